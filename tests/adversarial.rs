//! Adversarial requests against `air2 serve` as a process (so its memory can
//! be read from /proc): each gets a clear status code within a bounded time,
//! the process's peak memory stays bounded, and a client sending ordinary
//! requests all along is served throughout.
//!
//! The byte-level cases (unknown fields, deep nesting, garbage) go through a
//! raw-bytes codec, because the generated client can only send valid
//! messages.

mod support;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use air2::proto::air2::v1 as api;
use air2::proto::air2::v1::prediction_service_client::PredictionServiceClient;
use bytes::{Buf, BufMut};
use prost::Message;
use support::{ServerProcess, memory_mb, snapshot, snapshot_request, start_process, womd_records, womd_request};
use tonic::Code;
use tonic::codec::{Codec, DecodeBuf, Decoder, EncodeBuf, Encoder};
use tonic::transport::Channel;

/// Every adversarial request is answered within this (2-core CI machine,
/// debug-free release models; the slowest case rasterizes 10^6 map points).
const BOUND: Duration = Duration::from_secs(15);
/// The server's peak resident memory after all cases.
const MAX_PEAK_RSS_MB: u64 = 1024;

fn is_running(server: &mut ServerProcess) -> bool {
    server.child.try_wait().unwrap().is_none()
}

/// Sends and receives raw message bytes.
#[derive(Clone, Default)]
struct RawCodec;

struct RawEncoder;
struct RawDecoder;

impl Encoder for RawEncoder {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn encode(&mut self, item: Vec<u8>, dst: &mut EncodeBuf<'_>) -> Result<(), Self::Error> {
        dst.put_slice(&item);
        Ok(())
    }
}

impl Decoder for RawDecoder {
    type Item = Vec<u8>;
    type Error = tonic::Status;
    fn decode(&mut self, src: &mut DecodeBuf<'_>) -> Result<Option<Vec<u8>>, Self::Error> {
        Ok(Some(src.copy_to_bytes(src.remaining()).to_vec()))
    }
}

impl Codec for RawCodec {
    type Encode = Vec<u8>;
    type Decode = Vec<u8>;
    type Encoder = RawEncoder;
    type Decoder = RawDecoder;
    fn encoder(&mut self) -> RawEncoder {
        RawEncoder
    }
    fn decoder(&mut self) -> RawDecoder {
        RawDecoder
    }
}

async fn send_raw(channel: Channel, bytes: Vec<u8>) -> Result<Vec<u8>, tonic::Status> {
    let mut grpc = tonic::client::Grpc::new(channel).max_encoding_message_size(64 << 20);
    grpc.ready().await.map_err(|e| tonic::Status::unavailable(e.to_string()))?;
    let path = http::uri::PathAndQuery::from_static("/air2.v1.PredictionService/PredictInteraction");
    grpc.unary(tonic::Request::new(bytes), path, RawCodec).await.map(|r| r.into_inner())
}

/// What a case expects: a code and, for errors, text the message must hold.
enum Want {
    Ok,
    Invalid(&'static str),
}

fn varint(mut v: u64, out: &mut Vec<u8>) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn tag(field: u64, wire: u64, out: &mut Vec<u8>) {
    varint((field << 3) | wire, out);
}

/// Unknown fields of every wire type, as a protobuf fragment.
fn unknown_fields() -> Vec<u8> {
    let mut b = Vec::new();
    tag(1000, 0, &mut b);
    varint(12345, &mut b);
    tag(1001, 1, &mut b);
    b.extend_from_slice(&7u64.to_le_bytes());
    tag(1002, 2, &mut b);
    varint(5, &mut b);
    b.extend_from_slice(b"hello");
    tag(1003, 5, &mut b);
    b.extend_from_slice(&7u32.to_le_bytes());
    tag(1004, 3, &mut b); // a group with a field inside
    tag(1, 0, &mut b);
    varint(1, &mut b);
    tag(1004, 4, &mut b);
    b
}

type SetField = fn(&mut api::AgentState, f64);

fn cases() -> Vec<(String, Vec<u8>, Want)> {
    let enc = |r: api::PredictInteractionRequest| r.encode_to_vec();
    let mut out: Vec<(String, Vec<u8>, Want)> = Vec::new();

    // NaN and infinities in every number of an agent state and a map point.
    for bad in [f64::NAN, f64::INFINITY, f64::NEG_INFINITY] {
        let fields: [(&str, SetField); 7] = [
            ("x", |s, v| s.x = v),
            ("y", |s, v| s.y = v),
            ("heading", |s, v| s.heading = v as f32),
            ("velocity_x", |s, v| s.velocity_x = v as f32),
            ("velocity_y", |s, v| s.velocity_y = v as f32),
            ("length", |s, v| s.length = v as f32),
            ("width", |s, v| s.width = v as f32),
        ];
        for (name, set) in fields {
            let mut s = snapshot();
            set(&mut s.agents[1].history[10], bad);
            let want = Box::leak(format!("scene.snapshot.agents[1].history[10].{name}").into_boxed_str());
            out.push((format!("{bad} in {name}"), enc(snapshot_request(s, vec![1, 2])), Want::Invalid(want)));
        }
        let mut s = snapshot();
        s.map_features[0].points[7].y = bad;
        out.push((
            format!("{bad} in a map point"),
            enc(snapshot_request(s, vec![1, 2])),
            Want::Invalid("scene.snapshot.map_features[0].points[7].y"),
        ));
    }

    // 10^6 map points (the default limit) are served; one more is refused.
    let mut s = snapshot();
    s.map_features[0].points =
        (0..1_000_000).map(|i| api::Point2 { x: -5000.0 + i as f64 * 0.01, y: (i % 7) as f64 * 0.1 }).collect();
    out.push(("10^6 map points".into(), enc(snapshot_request(s.clone(), vec![1, 2])), Want::Ok));
    s.map_features.push(api::MapFeature {
        id: 11,
        points: vec![api::Point2 { x: 0.0, y: 1.0 }],
        ..s.map_features[0].clone()
    });
    out.push((
        "10^6 + 1 map points".into(),
        enc(snapshot_request(s, vec![1, 2])),
        Want::Invalid("scene.snapshot.map_features"),
    ));

    // 10^4 agents.
    let mut s = snapshot();
    let template = s.agents[1].clone();
    s.agents.extend((3..10_003).map(|id| api::Agent { id, ..template.clone() }));
    out.push(("10^4 agents".into(), enc(snapshot_request(s, vec![1, 2])), Want::Invalid("scene.snapshot.agents")));

    // A polyline of no points is refused (nothing to draw is a client bug);
    // one point is a legal, if degenerate, feature.
    for (n, want) in [(0, Want::Invalid("scene.snapshot.map_features[1].points")), (1, Want::Ok)] {
        let mut s = snapshot();
        s.map_features.push(api::MapFeature {
            id: 20,
            points: vec![api::Point2 { x: 1.0, y: 1.0 }; n],
            ..s.map_features[0].clone()
        });
        out.push((format!("a {n}-point polyline"), enc(snapshot_request(s, vec![1, 2])), want));
    }

    // Huge coordinates.
    let mut s = snapshot();
    for st in &mut s.agents[0].history {
        st.x = 1e9;
    }
    out.push((
        "an agent at 1e9 m".into(),
        enc(snapshot_request(s, vec![1, 2])),
        Want::Invalid("scene.snapshot.agents[0].history"),
    ));
    let mut s = snapshot();
    s.map_features[0].points[0].x = -1e9;
    out.push((
        "a map point at -1e9 m".into(),
        enc(snapshot_request(s, vec![1, 2])),
        Want::Invalid("scene.snapshot.map_features[0].points[0].x"),
    ));

    // Headings outside [-pi, pi] are angles like any other (checked against
    // the wrapped heading's answer in its own test below).
    let mut s = snapshot();
    for st in &mut s.agents[1].history {
        st.heading = 100.0;
    }
    out.push(("heading 100 rad".into(), enc(snapshot_request(s, vec![1, 2])), Want::Ok));

    // Duplicate ids, an empty scene, a missing pair.
    let mut s = snapshot();
    s.agents[1].id = 1;
    out.push((
        "duplicate agent ids".into(),
        enc(snapshot_request(s, vec![1, 2])),
        Want::Invalid("scene.snapshot.agents[1].id"),
    ));
    out.push((
        "an empty scene".into(),
        enc(snapshot_request(api::Scene::default(), vec![1, 2])),
        Want::Invalid("agent_ids[0]: no agent with id 1"),
    ));
    out.push(("the pair missing".into(), enc(snapshot_request(snapshot(), vec![])), Want::Invalid("agent_ids")));
    out.push(("an empty request".into(), Vec::new(), Want::Invalid("scene: must be set")));

    // A WOMD Scenario cut at several places.
    let record = womd_records().remove(0);
    for frac in [0.01, 0.3, 0.77, 0.999] {
        let cut = &record[..(record.len() as f64 * frac) as usize];
        out.push((format!("WOMD cut at {frac}"), enc(womd_request(cut)), Want::Invalid("scene.womd_scenario")));
    }

    // Unknown fields at the top level and inside the snapshot are ignored.
    let mut bytes = enc(snapshot_request(snapshot(), vec![1, 2]));
    bytes.extend(unknown_fields());
    out.push(("unknown top-level fields".into(), bytes, Want::Ok));
    let mut scene = snapshot().encode_to_vec();
    scene.extend(unknown_fields());
    let mut input = Vec::new();
    tag(1, 2, &mut input);
    varint(scene.len() as u64, &mut input);
    input.extend(scene);
    let mut bytes = Vec::new();
    tag(1, 2, &mut bytes);
    varint(input.len() as u64, &mut bytes);
    bytes.extend(input);
    for id in [1u64, 2] {
        tag(2, 0, &mut bytes);
        varint(id, &mut bytes);
    }
    out.push(("unknown fields inside the scene".into(), bytes, Want::Ok));

    // 100 000 nested groups: past prost's recursion limit.
    let mut deep = Vec::new();
    for _ in 0..100_000 {
        tag(1005, 3, &mut deep);
    }
    out.push(("100000 nested groups".into(), deep.clone(), Want::Invalid("request does not decode")));
    // The same inside the WOMD bytes.
    out.push(("nested groups in womd_scenario".into(), enc(womd_request(&deep)), Want::Invalid("scene.womd_scenario")));
    // Deeply nested length-delimited unknown fields.
    let mut nested = Vec::new();
    for _ in 0..2_000 {
        let mut outer = Vec::new();
        tag(1006, 2, &mut outer);
        varint(nested.len() as u64, &mut outer);
        outer.extend(nested);
        nested = outer;
    }
    let mut bytes = enc(snapshot_request(snapshot(), vec![1, 2]));
    bytes.extend(nested);
    out.push(("2000 nested unknown messages".into(), bytes, Want::Ok));
    // Garbage: an invalid wire type, a length past the end.
    out.push(("an invalid wire type".into(), vec![0x0f, 0x01], Want::Invalid("request does not decode")));
    out.push((
        "a length past the end".into(),
        vec![0x0a, 0xff, 0xff, 0x03, 0x00],
        Want::Invalid("request does not decode"),
    ));
    out
}

#[test]
fn adversarial_requests_get_clear_codes_in_bounded_time_and_memory() {
    // The 10^6-point cases need a message limit above the default 16 MiB.
    let mut server = start_process(&[("AIR2__SERVER__MAX_MESSAGE_BYTES", "33554432")]);
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let url = format!("http://{}", server.addr);
    let channel = rt.block_on(Channel::from_shared(url.clone()).unwrap().connect()).unwrap();

    // A well-behaved client, all along.
    let stop = Arc::new(AtomicBool::new(false));
    let served = Arc::new(AtomicUsize::new(0));
    let background = {
        let (stop, served, ch) = (stop.clone(), served.clone(), channel.clone());
        rt.spawn(async move {
            let mut c = PredictionServiceClient::new(ch);
            let record = womd_records().remove(1);
            while !stop.load(Ordering::Relaxed) {
                c.predict_interaction(womd_request(&record)).await.expect("an ordinary request fails");
                served.fetch_add(1, Ordering::Relaxed);
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        })
    };

    let (base_rss, _) = memory_mb(&server);
    let mut report = Vec::new();
    for (name, bytes, want) in cases() {
        let t = Instant::now();
        let got = rt.block_on(send_raw(channel.clone(), bytes));
        let took = t.elapsed();
        match (&want, &got) {
            (Want::Ok, Ok(body)) => {
                let r = api::PredictInteractionResponse::decode(&body[..]).unwrap();
                assert_eq!(r.modes.len(), 6, "{name}");
                assert!(r.modes.iter().all(|m| m.confidence.is_finite()), "{name}");
            }
            (Want::Invalid(text), Err(s)) => {
                assert_eq!(s.code(), Code::InvalidArgument, "{name}: {s:?}");
                assert!(s.message().contains(text), "{name}: {:?} lacks {text:?}", s.message());
            }
            (_, got) => panic!("{name}: unexpected {:?}", got.as_ref().map(|b| b.len())),
        }
        assert!(took < BOUND, "{name} took {took:?}");
        assert!(is_running(&mut server), "the server died on {name}");
        report.push(format!("{name}: {took:.1?}"));
    }
    stop.store(true, Ordering::Relaxed);
    rt.block_on(background).unwrap();
    let (rss, peak) = memory_mb(&server);
    eprintln!("{}\nRSS {base_rss} MiB before, {rss} MiB after, peak {peak} MiB", report.join("\n"));
    assert!(served.load(Ordering::Relaxed) > 0);
    assert!(peak < MAX_PEAK_RSS_MB, "peak RSS {peak} MiB");
}

/// A heading outside [-pi, pi] means the same as its wrapped value.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_heading_outside_pi_answers_like_its_wrapped_value() {
    let server = support::start(support::config()).await;
    let mut client = server.client().await;
    let with_heading = |h: f32| {
        let mut s = snapshot();
        for st in &mut s.agents[1].history {
            st.heading = h;
        }
        snapshot_request(s, vec![1, 2])
    };
    let a = client.predict_interaction(with_heading(0.3)).await.unwrap().into_inner();
    let b = client.predict_interaction(with_heading(0.3 + 4.0 * std::f32::consts::PI)).await.unwrap().into_inner();
    for (ma, mb) in a.modes.iter().zip(&b.modes) {
        assert!((ma.confidence - mb.confidence).abs() < 1e-3);
        for (ta, tb) in ma.trajectories.iter().zip(&mb.trajectories) {
            for (pa, pb) in ta.points.iter().zip(&tb.points) {
                assert!((pa.x - pb.x).abs() < 0.05 && (pa.y - pb.y).abs() < 0.05, "{pa:?} vs {pb:?}");
            }
        }
    }
    server.stop().await.unwrap();
}

//! The gRPC service end to end: a real server (the built-in default models)
//! on an ephemeral loopback port, a real tonic client.

mod support;

use std::time::Duration;

use air2::proto::air2::v1 as api;
use air2::service::ModelSources;
use air2::service::server::{DEFAULT_AIR, ModelSource};
use air2_core::scene::{Limits, Scene};
use support::*;
use tonic::Code;
use tonic_health::ServingStatus;

fn dist(a: &api::Point2, x: f64, y: f64) -> f64 {
    ((a.x - x).powi(2) + (a.y - y).powi(2)).sqrt()
}

/// The response invariants every interaction answer must satisfy; returns
/// the modes' first points per agent.
fn check_interaction(r: &api::PredictInteractionResponse, modes: usize, now: [[f64; 2]; 2]) {
    assert_eq!(r.modes.len(), modes);
    let mut sum = 0.0;
    for (i, m) in r.modes.iter().enumerate() {
        assert!((0.0..=1.0).contains(&m.confidence), "confidence {}", m.confidence);
        if i > 0 {
            assert!(m.confidence <= r.modes[i - 1].confidence, "modes sorted by confidence");
        }
        sum += m.confidence;
        assert_eq!(m.trajectories.len(), 2);
        for (k, t) in m.trajectories.iter().enumerate() {
            assert_eq!(t.points.len(), 80);
            assert!(t.points.iter().all(|p| p.x.is_finite() && p.y.is_finite()));
            let d = dist(&t.points[0], now[k][0], now[k][1]);
            assert!(d < 5.0, "mode {i} agent {k}: first point {d:.1} m from the agent");
        }
    }
    assert!(sum <= 1.0 + 1e-5, "confidences sum to {sum}");
    assert!(r.model.as_ref().is_some_and(|m| !m.name.is_empty()));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn womd_and_snapshot_round_trips() {
    let server = start(config()).await;
    let mut client = server.client().await;
    for record in womd_records() {
        let scene = Scene::from_womd_bytes(&record, &Limits::default(), "s").unwrap();
        let mut req = womd_request(&record);
        req.options = Some(api::InteractionOptions { num_modes: 0, include_marginals: true });
        let r = client.predict_interaction(req).await.unwrap().into_inner();
        assert_eq!(r.agent_ids, scene.objects_of_interest, "the WOMD pair is objects_of_interest");
        let now = [0, 1].map(|k| {
            let s = scene.current_state(scene.agent_index(r.agent_ids[k]).unwrap());
            [s.x, s.y]
        });
        check_interaction(&r, 6, now);
        // The same scene as the planner's snapshot gets the same answer.
        let scenario = <air2::proto::waymo::Scenario as prost::Message>::decode(&record[..]).unwrap();
        let snap = air2_core::scene::womd_to_snapshot(&scenario, "s").unwrap();
        let mut req = snapshot_request(snap, r.agent_ids.clone());
        req.options = Some(api::InteractionOptions { num_modes: 0, include_marginals: true });
        let s = client.predict_interaction(req).await.unwrap().into_inner();
        assert_eq!(s.modes.len(), r.modes.len());
        for (a, b) in s.modes.iter().zip(&r.modes) {
            assert!((a.confidence - b.confidence).abs() < 1e-5, "{} vs {}", a.confidence, b.confidence);
            let (p, q) = (&a.trajectories[1].points[79], &b.trajectories[1].points[79]);
            assert!((p.x - q.x).abs() < 1e-3 && (p.y - q.y).abs() < 1e-3);
        }
        assert_eq!(r.marginals.len(), 2);
        for (m, id) in r.marginals.iter().zip(&r.agent_ids) {
            assert_eq!(m.agent_id, *id);
            assert!(m.modes.windows(2).all(|w| w[0].confidence >= w[1].confidence));
            let s: f32 = m.modes.iter().map(|x| x.confidence).sum();
            assert!((s - 1.0).abs() < 1e-3, "marginal over all anchors sums to 1, got {s}");
        }
    }
    let mut req = snapshot_request(snapshot(), vec![2, 1]);
    req.options = Some(api::InteractionOptions { num_modes: 3, include_marginals: false });
    let r = client.predict_interaction(req).await.unwrap().into_inner();
    assert_eq!(r.agent_ids, [2, 1]);
    assert!(r.marginals.is_empty());
    check_interaction(&r, 3, [[0.0, 20.0], [0.0, 0.0]]);
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn motion_and_model_info() {
    let server = start(config()).await;
    let mut client = server.client().await;
    let record = &womd_records()[0];
    let scene = Scene::from_womd_bytes(record, &Limits::default(), "s").unwrap();
    let req = api::PredictMotionRequest { scene: womd_request(record).scene, agent_ids: vec![], max_modes: 3 };
    let r = client.predict_motion(req).await.unwrap().into_inner();
    let ids: Vec<i64> = r.agents.iter().map(|a| a.agent_id).collect();
    assert_eq!(ids, scene.tracks_to_predict);
    for a in &r.agents {
        assert_eq!(a.modes.len(), 3);
        let s = scene.current_state(scene.agent_index(a.agent_id).unwrap());
        for m in &a.modes {
            let t = m.trajectory.as_ref().unwrap();
            assert_eq!(t.points.len(), 80);
            assert!(dist(&t.points[0], s.x, s.y) < 5.0);
        }
    }
    let info = client.get_model_info(api::GetModelInfoRequest {}).await.unwrap().into_inner();
    assert_eq!(info.models.len(), 2, "AIR then AIR²");
    assert_eq!(info.models[0].kind, api::ModelKind::Air as i32);
    assert_eq!(info.models[1].kind, api::ModelKind::Air2 as i32);
    assert_eq!(info.models[0].model, r.model);
    for m in &info.models {
        assert_eq!(m.contract_version, air2_core::contract::CONTRACT_VERSION);
        assert_eq!(m.raster.as_ref().unwrap().width, 448);
        assert_eq!(m.anchors.iter().map(|a| a.count).collect::<Vec<_>>(), [32, 8, 30]);
        air2_core::contract::ModelMetadata::from_json(Some(&m.metadata_json)).unwrap();
    }
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn each_validation_error_is_invalid_argument_naming_its_field() {
    let server = start(config()).await;
    let mut client = server.client().await;
    let mut nan = snapshot();
    nan.agents[0].history[3].x = f64::NAN;
    let mut untyped = snapshot();
    untyped.agents[1].r#type = 0;
    let mut short = snapshot();
    short.agents[0].history.pop();
    let mut far = snapshot();
    far.agents[1].history[10].y = 1e9;
    let record = &womd_records()[0];
    let cases: Vec<(api::PredictInteractionRequest, &str)> = vec![
        (api::PredictInteractionRequest { scene: None, agent_ids: vec![1, 2], options: None }, "scene: must be set"),
        (snapshot_request(nan, vec![1, 2]), "scene.snapshot.agents[0].history[3].x"),
        (snapshot_request(untyped, vec![1, 2]), "scene.snapshot.agents[1].type"),
        (snapshot_request(short, vec![1, 2]), "scene.snapshot.agents[0].history"),
        (snapshot_request(far, vec![1, 2]), "scene.snapshot.agents[1].history[10].y"),
        (snapshot_request(snapshot(), vec![1, 1]), "agent_ids[1]"),
        (snapshot_request(snapshot(), vec![1]), "agent_ids: must name exactly 2"),
        (snapshot_request(snapshot(), vec![]), "agent_ids: must name exactly 2"),
        (snapshot_request(snapshot(), vec![1, 99]), "agent_ids[1]: no agent with id 99"),
        (
            api::PredictInteractionRequest {
                options: Some(api::InteractionOptions { num_modes: 65, include_marginals: false }),
                ..snapshot_request(snapshot(), vec![1, 2])
            },
            "options.num_modes",
        ),
        (womd_request(&record[..record.len() / 2]), "scene.womd_scenario"),
    ];
    for (req, field) in cases {
        let s = client.predict_interaction(req).await.unwrap_err();
        assert_eq!(s.code(), Code::InvalidArgument, "{field}: {s:?}");
        assert!(s.message().contains(field), "{:?} does not name {field}", s.message());
    }
    let motion = api::PredictMotionRequest {
        scene: snapshot_request(snapshot(), vec![]).scene,
        agent_ids: vec![1],
        max_modes: 33,
    };
    let s = client.predict_motion(motion).await.unwrap_err();
    assert_eq!(s.code(), Code::InvalidArgument);
    assert!(s.message().contains("max_modes"), "{}", s.message());
    // And the server still answers.
    client.predict_interaction(snapshot_request(snapshot(), vec![1, 2])).await.unwrap();
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn overload_is_shed_at_once_and_the_server_recovers() {
    let mut cfg = config();
    cfg.server.max_concurrent_requests = 1;
    cfg.server.max_queued_requests = 1;
    let server = start(cfg).await;
    let client = server.client().await;
    let record = womd_records().remove(0);
    let mut tasks = Vec::new();
    for _ in 0..16 {
        let (mut c, req) = (client.clone(), womd_request(&record));
        tasks.push(tokio::spawn(async move {
            let t = std::time::Instant::now();
            (c.predict_interaction(req).await.map(|_| ()).map_err(|s| s.code()), t.elapsed())
        }));
    }
    let (mut ok, mut shed) = (0, 0);
    for t in tasks {
        match t.await.unwrap() {
            (Ok(()), _) => ok += 1,
            (Err(Code::ResourceExhausted), d) => {
                shed += 1;
                assert!(d < Duration::from_secs(1), "shedding is immediate, took {d:?}");
            }
            (Err(c), _) => panic!("unexpected {c:?}"),
        }
    }
    assert!(ok >= 1 && shed >= 1, "ok {ok}, shed {shed}");
    let mut c = client.clone();
    c.predict_interaction(womd_request(&record)).await.expect("recovers once the load is gone");
    server.stop().await.unwrap();
}

/// One pipeline slot and the overload rule at test speed (a 2 ms target, a
/// 10 ms span), with the given depth.
fn one_slot_shedding(depth: usize) -> air2::service::Config {
    let mut cfg = config();
    cfg.server.max_concurrent_requests = 1;
    cfg.server.max_queued_requests = 256;
    cfg.server.queue_target_ms = 2;
    cfg.server.queue_standing_ms = 10;
    cfg.server.queue_shed_depth = depth;
    cfg
}

/// `n` interaction requests at once; how long each took, or its status.
async fn wave(
    client: &api::prediction_service_client::PredictionServiceClient<tonic::transport::Channel>,
    record: &[u8],
    n: usize,
) -> Vec<Result<Duration, tonic::Status>> {
    let tasks: Vec<_> = (0..n)
        .map(|_| {
            let (mut c, req) = (client.clone(), womd_request(record));
            tokio::spawn(async move {
                let t = std::time::Instant::now();
                c.predict_interaction(req).await.map(|_| t.elapsed())
            })
        })
        .collect();
    let mut out = Vec::new();
    for t in tasks {
        out.push(t.await.unwrap());
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_standing_queue_sheds_after_the_target_wait_and_the_server_recovers() {
    let server = start(one_slot_shedding(4)).await;
    let client = server.client().await;
    let record = womd_records().remove(0);
    // Sequential requests never queue: none is shed.
    for _ in 0..5 {
        client.clone().predict_interaction(womd_request(&record)).await.expect("no queue, no shedding");
    }
    // Waves of 24 at once: far more waiting than the one slot takes, and
    // deeper than 4.
    let (mut ok, mut shed) = (0, 0);
    for _ in 0..4 {
        for r in wave(&client, &record, 24).await {
            match r {
                Ok(_) => ok += 1,
                Err(s) => {
                    assert_eq!(s.code(), Code::ResourceExhausted, "{s:?}");
                    assert!(s.message().contains("in a standing queue"), "{}", s.message());
                    shed += 1;
                }
            }
        }
    }
    assert!(ok >= 4 && shed >= 1, "ok {ok}, shed {shed}");
    // Once the queue has drained, requests are served again.
    for _ in 0..3 {
        client.clone().predict_interaction(womd_request(&record)).await.expect("recovered");
    }
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_queue_no_deeper_than_the_shed_depth_is_served_however_long_it_stands() {
    // A dip in capacity: a few more requests than the one slot takes wait
    // for far longer than queue_standing_ms, but never more than
    // queue_shed_depth of them, so none is shed.
    let server = start(one_slot_shedding(8)).await;
    let client = server.client().await;
    let record = womd_records().remove(0);
    let mut slowest = Duration::ZERO;
    for _ in 0..3 {
        for r in wave(&client, &record, 6).await {
            slowest = slowest.max(r.expect("a queue of five is served, not shed"));
        }
    }
    // The last of each wave waited for five others: a standing queue, far
    // past the 10 ms span.
    assert!(slowest > Duration::from_millis(30), "the queue stood: {slowest:?}");
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn expired_deadlines_are_deadline_exceeded() {
    // Called on the service itself: every tonic client also enforces the
    // `grpc-timeout` it sends, answering CANCELLED locally, which would hide
    // what the server does (grpc-go and grpc-java clients do the same but
    // say DEADLINE_EXCEEDED).
    use air2::service::codec::Encoded;
    use air2::service::raw::prediction_service_server::PredictionService;
    let cfg = config();
    let sources = ModelSources::from_config(&cfg).unwrap();
    let pipeline = air2::service::server::load_pipeline(&cfg, &sources).unwrap();
    let state = std::sync::Arc::new(air2::service::grpc::State::default());
    let _ = state.pipeline.set(std::sync::Arc::new(pipeline));
    let service = air2::service::grpc::Service::new(state);
    let record = womd_records().remove(0);
    let call = |timeout: &str| {
        let mut req = tonic::Request::new(Encoded::from_message(&womd_request(&record)));
        req.metadata_mut().insert("grpc-timeout", timeout.parse().unwrap());
        service.predict_interaction(req)
    };
    for timeout in ["1m", "2000u", "1n"] {
        let s = call(timeout).await.unwrap_err();
        assert_eq!(s.code(), Code::DeadlineExceeded, "{timeout}: {s:?}");
    }
    call("30S").await.expect("a generous deadline is met");
    assert_eq!(call("12x").await.unwrap_err().code(), Code::InvalidArgument, "a malformed grpc-timeout is refused");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn health_follows_loading_serving_and_draining() {
    let mut cfg = config();
    cfg.models.warmup_runs = 60; // long enough to observe loading
    let sources = ModelSources::from_config(&cfg).unwrap();
    let mut server = spawn(cfg, sources).await;
    let first = loop {
        match server.health().await {
            Ok(s) => break s,
            Err(_) => tokio::time::sleep(Duration::from_millis(5)).await,
        }
    };
    assert_eq!(first, ServingStatus::NotServing, "not serving while the models load");
    let s = server.client().await.predict_interaction(snapshot_request(snapshot(), vec![1, 2])).await.unwrap_err();
    assert_eq!(s.code(), Code::Unavailable);
    server.wait_for(ServingStatus::Serving, Duration::from_secs(120)).await;

    // A watcher sees NOT_SERVING as soon as the drain starts.
    let channel = tonic::transport::Channel::from_shared(server.url()).unwrap().connect().await.unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let mut watch = health
        .watch(tonic_health::pb::HealthCheckRequest { service: "air2.v1.PredictionService".into() })
        .await
        .unwrap()
        .into_inner();
    let serving = tonic_health::pb::health_check_response::ServingStatus::Serving as i32;
    assert_eq!(watch.message().await.unwrap().unwrap().status, serving);
    server.begin_shutdown();
    let next = tokio::time::timeout(Duration::from_secs(10), watch.message()).await.unwrap();
    let not_serving = tonic_health::pb::health_check_response::ServingStatus::NotServing as i32;
    assert_eq!(next.unwrap().unwrap().status, not_serving);
    drop(watch);
    tokio::time::timeout(Duration::from_secs(20), server.task).await.unwrap().unwrap().unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn graceful_shutdown_answers_every_in_flight_request() {
    let mut server = start(config()).await;
    let client = server.client().await;
    let record = womd_records().remove(0);
    let tasks: Vec<_> = (0..8)
        .map(|_| {
            let (mut c, req) = (client.clone(), womd_request(&record));
            tokio::spawn(async move { c.predict_interaction(req).await.map(|_| ()) })
        })
        .collect();
    tokio::time::sleep(Duration::from_millis(15)).await;
    server.begin_shutdown();
    for t in tasks {
        t.await.unwrap().expect("in-flight requests are answered during the drain");
    }
    tokio::time::timeout(Duration::from_secs(20), server.task).await.unwrap().unwrap().unwrap();
    let again = tonic::transport::Channel::from_shared(format!("http://{}", server.addr)).unwrap().connect().await;
    assert!(again.is_err(), "no new connections after shutdown");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_model_files_stop_start_up_with_clear_errors() {
    let mut cfg = config();
    cfg.models.air = Some("/nonexistent/air.onnx".into());
    let e = ModelSources::from_config(&cfg).err().unwrap().to_string();
    assert!(e.contains("/nonexistent/air.onnx"), "{e}");

    let good = ModelSources::from_config(&config()).unwrap();
    let corrupt = ModelSources {
        air: ModelSource { name: "corrupt.onnx".into(), bytes: b"not onnx"[..].into() },
        ..good.clone()
    };
    let swapped = ModelSources { air2: vec![ModelSource::builtin("air-as-air2", DEFAULT_AIR)], ..good.clone() };
    for (sources, want) in [(corrupt, "model corrupt.onnx"), (swapped, "expected an Air2 model")] {
        let server = spawn(config(), sources).await;
        let e = tokio::time::timeout(Duration::from_secs(60), server.task).await.unwrap().unwrap().unwrap_err();
        assert!(e.to_string().contains(want), "{e}");
    }
}

async fn http_get(addr: std::net::SocketAddr, path: &str) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    s.write_all(format!("GET {path} HTTP/1.0\r\nHost: x\r\n\r\n").as_bytes()).await.unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).await.unwrap();
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn metrics_report_requests_stages_and_batches() {
    let server = start(config()).await;
    let mut client = server.client().await;
    client.predict_interaction(womd_request(&womd_records()[0])).await.unwrap();
    client.predict_interaction(snapshot_request(snapshot(), vec![1])).await.unwrap_err();
    let body = http_get(server.metrics, "/metrics").await;
    for want in [
        "air2_requests_total{method=\"PredictInteraction\",code=\"OK\"}",
        "air2_requests_total{method=\"PredictInteraction\",code=\"INVALID_ARGUMENT\"}",
        "air2_request_duration_seconds_bucket{method=\"PredictInteraction\"",
        "air2_stage_duration_seconds_bucket{stage=\"prepare\"",
        "air2_stage_duration_seconds_bucket{stage=\"rerasterize\"",
        "air2_stage_duration_seconds_bucket{stage=\"inference\"",
        "air2_stage_duration_seconds_bucket{stage=\"admission\"",
        "air2_stage_duration_seconds_bucket{stage=\"postprocess\"",
        "air2_batch_size_bucket{model=\"air2\"",
        "air2_in_flight_requests",
        "air2_model_info{role=\"joint\"",
    ] {
        assert!(body.contains(want), "/metrics lacks {want}:\n{body}");
    }
    server.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_ensemble_of_one_model_twice_answers_like_the_model() {
    let single = start(config()).await;
    let cfg = config();
    let mut sources = ModelSources::from_config(&cfg).unwrap();
    sources.air2.push(sources.air2[0].clone());
    let ensemble = spawn(cfg, sources).await;
    ensemble.wait_for(ServingStatus::Serving, Duration::from_secs(120)).await;
    let record = womd_records().remove(0);
    let a = single.client().await.predict_interaction(womd_request(&record)).await.unwrap().into_inner();
    let b = ensemble.client().await.predict_interaction(womd_request(&record)).await.unwrap().into_inner();
    assert_eq!(a.modes.len(), b.modes.len());
    for (x, y) in a.modes.iter().zip(&b.modes) {
        assert!((x.confidence - y.confidence).abs() < 1e-6);
        for (tx, ty) in x.trajectories.iter().zip(&y.trajectories) {
            for (p, q) in tx.points.iter().zip(&ty.points) {
                assert!((p.x - q.x).abs() < 1e-4 && (p.y - q.y).abs() < 1e-4);
            }
        }
    }
    let info = ensemble.client().await.get_model_info(api::GetModelInfoRequest {}).await.unwrap().into_inner();
    assert_eq!(info.models.len(), 3, "AIR and both members");

    // Members must agree on what anchor i means.
    let meta = air2_core::contract::ModelMetadata::from_json(Some(&info.models[1].metadata_json)).unwrap();
    let spec = air2::inference::JointSpec::new(meta.clone()).unwrap();
    let mut other = meta.clone();
    other.anchors.pedestrian = other.anchors.vehicle.clone();
    assert!(spec.check_ensemble(&other).unwrap_err().to_string().contains("anchors"));
    assert!(spec.check_ensemble(&meta).is_ok());
    single.stop().await.unwrap();
    ensemble.stop().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_message_over_the_size_limit_is_refused_and_the_server_serves_on() {
    let mut cfg = config();
    cfg.server.max_message_bytes = 64 << 10;
    let server = start(cfg).await;
    let mut client = server.client().await;
    let record = womd_records().remove(0);
    assert!(record.len() > 64 << 10, "the fixture scenario is larger than the limit");
    let s = client.predict_interaction(womd_request(&record)).await.unwrap_err();
    assert!(matches!(s.code(), Code::OutOfRange | Code::ResourceExhausted), "{s:?}");
    assert!(s.message().contains("message length too large") || s.message().contains("too large"), "{}", s.message());
    client.predict_interaction(snapshot_request(snapshot(), vec![1, 2])).await.expect("small requests still served");
    server.stop().await.unwrap();
}

/// An overloaded client on one connection (a planner's channel) must be
/// shed, not left to queue inside its own channel for a stream: with the
/// stream limit above pipeline + queue the calls past them are refused at
/// once; with it below, none is refused, the failure `Config::warnings`
/// names at start-up.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn one_connection_past_the_queue_is_shed_not_held_in_the_client() {
    let record = womd_records().remove(0);
    for (streams, want_shed) in [(16u32, true), (4, false)] {
        let mut cfg = config();
        cfg.server.max_concurrent_requests = 1;
        cfg.server.max_queued_requests = 3;
        cfg.server.max_concurrent_streams = streams;
        assert_eq!(cfg.warnings().is_empty(), want_shed, "{streams} streams: {:?}", cfg.warnings());
        let server = start(cfg).await;
        let client = server.client().await; // one channel: one HTTP/2 connection
        // One call first, as a planner's long-lived channel has made: until
        // the client has the server's SETTINGS it does not know the stream
        // limit, and streams it opens past it are reset (REFUSED_STREAM,
        // UNAVAILABLE here), which is not what this test is about.
        client.clone().predict_interaction(womd_request(&record)).await.expect("the first call is served");
        let (mut ok, mut shed) = (0, 0);
        for r in wave(&client, &record, 16).await {
            match r {
                Ok(_) => ok += 1,
                Err(s) => {
                    assert_eq!(s.code(), Code::ResourceExhausted, "{s:?}");
                    shed += 1;
                }
            }
        }
        if want_shed {
            // 16 calls at once against 1 running + 3 queued.
            assert!(shed >= 1 && ok >= 4, "{streams} streams: ok {ok}, shed {shed}");
        } else {
            assert_eq!((ok, shed), (16, 0), "{streams} streams: the excess waited in the client, unshed");
        }
        server.stop().await.unwrap();
    }
}

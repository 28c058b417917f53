//! Faults behind the API, through a real gRPC server and the built-in
//! models: an ONNX Runtime error in one batch fails exactly that batch's
//! requests (INTERNAL, with the runtime's message) and the next batch is
//! served; clients that hang up at any stage leak nothing (no call counted
//! active, no pipeline slot held).
//!
//! The pipeline is assembled by hand here, as `server::load_pipeline` does,
//! so that one backend can be wrapped in a fault injector. The injected
//! fault is a genuine ONNX Runtime error: the batch is handed to the real
//! session as an image of the wrong size, which the model's fixed input
//! shape refuses.

mod support;

use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use air2::inference::{AirSpec, Backend, InferenceError, JointSpec, OrtBackend, Outputs, Rows, load_backend};
use air2::proto::air2::v1::prediction_service_client::PredictionServiceClient;
use air2::runtime::SessionOptions;
use air2::service::batcher::{BatchPolicy, Batcher, Sessions};
use air2::service::grpc::State;
use air2::service::pipeline::{Pipeline, PipelineLimits, Served};
use air2::service::server::{DEFAULT_AIR, DEFAULT_AIR2};
use air2_core::contract::ModelKind;
use air2_core::scene::Limits;
use support::{womd_records, womd_request};
use tonic::Code;
use tonic::transport::Channel;

/// The real session, except that call number `fail_on` gets a malformed
/// batch.
struct Flaky {
    inner: OrtBackend,
    calls: Arc<AtomicUsize>,
    fail_on: usize,
    /// Rows of the batch that failed.
    failed_rows: Arc<AtomicUsize>,
}

impl Backend for Flaky {
    fn run(&mut self, rows: &Rows) -> Result<Outputs, InferenceError> {
        if self.calls.fetch_add(1, Ordering::SeqCst) == self.fail_on {
            self.failed_rows.store(rows.n, Ordering::SeqCst);
            let mut bad = rows.clone();
            bad.height /= 2;
            bad.chw = 3 * bad.height * bad.width;
            bad.image.truncate(bad.n * bad.chw);
            return self.inner.run(&bad);
        }
        self.inner.run(rows)
    }
}

struct Harness {
    channel: Channel,
    state: Arc<State>,
    air_calls: Arc<AtomicUsize>,
    failed_rows: Arc<AtomicUsize>,
}

async fn start(fail_on: usize, policy: BatchPolicy, max_concurrent: usize, max_queued: usize) -> Harness {
    let opts = SessionOptions { intra_threads: 1, spinning: false };
    let (air_meta, air_backend) = load_backend(DEFAULT_AIR, ModelKind::Air, &opts).unwrap();
    let (joint_meta, joint_backend) = load_backend(DEFAULT_AIR2, ModelKind::Air2, &opts).unwrap();
    let (air_calls, failed_rows) = (Arc::new(AtomicUsize::new(0)), Arc::new(AtomicUsize::new(0)));
    let flaky = Flaky { inner: air_backend, calls: air_calls.clone(), fail_on, failed_rows: failed_rows.clone() };
    let air = Served {
        spec: Arc::new(AirSpec::new(air_meta).unwrap()),
        batcher: Batcher::spawn("air", Sessions::uniform(vec![Box::new(flaky)]), policy.clone()),
    };
    let joint = Served {
        spec: Arc::new(JointSpec::new(joint_meta).unwrap()),
        batcher: Batcher::spawn("air2", Sessions::uniform(vec![Box::new(joint_backend)]), policy),
    };
    let limits = PipelineLimits {
        scene: Limits::default(),
        max_concurrent,
        max_queued,
        max_queue_wait: None,
        queue_target: None,
        queue_standing: std::time::Duration::ZERO,
        queue_shed_depth: 0,
        raster_workers: 4,
        motion_chunk: 8,
        max_motion_agents: 64,
        max_drawn_pixels: air2_core::raster::DEFAULT_MAX_DRAWN_PIXELS,
    };
    let state = Arc::new(State::default());
    assert!(state.pipeline.set(Arc::new(Pipeline::new(air, vec![joint], limits, Arc::default()))).is_ok());
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let incoming = tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true));
    let service = air2::service::grpc::routes(state.clone(), 32 << 20);
    tokio::spawn(tonic::transport::Server::builder().add_service(service).serve_with_incoming(incoming));
    let channel = Channel::from_shared(format!("http://{addr}")).unwrap().connect().await.unwrap();
    Harness { channel, state, air_calls, failed_rows }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn an_onnx_runtime_error_fails_only_its_batch() {
    // Batches of up to 3 requests (6 images); the first AIR call fails.
    let policy = BatchPolicy { max_batch_size: 6, max_batch_delay: Duration::from_millis(300) };
    let h = start(0, policy, 8, 8).await;
    let records = womd_records();
    let burst = |n: usize| {
        let tasks: Vec<_> = (0..n)
            .map(|i| {
                let (mut c, req) =
                    (PredictionServiceClient::new(h.channel.clone()), womd_request(&records[i % records.len()]));
                tokio::spawn(async move { c.predict_interaction(req).await })
            })
            .collect();
        async move {
            let mut out = Vec::new();
            for t in tasks {
                out.push(t.await.unwrap());
            }
            out
        }
    };
    let first = burst(3).await;
    let failed: Vec<_> = first.iter().filter_map(|r| r.as_ref().err()).collect();
    for s in &failed {
        assert_eq!(s.code(), Code::Internal, "{s:?}");
        assert!(s.message().contains("ONNX Runtime"), "the message says what failed: {}", s.message());
    }
    assert!(!failed.is_empty());
    assert_eq!(failed.len() * 2, h.failed_rows.load(Ordering::SeqCst), "exactly the failed batch's requests fail");
    // Requests that were in other batches, and every later batch, succeed.
    for r in burst(3).await {
        let r = r.expect("the next batches are served");
        assert_eq!(r.into_inner().modes.len(), 6);
    }
    assert!(h.air_calls.load(Ordering::SeqCst) >= 2);
    assert_eq!(h.state.active.load(Ordering::SeqCst), 0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn clients_that_hang_up_mid_request_leak_nothing() {
    let policy = BatchPolicy { max_batch_size: 0, max_batch_delay: Duration::ZERO };
    let (max_concurrent, max_queued) = (2, 2);
    let h = start(usize::MAX, policy, max_concurrent, max_queued).await;
    let record = womd_records().remove(0);
    // Time one request, then hang up at points spread over its life
    // (queued, rasterizing, waiting for a session, in inference).
    let mut c = PredictionServiceClient::new(h.channel.clone());
    let t = Instant::now();
    c.predict_interaction(womd_request(&record)).await.unwrap();
    let full = t.elapsed();
    let mut hangups = Vec::new();
    for i in 0..24u32 {
        let (mut c, req) = (c.clone(), womd_request(&record));
        let after = full.mul_f64(f64::from(i % 8) / 8.0) + Duration::from_micros(200);
        hangups.push(tokio::spawn(async move { tokio::time::timeout(after, c.predict_interaction(req)).await }));
    }
    for t in hangups {
        let _ = t.await.unwrap();
    }
    let t = Instant::now();
    while h.state.active.load(Ordering::SeqCst) != 0 {
        assert!(t.elapsed() < Duration::from_secs(5), "calls still counted active after their clients left");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    // Abandoned work keeps its slot until it stops (so it can never run
    // beside more admitted work than the limits allow), and it stops soon:
    // it is cancelled.
    let pipeline = h.state.pipeline.get().unwrap().clone();
    let t = Instant::now();
    while pipeline.admitted() != 0 {
        assert!(t.elapsed() < Duration::from_secs(5), "abandoned work still holds slots after 5 s");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    // Every slot is free again: a burst of exactly the admission capacity is
    // served without any RESOURCE_EXHAUSTED.
    let tasks: Vec<_> = (0..max_concurrent + max_queued)
        .map(|_| {
            let (mut c, req) = (c.clone(), womd_request(&record));
            tokio::spawn(async move { c.predict_interaction(req).await.map(drop) })
        })
        .collect();
    for t in tasks {
        t.await.unwrap().expect("no slot leaked by the hung-up calls");
    }
}

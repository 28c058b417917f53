//! A real server on ephemeral loopback ports, for integration tests: the
//! built-in default models, the library's `serve`, a tonic client.

#![allow(dead_code)]

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use air2::proto::air2::v1 as api;
use air2::proto::air2::v1::prediction_service_client::PredictionServiceClient;
use air2::service::{Config, ModelSources, ServeError};
use tonic::transport::Channel;
use tonic_health::ServingStatus;

pub const FIXTURE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/intersections.tfrecord");

pub struct TestServer {
    pub addr: SocketAddr,
    pub metrics: SocketAddr,
    shutdown: Option<tokio::sync::oneshot::Sender<()>>,
    pub task: tokio::task::JoinHandle<Result<(), ServeError>>,
}

/// A config for tests: loopback, small pools.
pub fn config() -> Config {
    let mut c = Config::default();
    c.server.addr = "127.0.0.1:0".parse().unwrap();
    c.server.metrics_addr = "127.0.0.1:0".parse().unwrap();
    c.server.drain_timeout_s = 30.0;
    c.models.warmup_runs = 1;
    // Tests send bursts larger than the pipeline and expect them queued, not
    // cut short by the overload detection (the shedding tests set their own).
    c.server.max_queue_wait_ms = 0;
    c.server.queue_target_ms = 0;
    c
}

/// Starts a server; does not wait for it to be ready.
pub async fn spawn(cfg: Config, sources: ModelSources) -> TestServer {
    let grpc = tokio::net::TcpListener::bind(cfg.server.addr).await.unwrap();
    let metrics = tokio::net::TcpListener::bind(cfg.server.metrics_addr).await.unwrap();
    let (addr, metrics_addr) = (grpc.local_addr().unwrap(), metrics.local_addr().unwrap());
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let task = tokio::spawn(air2::service::serve(cfg, grpc, Some(metrics), sources, async move {
        let _ = rx.await;
    }));
    TestServer { addr, metrics: metrics_addr, shutdown: Some(tx), task }
}

/// Starts a server with the built-in models and waits until SERVING.
pub async fn start(cfg: Config) -> TestServer {
    let sources = ModelSources::from_config(&cfg).unwrap();
    let s = spawn(cfg, sources).await;
    s.wait_for(ServingStatus::Serving, Duration::from_secs(120)).await;
    s
}

impl TestServer {
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    pub async fn health(&self) -> Result<ServingStatus, String> {
        air2::service::check_health(&self.url(), "", Duration::from_secs(5)).await
    }

    pub async fn wait_for(&self, want: ServingStatus, limit: Duration) {
        let t = Instant::now();
        loop {
            if self.health().await.ok() == Some(want) {
                return;
            }
            assert!(t.elapsed() < limit, "server not {want:?} after {limit:?}");
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    pub async fn client(&self) -> PredictionServiceClient<Channel> {
        PredictionServiceClient::connect(self.url()).await.unwrap().max_decoding_message_size(64 << 20)
    }

    /// Starts the drain (as SIGTERM would).
    pub fn begin_shutdown(&mut self) {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
    }

    pub async fn stop(mut self) -> Result<(), ServeError> {
        self.begin_shutdown();
        self.task.await.unwrap()
    }
}

/// The fixture's serialized WOMD scenarios.
pub fn womd_records() -> Vec<Vec<u8>> {
    air2_core::tfrecord::RecordReader::open(FIXTURE).unwrap().map(|r| r.unwrap()).collect()
}

pub fn womd_request(record: &[u8]) -> api::PredictInteractionRequest {
    api::PredictInteractionRequest {
        scene: Some(api::SceneInput { scene: Some(api::scene_input::Scene::WomdScenario(record.to_vec().into())) }),
        agent_ids: vec![],
        options: None,
    }
}

/// A small hand-made snapshot: two vehicles driving east 20 m apart, a lane.
pub fn snapshot() -> api::Scene {
    let agent = |id: i64, y: f64| api::Agent {
        id,
        r#type: api::AgentType::Vehicle as i32,
        is_sdc: id == 1,
        history: (0..11)
            .map(|t| api::AgentState {
                x: -10.0 + t as f64,
                y,
                heading: 0.0,
                velocity_x: 10.0,
                velocity_y: 0.0,
                length: 4.5,
                width: 2.0,
                valid: true,
            })
            .collect(),
    };
    api::Scene {
        agents: vec![agent(1, 0.0), agent(2, 20.0)],
        map_features: vec![api::MapFeature {
            id: 10,
            kind: api::MapFeatureKind::Lane as i32,
            womd_type: Some(api::map_feature::WomdType::LaneType(api::LaneType::SurfaceStreet as i32)),
            points: (0..100).map(|i| api::Point2 { x: -50.0 + i as f64, y: 0.0 }).collect(),
        }],
        traffic_signals: vec![],
    }
}

pub fn snapshot_request(scene: api::Scene, ids: Vec<i64>) -> api::PredictInteractionRequest {
    api::PredictInteractionRequest {
        scene: Some(api::SceneInput { scene: Some(api::scene_input::Scene::Snapshot(scene)) }),
        agent_ids: ids,
        options: None,
    }
}

/// `air2 serve` as a child process on free loopback ports (killed on drop),
/// for tests that need a real process: signals, exit codes, its memory.
pub const BIN: &str = env!("CARGO_BIN_EXE_air2");

pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// `air2 health` against `addr`: true only if SERVING.
pub fn health(addr: &str) -> bool {
    std::process::Command::new(BIN)
        .args(["health", "--addr", addr, "--timeout", "2"])
        .output()
        .unwrap()
        .status
        .success()
}

pub struct ServerProcess {
    pub child: std::process::Child,
    pub addr: String,
    pub metrics: String,
}

impl Drop for ServerProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The process's (VmRSS, VmHWM) in MiB, from /proc.
pub fn memory_mb(server: &ServerProcess) -> (u64, u64) {
    let status = std::fs::read_to_string(format!("/proc/{}/status", server.child.id())).unwrap();
    let field = |name: &str| {
        let line = status.lines().find(|l| l.starts_with(name)).unwrap();
        line.split_whitespace().nth(1).unwrap().parse::<u64>().unwrap() / 1024
    };
    (field("VmRSS:"), field("VmHWM:"))
}

/// Starts `air2 serve` with `extra_env` and waits until it is SERVING.
pub fn start_process(extra_env: &[(&str, &str)]) -> ServerProcess {
    use std::process::{Command, Stdio};
    let addr = format!("127.0.0.1:{}", free_port());
    let metrics = format!("127.0.0.1:{}", free_port());
    let mut cmd = Command::new(BIN);
    cmd.args(["serve", "--addr", &addr, "--metrics-addr", &metrics]).stdout(Stdio::null());
    // AIR2_TEST_SERVER_LOG=1 shows the server's log while debugging a test.
    if std::env::var_os("AIR2_TEST_SERVER_LOG").is_none() {
        cmd.stderr(Stdio::null());
    }
    for (k, v) in extra_env {
        cmd.env(k, v);
    }
    let server = ServerProcess { child: cmd.spawn().unwrap(), addr, metrics };
    let t = Instant::now();
    while !health(&server.addr) {
        assert!(t.elapsed() < Duration::from_secs(120), "server did not become SERVING");
        std::thread::sleep(Duration::from_millis(100));
    }
    server
}

//! `air2_loadtest` and `air2 loadtest` against a fake in-process server,
//! and the WOMD -> snapshot conversion the load tester sends by default.
//!
//! The fake answers after a fixed sleep with a fixed-size response and sheds
//! every 5th call with RESOURCE_EXHAUSTED, so counts and the status tally are
//! exact and latencies have a known floor. It validates each scene as the
//! real server does, so a malformed request would show up as
//! INVALID_ARGUMENT in the tally.

use std::collections::BTreeSet;
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use air2::proto::air2::v1::{self as api, prediction_service_server as server};
use air2_core::scene::{Limits, Scene, State, womd_to_snapshot};
use air2_core::tfrecord::read_scenarios;
use air2_loadtest::{
    self as loadtest, Load, LoadTestError, Method, PairChoice, Report, RequestOptions, RunConfig, SceneForm, Stop,
    Workload,
};
use tonic::transport::Server;
use tonic::transport::server::TcpIncoming;
use tonic::{Request, Response, Status};

const FIXTURE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/intersections.tfrecord");

/// Requests that reached the fake's model: agent ids and whether the scene
/// came as WOMD bytes.
type Seen = Mutex<Vec<(Vec<i64>, bool)>>;

struct Fake {
    delay: Duration,
    calls: AtomicU64,
    seen: Seen,
}

impl Fake {
    fn new(delay: Duration) -> Arc<Fake> {
        Arc::new(Fake { delay, calls: AtomicU64::new(0), seen: Mutex::new(Vec::new()) })
    }

    fn calls(&self) -> u64 {
        self.calls.load(Ordering::SeqCst)
    }

    /// Every 5th call is shed before any work, as an overloaded server does.
    fn admit(&self) -> Result<(), Status> {
        if (self.calls.fetch_add(1, Ordering::SeqCst) + 1).is_multiple_of(5) {
            return Err(Status::resource_exhausted("fake: every 5th call is shed"));
        }
        Ok(())
    }

    fn check(&self, scene: Option<&api::SceneInput>, ids: &[i64]) -> Result<(), Status> {
        let invalid = |e: air2_core::scene::SceneError| Status::invalid_argument(e.to_string());
        let parsed = Scene::from_input(scene, &Limits::default(), "scene").map_err(invalid)?;
        parsed.resolve_pair(ids, "agent_ids").map_err(invalid)?;
        let womd = matches!(scene.and_then(|s| s.scene.as_ref()), Some(api::scene_input::Scene::WomdScenario(_)));
        self.seen.lock().unwrap().push((ids.to_vec(), womd));
        Ok(())
    }
}

fn trajectory(agent: i64) -> api::Trajectory {
    api::Trajectory { points: (1..=80).map(|t| api::Point2 { x: agent as f64, y: f64::from(t) * 0.1 }).collect() }
}

#[tonic::async_trait]
impl server::PredictionService for Fake {
    async fn predict_interaction(
        &self,
        request: Request<api::PredictInteractionRequest>,
    ) -> Result<Response<api::PredictInteractionResponse>, Status> {
        self.admit()?;
        let r = request.into_inner();
        self.check(r.scene.as_ref(), &r.agent_ids)?;
        tokio::time::sleep(self.delay).await;
        let mode = |confidence| api::JointMode {
            confidence,
            trajectories: r.agent_ids.iter().map(|&a| trajectory(a)).collect(),
        };
        Ok(Response::new(api::PredictInteractionResponse {
            agent_ids: r.agent_ids.clone(),
            modes: (0..6).map(|k| mode(1.0 / (k as f32 + 2.0))).collect(),
            marginals: vec![],
            model: Some(api::ModelRef { name: "fake".into(), version: "0".into() }),
            implausible_states_ignored: 0,
        }))
    }

    async fn predict_motion(
        &self,
        request: Request<api::PredictMotionRequest>,
    ) -> Result<Response<api::PredictMotionResponse>, Status> {
        self.admit()?;
        let r = request.into_inner();
        self.check(r.scene.as_ref(), &r.agent_ids)?;
        tokio::time::sleep(self.delay).await;
        let agents = r
            .agent_ids
            .iter()
            .map(|&agent_id| api::AgentPrediction {
                agent_id,
                modes: vec![api::MarginalMode { confidence: 1.0, trajectory: Some(trajectory(agent_id)) }],
            })
            .collect();
        Ok(Response::new(api::PredictMotionResponse { agents, model: None, implausible_states_ignored: 0 }))
    }

    async fn get_model_info(
        &self,
        _: Request<api::GetModelInfoRequest>,
    ) -> Result<Response<api::GetModelInfoResponse>, Status> {
        Err(Status::unimplemented("fake"))
    }
}

/// Serves `fake` on an ephemeral port for the rest of the test's runtime.
fn serve(fake: Arc<Fake>) -> SocketAddr {
    let incoming = TcpIncoming::bind("127.0.0.1:0".parse().unwrap()).unwrap();
    let addr = incoming.local_addr().unwrap();
    let service = server::PredictionServiceServer::from_arc(fake);
    tokio::spawn(Server::builder().add_service(service).serve_with_incoming(incoming));
    addr
}

fn workload(form: SceneForm, method: Method) -> Workload {
    Workload::from_tfrecord(FIXTURE, RequestOptions { method, form, num_modes: 6, ..Default::default() }).unwrap()
}

/// The pairs the fixture's scenarios should be replayed with.
fn fixture_pairs() -> BTreeSet<Vec<i64>> {
    read_scenarios(FIXTURE)
        .unwrap()
        .iter()
        .map(|s| s.objects_of_interest.iter().map(|&i| i64::from(i)).collect())
        .collect()
}

async fn run(addr: SocketAddr, w: &Workload, config: RunConfig) -> Report {
    let channel = loadtest::connect(&addr.to_string()).await.unwrap();
    loadtest::run(channel, w, &config).await.unwrap()
}

/// Counts add up, every 5th call is RESOURCE_EXHAUSTED, nothing else failed.
fn assert_tally(r: &Report, fake: &Fake) {
    assert_eq!(r.requests, fake.calls(), "every request reached the server once");
    assert_eq!(r.ok + r.errors, r.requests);
    let shed = r.requests / 5;
    assert_eq!(r.errors, shed, "{:?}", r.errors_by_code);
    if shed > 0 {
        assert_eq!(r.errors_by_code, [("RESOURCE_EXHAUSTED".to_string(), shed)].into(), "{r}");
    }
    assert_eq!(fake.seen.lock().unwrap().len() as u64, r.ok, "every admitted request was a valid one");
}

/// Percentiles ordered, none below the fake's sleep, none absurd.
fn assert_latency(r: &Report, delay: Duration, ceiling: Duration) {
    let l = r.latency_ms.expect("some requests succeeded");
    let floor = delay.as_secs_f64() * 1000.0;
    assert!(l.min >= floor * 0.99, "min {} ms below the fake's {floor} ms sleep", l.min);
    assert!(l.min <= l.p50 && l.p50 <= l.p90 && l.p90 <= l.p99 && l.p99 <= l.max, "{l:?}");
    assert!(l.min <= l.mean && l.mean <= l.max, "{l:?}");
    assert!(l.max <= ceiling.as_secs_f64() * 1000.0, "max {} ms (ceiling {ceiling:?})", l.max);
    assert_eq!(r.latency_us.len(), r.ok, "one histogram entry per success");
}

const DELAY: Duration = Duration::from_millis(20);
const CEILING: Duration = Duration::from_secs(3);

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn closed_loop_for_a_count() {
    let fake = Fake::new(DELAY);
    let addr = serve(fake.clone());
    let w = workload(SceneForm::Snapshot, Method::Interaction);
    let r = run(addr, &w, RunConfig::new(Load::Concurrency(4), Stop::Requests(40))).await;
    assert_eq!((r.requests, r.ok, r.errors), (40, 32, 8));
    assert_tally(&r, &fake);
    assert_latency(&r, DELAY, CEILING);
    // Four workers, each success holding one for at least DELAY.
    assert!(r.elapsed_s >= 32.0 * DELAY.as_secs_f64() / 4.0 * 0.99, "{r}");
    assert!(r.throughput_rps > 0.0 && r.throughput_rps <= 4.0 / DELAY.as_secs_f64() * 1.01, "{r}");
    let seen: BTreeSet<_> = fake.seen.lock().unwrap().iter().map(|(ids, _)| ids.clone()).collect();
    assert_eq!(seen, fixture_pairs(), "each scenario replayed with its objects_of_interest");
    assert!(fake.seen.lock().unwrap().iter().all(|(_, womd)| !womd), "snapshots by default");
    assert_eq!((r.concurrency, r.rate, r.requests_limit, r.duration_s), (Some(4), None, Some(40), None));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn closed_loop_for_a_duration() {
    let fake = Fake::new(DELAY);
    let addr = serve(fake.clone());
    let w = workload(SceneForm::Snapshot, Method::Interaction);
    let d = Duration::from_millis(500);
    let r = run(addr, &w, RunConfig::new(Load::Concurrency(2), Stop::Duration(d))).await;
    assert_tally(&r, &fake);
    assert_latency(&r, DELAY, CEILING);
    assert!(r.elapsed_s >= d.as_secs_f64(), "{r}");
    // At most two requests in flight, each success at least DELAY long.
    assert!(r.ok >= 5 && r.throughput_rps <= 2.0 / DELAY.as_secs_f64() * 1.01, "{r}");
    assert_eq!(r.duration_s, Some(0.5));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn open_loop_for_a_duration_starts_rate_times_duration_requests() {
    let fake = Fake::new(DELAY);
    let addr = serve(fake.clone());
    let w = workload(SceneForm::Snapshot, Method::Interaction);
    let r = run(addr, &w, RunConfig::new(Load::Rate(50.0), Stop::Duration(Duration::from_secs(1)))).await;
    assert_eq!((r.requests, r.ok, r.errors), (50, 40, 10));
    assert_tally(&r, &fake);
    assert_latency(&r, DELAY, CEILING);
    // The last request is scheduled at 0.98 s and takes at least DELAY.
    assert!(r.elapsed_s >= 0.98, "{r}");
    assert_eq!((r.concurrency, r.rate), (None, Some(50.0)));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn open_loop_for_a_count() {
    let fake = Fake::new(DELAY);
    let addr = serve(fake.clone());
    let w = workload(SceneForm::Snapshot, Method::Interaction);
    let r = run(addr, &w, RunConfig::new(Load::Rate(200.0), Stop::Requests(30))).await;
    assert_eq!((r.requests, r.ok, r.errors), (30, 24, 6));
    assert_tally(&r, &fake);
    assert_latency(&r, DELAY, CEILING);
    assert!(r.elapsed_s >= 29.0 / 200.0, "{r}");
}

/// A server slower than the schedule: with one request in flight at most,
/// later requests wait, and the wait counts (no coordinated omission).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn open_loop_latency_counts_from_the_schedule() {
    let delay = Duration::from_millis(100);
    let fake = Fake::new(delay);
    let addr = serve(fake.clone());
    let w = workload(SceneForm::Snapshot, Method::Interaction);
    let mut config = RunConfig::new(Load::Rate(100.0), Stop::Requests(8));
    config.max_in_flight = 1;
    let r = run(addr, &w, config).await;
    assert_eq!((r.requests, r.ok), (8, 7));
    assert_tally(&r, &fake);
    let l = r.latency_ms.unwrap();
    // Request 8 is scheduled at 70 ms but waits for 6 earlier successes
    // (one was shed at once): about 600 ms, not 100.
    assert!(l.max >= 500.0, "{l:?}");
    assert!(l.min >= 99.0, "{l:?}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn timeouts_count_as_deadline_exceeded() {
    let fake = Fake::new(Duration::from_secs(2));
    let addr = serve(fake.clone());
    let w = workload(SceneForm::Snapshot, Method::Interaction);
    let mut config = RunConfig::new(Load::Concurrency(5), Stop::Requests(5));
    config.timeout = Some(Duration::from_millis(100));
    let r = run(addr, &w, config).await;
    assert_eq!((r.requests, r.ok), (5, 0));
    assert_eq!(r.errors_by_code, [("DEADLINE_EXCEEDED".to_string(), 4), ("RESOURCE_EXHAUSTED".to_string(), 1)].into());
    assert!(r.latency_ms.is_none());
    assert!(r.elapsed_s < 1.5, "cancelled, not waited for: {r}");
    let json: serde_json::Value = serde_json::from_str(&r.to_json()).unwrap();
    assert!(json["latency_ms"].is_null());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn womd_form_and_motion_method() {
    let fake = Fake::new(DELAY);
    let addr = serve(fake.clone());
    let r = run(
        addr,
        &workload(SceneForm::Womd, Method::Interaction),
        RunConfig::new(Load::Concurrency(2), Stop::Requests(10)),
    )
    .await;
    assert_eq!((r.requests, r.ok), (10, 8));
    assert_tally(&r, &fake);
    assert!(fake.seen.lock().unwrap().iter().all(|(_, womd)| *womd), "WOMD bytes with --womd");
    assert_eq!(r.scene_form, SceneForm::Womd);

    let fake = Fake::new(DELAY);
    let addr = serve(fake.clone());
    let r = run(
        addr,
        &workload(SceneForm::Snapshot, Method::Motion),
        RunConfig::new(Load::Concurrency(2), Stop::Requests(10)),
    )
    .await;
    assert_eq!((r.requests, r.ok), (10, 8));
    assert_tally(&r, &fake);
    assert_eq!(r.method, Method::Motion);
    assert!(r.to_string().starts_with("PredictMotion"), "{r}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_recovery_probe_times_the_first_success_after_the_load() {
    let fake = Fake::new(DELAY);
    let addr = serve(fake.clone());
    let w = workload(SceneForm::Snapshot, Method::Interaction);
    let config = RunConfig {
        recovery_probe: true,
        ..RunConfig::new(Load::Rate(100.0), Stop::Duration(Duration::from_millis(500)))
    };
    let r = run(addr, &w, config).await;
    assert_eq!(r.requests, 50, "probes are not counted");
    let recovery = r.recovery_ms.expect("the fake answers");
    // At least one call of the fake's delay; at most a shed call and a retry.
    assert!(recovery >= DELAY.as_secs_f64() * 1000.0 && recovery < 500.0, "{recovery} ms");
    assert!(fake.calls() > 50, "the probe called the server");
    assert!(r.to_string().contains("recovery"), "{r}");
    let plain = run(addr, &w, RunConfig::new(Load::Rate(100.0), Stop::Duration(Duration::from_millis(100)))).await;
    assert!(plain.recovery_ms.is_none());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_timeline_splits_the_run_by_second_of_answer() {
    let fake = Fake::new(DELAY);
    let addr = serve(fake.clone());
    let w = workload(SceneForm::Snapshot, Method::Interaction);
    let config =
        RunConfig { timeline: true, ..RunConfig::new(Load::Rate(100.0), Stop::Duration(Duration::from_millis(2500))) };
    let r = run(addr, &w, config).await;
    assert_tally(&r, &fake);
    let timeline = r.timeline.as_ref().expect("asked for");
    // Answers come 20 ms after each start: seconds 0, 1 and the half of 2.
    assert_eq!(timeline.iter().map(|s| s.t_s).collect::<Vec<_>>(), [0, 1, 2], "{r}");
    assert_eq!(timeline.iter().map(|s| s.ok).sum::<u64>(), r.ok);
    let shed: u64 = timeline.iter().map(|s| s.errors_by_code.get("RESOURCE_EXHAUSTED").copied().unwrap_or(0)).sum();
    assert_eq!(shed, r.errors);
    for s in &timeline[..2] {
        let errors: u64 = s.errors_by_code.values().sum();
        assert!((90..=110).contains(&(s.ok + errors)), "a full second at 100 req/s: {s:?}");
        assert!((15..=25).contains(&errors), "every 5th call is shed: {s:?}");
    }
    for s in timeline {
        let (p50, p99, max) = (s.p50_ms.unwrap(), s.p99_ms.unwrap(), s.max_ms.unwrap());
        assert!(p50 >= DELAY.as_secs_f64() * 1000.0 * 0.99 && p50 <= p99 && p99 <= max, "{s:?}");
        assert!(max <= r.latency_ms.unwrap().max, "{s:?}");
    }
    let table = r.to_string();
    assert!(
        table.contains("second") && table.lines().filter(|l| l.contains("RESOURCE_EXHAUSTED")).count() >= 3,
        "{table}"
    );
    let plain = run(addr, &w, RunConfig::new(Load::Rate(100.0), Stop::Duration(Duration::from_millis(100)))).await;
    assert!(plain.timeline.is_none() && !plain.to_string().contains("second"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn json_report_has_the_documented_fields() {
    let fake = Fake::new(DELAY);
    let addr = serve(fake.clone());
    let w = workload(SceneForm::Snapshot, Method::Interaction);
    let r = run(addr, &w, RunConfig::new(Load::Concurrency(2), Stop::Requests(10))).await;
    let j: serde_json::Value = serde_json::from_str(&r.to_json()).unwrap();
    let keys: BTreeSet<&str> = j.as_object().unwrap().keys().map(String::as_str).collect();
    let documented = [
        "method",
        "scene_form",
        "concurrency",
        "rate",
        "duration_s",
        "requests_limit",
        "scenarios_used",
        "scenarios_skipped",
        "requests",
        "ok",
        "errors",
        "errors_by_code",
        "started_unix_s",
        "elapsed_s",
        "throughput_rps",
        "latency_ms",
        "recovery_ms",
        "timeline",
    ];
    assert_eq!(keys, documented.into_iter().collect());
    assert_eq!(j["method"], "interaction");
    assert_eq!(j["scene_form"], "snapshot");
    assert_eq!(j["concurrency"], 2);
    assert!(j["rate"].is_null() && j["duration_s"].is_null());
    assert_eq!(j["requests_limit"], 10);
    assert_eq!((j["requests"].as_u64(), j["ok"].as_u64(), j["errors"].as_u64()), (Some(10), Some(8), Some(2)));
    assert_eq!(j["errors_by_code"]["RESOURCE_EXHAUSTED"], 2);
    assert_eq!(j["scenarios_used"].as_u64(), Some(w.len() as u64));
    assert!(j["elapsed_s"].as_f64().unwrap() > 0.0 && j["throughput_rps"].as_f64().unwrap() > 0.0);
    let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_secs_f64();
    let started = j["started_unix_s"].as_f64().unwrap();
    assert!(started <= now && now - started < 60.0, "{started} vs now {now}");
    let lat = j["latency_ms"].as_object().unwrap();
    let lkeys: BTreeSet<&str> = lat.keys().map(String::as_str).collect();
    assert_eq!(lkeys, ["min", "mean", "p50", "p90", "p99", "max"].into_iter().collect());
    assert!(lat.values().all(|v| v.as_f64().unwrap() >= DELAY.as_secs_f64() * 1000.0 * 0.99));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn bad_runs_and_unreachable_servers_are_errors() {
    let w = workload(SceneForm::Snapshot, Method::Interaction);
    // A port that was just free: nothing listens there.
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let addr = format!("127.0.0.1:{port}");
    let err = loadtest::connect(&addr).await.unwrap_err();
    assert!(matches!(err, LoadTestError::Connect { .. }), "{err}");
    assert!(err.to_string().contains(&addr), "{err}");
    assert!(matches!(loadtest::connect("not an address").await, Err(LoadTestError::BadAddress { .. })));

    let fake = Fake::new(DELAY);
    let channel = loadtest::connect(&serve(fake).to_string()).await.unwrap();
    for config in [
        RunConfig::new(Load::Concurrency(0), Stop::Requests(1)),
        RunConfig::new(Load::Rate(0.0), Stop::Requests(1)),
        RunConfig::new(Load::Rate(f64::NAN), Stop::Requests(1)),
        RunConfig::new(Load::Concurrency(1), Stop::Requests(0)),
        RunConfig::new(Load::Concurrency(1), Stop::Duration(Duration::ZERO)),
        RunConfig { recovery_probe: true, ..RunConfig::new(Load::Concurrency(1), Stop::Requests(5)) },
    ] {
        let err = loadtest::run(channel.clone(), &w, &config).await.unwrap_err();
        assert!(matches!(err, LoadTestError::Config(_)), "{config:?}: {err}");
    }
}

#[test]
fn scenarios_without_a_predictable_pair_are_skipped() {
    let mut scenarios = read_scenarios(FIXTURE).unwrap();
    let options = RequestOptions::default();
    let all = Workload::from_scenarios(&scenarios, options).unwrap();
    assert!(all.skipped.is_empty());
    assert_eq!(all.len(), scenarios.len());

    scenarios[0].objects_of_interest.truncate(1);
    let w = Workload::from_scenarios(&scenarios, options).unwrap();
    assert_eq!(w.len(), scenarios.len() - 1);
    assert_eq!(w.skipped.len(), 1);
    assert_eq!(w.skipped[0].index, 0);
    assert!(w.skipped[0].reason.contains("exactly 2 agents"), "{:?}", w.skipped);

    // Without objects_of_interest (as WOMD's non-interactive scenes, and
    // real-1), the first two tracks_to_predict are the pair.
    for s in &mut scenarios {
        s.objects_of_interest.clear();
    }
    let w = Workload::from_scenarios(&scenarios, options).unwrap();
    assert!(w.skipped.is_empty(), "{:?}", w.skipped);
    let named = |w: &Workload, i: usize| {
        let req = <api::PredictInteractionRequest as prost::Message>::decode(&w.requests()[i][..]).unwrap();
        req.agent_ids
    };
    let s0 = &scenarios[0];
    let want: Vec<i64> =
        s0.tracks_to_predict[..2].iter().map(|r| i64::from(s0.tracks[r.track_index() as usize].id())).collect();
    assert_eq!(named(&w, 0), want);
    // --agents names the same two in every scenario; where they are not
    // both there, the scenario is skipped with the reason.
    let ids = [want[1], want[0]];
    let w = Workload::from_scenarios(&scenarios, RequestOptions { pair: PairChoice::Agents(ids), ..options }).unwrap();
    assert_eq!(named(&w, 0), ids.to_vec());
    assert!(w.skipped.iter().all(|s| s.reason.contains("--agents")), "{:?}", w.skipped);

    for s in &mut scenarios {
        s.tracks_to_predict.clear();
    }
    let err = Workload::from_scenarios(&scenarios, options).unwrap_err();
    assert!(matches!(err, LoadTestError::NoRequests { .. }), "{err}");
    assert!(err.to_string().contains("tracks_to_predict"), "{err}");

    let err = Workload::from_tfrecord("/nonexistent.tfrecord", options).unwrap_err();
    assert!(err.to_string().contains("/nonexistent.tfrecord"), "{err}");
}

/// `from_snapshot(womd_to_snapshot(s))` is `from_womd(s)` cut to the history.
#[test]
fn snapshot_of_each_fixture_scenario_is_its_womd_history() {
    let limits = Limits::default();
    for s in read_scenarios(FIXTURE).unwrap() {
        let womd = Scene::from_womd(&s, &limits, "scenario").unwrap();
        let snapshot = womd_to_snapshot(&s, "scenario").unwrap();
        let snap = Scene::from_snapshot(&snapshot, &limits, "snapshot").unwrap();
        assert_eq!(snap.current_index, 10);
        assert_eq!(snap.agents.len(), womd.agents.len());
        for (i, (a, b)) in snap.agents.iter().zip(&womd.agents).enumerate() {
            assert_eq!((a.id, a.agent_type, a.is_sdc), (b.id, b.agent_type, b.is_sdc));
            // from_snapshot drops the fields of invalid states; so must we.
            let history: Vec<State> =
                womd.history(i).iter().map(|s| if s.valid { *s } else { State::INVALID }).collect();
            assert_eq!(a.states, history, "agent {}", a.id);
        }
        assert!(snap.agents.iter().any(|a| a.states.iter().filter(|s| s.valid).count() == 11));
        assert_eq!(snap.map_features, womd.map_features);
        assert_eq!(snap.signals, womd.signals);
        assert!(!snap.signals.is_empty() && !snap.map_features.is_empty(), "the fixture has both");
        // The pair is predictable from the snapshot as from the record.
        let pair: Vec<i64> = s.objects_of_interest.iter().map(|&i| i64::from(i)).collect();
        assert_eq!(snap.resolve_pair(&pair, "p").unwrap(), womd.resolve_pair(&pair, "p").unwrap());
    }
}

fn air2(args: &[String]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_air2")).args(args).output().unwrap()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn cli_prints_a_table_or_json() {
    let fake = Fake::new(DELAY);
    let addr = serve(fake.clone()).to_string();
    let args = |extra: &[&str]| {
        let mut v: Vec<String> = ["loadtest", "--addr", &addr, "--scenarios", FIXTURE].map(String::from).to_vec();
        v.extend(extra.iter().map(|s| s.to_string()));
        v
    };
    let json_args = args(&["--concurrency", "2", "--requests", "10", "--json", "--timeline"]);
    let o = tokio::task::spawn_blocking(move || air2(&json_args)).await.unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let j: serde_json::Value = serde_json::from_slice(&o.stdout).expect("stdout is one JSON object");
    assert_eq!((j["requests"].as_u64(), j["ok"].as_u64()), (Some(10), Some(8)));
    // Ten 20 ms calls two at a time: all answered in the first second.
    assert_eq!(j["timeline"][0]["ok"], 8, "{j}");
    assert_eq!(j["timeline"][0]["errors_by_code"]["RESOURCE_EXHAUSTED"], 2, "{j}");

    let table_args = args(&["--rate", "100", "--duration", "0.2", "--womd"]);
    let o = tokio::task::spawn_blocking(move || air2(&table_args)).await.unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = String::from_utf8(o.stdout).unwrap();
    println!("{out}"); // shown with --nocapture
    for want in [
        "PredictInteraction (womd scenes), rate 100 req/s",
        "requests       20 (16 ok, 4 errors)",
        "p99",
        "RESOURCE_EXHAUSTED 4",
    ] {
        assert!(out.contains(want), "{want:?} not in\n{out}");
    }
}

#[test]
fn cli_errors_are_clear() {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let addr = format!("127.0.0.1:{port}");
    let run = |extra: &[&str]| {
        let mut v: Vec<String> = ["loadtest", "--addr", &addr].map(String::from).to_vec();
        v.extend(extra.iter().map(|s| s.to_string()));
        let o = air2(&v);
        assert!(!o.status.success());
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let err = run(&["--scenarios", FIXTURE, "--requests", "1"]);
    assert!(err.contains(&format!("cannot connect to {addr}")), "{err}");
    let err = run(&["--scenarios", "/nonexistent.tfrecord"]);
    assert!(err.contains("/nonexistent.tfrecord"), "{err}");
    let err = run(&["--scenarios", FIXTURE, "--rate", "5", "--concurrency", "2"]);
    assert!(err.contains("cannot be used with"), "{err}");
    let err = run(&["--scenarios", FIXTURE, "--duration=-1"]);
    assert!(err.contains("--duration"), "{err}");
}

/// `air2 predict` is a client of one request built as the load tester
/// builds them: against the fake it sends the record's pair once and
/// writes the answer as a picture and a table.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn predict_draws_the_answer_and_prints_its_table() {
    let fake = Fake::new(DELAY);
    let addr = serve(fake.clone()).to_string();
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("answer.png");
    let args: Vec<String> =
        ["predict", "--addr", &addr, "--scenario", FIXTURE, "--index", "1", "--out", png.to_str().unwrap()]
            .map(String::from)
            .to_vec();
    let o = tokio::task::spawn_blocking(move || air2(&args)).await.unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = String::from_utf8(o.stdout).unwrap();
    println!("{out}"); // shown with --nocapture
    for want in ["(record 1 of ", "sent as a snapshot; model fake 0", "6 joint modes", "   0 blue", "   5 brown"] {
        assert!(out.contains(want), "{want:?} not in\n{out}");
    }
    // The fixture's tracks are 9.1 s long: every horizon is measured.
    for want in [" 3 s: minADE ", " 5 s: minADE ", " 8 s: minADE ", "picture: "] {
        assert!(out.lines().any(|l| l.starts_with(want) && !l.contains(" -")), "{want:?} measured in\n{out}");
    }
    let picture = tiny_skia::Pixmap::load_png(&png).unwrap();
    assert_eq!((picture.width(), picture.height()), (800, 800));

    let pair: Vec<i64> =
        read_scenarios(FIXTURE).unwrap()[1].objects_of_interest.iter().map(|&i| i64::from(i)).collect();
    assert_eq!(*fake.seen.lock().unwrap(), [(pair, false)], "one snapshot request for the record's pair");
}

#[test]
fn predict_errors_name_the_flag() {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let addr = format!("127.0.0.1:{port}");
    let dir = tempfile::tempdir().unwrap();
    let png = dir.path().join("p.png");
    let run = |extra: &[&str]| {
        let mut v: Vec<String> = ["predict", "--addr", &addr, "--scenario", FIXTURE].map(String::from).to_vec();
        if !extra.contains(&"--out") {
            v.extend(["--out".to_string(), png.display().to_string()]);
        }
        v.extend(extra.iter().map(|s| s.to_string()));
        let o = air2(&v);
        assert!(!o.status.success());
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let records = read_scenarios(FIXTURE).unwrap().len();
    let err = run(&["--index", "99"]);
    assert!(err.contains(&format!("--index 99: {FIXTURE} has {records} records")), "{err}");
    let err = run(&["--scenario-id", "nope"]);
    assert!(err.contains("--scenario-id nope: no scenario with that id"), "{err}");
    let err = run(&["--agents", "424242,1"]);
    assert!(err.contains("--agents[0]: no agent with id 424242"), "{err}");
    let err = run(&["--agents", "7"]);
    assert!(err.contains("--agents: must name exactly 2 agents"), "{err}");
    let err = run(&["--num-modes", "65"]);
    assert!(err.contains("--num-modes 65"), "{err}");
    let err = run(&["--index", "1", "--scenario-id", "x"]);
    assert!(err.contains("cannot be used with"), "{err}");
    let err = run(&["--out", "/nonexistent/p.png"]);
    assert!(err.contains("--out /nonexistent/p.png: /nonexistent is not a directory"), "{err}");
    // Nothing listens there: the scene is fine, the server is not.
    let err = run(&[]);
    assert!(err.contains("--addr") && err.contains(&format!("cannot connect to {addr}")), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(!png.exists(), "no picture without an answer");
}

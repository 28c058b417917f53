//! air2-loadtest: load testing a running air2 server (`air2 loadtest`): replays recorded
//! WOMD scenarios as `PredictInteraction` (or `PredictMotion`) requests and
//! measures throughput, latency percentiles and errors by gRPC status code.
//!
//! The pieces, in the order a run uses them:
//!
//! - [`Workload::from_tfrecord`] / [`Workload::from_scenarios`] turn each
//!   scenario's pair ([`PairChoice`]: its own, or `--agents`) into one request, sent as the
//!   native snapshot ([`SceneForm::Snapshot`], converted by
//!   [`air2_core::scene::womd_to_snapshot`]) or as the serialized `Scenario`
//!   ([`SceneForm::Womd`]). Requests are encoded once, here, before the clock
//!   starts, so the measurement does not include building or encoding
//!   requests (and the client's CPU is spent on the wire, not on prost).
//! - [`connect`] opens the channel (and fails early and clearly when the
//!   server is not there).
//! - [`run`] sends them round-robin under a [`Load`] until a [`Stop`], and
//!   returns a [`Report`]: printable as a table ([`std::fmt::Display`]) or as
//!   one JSON object ([`Report::to_json`], fields documented on [`Report`]).
//!
//! `air2 predict` is a client of one request built the same way: it picks
//! a scene and its agents, encodes the request with [`encode_request`] and
//! sends it with [`predict_interaction`] over a channel from [`connect`].
//!
//! With [`RunConfig::timeline`] the report also has one [`Second`] per
//! second of the run (outcomes and latencies of the requests answered in
//! it), to tell a server that slowed for a moment from one that shed
//! steadily, and to line either up with what else the machine did.
//!
//! Two load models, because they answer different questions:
//!
//! - [`Load::Concurrency`]: N workers in a closed loop, each sending its
//!   next request when the previous one is answered. Measures the capacity
//!   at a given parallelism; latency is measured per request.
//! - [`Load::Rate`]: an open loop, requests started on a fixed schedule
//!   whether or not earlier ones were answered (like a fleet of planners,
//!   which do not wait for each other). Latency is measured from each
//!   request's *scheduled* start, so a stalled server is charged for the
//!   requests it delayed, not only for the ones that were sent ("coordinated
//!   omission").

use std::collections::BTreeMap;
use std::fmt;
use std::marker::PhantomData;
use std::path::Path;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use hdrhistogram::Histogram;
use prost::Message;
use prost::bytes::{BufMut, Bytes};
use tokio::sync::Semaphore;
use tokio::task::JoinSet;
use tokio::time::Instant;
use tonic::codec::{Codec, EncodeBuf, Encoder};
use tonic::codegen::http::uri::PathAndQuery;
use tonic::transport::{Channel, Endpoint};
use tonic::{Code, Status};

use air2_core::proto::air2::v1 as api;
use air2_core::proto::waymo::Scenario;
use air2_core::scene::{Limits, Scene, SceneError, womd_to_snapshot};
use air2_core::tfrecord::{TfRecordError, read_scenarios};

/// Which RPC is loaded.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// `PredictInteraction` for the pair.
    #[default]
    Interaction,
    /// `PredictMotion` for the same two agents (marginal futures).
    Motion,
}

impl Method {
    /// The RPC's name in the service.
    pub fn rpc_name(self) -> &'static str {
        match self {
            Self::Interaction => "PredictInteraction",
            Self::Motion => "PredictMotion",
        }
    }

    fn path(self) -> PathAndQuery {
        PathAndQuery::from_static(match self {
            Self::Interaction => "/air2.v1.PredictionService/PredictInteraction",
            Self::Motion => "/air2.v1.PredictionService/PredictMotion",
        })
    }
}

/// How the scene travels in a request (`SceneInput`'s oneof).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SceneForm {
    /// `air2.v1.Scene` at the current time, as a planner sends it.
    #[default]
    Snapshot,
    /// The serialized WOMD `Scenario` (`womd_scenario` bytes).
    Womd,
}

/// What each request asks for.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct RequestOptions {
    pub method: Method,
    pub form: SceneForm,
    /// `options.num_modes` (interaction) or `max_modes` (motion); 0 is the
    /// server's default.
    pub num_modes: u32,
    /// The agents each request names.
    pub pair: PairChoice,
}

/// Which two agents of each scenario a request names.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum PairChoice {
    /// The scenario's own: its `objects_of_interest`, or where it names
    /// none (WOMD's non-interactive scenes, like real-1), the first two of
    /// its `tracks_to_predict` (`Scene::interacting_pair`, as `air2
    /// predict` and the trainer's `eval` pick them).
    #[default]
    Recorded,
    /// These two track ids (`--agents A,B`), in every scenario.
    Agents([i64; 2]),
}

/// A scenario no request was made of, and why.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize)]
pub struct Skipped {
    /// Record index in the input.
    pub index: usize,
    pub scenario_id: String,
    pub reason: String,
}

/// The requests of a run, encoded, ready to be sent round-robin.
#[derive(Clone, Debug)]
pub struct Workload {
    pub options: RequestOptions,
    requests: Arc<[Bytes]>,
    /// Scenarios that gave no request (no predictable pair).
    pub skipped: Vec<Skipped>,
}

impl Workload {
    /// Reads a TFRecord file of WOMD scenarios and builds their requests.
    pub fn from_tfrecord(path: impl AsRef<Path>, options: RequestOptions) -> Result<Workload, LoadTestError> {
        Workload::from_scenarios(&read_scenarios(path)?, options)
    }

    /// Builds one request per scenario whose pair ([`RequestOptions::pair`])
    /// is predictable (two distinct vehicles, pedestrians or cyclists valid
    /// now, in a scene the server's default limits accept); the others are
    /// listed in [`Workload::skipped`]. Fails when no request is left.
    pub fn from_scenarios(scenarios: &[Scenario], options: RequestOptions) -> Result<Workload, LoadTestError> {
        let mut requests = Vec::with_capacity(scenarios.len());
        let mut skipped = Vec::new();
        for (index, s) in scenarios.iter().enumerate() {
            match request_of(s, options) {
                Ok(bytes) => requests.push(bytes),
                Err(reason) => {
                    skipped.push(Skipped { index, scenario_id: s.scenario_id.clone().unwrap_or_default(), reason })
                }
            }
        }
        if requests.is_empty() {
            return Err(LoadTestError::NoRequests {
                read: scenarios.len(),
                first_reason: skipped.first().map(|s| s.reason.clone()),
            });
        }
        Ok(Workload { options, requests: requests.into(), skipped })
    }

    /// Number of distinct requests (scenarios used).
    pub fn len(&self) -> usize {
        self.requests.len()
    }

    /// Never true for a workload that was built (one request at least).
    pub fn is_empty(&self) -> bool {
        self.requests.is_empty()
    }

    /// The encoded request messages, in scenario order.
    pub fn requests(&self) -> &[Bytes] {
        &self.requests
    }
}

/// One scenario's request, encoded; `Err` says why it has none.
fn request_of(s: &Scenario, options: RequestOptions) -> Result<Bytes, String> {
    let scene = Scene::from_womd(s, &Limits::default(), "scenario").map_err(|e| e.to_string())?;
    let pair = match options.pair {
        PairChoice::Recorded => scene.interacting_pair(),
        PairChoice::Agents(ids) => scene.resolve_pair(&ids, "--agents"),
    }
    .map_err(|e| e.to_string())?;
    let agent_ids = pair.iter().map(|&i| scene.agents[i].id).collect::<Vec<_>>();
    encode_request(s, &agent_ids, options).map_err(|e| e.to_string())
}

/// The request for `agent_ids` of scenario `s` (already resolved against
/// its scene by the caller), in the form and for the method `options` say,
/// encoded: what the load tester replays and `air2 predict` sends once. A
/// snapshot is checked as the server will check it, so a request built here
/// reaches the model.
pub fn encode_request(s: &Scenario, agent_ids: &[i64], options: RequestOptions) -> Result<Bytes, SceneError> {
    let agent_ids = agent_ids.to_vec();
    let scene = match options.form {
        SceneForm::Snapshot => {
            let snapshot = womd_to_snapshot(s, "scenario")?;
            // Refuse here what the server would refuse, so the load is made
            // of requests that reach the model.
            Scene::from_snapshot(&snapshot, &Limits::default(), "snapshot")?;
            api::scene_input::Scene::Snapshot(snapshot)
        }
        SceneForm::Womd => api::scene_input::Scene::WomdScenario(s.encode_to_vec().into()),
    };
    let scene = Some(api::SceneInput { scene: Some(scene) });
    Ok(match options.method {
        Method::Interaction => api::PredictInteractionRequest {
            scene,
            agent_ids,
            options: Some(api::InteractionOptions { num_modes: options.num_modes, include_marginals: false }),
        }
        .encode_to_vec(),
        Method::Motion => api::PredictMotionRequest { scene, agent_ids, max_modes: options.num_modes }.encode_to_vec(),
    }
    .into())
}

/// How load is applied.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Load {
    /// This many workers, each with one request in flight (closed loop).
    Concurrency(usize),
    /// Requests started per second on a fixed schedule (open loop).
    Rate(f64),
}

/// When a run ends.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Stop {
    /// No request is started after this long; those in flight are awaited
    /// and counted. At a rate R, a duration D starts ⌈D·R⌉ requests.
    Duration(Duration),
    /// Exactly this many requests are sent.
    Requests(u64),
}

/// A run's parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RunConfig {
    pub load: Load,
    pub stop: Stop,
    /// Client-side deadline of each request. A request not answered in time
    /// is cancelled (the stream is reset, which the server sees) and counted
    /// as `DEADLINE_EXCEEDED`. `None`: wait as long as it takes.
    pub timeout: Option<Duration>,
    /// Open loop only: most requests in flight at once. Beyond it new
    /// requests wait, and that wait counts in their latency (measured from
    /// the schedule), so the bound protects the client's memory without
    /// hiding a slow server.
    pub max_in_flight: usize,
    /// With [`Stop::Duration`]: when the load ends, send one request at a
    /// time until one succeeds and report how long that took
    /// ([`Report::recovery_ms`]). Probes are not counted in the tallies.
    pub recovery_probe: bool,
    /// Keep per-second figures ([`Report::timeline`]).
    pub timeline: bool,
}

/// Probing for recovery gives up after this long.
const RECOVERY_LIMIT: Duration = Duration::from_secs(30);

impl RunConfig {
    pub fn new(load: Load, stop: Stop) -> Self {
        Self { load, stop, timeout: None, max_in_flight: 10_000, recovery_probe: false, timeline: false }
    }

    fn check(&self) -> Result<(), LoadTestError> {
        let bad = |m: String| Err(LoadTestError::Config(m));
        match self.load {
            Load::Concurrency(0) => return bad("concurrency must be at least 1".into()),
            Load::Rate(r) if !(r.is_finite() && r > 0.0) => {
                return bad(format!("rate must be a positive number of requests per second (got {r})"));
            }
            _ => {}
        }
        match self.stop {
            Stop::Duration(d) if d.is_zero() => return bad("duration must be positive".into()),
            Stop::Requests(0) => return bad("the number of requests must be at least 1".into()),
            _ => {}
        }
        if self.timeout.is_some_and(|t| t.is_zero()) {
            return bad("timeout must be positive".into());
        }
        if self.max_in_flight == 0 {
            return bad("max_in_flight must be at least 1".into());
        }
        if self.recovery_probe && !matches!(self.stop, Stop::Duration(_)) {
            return bad("the recovery probe needs a duration (it starts when the load ends)".into());
        }
        Ok(())
    }
}

/// Errors of the load tester itself (not of the requests, which are
/// counted in the report).
#[derive(Debug, thiserror::Error)]
pub enum LoadTestError {
    #[error(transparent)]
    Read(#[from] TfRecordError),
    #[error(
        "none of the {read} scenarios has a predictable pair (objects_of_interest, tracks_to_predict or --agents){}",
        first_reason.as_ref().map(|r| format!(" (first: {r})")).unwrap_or_default()
    )]
    NoRequests { read: usize, first_reason: Option<String> },
    #[error("{addr:?} is not a server address (want HOST:PORT or http://HOST:PORT): {reason}")]
    BadAddress { addr: String, reason: String },
    #[error("cannot connect to {addr}: {reason}")]
    Connect { addr: String, reason: String },
    #[error("invalid load test: {0}")]
    Config(String),
}

/// Connects to a server at `HOST:PORT` (or an `http://` URI), failing within
/// a few seconds if nothing answers there.
pub async fn connect(addr: &str) -> Result<Channel, LoadTestError> {
    let uri = if addr.contains("://") { addr.to_string() } else { format!("http://{addr}") };
    let endpoint = Endpoint::from_shared(uri)
        .map_err(|e| LoadTestError::BadAddress { addr: addr.into(), reason: error_chain(&e) })?
        .connect_timeout(Duration::from_secs(5));
    endpoint.connect().await.map_err(|e| LoadTestError::Connect { addr: addr.into(), reason: error_chain(&e) })
}

/// `transport error` alone says nothing; its sources say what failed.
fn error_chain(e: &dyn std::error::Error) -> String {
    let mut s = e.to_string();
    let mut src = e.source();
    while let Some(e) = src {
        s.push_str(": ");
        s.push_str(&e.to_string());
        src = e.source();
    }
    s
}

/// Latency summary of the successful requests, milliseconds.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct LatencySummary {
    pub min: f64,
    pub mean: f64,
    pub p50: f64,
    pub p90: f64,
    pub p99: f64,
    pub max: f64,
}

/// One second of a run: the requests *answered* in
/// `[t_s, t_s + 1)` seconds after the run's start.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Second {
    pub t_s: u64,
    pub ok: u64,
    /// Failed requests by canonical gRPC code name.
    pub errors_by_code: BTreeMap<&'static str, u64>,
    /// Latency of the successful ones (as in [`Report::latency_ms`]);
    /// `None` when none succeeded in this second.
    pub p50_ms: Option<f64>,
    pub p99_ms: Option<f64>,
    pub max_ms: Option<f64>,
}

/// What a run measured. [`Report::to_json`] writes these fields as one JSON
/// object (`null` where not applicable):
///
/// - `method`: `"interaction"` or `"motion"`; `scene_form`: `"snapshot"` or
///   `"womd"`;
/// - `concurrency` (closed loop) or `rate` (open loop, requests/s): the load;
/// - `duration_s` or `requests_limit`: the stop condition as configured;
/// - `scenarios_used`, `scenarios_skipped`: scenarios that gave a request,
///   and those without a predictable pair;
/// - `requests` (= `ok` + `errors`): requests completed; `ok`; `errors`;
/// - `errors_by_code`: `{ "RESOURCE_EXHAUSTED": 10, ... }`, canonical gRPC
///   code names; client-side failures appear as the code tonic reports
///   (e.g. `UNAVAILABLE` for a dropped connection, `DEADLINE_EXCEEDED` for
///   the timeout);
/// - `started_unix_s`: when the run started, seconds since the Unix epoch
///   (to line the run up with other records of the same machine);
/// - `elapsed_s`: from the first request's start to the last answer;
/// - `throughput_rps`: `ok / elapsed_s`;
/// - `latency_ms`: `{min, mean, p50, p90, p99, max}` over the successful
///   requests (HDR histogram, 3 significant digits), or `null` when none
///   succeeded. Open loop: measured from each request's scheduled start;
/// - `recovery_ms`: with the recovery probe, the time from the end of the
///   load (the configured duration) to the first successful answer of
///   requests sent one at a time from then on; `null` without the probe or
///   when none succeeded within 30 s;
/// - `timeline`: with [`RunConfig::timeline`], one object per second of the
///   run, `{t_s, ok, errors_by_code, p50_ms, p99_ms, max_ms}` (see
///   [`Second`]); `null` otherwise.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Report {
    pub method: Method,
    pub scene_form: SceneForm,
    pub concurrency: Option<usize>,
    pub rate: Option<f64>,
    pub duration_s: Option<f64>,
    pub requests_limit: Option<u64>,
    pub scenarios_used: usize,
    pub scenarios_skipped: usize,
    pub requests: u64,
    pub ok: u64,
    pub errors: u64,
    pub errors_by_code: BTreeMap<String, u64>,
    pub started_unix_s: f64,
    pub elapsed_s: f64,
    pub throughput_rps: f64,
    pub latency_ms: Option<LatencySummary>,
    pub recovery_ms: Option<f64>,
    pub timeline: Option<Vec<Second>>,
    /// The successful requests' latencies in microseconds, for other
    /// quantiles.
    #[serde(skip)]
    pub latency_us: Histogram<u64>,
}

impl Report {
    /// The report as one line of JSON (fields documented on [`Report`]).
    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("a report always serializes")
    }
}

impl fmt::Display for Report {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let load = match (self.concurrency, self.rate) {
            (Some(c), _) => format!("concurrency {c} (closed loop)"),
            (_, Some(r)) => format!("rate {r} req/s (open loop)"),
            _ => String::new(),
        };
        let form = match self.scene_form {
            SceneForm::Snapshot => "snapshot",
            SceneForm::Womd => "womd",
        };
        writeln!(f, "{} ({form} scenes), {load}", self.method.rpc_name())?;
        writeln!(f, "{:<14} {} used, {} skipped", "scenarios", self.scenarios_used, self.scenarios_skipped)?;
        writeln!(
            f,
            "{:<14} {} ({} ok, {} errors) in {:.3} s",
            "requests", self.requests, self.ok, self.errors, self.elapsed_s
        )?;
        writeln!(f, "{:<14} {:.1} ok req/s", "throughput", self.throughput_rps)?;
        match &self.latency_ms {
            Some(l) => {
                writeln!(
                    f,
                    "{:<14} {:>9} {:>9} {:>9} {:>9} {:>9} {:>9}",
                    "latency (ms)", "min", "mean", "p50", "p90", "p99", "max"
                )?;
                writeln!(
                    f,
                    "{:<14} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3}",
                    "", l.min, l.mean, l.p50, l.p90, l.p99, l.max
                )?;
            }
            None => writeln!(f, "{:<14} no successful request", "latency (ms)")?,
        }
        for (code, n) in &self.errors_by_code {
            writeln!(f, "{:<14} {code} {n}", "error")?;
        }
        if let Some(r) = self.recovery_ms {
            writeln!(f, "{:<14} first success {r:.1} ms after the load ended", "recovery")?;
        }
        if let Some(timeline) = &self.timeline {
            writeln!(
                f,
                "{:>6} {:>7} {:>7} {:>9} {:>9} {:>9}  errors",
                "second", "ok", "errors", "p50 ms", "p99 ms", "max ms"
            )?;
            let ms = |v: Option<f64>| v.map_or_else(|| "-".to_string(), |v| format!("{v:.1}"));
            for s in timeline {
                let errors: u64 = s.errors_by_code.values().sum();
                let codes = s.errors_by_code.iter().map(|(c, n)| format!("{c} {n}")).collect::<Vec<_>>().join(", ");
                writeln!(
                    f,
                    "{:>6} {:>7} {:>7} {:>9} {:>9} {:>9}  {codes}",
                    s.t_s,
                    s.ok,
                    errors,
                    ms(s.p50_ms),
                    ms(s.p99_ms),
                    ms(s.max_ms)
                )?;
            }
        }
        Ok(())
    }
}

/// Canonical gRPC status code names, as in the gRPC spec and `grpc_cli`.
pub fn code_name(code: Code) -> &'static str {
    match code {
        Code::Ok => "OK",
        Code::Cancelled => "CANCELLED",
        Code::Unknown => "UNKNOWN",
        Code::InvalidArgument => "INVALID_ARGUMENT",
        Code::DeadlineExceeded => "DEADLINE_EXCEEDED",
        Code::NotFound => "NOT_FOUND",
        Code::AlreadyExists => "ALREADY_EXISTS",
        Code::PermissionDenied => "PERMISSION_DENIED",
        Code::ResourceExhausted => "RESOURCE_EXHAUSTED",
        Code::FailedPrecondition => "FAILED_PRECONDITION",
        Code::Aborted => "ABORTED",
        Code::OutOfRange => "OUT_OF_RANGE",
        Code::Unimplemented => "UNIMPLEMENTED",
        Code::Internal => "INTERNAL",
        Code::Unavailable => "UNAVAILABLE",
        Code::DataLoss => "DATA_LOSS",
        Code::Unauthenticated => "UNAUTHENTICATED",
    }
}

/// Sends a request that is already encoded and decodes the typed response,
/// so each call costs the client one copy of the request bytes.
struct PreEncoded<R>(PhantomData<R>);

impl<R: Message + Default + Send + 'static> Codec for PreEncoded<R> {
    type Encode = Bytes;
    type Decode = R;
    type Encoder = BytesEncoder;
    type Decoder = tonic_prost::ProstDecoder<R>;

    fn encoder(&mut self) -> BytesEncoder {
        BytesEncoder
    }

    fn decoder(&mut self) -> Self::Decoder {
        tonic_prost::ProstDecoder::default()
    }
}

struct BytesEncoder;

impl Encoder for BytesEncoder {
    type Item = Bytes;
    type Error = Status;

    fn encode(&mut self, item: Bytes, dst: &mut EncodeBuf<'_>) -> Result<(), Status> {
        dst.put_slice(&item);
        Ok(())
    }
}

/// Outcomes gathered while the run goes on.
struct Tally {
    latency_us: Histogram<u64>,
    ok: u64,
    errors: BTreeMap<&'static str, u64>,
    /// With a timeline: one entry per second of completion.
    seconds: Option<Vec<SecondTally>>,
}

/// The answers of one second. Raw latencies, not a histogram per second: a
/// run answers at most some thousands of requests a second, and a 10-minute
/// soak keeps well under a megabyte.
#[derive(Default)]
struct SecondTally {
    latencies_us: Vec<u32>,
    errors: BTreeMap<&'static str, u64>,
}

impl Tally {
    fn new(timeline: bool) -> Self {
        // 1 µs to 1 h at 3 significant digits: any latency a run can see.
        let latency_us = Histogram::new_with_bounds(1, 3_600_000_000, 3).expect("valid histogram bounds");
        Self { latency_us, ok: 0, errors: BTreeMap::new(), seconds: timeline.then(Vec::new) }
    }

    /// `at`: when the answer came, from the run's start.
    fn record(&mut self, outcome: Result<(), Code>, latency: Duration, at: Duration) {
        let us = u64::try_from(latency.as_micros()).unwrap_or(u64::MAX).max(1);
        let second = self.seconds.as_mut().map(|seconds| {
            let t = at.as_secs() as usize;
            if seconds.len() <= t {
                seconds.resize_with(t + 1, Default::default);
            }
            &mut seconds[t]
        });
        match outcome {
            Ok(()) => {
                self.ok += 1;
                self.latency_us.saturating_record(us);
                if let Some(second) = second {
                    second.latencies_us.push(u32::try_from(us).unwrap_or(u32::MAX));
                }
            }
            Err(code) => {
                *self.errors.entry(code_name(code)).or_default() += 1;
                if let Some(second) = second {
                    *second.errors.entry(code_name(code)).or_default() += 1;
                }
            }
        }
    }

    fn timeline(&mut self) -> Option<Vec<Second>> {
        let seconds = self.seconds.take()?;
        Some(
            seconds
                .into_iter()
                .enumerate()
                .map(|(t, SecondTally { latencies_us: mut latencies, errors: errors_by_code })| {
                    latencies.sort_unstable();
                    // Nearest rank, as the HDR histogram's quantiles.
                    let at = |q: f64| {
                        let n = latencies.len();
                        (n > 0).then(|| latencies[((q * n as f64).ceil() as usize).clamp(1, n) - 1] as f64 / 1000.0)
                    };
                    Second {
                        t_s: t as u64,
                        ok: latencies.len() as u64,
                        errors_by_code,
                        p50_ms: at(0.50),
                        p99_ms: at(0.99),
                        max_ms: latencies.last().map(|&us| us as f64 / 1000.0),
                    }
                })
                .collect(),
        )
    }
}

/// What every request of a run shares.
struct Sender {
    grpc: tonic::client::Grpc<Channel>,
    method: Method,
    requests: Arc<[Bytes]>,
    timeout: Option<Duration>,
    tally: Mutex<Tally>,
    start: Instant,
}

impl Sender {
    /// Sends request number `i` (round-robin over the workload) and records
    /// its outcome with the latency measured from `since`.
    async fn send(&self, i: u64, since: Instant) {
        let body = self.requests[(i % self.requests.len() as u64) as usize].clone();
        let call = call(self.grpc.clone(), self.method, body);
        let outcome = match self.timeout {
            Some(t) => tokio::time::timeout(t, call).await.unwrap_or(Err(Code::DeadlineExceeded)),
            None => call.await,
        };
        let now = Instant::now();
        let (latency, at) = (now - since, now - self.start);
        self.tally.lock().expect("no panic while holding the tally").record(outcome, latency, at);
    }
}

async fn call(mut grpc: tonic::client::Grpc<Channel>, method: Method, body: Bytes) -> Result<(), Code> {
    grpc.ready().await.map_err(|_| Code::Unavailable)?;
    let request = tonic::Request::new(body);
    let result = match method {
        Method::Interaction => grpc
            .unary(request, method.path(), PreEncoded::<api::PredictInteractionResponse>(PhantomData))
            .await
            .map(drop),
        Method::Motion => {
            grpc.unary(request, method.path(), PreEncoded::<api::PredictMotionResponse>(PhantomData)).await.map(drop)
        }
    };
    result.map_err(|s| s.code())
}

/// Sends one encoded `PredictInteraction` request (see [`encode_request`])
/// and returns the server's answer, or its status.
pub async fn predict_interaction(channel: Channel, body: Bytes) -> Result<api::PredictInteractionResponse, Status> {
    let mut grpc = tonic::client::Grpc::new(channel);
    grpc.ready().await.map_err(|e| Status::unavailable(error_chain(&e)))?;
    let method = Method::Interaction;
    let codec = PreEncoded::<api::PredictInteractionResponse>(PhantomData);
    Ok(grpc.unary(tonic::Request::new(body), method.path(), codec).await?.into_inner())
}

/// Runs a load test of `workload` against the server behind `channel`.
///
/// Errors only for an invalid `config`; failed requests are counted in the
/// report. Must be called within a Tokio runtime (multi-threaded for the
/// client not to be the bottleneck).
pub async fn run(channel: Channel, workload: &Workload, config: &RunConfig) -> Result<Report, LoadTestError> {
    config.check()?;
    let start = Instant::now();
    let started_unix_s =
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64());
    let sender = Arc::new(Sender {
        grpc: tonic::client::Grpc::new(channel),
        method: workload.options.method,
        requests: workload.requests.clone(),
        timeout: config.timeout,
        tally: Mutex::new(Tally::new(config.timeline)),
        start,
    });
    let probe = match (config.recovery_probe, config.stop) {
        (true, Stop::Duration(d)) => {
            let sender = sender.clone();
            Some(tokio::spawn(async move {
                let load_end = start + d;
                tokio::time::sleep_until(load_end).await;
                while load_end.elapsed() < RECOVERY_LIMIT {
                    let body = sender.requests[0].clone();
                    if call(sender.grpc.clone(), sender.method, body).await.is_ok() {
                        return Some(load_end.elapsed().as_secs_f64() * 1000.0);
                    }
                    tokio::time::sleep(Duration::from_millis(1)).await;
                }
                None
            }))
        }
        _ => None,
    };
    let mut tasks = JoinSet::new();
    match config.load {
        Load::Concurrency(n) => {
            let issued = Arc::new(AtomicU64::new(0));
            for _ in 0..n {
                let (sender, issued, stop) = (sender.clone(), issued.clone(), config.stop);
                tasks.spawn(async move {
                    loop {
                        let i = issued.fetch_add(1, Ordering::Relaxed);
                        let done = match stop {
                            Stop::Requests(n) => i >= n,
                            Stop::Duration(d) => start.elapsed() >= d,
                        };
                        if done {
                            return;
                        }
                        sender.send(i, Instant::now()).await;
                    }
                });
            }
        }
        Load::Rate(rate) => {
            let in_flight = Arc::new(Semaphore::new(config.max_in_flight));
            for i in 0u64.. {
                // From the start, not by adding intervals: no drift.
                let offset = i as f64 / rate;
                let done = match config.stop {
                    Stop::Requests(n) => i >= n,
                    Stop::Duration(d) => offset >= d.as_secs_f64(),
                };
                if done {
                    break;
                }
                let scheduled = start + Duration::from_secs_f64(offset);
                tokio::time::sleep_until(scheduled).await;
                let permit = in_flight.clone().acquire_owned().await.expect("the semaphore is never closed");
                let sender = sender.clone();
                tasks.spawn(async move {
                    sender.send(i, scheduled).await;
                    drop(permit);
                });
                // Reap finished tasks as we go, so a long run holds only
                // the handles of requests in flight.
                while let Some(r) = tasks.try_join_next() {
                    propagate_panic(r);
                }
            }
        }
    }
    while let Some(r) = tasks.join_next().await {
        propagate_panic(r);
    }
    let elapsed_s = start.elapsed().as_secs_f64();
    let recovery_ms = match probe {
        Some(p) => p.await.unwrap_or_else(|e| std::panic::resume_unwind(e.into_panic())),
        None => None,
    };

    let mut tally =
        std::mem::replace(&mut *sender.tally.lock().expect("no panic while holding the tally"), Tally::new(false));
    let errors: u64 = tally.errors.values().sum();
    let h = &tally.latency_us;
    let ms = |us: u64| us as f64 / 1000.0;
    let latency_ms = (tally.ok > 0).then(|| LatencySummary {
        min: ms(h.min()),
        mean: h.mean() / 1000.0,
        p50: ms(h.value_at_quantile(0.50)),
        p90: ms(h.value_at_quantile(0.90)),
        p99: ms(h.value_at_quantile(0.99)),
        max: ms(h.max()),
    });
    let (concurrency, rate) = match config.load {
        Load::Concurrency(n) => (Some(n), None),
        Load::Rate(r) => (None, Some(r)),
    };
    let (duration_s, requests_limit) = match config.stop {
        Stop::Duration(d) => (Some(d.as_secs_f64()), None),
        Stop::Requests(n) => (None, Some(n)),
    };
    Ok(Report {
        method: workload.options.method,
        scene_form: workload.options.form,
        concurrency,
        rate,
        duration_s,
        requests_limit,
        scenarios_used: workload.len(),
        scenarios_skipped: workload.skipped.len(),
        requests: tally.ok + errors,
        ok: tally.ok,
        errors,
        errors_by_code: tally.errors.iter().map(|(k, v)| (k.to_string(), *v)).collect(),
        started_unix_s,
        elapsed_s,
        throughput_rps: if elapsed_s > 0.0 { tally.ok as f64 / elapsed_s } else { 0.0 },
        latency_ms,
        recovery_ms,
        timeline: tally.timeline(),
        latency_us: tally.latency_us,
    })
}

fn propagate_panic(r: Result<(), tokio::task::JoinError>) {
    if let Err(e) = r
        && e.is_panic()
    {
        std::panic::resume_unwind(e.into_panic());
    }
}

//! The service's configuration: defaults (here, documented key by key in the
//! docs/service.md) < a TOML file (`--config air2.toml`) < environment variables
//! (`AIR2__SERVER__ADDR=0.0.0.0:50051`, `AIR2__BATCHING__ENABLED=false`,
//! lists comma-separated) < command-line flags. Loaded with the `config`
//! crate; unknown keys are errors, so a typo never silently does nothing.
//!
//! Every key has a range, checked at start-up by [`Config::validate`] with an
//! error naming the key: a value out of range would otherwise surface much
//! later, as a panic (a `Duration` overflow at SIGTERM, a semaphore's permit
//! limit), a silent wrap (admission capacity), a stalled start-up (a hundred
//! thousand ONNX Runtime threads) or a check that refuses or accepts
//! everything (`limits.max_box_size = -1`, `limits.max_abs_coordinate =
//! NaN`). The ranges are generous production bounds, not tuning advice.
//!
//! Nothing here shapes a model's input: raster geometry, features and
//! anchors come from the model's metadata (see `contract`).

use std::fmt::{Debug, Display};
use std::net::SocketAddr;
use std::ops::RangeInclusive;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use air2_core::scene::{HISTORY_STEPS, Limits};

const KIB: usize = 1 << 10;
const MIB: usize = 1 << 20;
/// As u64: 64 GiB does not fit a 32-bit usize.
const GIB: u64 = 1 << 30;

/// Upper bound of `server.raster_workers` and of what
/// [`Config::raster_workers`] returns: far above any core count this service
/// meets, far below tokio's semaphore limit (`usize::MAX >> 3`).
const MAX_RASTER_WORKERS: usize = 1024;
/// Upper bound of `models.intra_threads` and of what
/// [`Config::intra_threads`] returns.
const MAX_INTRA_THREADS: usize = 1024;
/// Most ONNX Runtime intra-op threads over all sessions of all models: each
/// is an OS thread created at start-up, and far more than the cores only
/// contend.
const MAX_TOTAL_INTRA_THREADS: usize = 4096;
/// Most members of an AIR² ensemble: each holds `models.sessions` sessions.
const MAX_ENSEMBLE: usize = 16;
/// Longest `logging.filter` (bytes); a real one is a few dozen.
const MAX_FILTER_LEN: usize = 4096;

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    pub server: ServerConfig,
    pub models: ModelsConfig,
    pub batching: BatchingConfig,
    pub logging: LoggingConfig,
    /// What one scene may hold (see `scene::Limits`). Ranges, checked by
    /// [`Config::validate`]: `max_agents` 1..=100 000; `max_steps`
    /// 11..=1000 (a track needs the 11 history states); `max_map_features`
    /// 1..=1 000 000; `max_map_points` 1..=10 000 000; `max_signals`
    /// 1..=100 000; `max_abs_coordinate`, `max_box_size` and `max_speed`
    /// finite and above 0 (0, a negative value or NaN would refuse or accept
    /// every scene).
    pub limits: Limits,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServerConfig {
    /// gRPC listen address (port 0 = any free port).
    pub addr: SocketAddr,
    /// Prometheus `/metrics` listen address. Must not be `addr` (nor share
    /// its port where either address is unspecified, `0.0.0.0` or `::`),
    /// unless its port is 0.
    pub metrics_addr: SocketAddr,
    /// Largest request message accepted (bytes); a WOMD scenario is ~1 MB.
    /// 1 KiB..=256 MiB.
    pub max_message_bytes: usize,
    /// Requests processed at once (past admission, in the pipeline). With one
    /// ONNX Runtime session, 2 keeps it busy while the next request
    /// rasterizes; more requests only wait inside the pipeline, which the
    /// overload measurements showed costs latency without throughput.
    /// 1..=1024.
    pub max_concurrent_requests: usize,
    /// Requests admitted but waiting for a pipeline slot; beyond this the
    /// server answers RESOURCE_EXHAUSTED at once. 0..=65 536 (the bound
    /// keeps `max_concurrent_requests + max_queued_requests` from wrapping).
    pub max_queued_requests: usize,
    /// Longest a request waits in that queue for a pipeline slot before it
    /// is shed with RESOURCE_EXHAUSTED (milliseconds; 0 = no limit).
    /// 0..=60 000.
    pub max_queue_wait_ms: u64,
    /// Overload rule (`service::admission`): once more than
    /// `queue_shed_depth` requests have been waiting for a slot for
    /// `queue_standing_ms`, a request that has waited this long for a slot
    /// is shed while more wait than the pipeline takes at once, which bounds
    /// the served requests' latency under overload. Milliseconds; 0 = off.
    /// 0..=60 000.
    pub queue_target_ms: u64,
    /// How long the queue must be deep before that rule sheds anyone, and
    /// short (no more waiting than the pipeline takes) before it stops:
    /// longer than the stalls a healthy server rides out (milliseconds;
    /// 0 = shed as soon as it is deep). 0..=60 000.
    pub queue_standing_ms: u64,
    /// Waiting requests beyond which the queue is deep: the sign of
    /// overload, where a dip in capacity leaves only a few waiting. Bounds
    /// the queueing a dip costs (about depth / throughput). Values below
    /// `max_concurrent_requests` mean `max_concurrent_requests`.
    /// 0..=65 536.
    pub queue_shed_depth: usize,
    /// Threads that decode, validate and rasterize (blocking pool, never the
    /// async runtime's threads). 0 = the number of cores. 0..=1024.
    pub raster_workers: usize,
    /// Most agents one PredictMotion request may name (each is an image).
    /// 1..=1024.
    pub max_motion_agents: usize,
    /// On SIGTERM/SIGINT: seconds to keep answering in-flight requests
    /// (health says NOT_SERVING meanwhile) before exiting anyway. Finite,
    /// 0..=3600 (an hour: longer than any orchestrator waits).
    pub drain_timeout_s: f64,
    /// gRPC connections open at once; more are accepted and closed at once,
    /// so a flood of idle connections cannot exhaust file descriptors or
    /// memory. 1..=100 000.
    pub max_connections: usize,
    /// HTTP/2 streams (calls) one connection may have open at once.
    /// Above `max_concurrent_requests + max_queued_requests`, so that one
    /// connection can overflow the queue and be shed: below it, a client's
    /// extra calls wait inside the client for a stream, unseen by admission
    /// control, however long (start-up warns; [`Config::warnings`]).
    /// 1..=1024.
    pub max_concurrent_streams: u32,
    /// A new connection must send its first bytes (the HTTP/2 preface or the
    /// TLS hello) and finish its TLS handshake within this, else it is
    /// closed: a silent connection would hold a slot of `max_connections`
    /// forever (milliseconds). 100..=60 000.
    pub handshake_timeout_ms: u64,
    /// A connection with no call open for this long is closed (seconds;
    /// 0 = never). 0..=86 400.
    pub connection_idle_timeout_s: u64,
    /// Interval of the HTTP/2 pings that find dead peers (seconds; 0 = no
    /// pings). 0..=3600.
    pub http2_keepalive_interval_s: u64,
    /// A ping not answered within this closes the connection (seconds).
    /// 1..=600.
    pub http2_keepalive_timeout_s: u64,
    /// Calls of any gRPC method except health checks open at once, from
    /// their headers until their response is sent or dropped; beyond it
    /// RESOURCE_EXHAUSTED at once. Unlike `max_queued_requests` it also
    /// counts calls still receiving their request. 1..=100 000.
    pub max_open_calls: usize,
    /// Request bytes buffered over all calls at once (bytes). 1 MiB..=64 GiB,
    /// and at least `max_message_bytes`, so one largest request always fits.
    pub max_request_memory_bytes: usize,
    /// Connections to `/metrics` open at once. 1..=10 000.
    pub metrics_max_connections: usize,
    /// A `/metrics` connection must send its request headers within this,
    /// else it is closed (milliseconds). 100..=60 000.
    pub metrics_header_timeout_ms: u64,
    /// A call whose request body has not fully arrived this long after its
    /// headers is answered DEADLINE_EXCEEDED, and a connection on which
    /// answers wait unread this long without one being taken is closed
    /// (seconds). Without it a client could hold every open-call slot by
    /// never finishing an upload or never reading. 1..=3600.
    pub stalled_call_timeout_s: u64,
    /// TLS; absent = plaintext.
    pub tls: Option<TlsConfig>,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            addr: "0.0.0.0:50051".parse().expect("literal"),
            metrics_addr: "0.0.0.0:9090".parse().expect("literal"),
            max_message_bytes: 16 * MIB,
            max_concurrent_requests: 2,
            max_queued_requests: 64,
            max_queue_wait_ms: 0,
            queue_target_ms: 5,
            queue_standing_ms: 250,
            queue_shed_depth: 32,
            raster_workers: 0,
            max_motion_agents: 64,
            drain_timeout_s: 20.0,
            max_connections: 512,
            max_concurrent_streams: 128,
            handshake_timeout_ms: 5000,
            connection_idle_timeout_s: 120,
            http2_keepalive_interval_s: 20,
            http2_keepalive_timeout_s: 10,
            max_open_calls: 256,
            max_request_memory_bytes: 256 * MIB,
            metrics_max_connections: 32,
            metrics_header_timeout_ms: 5000,
            stalled_call_timeout_s: 30,
            tls: None,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TlsConfig {
    /// PEM certificate chain of the server. Must not be empty (the file is
    /// read at start-up).
    pub cert: PathBuf,
    /// PEM private key of the server. Must not be empty.
    pub key: PathBuf,
    /// PEM CA bundle; when set, clients must present a certificate it
    /// signed (mTLS). Must not be empty when set.
    #[serde(default)]
    pub client_ca: Option<PathBuf>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelsConfig {
    /// AIR (marginal) model file; absent = the default model built into the
    /// binary (models/air.onnx). Must not be empty when set.
    pub air: Option<PathBuf>,
    /// AIR² (joint) model files; several = an ensemble averaged over its
    /// members (they must share raster config and anchors). Empty = the
    /// built-in default (models/air2.onnx). At most 16 members, none empty.
    pub air2: Vec<PathBuf>,
    /// ONNX Runtime sessions per model (parallel inference calls). 1..=64.
    pub sessions: usize,
    /// ONNX Runtime intra-op threads per session. 0 = cores / sessions.
    /// 0..=1024, and at most 4096 threads over all sessions of all models
    /// (`(intra_threads × sessions + narrow sessions) × (1 + AIR² members)`): each is an OS
    /// thread made at start-up.
    pub intra_threads: usize,
    /// Let idle ONNX Runtime threads spin (lower latency on an idle
    /// machine, stolen cores on a busy one).
    pub spinning: bool,
    /// Also open one single-thread session per core for each model, used
    /// while other requests are in the pipeline (the `sessions` above serve
    /// a request that is alone): calls side by side then share the cores
    /// instead of fighting over them (docs/benchmarks.md, "Threads per
    /// call"). false: every call uses the `sessions` above.
    pub adaptive_width: bool,
    /// Inference calls per session at start-up, before health says SERVING
    /// (ONNX Runtime allocates and plans on its first calls). 0..=100.
    pub warmup_runs: usize,
}

impl Default for ModelsConfig {
    fn default() -> Self {
        Self {
            air: None,
            air2: Vec::new(),
            sessions: 1,
            intra_threads: 0,
            spinning: false,
            adaptive_width: true,
            warmup_runs: 2,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BatchingConfig {
    /// Batch images of concurrent requests into one inference call.
    pub enabled: bool,
    /// Most images in one call (a pair is 2 images); also the chunk size of
    /// PredictMotion, batching or not. 2..=1024.
    pub max_batch_size: usize,
    /// Longest a request waits for others to join its batch (microseconds);
    /// 0 = greedy: take what queued while the session was busy, never wait.
    /// 0..=100 000 (100 ms): longer would hold a lone request for most of
    /// its deadline.
    pub max_batch_delay_us: u64,
}

impl Default for BatchingConfig {
    /// Off by default: on this project's 2-core CPU batching lowered
    /// throughput (docs/benchmarks.md#batching); ONNX Runtime already uses
    /// every core for one pair. Turn it on for accelerators or many cores.
    fn default() -> Self {
        Self { enabled: false, max_batch_size: 8, max_batch_delay_us: 0 }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LogFormat {
    Human,
    Json,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LoggingConfig {
    /// `human` or `json`.
    pub format: LogFormat,
    /// `tracing` filter (RUST_LOG syntax); `RUST_LOG` overrides it. Must
    /// parse as one (a typo would otherwise silently drop logs), at most
    /// 4096 bytes.
    pub filter: String,
}

impl Default for LoggingConfig {
    fn default() -> Self {
        Self { format: LogFormat::Human, filter: "info,ort=warn".into() }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("configuration: {0}")]
    Load(#[from] config::ConfigError),
    #[error("configuration: {key}: {reason}")]
    Invalid { key: &'static str, reason: String },
}

/// `v` in `range` (integers), else an error naming `key`, the range and `v`.
fn in_range<T: PartialOrd + Display>(
    key: &'static str,
    v: T,
    range: RangeInclusive<T>,
    unit: &str,
) -> Result<(), ConfigError> {
    if range.contains(&v) {
        return Ok(());
    }
    let reason = format!("must be between {} and {}{unit}, got {v}", range.start(), range.end());
    Err(ConfigError::Invalid { key, reason })
}

/// A byte count in `lo..=hi`; the error gives the bounds in binary units.
fn bytes_in_range(key: &'static str, v: usize, lo: u64, hi: u64) -> Result<(), ConfigError> {
    if (lo..=hi).contains(&(v as u64)) {
        return Ok(());
    }
    let reason = format!("must be between {} and {} ({lo} and {hi} bytes), got {v}", human_bytes(lo), human_bytes(hi));
    Err(ConfigError::Invalid { key, reason })
}

fn human_bytes(n: u64) -> String {
    match n {
        n if n >= GIB && n.is_multiple_of(GIB) => format!("{} GiB", n / GIB),
        n if n >= MIB as u64 && n.is_multiple_of(MIB as u64) => format!("{} MiB", n / MIB as u64),
        n if n >= KIB as u64 && n.is_multiple_of(KIB as u64) => format!("{} KiB", n / KIB as u64),
        n => format!("{n} bytes"),
    }
}

/// A finite `v` in `lo..=hi`. The value is shown with `Debug` so that 1e300
/// reads as `1e300`, not as 301 digits.
fn finite_in_range(key: &'static str, v: f64, lo: f64, hi: f64, unit: &str) -> Result<(), ConfigError> {
    // `contains` is false for NaN; infinities fall outside any finite range.
    if (lo..=hi).contains(&v) {
        return Ok(());
    }
    Err(ConfigError::Invalid { key, reason: format!("must be between {lo} and {hi}{unit}, got {v:?}") })
}

/// A finite `v` above 0 (f32 or f64).
fn finite_positive<T: Copy + Into<f64> + Debug>(key: &'static str, v: T, unit: &str) -> Result<(), ConfigError> {
    let x: f64 = v.into();
    if x.is_finite() && x > 0.0 {
        return Ok(());
    }
    Err(ConfigError::Invalid { key, reason: format!("must be a finite number above 0{unit}, got {v:?}") })
}

fn non_empty_path(key: &'static str, p: &Path) -> Result<(), ConfigError> {
    if p.as_os_str().is_empty() {
        return Err(ConfigError::Invalid { key, reason: "must not be empty".into() });
    }
    Ok(())
}

/// Refuses a fractional, negative or non-finite number where `defaults` holds
/// an integer (every integer key is unsigned). The `config` crate reads an
/// environment value as an integer where it can, else as a float, and casts
/// a float into an integer field with `as`: `NaN` and `-1.0` would become 0
/// (for many keys "off" or "automatic") and `1.5` would become 2, silently.
/// Integral floats pass (`1e300` saturates, and the range check refuses it).
fn whole_numbers(defaults: &config::Value, loaded: &config::Value, key: &str) -> Result<(), ConfigError> {
    use config::ValueKind as K;
    match (&defaults.kind, &loaded.kind) {
        (K::Table(d), K::Table(l)) => {
            for (name, default) in d {
                if let Some(value) = l.get(name) {
                    let key = if key.is_empty() { name.clone() } else { format!("{key}.{name}") };
                    whole_numbers(default, value, &key)?;
                }
            }
            Ok(())
        }
        (K::I64(_) | K::U64(_) | K::I128(_) | K::U128(_), &K::Float(v))
            if !(v.is_finite() && v.fract() == 0.0 && v >= 0.0) =>
        {
            let reason = format!("{key}: must be a whole number of at least 0, got {v:?}");
            Err(ConfigError::Load(config::ConfigError::Message(reason)))
        }
        _ => Ok(()),
    }
}

/// Whether binding `a` and then `b` would collide: the same port (not 0,
/// which picks a free one) on the same address, or where either is the
/// unspecified address, which takes the port on every interface.
fn addrs_collide(a: SocketAddr, b: SocketAddr) -> bool {
    b.port() != 0 && a.port() == b.port() && (a.ip() == b.ip() || a.ip().is_unspecified() || b.ip().is_unspecified())
}

impl Config {
    /// Defaults < `file` < `AIR2__…` environment variables.
    pub fn load(file: Option<&Path>) -> Result<Self, ConfigError> {
        Self::load_with_env(file, None)
    }

    /// [`Config::load`] reading the environment from `env` when given
    /// (tests), else from the process.
    pub fn load_with_env(
        file: Option<&Path>,
        env: Option<std::collections::HashMap<String, String>>,
    ) -> Result<Self, ConfigError> {
        let defaults = config::Config::try_from(&Config::default())?;
        let mut b = config::Config::builder().add_source(defaults.clone());
        if let Some(f) = file {
            b = b.add_source(config::File::from(f).format(config::FileFormat::Toml).required(true));
        }
        let env_source = config::Environment::with_prefix("AIR2")
            .separator("__")
            .try_parsing(true)
            .list_separator(",")
            .with_list_parse_key("models.air2")
            .source(env);
        let built = b.add_source(env_source).build()?;
        whole_numbers(&defaults.try_deserialize()?, &built.clone().try_deserialize()?, "")?;
        let cfg: Config = built.try_deserialize()?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Settings that are in range but defeat another: logged at start-up.
    /// Today one: a connection's stream limit too low for it to overflow
    /// the admission queue, so that an overloaded single-connection client
    /// (a planner) queues in its own channel instead of being shed.
    pub fn warnings(&self) -> Vec<String> {
        let s = &self.server;
        let streams = s.max_concurrent_streams as usize;
        let refused_above = s.max_concurrent_requests + s.max_queued_requests;
        let shed_above = s.max_concurrent_requests + s.queue_shed_depth.max(s.max_concurrent_requests);
        let sheds =
            streams > refused_above || (s.queue_target_ms > 0 && streams > shed_above) || s.max_queue_wait_ms > 0;
        let mut out = Vec::new();
        if !sheds {
            out.push(format!(
                "server.max_concurrent_streams = {streams} cannot overflow the admission queue \
                 (max_concurrent_requests + max_queued_requests = {refused_above}): an overloaded client on one \
                 connection waits in its own channel instead of getting RESOURCE_EXHAUSTED; raise it above {refused_above}"
            ));
        }
        out
    }

    /// Checks every key against its range (see each field's documentation);
    /// the first key out of range is the error. Run again after changing a
    /// loaded config (command-line flags).
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.validate_server()?;
        self.validate_models()?;
        self.validate_batching()?;
        self.validate_logging()?;
        self.validate_limits()
    }

    fn validate_server(&self) -> Result<(), ConfigError> {
        let s = &self.server;
        if addrs_collide(s.addr, s.metrics_addr) {
            return Err(ConfigError::Invalid {
                key: "server.metrics_addr",
                reason: format!(
                    "{} collides with server.addr {} (use another port, or port 0)",
                    s.metrics_addr, s.addr
                ),
            });
        }
        bytes_in_range("server.max_message_bytes", s.max_message_bytes, KIB as u64, 256 * MIB as u64)?;
        in_range("server.max_concurrent_requests", s.max_concurrent_requests, 1..=1024, "")?;
        in_range("server.max_queued_requests", s.max_queued_requests, 0..=65_536, "")?;
        in_range("server.max_queue_wait_ms", s.max_queue_wait_ms, 0..=60_000, " ms")?;
        in_range("server.queue_target_ms", s.queue_target_ms, 0..=60_000, " ms")?;
        in_range("server.queue_standing_ms", s.queue_standing_ms, 0..=60_000, " ms")?;
        in_range("server.queue_shed_depth", s.queue_shed_depth, 0..=65_536, "")?;
        in_range("server.raster_workers", s.raster_workers, 0..=MAX_RASTER_WORKERS, "")?;
        in_range("server.max_motion_agents", s.max_motion_agents, 1..=1024, "")?;
        finite_in_range("server.drain_timeout_s", s.drain_timeout_s, 0.0, 3600.0, " seconds")?;
        in_range("server.max_connections", s.max_connections, 1..=100_000, "")?;
        in_range("server.max_concurrent_streams", s.max_concurrent_streams, 1..=1024, "")?;
        in_range("server.handshake_timeout_ms", s.handshake_timeout_ms, 100..=60_000, " ms")?;
        in_range("server.connection_idle_timeout_s", s.connection_idle_timeout_s, 0..=86_400, " seconds")?;
        in_range("server.http2_keepalive_interval_s", s.http2_keepalive_interval_s, 0..=3600, " seconds")?;
        in_range("server.http2_keepalive_timeout_s", s.http2_keepalive_timeout_s, 1..=600, " seconds")?;
        in_range("server.max_open_calls", s.max_open_calls, 1..=100_000, "")?;
        bytes_in_range("server.max_request_memory_bytes", s.max_request_memory_bytes, MIB as u64, 64 * GIB)?;
        if s.max_request_memory_bytes < s.max_message_bytes {
            return Err(ConfigError::Invalid {
                key: "server.max_request_memory_bytes",
                reason: format!(
                    "must be at least server.max_message_bytes ({}), got {}",
                    s.max_message_bytes, s.max_request_memory_bytes
                ),
            });
        }
        in_range("server.metrics_max_connections", s.metrics_max_connections, 1..=10_000, "")?;
        in_range("server.metrics_header_timeout_ms", s.metrics_header_timeout_ms, 100..=60_000, " ms")?;
        in_range("server.stalled_call_timeout_s", s.stalled_call_timeout_s, 1..=3600, " seconds")?;
        if let Some(t) = &s.tls {
            non_empty_path("server.tls.cert", &t.cert)?;
            non_empty_path("server.tls.key", &t.key)?;
            if let Some(ca) = &t.client_ca {
                non_empty_path("server.tls.client_ca", ca)?;
            }
        }
        Ok(())
    }

    fn validate_models(&self) -> Result<(), ConfigError> {
        let m = &self.models;
        if let Some(p) = &m.air {
            non_empty_path("models.air", p)?;
        }
        in_range("models.air2", m.air2.len(), 0..=MAX_ENSEMBLE, " members")?;
        for p in &m.air2 {
            non_empty_path("models.air2", p)?;
        }
        in_range("models.sessions", m.sessions, 1..=64, "")?;
        in_range("models.intra_threads", m.intra_threads, 0..=MAX_INTRA_THREADS, "")?;
        // 0 means cores / sessions, which is at most the cores, and is
        // checked by nothing here: this bounds only what was asked for.
        let models = 1 + m.air2.len().max(1);
        let narrow = self.narrow_sessions();
        let threads = (m.intra_threads * m.sessions + narrow) * models;
        if threads > MAX_TOTAL_INTRA_THREADS {
            return Err(ConfigError::Invalid {
                key: "models.intra_threads",
                reason: format!(
                    "({} threads × {} sessions + {} single-thread sessions of models.adaptive_width) × {models} \
                     models = {threads} ONNX Runtime threads, more than {MAX_TOTAL_INTRA_THREADS}",
                    m.intra_threads, m.sessions, narrow
                ),
            });
        }
        in_range("models.warmup_runs", m.warmup_runs, 0..=100, "")
    }

    fn validate_batching(&self) -> Result<(), ConfigError> {
        let b = &self.batching;
        in_range("batching.max_batch_size", b.max_batch_size, 2..=1024, " images (at least one pair)")?;
        in_range("batching.max_batch_delay_us", b.max_batch_delay_us, 0..=100_000, " µs")
    }

    fn validate_logging(&self) -> Result<(), ConfigError> {
        let f = &self.logging.filter;
        in_range("logging.filter", f.len(), 0..=MAX_FILTER_LEN, " bytes long")?;
        tracing_subscriber::EnvFilter::try_new(f).map(|_| ()).map_err(|e| ConfigError::Invalid {
            key: "logging.filter",
            reason: format!("not a tracing filter directive ({e}): {f:?}"),
        })
    }

    fn validate_limits(&self) -> Result<(), ConfigError> {
        let l = &self.limits;
        in_range("limits.max_agents", l.max_agents, 1..=100_000, "")?;
        in_range("limits.max_steps", l.max_steps, HISTORY_STEPS..=1000, " (a track needs the history states)")?;
        in_range("limits.max_map_features", l.max_map_features, 1..=1_000_000, "")?;
        in_range("limits.max_map_points", l.max_map_points, 1..=10_000_000, "")?;
        in_range("limits.max_signals", l.max_signals, 1..=100_000, "")?;
        finite_positive("limits.max_abs_coordinate", l.max_abs_coordinate, " m")?;
        finite_positive("limits.max_box_size", l.max_box_size, " m")?;
        finite_positive("limits.max_speed", l.max_speed, " m/s")?;
        in_range("limits.max_drawn_pixels", l.max_drawn_pixels, 10_000..=10_000_000_000, " pixels")
    }

    /// Cores this process may use.
    pub fn cores() -> usize {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    }

    /// Raster threads: `server.raster_workers`, or the cores where 0; always
    /// in 1..=1024, even for a config that skipped [`Config::validate`].
    pub fn raster_workers(&self) -> usize {
        let n = if self.server.raster_workers == 0 { Self::cores() } else { self.server.raster_workers };
        n.clamp(1, MAX_RASTER_WORKERS)
    }

    /// Single-thread sessions per model (`models.adaptive_width`): one per
    /// core, or none.
    pub fn narrow_sessions(&self) -> usize {
        if self.models.adaptive_width { Self::cores().min(MAX_INTRA_THREADS) } else { 0 }
    }

    /// Intra-op threads per ONNX Runtime session: `models.intra_threads`, or
    /// cores / sessions where 0; always in 1..=1024.
    pub fn intra_threads(&self) -> usize {
        let n = if self.models.intra_threads == 0 {
            Self::cores() / self.models.sessions.max(1)
        } else {
            self.models.intra_threads
        };
        n.clamp(1, MAX_INTRA_THREADS)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn env(vars: &[(&str, &str)]) -> HashMap<String, String> {
        vars.iter().map(|(k, v)| (format!("AIR2__{k}"), v.to_string())).collect()
    }

    const U64_MAX: &str = "18446744073709551615";

    #[test]
    fn defaults_then_file_then_environment() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("air2.toml");
        std::fs::write(
            &f,
            "[server]\naddr = \"127.0.0.1:6000\"\nmax_queued_requests = 5\n[batching]\nenabled = true\n",
        )
        .unwrap();
        let env: HashMap<String, String> = [
            ("AIR2__SERVER__ADDR", "127.0.0.1:7000"),
            ("AIR2__MODELS__AIR2", "a.onnx,b.onnx"),
            ("AIR2__LIMITS__MAX_AGENTS", "12"),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect();
        let c = Config::load_with_env(Some(&f), Some(env)).unwrap();
        assert_eq!(c.server.addr.to_string(), "127.0.0.1:7000", "environment beats file");
        assert_eq!(c.server.max_queued_requests, 5, "file beats defaults");
        assert!(c.batching.enabled, "the file turns batching on");
        assert_eq!(c.models.air2, [PathBuf::from("a.onnx"), PathBuf::from("b.onnx")]);
        assert_eq!(c.limits.max_agents, 12);
        assert_eq!(c.server.metrics_addr, ServerConfig::default().metrics_addr, "untouched keys keep defaults");
    }

    #[test]
    fn typos_and_bad_values_are_refused_by_name() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("air2.toml");
        std::fs::write(&f, "[server]\nadress = \"127.0.0.1:6000\"\n").unwrap();
        let e = Config::load_with_env(Some(&f), Some(HashMap::new())).unwrap_err().to_string();
        assert!(e.contains("adress"), "{e}");
        let env = HashMap::from([("AIR2__MODELS__SESSIONS".to_string(), "0".to_string())]);
        let e = Config::load_with_env(None, Some(env)).unwrap_err().to_string();
        assert!(e.contains("models.sessions"), "{e}");
    }

    #[test]
    fn defaults_validate() {
        Config::default().validate().unwrap();
        let c = Config::load_with_env(None, Some(HashMap::new())).unwrap();
        assert_eq!(c, Config::default(), "loading nothing gives the defaults");
        assert_eq!(c.server.max_message_bytes, 16 << 20);
        assert_eq!(c.server.max_request_memory_bytes, 256 << 20);
    }

    #[test]
    fn a_stream_limit_too_low_to_overflow_the_queue_is_warned() {
        assert_eq!(Config::default().warnings(), Vec::<String>::new(), "the defaults let one connection be shed");
        let mut c = Config::default();
        c.server.max_concurrent_streams = 32; // pipeline 2 + queue 64 = 66, standing rule past 2 + 32
        let w = c.warnings();
        assert_eq!(w.len(), 1, "{w:?}");
        assert!(w[0].contains("server.max_concurrent_streams = 32") && w[0].contains("above 66"), "{}", w[0]);
        // Either shedding rule reachable from one connection is enough.
        c.server.max_concurrent_streams = 35;
        assert!(c.warnings().is_empty(), "35 streams pass the standing-queue rule's 34");
        c.server.queue_target_ms = 0;
        assert_eq!(c.warnings().len(), 1, "without the standing rule only the queue's end sheds");
        c.server.max_queue_wait_ms = 10;
        assert!(c.warnings().is_empty(), "a fixed wait limit sheds whatever the streams");
    }

    /// Every value out of range is refused at load, by the key's name:
    /// either by `validate` (ConfigError::Invalid) or, where the value does
    /// not even fit the field's type, by the loader, whose error names the
    /// key too.
    #[test]
    fn out_of_range_values_are_refused_by_key() {
        let ensemble = ["m.onnx"; MAX_ENSEMBLE + 1].join(",");
        let cases: &[(&[(&str, &str)], &str)] = &[
            // The cases of the problem report.
            (&[("SERVER__DRAIN_TIMEOUT_S", "1e300")], "server.drain_timeout_s"),
            (&[("SERVER__DRAIN_TIMEOUT_S", "NaN")], "server.drain_timeout_s"),
            (&[("SERVER__DRAIN_TIMEOUT_S", "inf")], "server.drain_timeout_s"),
            (&[("SERVER__DRAIN_TIMEOUT_S", "-1")], "server.drain_timeout_s"),
            (&[("SERVER__DRAIN_TIMEOUT_S", "3600.5")], "server.drain_timeout_s"),
            (&[("SERVER__MAX_QUEUED_REQUESTS", U64_MAX)], "server.max_queued_requests"),
            (&[("SERVER__MAX_QUEUED_REQUESTS", "65537")], "server.max_queued_requests"),
            (&[("SERVER__MAX_QUEUED_REQUESTS", "-1")], "server.max_queued_requests"),
            // Floats in integer keys would be cast: NaN and -1.0 to 0, 1.5 to 2.
            (&[("SERVER__MAX_QUEUED_REQUESTS", "NaN")], "server.max_queued_requests"),
            (&[("SERVER__MAX_QUEUED_REQUESTS", "-1.0")], "server.max_queued_requests"),
            (&[("SERVER__RASTER_WORKERS", "1.5")], "server.raster_workers"),
            (&[("MODELS__INTRA_THREADS", "inf")], "models.intra_threads"),
            (&[("LIMITS__MAX_AGENTS", "NaN")], "limits.max_agents"),
            (&[("SERVER__RASTER_WORKERS", U64_MAX)], "server.raster_workers"),
            (&[("SERVER__RASTER_WORKERS", "2305843009213693952")], "server.raster_workers"),
            (&[("SERVER__RASTER_WORKERS", "1025")], "server.raster_workers"),
            (&[("BATCHING__MAX_BATCH_DELAY_US", U64_MAX)], "batching.max_batch_delay_us"),
            (&[("BATCHING__MAX_BATCH_DELAY_US", "100001")], "batching.max_batch_delay_us"),
            (&[("MODELS__INTRA_THREADS", "100000")], "models.intra_threads"),
            (&[("MODELS__INTRA_THREADS", "1025")], "models.intra_threads"),
            (&[("LIMITS__MAX_BOX_SIZE", "-1")], "limits.max_box_size"),
            (&[("LIMITS__MAX_ABS_COORDINATE", "NaN")], "limits.max_abs_coordinate"),
            // The other existing keys.
            (&[("SERVER__ADDR", "0.0.0.0:9090")], "server.metrics_addr"),
            (&[("SERVER__METRICS_ADDR", "127.0.0.1:50051")], "server.metrics_addr"),
            (&[("SERVER__MAX_MESSAGE_BYTES", "1023")], "server.max_message_bytes"),
            (&[("SERVER__MAX_MESSAGE_BYTES", "268435457")], "server.max_message_bytes"),
            (&[("SERVER__MAX_CONCURRENT_REQUESTS", "0")], "server.max_concurrent_requests"),
            (&[("SERVER__MAX_CONCURRENT_REQUESTS", "1025")], "server.max_concurrent_requests"),
            (&[("SERVER__MAX_QUEUE_WAIT_MS", "60001")], "server.max_queue_wait_ms"),
            (&[("SERVER__QUEUE_TARGET_MS", "60001")], "server.queue_target_ms"),
            (&[("SERVER__QUEUE_STANDING_MS", "60001")], "server.queue_standing_ms"),
            (&[("SERVER__QUEUE_SHED_DEPTH", "65537")], "server.queue_shed_depth"),
            (&[("SERVER__MAX_MOTION_AGENTS", "0")], "server.max_motion_agents"),
            (&[("SERVER__MAX_MOTION_AGENTS", "1025")], "server.max_motion_agents"),
            (&[("SERVER__TLS__CERT", ""), ("SERVER__TLS__KEY", "k.pem")], "server.tls.cert"),
            (&[("SERVER__TLS__CERT", "c.pem"), ("SERVER__TLS__KEY", "")], "server.tls.key"),
            (&[("MODELS__AIR", "")], "models.air"),
            (&[("MODELS__AIR2", &ensemble)], "models.air2"),
            (&[("MODELS__SESSIONS", "0")], "models.sessions"),
            (&[("MODELS__SESSIONS", "65")], "models.sessions"),
            (&[("MODELS__SESSIONS", "64"), ("MODELS__INTRA_THREADS", "33")], "models.intra_threads"),
            // 4096 wide threads plus at least one single-thread session per model.
            (&[("MODELS__SESSIONS", "64"), ("MODELS__INTRA_THREADS", "32")], "models.intra_threads"),
            (&[("MODELS__WARMUP_RUNS", "101")], "models.warmup_runs"),
            (&[("BATCHING__MAX_BATCH_SIZE", "1")], "batching.max_batch_size"),
            (&[("BATCHING__MAX_BATCH_SIZE", "1025")], "batching.max_batch_size"),
            (&[("LOGGING__FILTER", "info,ort=loud")], "logging.filter"),
            (&[("LOGGING__FILTER", &"a".repeat(MAX_FILTER_LEN + 1))], "logging.filter"),
            (&[("LIMITS__MAX_AGENTS", "0")], "limits.max_agents"),
            (&[("LIMITS__MAX_AGENTS", "100001")], "limits.max_agents"),
            (&[("LIMITS__MAX_STEPS", "10")], "limits.max_steps"),
            (&[("LIMITS__MAX_STEPS", "1001")], "limits.max_steps"),
            (&[("LIMITS__MAX_MAP_FEATURES", "0")], "limits.max_map_features"),
            (&[("LIMITS__MAX_MAP_FEATURES", "1000001")], "limits.max_map_features"),
            (&[("LIMITS__MAX_MAP_POINTS", "0")], "limits.max_map_points"),
            (&[("LIMITS__MAX_MAP_POINTS", "10000001")], "limits.max_map_points"),
            (&[("LIMITS__MAX_SIGNALS", "0")], "limits.max_signals"),
            (&[("LIMITS__MAX_SIGNALS", "100001")], "limits.max_signals"),
            (&[("LIMITS__MAX_ABS_COORDINATE", "0")], "limits.max_abs_coordinate"),
            (&[("LIMITS__MAX_ABS_COORDINATE", "1e400")], "limits.max_abs_coordinate"),
            (&[("LIMITS__MAX_BOX_SIZE", "NaN")], "limits.max_box_size"),
            // 1e300 does not fit an f32: it loads as infinity.
            (&[("LIMITS__MAX_BOX_SIZE", "1e300")], "limits.max_box_size"),
            (&[("LIMITS__MAX_SPEED", "0")], "limits.max_speed"),
            (&[("LIMITS__MAX_SPEED", "-inf")], "limits.max_speed"),
            (&[("LIMITS__MAX_DRAWN_PIXELS", "9999")], "limits.max_drawn_pixels"),
            (&[("LIMITS__MAX_DRAWN_PIXELS", "10000000001")], "limits.max_drawn_pixels"),
            // The new keys.
            (&[("SERVER__MAX_CONNECTIONS", "0")], "server.max_connections"),
            (&[("SERVER__MAX_CONNECTIONS", "100001")], "server.max_connections"),
            (&[("SERVER__MAX_CONCURRENT_STREAMS", "0")], "server.max_concurrent_streams"),
            (&[("SERVER__MAX_CONCURRENT_STREAMS", "1025")], "server.max_concurrent_streams"),
            // Does not fit a u32: refused by the loader, which names the key.
            (&[("SERVER__MAX_CONCURRENT_STREAMS", U64_MAX)], "server.max_concurrent_streams"),
            (&[("SERVER__HANDSHAKE_TIMEOUT_MS", "99")], "server.handshake_timeout_ms"),
            (&[("SERVER__HANDSHAKE_TIMEOUT_MS", "60001")], "server.handshake_timeout_ms"),
            (&[("SERVER__CONNECTION_IDLE_TIMEOUT_S", "86401")], "server.connection_idle_timeout_s"),
            (&[("SERVER__HTTP2_KEEPALIVE_INTERVAL_S", "3601")], "server.http2_keepalive_interval_s"),
            (&[("SERVER__HTTP2_KEEPALIVE_TIMEOUT_S", "0")], "server.http2_keepalive_timeout_s"),
            (&[("SERVER__HTTP2_KEEPALIVE_TIMEOUT_S", "601")], "server.http2_keepalive_timeout_s"),
            (&[("SERVER__MAX_OPEN_CALLS", "0")], "server.max_open_calls"),
            (&[("SERVER__MAX_OPEN_CALLS", "100001")], "server.max_open_calls"),
            (&[("SERVER__MAX_REQUEST_MEMORY_BYTES", "1048575")], "server.max_request_memory_bytes"),
            (&[("SERVER__MAX_REQUEST_MEMORY_BYTES", "68719476737")], "server.max_request_memory_bytes"),
            (&[("SERVER__MAX_REQUEST_MEMORY_BYTES", "8388608")], "server.max_request_memory_bytes"),
            (&[("SERVER__METRICS_MAX_CONNECTIONS", "0")], "server.metrics_max_connections"),
            (&[("SERVER__METRICS_MAX_CONNECTIONS", "10001")], "server.metrics_max_connections"),
            (&[("SERVER__METRICS_HEADER_TIMEOUT_MS", "99")], "server.metrics_header_timeout_ms"),
            (&[("SERVER__METRICS_HEADER_TIMEOUT_MS", "60001")], "server.metrics_header_timeout_ms"),
            (&[("SERVER__STALLED_CALL_TIMEOUT_S", "0")], "server.stalled_call_timeout_s"),
            (&[("SERVER__STALLED_CALL_TIMEOUT_S", "3601")], "server.stalled_call_timeout_s"),
        ];
        let mut failures = Vec::new();
        for (vars, key) in cases {
            match Config::load_with_env(None, Some(env(vars))) {
                Ok(_) => failures.push(format!("{vars:?}: accepted")),
                Err(e) => {
                    let named = match &e {
                        ConfigError::Invalid { key: k, .. } => k == key,
                        ConfigError::Load(_) => e.to_string().contains(key),
                    };
                    if !named {
                        failures.push(format!("{vars:?}: {e} (expected it to name {key})"));
                    }
                }
            }
        }
        assert!(failures.is_empty(), "{}", failures.join("\n"));
    }

    #[test]
    fn errors_say_the_range_and_the_value() {
        let e = Config::load_with_env(None, Some(env(&[("SERVER__DRAIN_TIMEOUT_S", "1e300")]))).unwrap_err();
        assert_eq!(
            e.to_string(),
            "configuration: server.drain_timeout_s: must be between 0 and 3600 seconds, got 1e300"
        );
        let e = Config::load_with_env(None, Some(env(&[("SERVER__MAX_MESSAGE_BYTES", "100")]))).unwrap_err();
        assert_eq!(
            e.to_string(),
            "configuration: server.max_message_bytes: must be between 1 KiB and 256 MiB (1024 and 268435456 bytes), \
             got 100"
        );
        let e = Config::load_with_env(None, Some(env(&[("SERVER__MAX_QUEUED_REQUESTS", "NaN")]))).unwrap_err();
        assert_eq!(
            e.to_string(),
            "configuration: server.max_queued_requests: must be a whole number of at least 0, got NaN"
        );
        let e = Config::load_with_env(None, Some(env(&[("LIMITS__MAX_BOX_SIZE", "-1")]))).unwrap_err();
        assert_eq!(e.to_string(), "configuration: limits.max_box_size: must be a finite number above 0 m, got -1.0");
    }

    /// Both ends of every range load (and so do the cases that need another
    /// key moved with them).
    #[test]
    fn range_boundaries_load() {
        let ensemble = ["m.onnx"; MAX_ENSEMBLE].join(",");
        let cases: &[&[(&str, &str)]] = &[
            &[("SERVER__ADDR", "127.0.0.1:0"), ("SERVER__METRICS_ADDR", "127.0.0.1:0")],
            &[("SERVER__ADDR", "127.0.0.1:9090"), ("SERVER__METRICS_ADDR", "127.0.0.2:9090")],
            &[("SERVER__MAX_MESSAGE_BYTES", "1024")],
            &[("SERVER__MAX_MESSAGE_BYTES", "268435456")],
            &[("SERVER__MAX_CONCURRENT_REQUESTS", "1")],
            &[("SERVER__MAX_CONCURRENT_REQUESTS", "1024")],
            &[("SERVER__MAX_QUEUED_REQUESTS", "0")],
            &[("SERVER__MAX_QUEUED_REQUESTS", "65536")],
            // An integral float is a whole number.
            &[("SERVER__MAX_QUEUED_REQUESTS", "1e3")],
            &[("SERVER__MAX_QUEUE_WAIT_MS", "0")],
            &[("SERVER__MAX_QUEUE_WAIT_MS", "60000")],
            &[("SERVER__QUEUE_TARGET_MS", "0")],
            &[("SERVER__QUEUE_TARGET_MS", "60000")],
            &[("SERVER__QUEUE_STANDING_MS", "0")],
            &[("SERVER__QUEUE_STANDING_MS", "60000")],
            &[("SERVER__QUEUE_SHED_DEPTH", "0")],
            &[("SERVER__QUEUE_SHED_DEPTH", "65536")],
            &[("SERVER__RASTER_WORKERS", "0")],
            &[("SERVER__RASTER_WORKERS", "1024")],
            &[("SERVER__MAX_MOTION_AGENTS", "1")],
            &[("SERVER__MAX_MOTION_AGENTS", "1024")],
            &[("SERVER__DRAIN_TIMEOUT_S", "0")],
            &[("SERVER__DRAIN_TIMEOUT_S", "3600")],
            &[("SERVER__MAX_CONNECTIONS", "1")],
            &[("SERVER__MAX_CONNECTIONS", "100000")],
            &[("SERVER__MAX_CONCURRENT_STREAMS", "1")],
            &[("SERVER__MAX_CONCURRENT_STREAMS", "1024")],
            &[("SERVER__HANDSHAKE_TIMEOUT_MS", "100")],
            &[("SERVER__HANDSHAKE_TIMEOUT_MS", "60000")],
            &[("SERVER__CONNECTION_IDLE_TIMEOUT_S", "0")],
            &[("SERVER__CONNECTION_IDLE_TIMEOUT_S", "86400")],
            &[("SERVER__HTTP2_KEEPALIVE_INTERVAL_S", "0")],
            &[("SERVER__HTTP2_KEEPALIVE_INTERVAL_S", "3600")],
            &[("SERVER__HTTP2_KEEPALIVE_TIMEOUT_S", "1")],
            &[("SERVER__HTTP2_KEEPALIVE_TIMEOUT_S", "600")],
            &[("SERVER__MAX_OPEN_CALLS", "1")],
            &[("SERVER__MAX_OPEN_CALLS", "100000")],
            &[("SERVER__MAX_REQUEST_MEMORY_BYTES", "1048576"), ("SERVER__MAX_MESSAGE_BYTES", "1048576")],
            &[("SERVER__MAX_REQUEST_MEMORY_BYTES", "68719476736"), ("SERVER__MAX_MESSAGE_BYTES", "268435456")],
            &[("SERVER__METRICS_MAX_CONNECTIONS", "1")],
            &[("SERVER__METRICS_MAX_CONNECTIONS", "10000")],
            &[("SERVER__METRICS_HEADER_TIMEOUT_MS", "100")],
            &[("SERVER__METRICS_HEADER_TIMEOUT_MS", "60000")],
            &[("SERVER__TLS__CERT", "c.pem"), ("SERVER__TLS__KEY", "k.pem"), ("SERVER__TLS__CLIENT_CA", "ca.pem")],
            &[("MODELS__AIR", "air.onnx"), ("MODELS__AIR2", &ensemble)],
            &[("MODELS__SESSIONS", "1"), ("MODELS__INTRA_THREADS", "1024")],
            &[("MODELS__SESSIONS", "64"), ("MODELS__INTRA_THREADS", "0")],
            // 32 threads × 64 sessions × 2 models = 4096 threads.
            // Exactly 4096 threads; adaptive width would add one per core.
            &[("MODELS__SESSIONS", "64"), ("MODELS__INTRA_THREADS", "32"), ("MODELS__ADAPTIVE_WIDTH", "false")],
            &[("MODELS__WARMUP_RUNS", "0")],
            &[("MODELS__WARMUP_RUNS", "100")],
            &[("BATCHING__MAX_BATCH_SIZE", "2")],
            &[("BATCHING__MAX_BATCH_SIZE", "1024")],
            &[("BATCHING__MAX_BATCH_DELAY_US", "0")],
            &[("BATCHING__MAX_BATCH_DELAY_US", "100000")],
            &[("LOGGING__FILTER", "")],
            &[("LOGGING__FILTER", "warn,air2::service=debug,ort=error"), ("LOGGING__FORMAT", "json")],
            &[("LIMITS__MAX_AGENTS", "1")],
            &[("LIMITS__MAX_AGENTS", "100000")],
            &[("LIMITS__MAX_STEPS", "11")],
            &[("LIMITS__MAX_STEPS", "1000")],
            &[("LIMITS__MAX_MAP_FEATURES", "1")],
            &[("LIMITS__MAX_MAP_FEATURES", "1000000")],
            &[("LIMITS__MAX_MAP_POINTS", "1")],
            &[("LIMITS__MAX_MAP_POINTS", "10000000")],
            &[("LIMITS__MAX_SIGNALS", "1")],
            &[("LIMITS__MAX_SIGNALS", "100000")],
            &[("LIMITS__MAX_ABS_COORDINATE", "1e-9")],
            &[("LIMITS__MAX_ABS_COORDINATE", "1e300")],
            &[("LIMITS__MAX_BOX_SIZE", "0.001")],
            &[("LIMITS__MAX_BOX_SIZE", "1e30")],
            &[("LIMITS__MAX_SPEED", "0.001")],
            &[("LIMITS__MAX_SPEED", "1e30")],
        ];
        let mut failures = Vec::new();
        for vars in cases {
            if let Err(e) = Config::load_with_env(None, Some(env(vars))) {
                failures.push(format!("{vars:?}: {e}"));
            }
        }
        assert!(failures.is_empty(), "{}", failures.join("\n"));
    }

    #[test]
    fn thread_counts_are_at_least_one_and_capped() {
        let mut c = Config::default();
        assert!((1..=MAX_RASTER_WORKERS).contains(&c.raster_workers()));
        assert!((1..=MAX_INTRA_THREADS).contains(&c.intra_threads()));
        // Sessions beyond the cores still get one thread each.
        c.models.sessions = Config::cores() + 1;
        assert_eq!(c.intra_threads(), 1);
        // A config that skipped `validate` still gets a usable count.
        c.server.raster_workers = usize::MAX;
        c.models.intra_threads = usize::MAX;
        assert_eq!(c.raster_workers(), MAX_RASTER_WORKERS);
        assert_eq!(c.intra_threads(), MAX_INTRA_THREADS);
        c.models.sessions = 0;
        c.models.intra_threads = 0;
        assert!((1..=MAX_INTRA_THREADS).contains(&c.intra_threads()));
        c.server.raster_workers = 3;
        assert_eq!(c.raster_workers(), 3);
    }
}

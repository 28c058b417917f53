//! The service's configuration: defaults (here, documented key by key in the
//! README) < a TOML file (`--config air2.toml`) < environment variables
//! (`AIR2__SERVER__ADDR=0.0.0.0:50051`, `AIR2__BATCHING__ENABLED=false`,
//! lists comma-separated) < command-line flags. Loaded with the `config`
//! crate; unknown keys are errors, so a typo never silently does nothing.
//!
//! Nothing here shapes a model's input: raster geometry, features and
//! anchors come from the model's metadata (see `contract`).

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::scene::Limits;

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    pub server: ServerConfig,
    pub models: ModelsConfig,
    pub batching: BatchingConfig,
    pub logging: LoggingConfig,
    /// What one scene may hold (see `scene::Limits`).
    pub limits: Limits,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServerConfig {
    /// gRPC listen address.
    pub addr: SocketAddr,
    /// Prometheus `/metrics` listen address.
    pub metrics_addr: SocketAddr,
    /// Largest request message accepted (bytes); a WOMD scenario is ~1 MB.
    pub max_message_bytes: usize,
    /// Requests processed at once (past admission, in the pipeline). With one
    /// ONNX Runtime session, 2 keeps it busy while the next request
    /// rasterizes; more requests only wait inside the pipeline, which the
    /// overload measurements showed costs latency without throughput.
    pub max_concurrent_requests: usize,
    /// Requests admitted but waiting for a pipeline slot; beyond this the
    /// server answers RESOURCE_EXHAUSTED at once.
    pub max_queued_requests: usize,
    /// Longest a request waits in that queue for a pipeline slot before it
    /// is shed with RESOURCE_EXHAUSTED (milliseconds; 0 = no limit).
    pub max_queue_wait_ms: u64,
    /// Overload rule (`service::admission`): once more than
    /// `queue_shed_depth` requests have been waiting for a slot for
    /// `queue_standing_ms`, a request that has waited this long for a slot
    /// is shed while more wait than the pipeline takes at once, which bounds
    /// the served requests' latency under overload. Milliseconds; 0 = off.
    pub queue_target_ms: u64,
    /// How long the queue must be deep before that rule sheds anyone, and
    /// short (no more waiting than the pipeline takes) before it stops:
    /// longer than the stalls a healthy server rides out (milliseconds;
    /// 0 = shed as soon as it is deep).
    pub queue_standing_ms: u64,
    /// Waiting requests beyond which the queue is deep: the sign of
    /// overload, where a dip in capacity leaves only a few waiting. Bounds
    /// the queueing a dip costs (about depth / throughput). Values below
    /// `max_concurrent_requests` mean `max_concurrent_requests`.
    pub queue_shed_depth: usize,
    /// Threads that decode, validate and rasterize (blocking pool, never the
    /// async runtime's threads). 0 = the number of cores.
    pub raster_workers: usize,
    /// Most agents one PredictMotion request may name (each is an image).
    pub max_motion_agents: usize,
    /// On SIGTERM/SIGINT: seconds to keep answering in-flight requests
    /// (health says NOT_SERVING meanwhile) before exiting anyway.
    pub drain_timeout_s: f64,
    /// TLS; absent = plaintext.
    pub tls: Option<TlsConfig>,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self {
            addr: "0.0.0.0:50051".parse().expect("literal"),
            metrics_addr: "0.0.0.0:9090".parse().expect("literal"),
            max_message_bytes: 32 << 20,
            max_concurrent_requests: 2,
            max_queued_requests: 64,
            max_queue_wait_ms: 0,
            queue_target_ms: 5,
            queue_standing_ms: 250,
            queue_shed_depth: 32,
            raster_workers: 0,
            max_motion_agents: 64,
            drain_timeout_s: 20.0,
            tls: None,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TlsConfig {
    /// PEM certificate chain of the server.
    pub cert: PathBuf,
    /// PEM private key of the server.
    pub key: PathBuf,
    /// PEM CA bundle; when set, clients must present a certificate it
    /// signed (mTLS).
    #[serde(default)]
    pub client_ca: Option<PathBuf>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelsConfig {
    /// AIR (marginal) model file; absent = the default model built into the
    /// binary (models/air.onnx).
    pub air: Option<PathBuf>,
    /// AIR² (joint) model files; several = an ensemble averaged over its
    /// members (they must share raster config and anchors). Empty = the
    /// built-in default (models/air2.onnx).
    pub air2: Vec<PathBuf>,
    /// ONNX Runtime sessions per model (parallel inference calls).
    pub sessions: usize,
    /// ONNX Runtime intra-op threads per session. 0 = cores / sessions.
    pub intra_threads: usize,
    /// Let idle ONNX Runtime threads spin (lower latency on an idle
    /// machine, stolen cores on a busy one).
    pub spinning: bool,
    /// Inference calls per session at start-up, before health says SERVING
    /// (ONNX Runtime allocates and plans on its first calls).
    pub warmup_runs: usize,
}

impl Default for ModelsConfig {
    fn default() -> Self {
        Self { air: None, air2: Vec::new(), sessions: 1, intra_threads: 0, spinning: false, warmup_runs: 2 }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BatchingConfig {
    /// Batch images of concurrent requests into one inference call.
    pub enabled: bool,
    /// Most images in one call (a pair is 2 images).
    pub max_batch_size: usize,
    /// Longest a request waits for others to join its batch (microseconds);
    /// 0 = greedy: take what queued while the session was busy, never wait.
    pub max_batch_delay_us: u64,
}

impl Default for BatchingConfig {
    /// Off by default: on this project's 2-core CPU batching lowered
    /// throughput (README, "Service benchmarks"); ONNX Runtime already uses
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
    pub format: LogFormat,
    /// `tracing` filter (RUST_LOG syntax); `RUST_LOG` overrides it.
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
        let mut b = config::Config::builder().add_source(config::Config::try_from(&Config::default())?);
        if let Some(f) = file {
            b = b.add_source(config::File::from(f).format(config::FileFormat::Toml).required(true));
        }
        let env_source = config::Environment::with_prefix("AIR2")
            .separator("__")
            .try_parsing(true)
            .list_separator(",")
            .with_list_parse_key("models.air2")
            .source(env);
        let cfg: Config = b.add_source(env_source).build()?.try_deserialize()?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        let bad = |key, reason: &str| Err(ConfigError::Invalid { key, reason: reason.into() });
        if self.server.max_concurrent_requests == 0 {
            return bad("server.max_concurrent_requests", "must be at least 1");
        }
        if self.server.max_message_bytes < 1024 {
            return bad("server.max_message_bytes", "must be at least 1024");
        }
        if !(self.server.drain_timeout_s.is_finite() && self.server.drain_timeout_s >= 0.0) {
            return bad("server.drain_timeout_s", "must be a non-negative number of seconds");
        }
        if self.models.sessions == 0 {
            return bad("models.sessions", "must be at least 1");
        }
        if self.batching.max_batch_size < 2 {
            return bad("batching.max_batch_size", "must be at least 2 (one pair)");
        }
        Ok(())
    }

    /// Cores this process may use.
    pub fn cores() -> usize {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    }

    pub fn raster_workers(&self) -> usize {
        if self.server.raster_workers == 0 { Self::cores() } else { self.server.raster_workers }
    }

    pub fn intra_threads(&self) -> usize {
        if self.models.intra_threads == 0 {
            (Self::cores() / self.models.sessions).max(1)
        } else {
            self.models.intra_threads
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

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
}

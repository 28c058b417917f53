//! Starting and stopping the service: load and check the models, warm them
//! up, wire the pipeline, and run the gRPC server (PredictionService,
//! grpc.health.v1, reflection v1 and v1alpha) and the metrics endpoint until
//! a shutdown signal, then drain.
//!
//! Health is NOT_SERVING while the models load and warm up, SERVING after,
//! NOT_SERVING again from the moment a drain starts. A model that cannot be
//! read, is not an air2 model, or whose contract this build cannot honour
//! stops the start-up with an error naming the file.

use std::future::Future;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use tokio::net::TcpListener;
use tonic::transport::{Certificate, Identity, Server, ServerTlsConfig};
use tonic_health::ServingStatus;

use crate::inference::{AirSpec, Backend, InferenceError, JointSpec, Rows, load_backend};
use crate::runtime::SessionOptions;
use air2_core::contract::ModelKind;

use super::batcher::{BatchPolicy, Batcher, Occupancy, Sessions};
use super::config::Config;
use super::conn::{self, ConnLimits};
use super::front::{FrontLayer, FrontLimits};
use super::grpc::{self, State};
use super::pipeline::{Pipeline, PipelineLimits, Served};
use super::telemetry;

/// The name health reports the prediction service under.
pub const SERVICE_NAME: &str = "air2.v1.PredictionService";

/// How long the drain waits with no prediction in flight before exiting.
const DRAIN_GRACE: Duration = Duration::from_millis(200);

/// The default models, built into the binary from models/.
pub const DEFAULT_AIR: &[u8] = include_bytes!(concat!(env!("CARGO_MANIFEST_DIR"), "/models/air.onnx"));
pub const DEFAULT_AIR2: &[u8] = include_bytes!(concat!(env!("CARGO_MANIFEST_DIR"), "/models/air2.onnx"));

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error(transparent)]
    Config(#[from] super::config::ConfigError),
    #[error("model {source_name}: {error}")]
    Model { source_name: String, error: InferenceError },
    #[error("reading model {path}: {error}")]
    ModelFile { path: PathBuf, error: std::io::Error },
    #[error("binding {what} {addr}: {error}")]
    Bind { what: &'static str, addr: std::net::SocketAddr, error: std::io::Error },
    #[error("TLS: {0}")]
    Tls(String),
    #[error("gRPC server: {0}")]
    Transport(#[from] tonic::transport::Error),
    #[error("{0}")]
    Internal(String),
}

/// An ONNX model's bytes and where they came from (for errors and logs).
#[derive(Clone)]
pub struct ModelSource {
    pub name: String,
    pub bytes: Arc<[u8]>,
}

impl ModelSource {
    pub fn file(path: &std::path::Path) -> Result<Self, ServeError> {
        // A FIFO or a device would block start-up (or never end) in read().
        let meta = std::fs::metadata(path).map_err(|error| ServeError::ModelFile { path: path.into(), error })?;
        if !meta.is_file() {
            let error = std::io::Error::new(std::io::ErrorKind::InvalidInput, "not a regular file");
            return Err(ServeError::ModelFile { path: path.into(), error });
        }
        let bytes = std::fs::read(path).map_err(|error| ServeError::ModelFile { path: path.into(), error })?;
        Ok(Self { name: path.display().to_string(), bytes: bytes.into() })
    }

    pub fn builtin(name: &str, bytes: &'static [u8]) -> Self {
        Self { name: format!("built-in {name}"), bytes: bytes.into() }
    }
}

/// The AIR model and the AIR² model(s) to serve.
#[derive(Clone)]
pub struct ModelSources {
    pub air: ModelSource,
    pub air2: Vec<ModelSource>,
}

impl ModelSources {
    /// From `models.*` of the config; built-in defaults where unset.
    pub fn from_config(cfg: &Config) -> Result<Self, ServeError> {
        let air = match &cfg.models.air {
            Some(p) => ModelSource::file(p)?,
            None => ModelSource::builtin("models/air.onnx", DEFAULT_AIR),
        };
        let air2 = if cfg.models.air2.is_empty() {
            vec![ModelSource::builtin("models/air2.onnx", DEFAULT_AIR2)]
        } else {
            cfg.models.air2.iter().map(|p| ModelSource::file(p)).collect::<Result<_, _>>()?
        };
        Ok(Self { air, air2 })
    }
}

fn warm_up(backend: &mut dyn Backend, height: usize, width: usize, joint: bool) -> Result<(), InferenceError> {
    // Two images of zeros: ONNX Runtime allocates and plans on its first run.
    let mut rows = Rows::new(height, width);
    rows.n = 2;
    rows.image = vec![0.0; 2 * rows.chw];
    rows.features = vec![0.0; 2 * air2_core::features::FEATURE_LEN];
    rows.agent_type = [1.0, 0.0, 0.0].repeat(2);
    if joint {
        rows.partner_type = [1.0, 0.0, 0.0].repeat(2);
        rows.pair_kind = [1.0, 0.0, 0.0, 0.0].repeat(2);
    }
    backend.run(&rows).map(|_| ())
}

/// Opens one model's sessions: `models.sessions` wide ones, and with
/// `models.adaptive_width` one narrow (single-thread) session per core
/// (`service::batcher` says when each is used).
fn open(
    source: &ModelSource,
    kind: ModelKind,
    cfg: &Config,
    occupancy: &Arc<Occupancy>,
) -> Result<(air2_core::contract::ModelMetadata, Sessions), ServeError> {
    let err = |error| ServeError::Model { source_name: source.name.clone(), error };
    let wide = SessionOptions { intra_threads: cfg.intra_threads(), spinning: cfg.models.spinning };
    let narrow = SessionOptions { intra_threads: 1, ..wide };
    let mut metadata = None;
    let mut open_n = |count: usize, opts: &SessionOptions| -> Result<Vec<Box<dyn Backend>>, ServeError> {
        let mut backends: Vec<Box<dyn Backend>> = Vec::with_capacity(count);
        for _ in 0..count {
            let (m, mut b) = load_backend(&source.bytes, kind, opts).map_err(err)?;
            for _ in 0..cfg.models.warmup_runs {
                warm_up(&mut b, m.raster.height as usize, m.raster.width as usize, kind == ModelKind::Air2)
                    .map_err(err)?;
            }
            metadata = Some(m);
            backends.push(Box::new(b));
        }
        Ok(backends)
    };
    let sessions = Sessions {
        wide: open_n(cfg.models.sessions, &wide)?,
        narrow: open_n(cfg.narrow_sessions(), &narrow)?,
        occupancy: occupancy.clone(),
    };
    Ok((metadata.expect("at least one session"), sessions))
}

/// Loads, checks and warms up every model (blocking), then starts their
/// batchers (needs the tokio runtime).
pub fn load_pipeline(cfg: &Config, sources: &ModelSources) -> Result<Pipeline, ServeError> {
    let occupancy = Arc::new(Occupancy::default());
    let (air_meta, air_sessions) = open(&sources.air, ModelKind::Air, cfg, &occupancy)?;
    let air_spec =
        AirSpec::new(air_meta).map_err(|error| ServeError::Model { source_name: sources.air.name.clone(), error })?;
    let policy = if cfg.batching.enabled {
        BatchPolicy {
            max_batch_size: cfg.batching.max_batch_size,
            max_batch_delay: Duration::from_micros(cfg.batching.max_batch_delay_us),
        }
    } else {
        BatchPolicy { max_batch_size: 0, max_batch_delay: Duration::ZERO }
    };
    let mut joint: Vec<Served<JointSpec>> = Vec::new();
    for source in &sources.air2 {
        let err = |error| ServeError::Model { source_name: source.name.clone(), error };
        let (meta, sessions) = open(source, ModelKind::Air2, cfg, &occupancy)?;
        let spec = JointSpec::new(meta).map_err(err)?;
        spec.check_air(Some(&air_spec), Some(&air2_core::contract::sha256_hex(&sources.air.bytes))).map_err(err)?;
        if let Some(first) = joint.first() {
            first.spec.check_ensemble(&spec.metadata).map_err(err)?;
        }
        tracing::info!(model = %source.name, name = %spec.metadata.name, version = %spec.metadata.version,
            raster_mode = ?spec.raster_mode(), "loaded AIR² model");
        joint.push(Served { spec: Arc::new(spec), batcher: Batcher::spawn("air2", sessions, policy.clone()) });
    }
    tracing::info!(model = %sources.air.name, name = %air_spec.metadata.name, version = %air_spec.metadata.version,
        "loaded AIR model");
    let air = Served { spec: Arc::new(air_spec), batcher: Batcher::spawn("air", air_sessions, policy.clone()) };
    let limits = PipelineLimits {
        scene: cfg.limits.clone(),
        max_concurrent: cfg.server.max_concurrent_requests,
        max_queued: cfg.server.max_queued_requests,
        max_queue_wait: (cfg.server.max_queue_wait_ms > 0).then(|| Duration::from_millis(cfg.server.max_queue_wait_ms)),
        queue_target: (cfg.server.queue_target_ms > 0).then(|| Duration::from_millis(cfg.server.queue_target_ms)),
        queue_standing: Duration::from_millis(cfg.server.queue_standing_ms),
        queue_shed_depth: cfg.server.queue_shed_depth,
        raster_workers: cfg.raster_workers(),
        motion_chunk: cfg.batching.max_batch_size,
        max_motion_agents: cfg.server.max_motion_agents,
        max_drawn_pixels: cfg.limits.max_drawn_pixels,
    };
    let pipeline = Pipeline::new(air, joint, limits, occupancy);
    for m in pipeline.models() {
        let role = if m.kind == ModelKind::Air { "marginal" } else { "joint" };
        let mode = m
            .raster_mode
            .map_or("none", |r| if r == air2_core::contract::RasterMode::Green { "green" } else { "rerasterized" });
        metrics::gauge!("air2_model_info", "role" => role, "name" => m.name.clone(), "version" => m.version.clone(),
            "raster_mode" => mode)
        .set(1.0);
    }
    Ok(pipeline)
}

fn tls_config(cfg: &Config) -> Result<Option<ServerTlsConfig>, ServeError> {
    let Some(t) = &cfg.server.tls else { return Ok(None) };
    let read = |key: &str, p: &PathBuf| {
        std::fs::read(p).map_err(|e| ServeError::Tls(format!("server.tls.{key} {}: {e}", p.display())))
    };
    let mut tls = ServerTlsConfig::new()
        .timeout(Duration::from_millis(cfg.server.handshake_timeout_ms))
        .identity(Identity::from_pem(read("cert", &t.cert)?, read("key", &t.key)?));
    if let Some(ca) = &t.client_ca {
        tls = tls.client_ca_root(Certificate::from_pem(read("client_ca", ca)?));
    }
    Ok(Some(tls))
}

/// Binds the configured addresses.
pub async fn bind(cfg: &Config) -> Result<(TcpListener, TcpListener), ServeError> {
    let grpc = TcpListener::bind(cfg.server.addr).await.map_err(|error| ServeError::Bind {
        what: "server.addr",
        addr: cfg.server.addr,
        error,
    })?;
    let metrics = telemetry::bind_metrics(cfg.server.metrics_addr).await.map_err(|error| ServeError::Bind {
        what: "server.metrics_addr",
        addr: cfg.server.metrics_addr,
        error,
    })?;
    Ok((grpc, metrics))
}

/// Runs the service on `grpc` (and `/metrics` on `metrics`) until `shutdown`
/// resolves, then drains: health NOT_SERVING, no new connections, in-flight
/// requests answered (up to `server.drain_timeout_s`), and returns.
pub async fn serve(
    cfg: Config,
    grpc: TcpListener,
    metrics: Option<TcpListener>,
    sources: ModelSources,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> Result<(), ServeError> {
    // A config built in code (tests, library users) gets the same checks.
    cfg.validate()?;
    for w in cfg.warnings() {
        tracing::warn!("{w}");
    }
    telemetry::handle();
    ignore_stray_signals();
    let (health, health_service) = tonic_health::server::health_reporter();
    health.set_service_status("", ServingStatus::NotServing).await;
    health.set_service_status(SERVICE_NAME, ServingStatus::NotServing).await;
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(crate::proto::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection_err = |e: tonic_reflection::server::Error| ServeError::Internal(format!("reflection: {e}"));
    // Both versions: grpcurl 1.8 speaks v1alpha, newer clients v1.
    let reflection_v1 = reflection().build_v1().map_err(reflection_err)?;
    let reflection_v1alpha = reflection().build_v1alpha().map_err(reflection_err)?;

    let state = Arc::new(State::default());
    let service = grpc::routes(state.clone(), cfg.server.max_message_bytes);

    let s = &cfg.server;
    let secs = |n: u64| (n > 0).then(|| Duration::from_secs(n));
    let mut builder = Server::builder()
        .max_concurrent_streams(s.max_concurrent_streams)
        .http2_keepalive_interval(secs(s.http2_keepalive_interval_s))
        .http2_keepalive_timeout(Some(Duration::from_secs(s.http2_keepalive_timeout_s)));
    if let Some(tls) = tls_config(&cfg)? {
        builder = builder.tls_config(tls)?;
    }
    let front = FrontLimits {
        max_open_calls: s.max_open_calls,
        max_request_memory_bytes: s.max_request_memory_bytes,
        upload_timeout: Duration::from_secs(s.stalled_call_timeout_s),
    };
    let mut builder = builder.layer(FrontLayer::new(state.clone(), &front));
    let (drain_tx, drain_rx) = tokio::sync::watch::channel(false);
    let mut drain_grpc = drain_rx.clone();
    let router = builder
        .add_service(health_service)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha)
        .add_service(service);
    let local = grpc.local_addr().ok();
    let incoming = conn::incoming(grpc, conn_limits(&cfg));
    let mut server = tokio::spawn(router.serve_with_incoming_shutdown(incoming, async move {
        let _ = drain_grpc.wait_for(|d| *d).await;
    }));
    let metrics_task = metrics.map(|l| {
        let mut drain = drain_rx.clone();
        let limits = telemetry::MetricsLimits {
            max_connections: cfg.server.metrics_max_connections,
            header_timeout: Duration::from_millis(cfg.server.metrics_header_timeout_ms),
        };
        tokio::spawn(telemetry::serve_metrics(l, limits, async move {
            let _ = drain.wait_for(|d| *d).await;
        }))
    });
    tracing::info!(addr = ?local, "listening; loading models");

    // Load (blocking work) while health already answers NOT_SERVING.
    let cfg_load = cfg.clone();
    let loaded = tokio::task::spawn_blocking(move || {
        let handle = tokio::runtime::Handle::current();
        let _guard = handle.enter();
        load_pipeline(&cfg_load, &sources)
    })
    .await
    .unwrap_or_else(|e| Err(ServeError::Internal(format!("model loading panicked: {e}"))));
    let pipeline = match loaded {
        Ok(p) => p,
        Err(e) => {
            let _ = drain_tx.send(true);
            let _ = server.await;
            return Err(e);
        }
    };
    let _ = state.pipeline.set(Arc::new(pipeline));
    health.set_service_status("", ServingStatus::Serving).await;
    health.set_service_status(SERVICE_NAME, ServingStatus::Serving).await;
    tracing::info!(addr = ?local, "serving");

    tokio::select! {
        r = &mut server => {
            // The server stopped by itself (e.g. the listener failed).
            return r.map_err(|e| ServeError::Internal(format!("server task: {e}")))?.map_err(ServeError::from);
        }
        _ = shutdown => {}
    }
    tracing::info!(timeout_s = cfg.server.drain_timeout_s, "shutdown requested; draining");
    health.set_service_status("", ServingStatus::NotServing).await;
    health.set_service_status(SERVICE_NAME, ServingStatus::NotServing).await;
    let _ = drain_tx.send(true);
    // The server finishes by itself once every connection is idle; health
    // watchers and idle keep-alive clients can hold it open, so it is also
    // done once no prediction call has been in flight for a short grace
    // (requests already on the wire get admitted meanwhile).
    let drained = tokio::time::timeout(Duration::from_secs_f64(cfg.server.drain_timeout_s), async {
        let mut idle_since: Option<tokio::time::Instant> = None;
        loop {
            tokio::select! {
                r = &mut server => return Some(r),
                _ = tokio::time::sleep(Duration::from_millis(10)) => {}
            }
            if state.active.load(std::sync::atomic::Ordering::SeqCst) == 0 {
                let since = *idle_since.get_or_insert_with(tokio::time::Instant::now);
                if since.elapsed() >= DRAIN_GRACE {
                    return None;
                }
            } else {
                idle_since = None;
            }
        }
    })
    .await;
    if let Some(m) = metrics_task {
        m.abort();
    }
    match drained {
        Ok(Some(r)) => {
            r.map_err(|e| ServeError::Internal(format!("server task: {e}")))??;
            tracing::info!("drained; exiting");
        }
        Ok(None) => {
            server.abort();
            tracing::info!("no requests in flight; exiting");
        }
        Err(_) => {
            server.abort();
            tracing::warn!("drain timeout reached with requests in flight; exiting anyway");
        }
    }
    Ok(())
}

/// Descriptors kept free of gRPC connections: the metrics port's
/// connections, model files, logs and the runtime's own.
const RESERVED_FILES: u64 = 128;

/// The connection limits in force: `server.max_connections`, lowered to
/// what the open-file limit allows (raised to its hard limit first).
fn conn_limits(cfg: &Config) -> ConnLimits {
    let s = &cfg.server;
    let mut max_connections = s.max_connections;
    if let Some(files) = conn::raise_open_file_limit() {
        let room = files.saturating_sub(RESERVED_FILES + s.metrics_max_connections as u64).max(1);
        if (max_connections as u64) > room {
            tracing::warn!(
                configured = max_connections,
                open_file_limit = files,
                allowed = room,
                "server.max_connections lowered to fit the open-file limit"
            );
            max_connections = room as usize;
        }
    }
    ConnLimits {
        max_connections,
        handshake_timeout: Duration::from_millis(s.handshake_timeout_ms),
        idle_timeout: (s.connection_idle_timeout_s > 0).then(|| Duration::from_secs(s.connection_idle_timeout_s)),
        stall_timeout: Duration::from_secs(s.stalled_call_timeout_s),
    }
}

/// Signals that end a process by default but mean nothing to this one
/// (SIGHUP from a closed terminal, SIGUSR1/2 from a stray `kill`): logged
/// and ignored, so they cannot drop requests in flight. Call once at
/// start-up, inside the runtime.
pub fn ignore_stray_signals() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{SignalKind, signal};
        for (kind, name) in [
            (SignalKind::hangup(), "SIGHUP"),
            (SignalKind::user_defined1(), "SIGUSR1"),
            (SignalKind::user_defined2(), "SIGUSR2"),
        ] {
            match signal(kind) {
                Ok(mut s) => {
                    tokio::spawn(async move {
                        while s.recv().await.is_some() {
                            tracing::warn!(signal = name, "ignored signal (SIGTERM or SIGINT drain the server)");
                        }
                    });
                }
                Err(e) => tracing::warn!(signal = name, error = %e, "could not install a handler"),
            }
        }
    }
}

/// Resolves on SIGTERM or SIGINT.
pub async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = term => {}
    }
}

/// One grpc.health.v1 Check against `addr` (`http://host:port`).
pub async fn check_health(addr: &str, service: &str, timeout: Duration) -> Result<ServingStatus, String> {
    use tonic_health::pb::health_check_response::ServingStatus as Pb;
    let endpoint = tonic::transport::Endpoint::from_shared(addr.to_string())
        .map_err(|e| format!("{addr}: {e}"))?
        .connect_timeout(timeout)
        .timeout(timeout);
    let channel = endpoint.connect().await.map_err(|e| format!("connecting to {addr}: {e}"))?;
    let mut client = tonic_health::pb::health_client::HealthClient::new(channel);
    let r = client
        .check(tonic_health::pb::HealthCheckRequest { service: service.into() })
        .await
        .map_err(|s| format!("health check: {} {}", telemetry::code_name(s.code()), s.message()))?;
    Ok(match r.into_inner().status() {
        Pb::Serving => ServingStatus::Serving,
        Pb::NotServing => ServingStatus::NotServing,
        _ => ServingStatus::Unknown,
    })
}

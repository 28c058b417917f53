//! Observability: the Prometheus metrics the service exports and the
//! tracing subscriber (human or JSON logs).
//!
//! Metrics go through the `metrics` facade into one process-wide Prometheus
//! recorder; `serve_metrics` answers `GET /metrics` on its own port. Names:
//! - `air2_requests_total{method, code}`: answered requests by gRPC code;
//! - `air2_request_duration_seconds{method}`: end to end, from the call's
//!   headers (`service::front`);
//! - `air2_stage_duration_seconds{stage}`: `admission` (waiting for a
//!   pipeline slot), `prepare` (decode, validate, the base images),
//!   `rerasterize` (the partner's predicted future drawn on), `batch_wait`
//!   (waiting to be batched), `inference` (one ONNX Runtime call),
//!   `postprocess` (decoding to the response);
//! - `air2_batch_size{model}`: images per ONNX Runtime call;
//!   `air2_inference_calls_total{model, width}`: calls on every core
//!   (`wide`) or on one thread (`narrow`, other requests in the pipeline);
//! - `air2_in_flight_requests`, `air2_queued_requests`: gauges;
//! - `air2_model_info{role, name, version, kind, raster_mode}`: 1 per model;
//! - `air2_open_connections`, `air2_connection_limit`: gauges;
//!   `air2_connections_refused_total` (over the limit),
//!   `air2_connections_closed_total{reason}` (handshake timeout, idle
//!   timeout, answers unread), `air2_accept_errors_total`;
//! - `air2_request_memory_refusals_total`: uploads refused because
//!   `server.max_request_memory_bytes` was in use;
//! - `air2_implausible_states_total`: physically impossible states of
//!   agents not being predicted, ignored (treated as invalid).

use std::net::SocketAddr;
use std::sync::OnceLock;
use std::time::Duration;

use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle};

use super::config::{LogFormat, LoggingConfig};

static HANDLE: OnceLock<PrometheusHandle> = OnceLock::new();

const LATENCY_BUCKETS: &[f64] =
    &[0.0002, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0];
const BATCH_BUCKETS: &[f64] = &[1.0, 2.0, 4.0, 6.0, 8.0, 12.0, 16.0, 24.0, 32.0, 64.0];

/// The process-wide recorder (installed on first use; later calls, e.g. a
/// second server in one test process, share it).
pub fn handle() -> &'static PrometheusHandle {
    HANDLE.get_or_init(|| {
        let recorder = PrometheusBuilder::new()
            .set_buckets_for_metric(Matcher::Suffix("_seconds".into()), LATENCY_BUCKETS)
            .and_then(|b| b.set_buckets_for_metric(Matcher::Full("air2_batch_size".into()), BATCH_BUCKETS))
            .expect("bucket lists are non-empty")
            .build_recorder();
        let handle = recorder.handle();
        // Fails only if another recorder was installed first (an embedding
        // application's); ours then still renders, just empty.
        let _ = metrics::set_global_recorder(recorder);
        describe();
        spawn_upkeep(handle.clone());
        handle
    })
}

/// How often histogram samples are folded into their buckets.
const UPKEEP_EVERY: Duration = Duration::from_secs(5);

/// Histograms keep every raw sample until a render or an upkeep folds them
/// into the buckets, so a server nobody scrapes grew by ~100 bytes per
/// request (the 10-minute soak's RSS rose linearly, 5.7%). The exporter's
/// `install()` runs this upkeep on its own thread; `build_recorder()`, which
/// we use to serve `/metrics` ourselves, does not, so we do.
fn spawn_upkeep(handle: PrometheusHandle) {
    let spawned = std::thread::Builder::new().name("air2-metrics-upkeep".into()).spawn(move || {
        loop {
            std::thread::sleep(UPKEEP_EVERY);
            handle.run_upkeep();
        }
    });
    if let Err(e) = spawned {
        tracing::warn!(error = %e, "no metrics upkeep thread: histogram memory grows until /metrics is scraped");
    }
}

fn describe() {
    metrics::describe_counter!("air2_requests_total", "Answered requests by method and gRPC status code");
    metrics::describe_histogram!(
        "air2_request_duration_seconds",
        metrics::Unit::Seconds,
        "End-to-end request latency in the server"
    );
    metrics::describe_histogram!(
        "air2_stage_duration_seconds",
        metrics::Unit::Seconds,
        "Time per pipeline stage: admission, prepare, rerasterize, batch_wait, inference, postprocess"
    );
    metrics::describe_histogram!("air2_batch_size", "Images per ONNX Runtime call");
    metrics::describe_counter!(
        "air2_inference_calls_total",
        "ONNX Runtime calls by model and width (wide: every core; narrow: one thread, with other requests in the pipeline)"
    );
    metrics::describe_gauge!("air2_in_flight_requests", "Requests in the pipeline");
    metrics::describe_gauge!("air2_queued_requests", "Requests admitted and waiting for a pipeline slot");
    metrics::describe_gauge!("air2_model_info", "Loaded models (value 1)");
}

pub fn observe_stage(stage: &'static str, d: Duration) {
    metrics::histogram!("air2_stage_duration_seconds", "stage" => stage).record(d.as_secs_f64());
}

/// One inference call: its images, and whether it ran on every core
/// (`wide`) or on one (`narrow`, see `service::batcher`).
pub fn observe_batch(model: &'static str, n: usize, width: &'static str) {
    metrics::histogram!("air2_batch_size", "model" => model).record(n as f64);
    metrics::counter!("air2_inference_calls_total", "model" => model, "width" => width).increment(1);
}

pub fn observe_request(method: &'static str, code: tonic::Code, d: Duration) {
    metrics::counter!("air2_requests_total", "method" => method, "code" => code_name(code)).increment(1);
    metrics::histogram!("air2_request_duration_seconds", "method" => method).record(d.as_secs_f64());
}

/// gRPC's canonical upper-case code names (what grpcurl prints).
pub fn code_name(code: tonic::Code) -> &'static str {
    use tonic::Code::*;
    match code {
        Ok => "OK",
        Cancelled => "CANCELLED",
        Unknown => "UNKNOWN",
        InvalidArgument => "INVALID_ARGUMENT",
        DeadlineExceeded => "DEADLINE_EXCEEDED",
        NotFound => "NOT_FOUND",
        AlreadyExists => "ALREADY_EXISTS",
        PermissionDenied => "PERMISSION_DENIED",
        ResourceExhausted => "RESOURCE_EXHAUSTED",
        FailedPrecondition => "FAILED_PRECONDITION",
        Aborted => "ABORTED",
        OutOfRange => "OUT_OF_RANGE",
        Unimplemented => "UNIMPLEMENTED",
        Internal => "INTERNAL",
        Unavailable => "UNAVAILABLE",
        DataLoss => "DATA_LOSS",
        Unauthenticated => "UNAUTHENTICATED",
    }
}

/// Bounds of the metrics port (`server.metrics_*`).
#[derive(Clone, Debug)]
pub struct MetricsLimits {
    pub max_connections: usize,
    /// A connection must deliver its request's headers within this.
    pub header_timeout: Duration,
}

/// Longest a metrics connection may live: a scrape takes milliseconds.
const METRICS_CONNECTION_LIFETIME: Duration = Duration::from_secs(30);

/// Serves `GET /metrics` on `listener` until `shutdown` resolves.
///
/// Its own accept loop rather than `axum::serve`, which sets no header
/// timeout and no connection limit: silent connections could otherwise
/// hold the port's descriptors forever. One request per connection (no
/// keep-alive), so the header timeout covers a connection's whole idle time.
pub async fn serve_metrics(
    listener: tokio::net::TcpListener,
    limits: MetricsLimits,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    use hyper_util::rt::{TokioIo, TokioTimer};
    use hyper_util::service::TowerToHyperService;
    let handle = handle();
    let app = axum::Router::new()
        .route("/metrics", axum::routing::get(move || async move { handle.render() }))
        .route("/", axum::routing::get(|| async { "air2: metrics at /metrics\n" }));
    let slots = std::sync::Arc::new(tokio::sync::Semaphore::new(limits.max_connections));
    let mut shutdown = std::pin::pin!(shutdown);
    loop {
        let (stream, _) = tokio::select! {
            _ = &mut shutdown => return Ok(()),
            accepted = listener.accept() => match accepted {
                Ok(a) => a,
                Err(e) => {
                    tracing::warn!(error = %e, "metrics port: accept failed; pausing");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                    continue;
                }
            },
        };
        let Ok(slot) = slots.clone().try_acquire_owned() else {
            drop(stream);
            continue;
        };
        let service = TowerToHyperService::new(app.clone());
        let header_timeout = limits.header_timeout;
        tokio::spawn(async move {
            let _slot = slot;
            let conn = hyper::server::conn::http1::Builder::new()
                .timer(TokioTimer::new())
                .header_read_timeout(header_timeout)
                .keep_alive(false)
                .serve_connection(TokioIo::new(stream), service);
            let _ = tokio::time::timeout(METRICS_CONNECTION_LIFETIME, conn).await;
        });
    }
}

/// Binds the metrics port (separately, so a bind failure is a start-up error).
pub async fn bind_metrics(addr: SocketAddr) -> std::io::Result<tokio::net::TcpListener> {
    tokio::net::TcpListener::bind(addr).await
}

/// Installs the tracing subscriber for the binary (once per process).
pub fn init_logging(cfg: &LoggingConfig) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(&cfg.filter));
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    let _ = match cfg.format {
        LogFormat::Human => builder.try_init(),
        LogFormat::Json => builder.json().with_current_span(true).try_init(),
    };
}

//! The gRPC handlers: `air2.v1.PredictionService` on top of the
//! [`Pipeline`]. They own what is about the API, not the work: readiness,
//! mapping errors to status codes, a tracing span per call. The call's
//! deadline and its metrics come from the front (`service::front`), which
//! sees the call from its headers on; called without it (tests), a handler
//! reads `grpc-timeout` and counts the call itself.

use std::future::Future;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use tonic::{Code, Request, Response, Status};
use tracing::Instrument;

use super::codec::Encoded;
use super::front::{CallInfo, DEADLINE_MARGIN};
use super::pipeline::{Pipeline, PipelineError};
use super::raw::prediction_service_server::{PredictionService, PredictionServiceServer};
use super::telemetry;
use crate::proto::air2::v1 as api;

/// What the front shares with the server task: the pipeline once the
/// models are loaded.
#[derive(Default)]
pub struct State {
    pub pipeline: OnceLock<Arc<Pipeline>>,
    /// Prediction calls being handled (the drain waits for these, not for
    /// long-lived streams such as health watchers).
    pub active: AtomicUsize,
}

/// One prediction call in flight, for the drain.
pub struct Active(Arc<State>);

impl Active {
    pub fn new(state: &Arc<State>) -> Self {
        state.active.fetch_add(1, Ordering::SeqCst);
        Self(state.clone())
    }
}

impl Drop for Active {
    fn drop(&mut self) {
        self.0.active.fetch_sub(1, Ordering::SeqCst);
    }
}

/// The PredictionService routes as the server mounts them.
pub fn routes(state: Arc<State>, max_message_bytes: usize) -> PredictionServiceServer<Service> {
    PredictionServiceServer::new(Service::new(state))
        .max_decoding_message_size(max_message_bytes)
        .max_encoding_message_size(max_message_bytes)
}

pub struct Service {
    state: Arc<State>,
    next_id: AtomicU64,
}

impl Service {
    pub fn new(state: Arc<State>) -> Self {
        Self { state, next_id: AtomicU64::new(1) }
    }

    async fn call<Req, Resp, F, Fut>(
        &self,
        method: &'static str,
        request: Request<Req>,
        f: F,
    ) -> Result<Response<Resp>, Status>
    where
        F: FnOnce(Arc<Pipeline>, Req, Option<Instant>) -> Fut,
        Fut: Future<Output = Result<Resp, PipelineError>>,
    {
        let front = request.extensions().get::<CallInfo>().cloned();
        if let Some(f) = &front {
            f.started();
        }
        let started = front.as_ref().map_or_else(Instant::now, |f| f.arrived);
        let _active = front.is_none().then(|| Active::new(&self.state));
        let id = request
            .metadata()
            .get("x-request-id")
            .and_then(|v| v.to_str().ok())
            .map(str::to_owned)
            .unwrap_or_else(|| self.next_id.fetch_add(1, Ordering::Relaxed).to_string());
        let span = tracing::info_span!("request", method, request_id = %id);
        // The front has read `grpc-timeout` already; only a direct call reads it here.
        let deadline = match &front {
            Some(f) => f.deadline,
            None => match request.metadata().get("grpc-timeout").map(|v| parse_grpc_timeout(v.as_bytes())) {
                None => None,
                Some(Some(d)) => Some(started + d.saturating_sub(DEADLINE_MARGIN)),
                Some(None) => {
                    let s = Status::invalid_argument("grpc-timeout header: malformed");
                    telemetry::observe_request(method, s.code(), started.elapsed());
                    return Err(s);
                }
            },
        };
        let result = async {
            let Some(pipeline) = self.state.pipeline.get().cloned() else {
                return Err(Status::unavailable("models are still loading; retry shortly"));
            };
            let work = f(pipeline, request.into_inner(), deadline);
            let outcome = match deadline {
                Some(d) => {
                    tokio::time::timeout_at(d.into(), work).await.unwrap_or(Err(PipelineError::DeadlineExceeded))
                }
                None => work.await,
            };
            outcome.map(Response::new).map_err(status)
        }
        .instrument(span.clone())
        .await;
        let code = result.as_ref().map_or_else(|s| s.code(), |_| Code::Ok);
        let elapsed = started.elapsed();
        match &front {
            Some(f) => f.answered(code),
            None => telemetry::observe_request(method, code, elapsed),
        }
        span.in_scope(|| match &result {
            Ok(_) => tracing::debug!(ms = elapsed.as_secs_f64() * 1e3, "ok"),
            Err(s) if s.code() == Code::Internal => {
                tracing::error!(code = telemetry::code_name(s.code()), message = s.message(), "failed")
            }
            Err(s) => tracing::info!(code = telemetry::code_name(s.code()), message = s.message(), "refused"),
        });
        result
    }
}

fn status(e: PipelineError) -> Status {
    let msg = e.to_string();
    match e {
        PipelineError::Invalid(_) | PipelineError::InvalidField { .. } | PipelineError::Decode(_) => {
            Status::invalid_argument(msg)
        }
        PipelineError::Cancelled => Status::cancelled(msg),
        PipelineError::Overloaded(_) | PipelineError::QueueTimeout(_) => Status::resource_exhausted(msg),
        PipelineError::DeadlineExceeded => Status::deadline_exceeded(msg),
        PipelineError::Internal(_) => Status::internal(msg),
    }
}

/// The gRPC `grpc-timeout` header: up to 8 digits and a unit (H M S m u n).
pub fn parse_grpc_timeout(v: &[u8]) -> Option<Duration> {
    let (digits, unit) = v.split_at(v.len().checked_sub(1)?);
    if digits.is_empty() || digits.len() > 8 || !digits.iter().all(u8::is_ascii_digit) {
        return None;
    }
    let n: u64 = std::str::from_utf8(digits).ok()?.parse().ok()?;
    Some(match unit {
        b"H" => Duration::from_secs(n * 3600),
        b"M" => Duration::from_secs(n * 60),
        b"S" => Duration::from_secs(n),
        b"m" => Duration::from_millis(n),
        b"u" => Duration::from_micros(n),
        b"n" => Duration::from_nanos(n),
        _ => return None,
    })
}

#[tonic::async_trait]
impl PredictionService for Service {
    async fn predict_interaction(
        &self,
        request: Request<Encoded<api::PredictInteractionRequest>>,
    ) -> Result<Response<api::PredictInteractionResponse>, Status> {
        self.call("PredictInteraction", request, |p, r, d| async move { p.interaction(r, d).await }).await
    }

    async fn predict_motion(
        &self,
        request: Request<Encoded<api::PredictMotionRequest>>,
    ) -> Result<Response<api::PredictMotionResponse>, Status> {
        self.call("PredictMotion", request, |p, r, d| async move { p.motion(r, d).await }).await
    }

    async fn get_model_info(
        &self,
        request: Request<Encoded<api::GetModelInfoRequest>>,
    ) -> Result<Response<api::GetModelInfoResponse>, Status> {
        self.call("GetModelInfo", request, |p, _, _| async move { Ok(p.model_info()) }).await
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grpc_timeouts_parse_per_the_spec() {
        assert_eq!(parse_grpc_timeout(b"250m"), Some(Duration::from_millis(250)));
        assert_eq!(parse_grpc_timeout(b"2S"), Some(Duration::from_secs(2)));
        assert_eq!(parse_grpc_timeout(b"1H"), Some(Duration::from_secs(3600)));
        assert_eq!(parse_grpc_timeout(b"99999999n"), Some(Duration::from_nanos(99_999_999)));
        for bad in [&b""[..], b"m", b"123456789m", b"12x", b"-1S", b"1.5S"] {
            assert_eq!(parse_grpc_timeout(bad), None, "{:?}", std::str::from_utf8(bad));
        }
    }
}

//! The front door of every call: a tower layer in front of all gRPC routes,
//! from the moment a call's headers arrive until its response has been sent
//! or dropped. It exists because the handler sees a call too late (after
//! its whole body has arrived and been framed) and too briefly (not while
//! its response waits on a client that does not read):
//!
//! - **One clock.** The call's deadline (`grpc-timeout`) runs from its
//!   headers, here, a little before tonic's own timer would answer
//!   CANCELLED "Timeout expired": an upload that eats the deadline is
//!   DEADLINE_EXCEEDED, counted and logged like any other answer.
//! - **Bounded buffering.** At most `server.max_open_calls` calls (any
//!   route but health checks) are open at once, each holding its slot until
//!   its response body is gone, so answers nobody reads cannot pile up; and
//!   request bytes buffered over all calls stay within
//!   `server.max_request_memory_bytes` (RESOURCE_EXHAUSTED past it).
//! - **Every answer counted**, including the ones tonic gives before the
//!   handler runs; a request whose gRPC framing is broken (truncated frame,
//!   trailing bytes, empty body, a compressed flag without an encoding) is
//!   the client's fault and becomes INVALID_ARGUMENT, not INTERNAL.
//! - **In flight from the headers**: the drain after SIGTERM waits for a
//!   call whose body is still arriving.
//! - Calls per connection, for the idle timeout (`service::conn`).

use std::future::Future;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicI32, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use bytes::Bytes;
use http_body::{Body as HttpBody, Frame, SizeHint};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tonic::body::Body;
use tonic::transport::server::TlsConnectInfo;
use tonic::{Code, Status};

use super::conn::{Activity, CallOnConn, ConnInfo, UnsentAnswer};
use super::grpc::{Active, State, parse_grpc_timeout};
use super::telemetry;

/// Answered this long before the client's deadline, so the client reads
/// DEADLINE_EXCEEDED from us rather than its transport (or tonic's timer)
/// giving up first.
pub const DEADLINE_MARGIN: Duration = Duration::from_millis(2);

/// Request memory is counted in units of this many bytes (a semaphore's
/// permits are u32 per acquisition and usize in all).
const MEMORY_UNIT: usize = 1024;

const SERVICE_PREFIX: &str = "/air2.v1.PredictionService/";
const HEALTH_PREFIX: &str = "/grpc.health.v1.Health/";

/// The limits of the front, from `server.*`.
#[derive(Clone, Debug)]
pub struct FrontLimits {
    pub max_open_calls: usize,
    pub max_request_memory_bytes: usize,
    /// Longest a request body may take to arrive after its headers.
    pub upload_timeout: Duration,
}

struct Shared {
    state: Arc<State>,
    upload_timeout: Duration,
    open_calls: Arc<Semaphore>,
    memory: Arc<Semaphore>,
}

/// What the front tells the handler about its call (a request extension).
#[derive(Clone, Debug)]
pub struct CallInfo {
    pub arrived: Instant,
    /// When the answer is due (the client's deadline less the margin).
    pub deadline: Option<Instant>,
    answered: Arc<AtomicI32>,
    /// The request has arrived whole (its body ended, or the handler runs).
    uploaded: Arc<AtomicBool>,
}

/// No code recorded yet.
const UNANSWERED: i32 = -1;

impl CallInfo {
    /// Called by the handler as it starts: the request has arrived whole.
    pub fn started(&self) {
        self.uploaded.store(true, Ordering::SeqCst);
    }

    /// The handler's answer, so the front counts the code the handler chose.
    pub fn answered(&self, code: Code) {
        self.answered.store(code as i32, Ordering::SeqCst);
    }

    fn handler_code(&self) -> Option<Code> {
        match self.answered.load(Ordering::SeqCst) {
            UNANSWERED => None,
            c => Some(Code::from(c)),
        }
    }
}

#[derive(Clone)]
pub struct FrontLayer(Arc<Shared>);

impl FrontLayer {
    pub fn new(state: Arc<State>, limits: &FrontLimits) -> Self {
        let units = limits.max_request_memory_bytes.div_ceil(MEMORY_UNIT).min(Semaphore::MAX_PERMITS);
        Self(Arc::new(Shared {
            state,
            upload_timeout: limits.upload_timeout,
            open_calls: Arc::new(Semaphore::new(limits.max_open_calls.min(Semaphore::MAX_PERMITS))),
            memory: Arc::new(Semaphore::new(units)),
        }))
    }
}

impl<S> tower::Layer<S> for FrontLayer {
    type Service = Front<S>;

    fn layer(&self, inner: S) -> Front<S> {
        Front { inner, shared: self.0.clone() }
    }
}

#[derive(Clone)]
pub struct Front<S> {
    inner: S,
    shared: Arc<Shared>,
}

/// The method name of a PredictionService path (metrics label).
fn method_of(path: &str) -> Option<&'static str> {
    match path.strip_prefix(SERVICE_PREFIX)? {
        "PredictInteraction" => Some("PredictInteraction"),
        "PredictMotion" => Some("PredictMotion"),
        "GetModelInfo" => Some("GetModelInfo"),
        _ => None,
    }
}

fn conn_of(req: &http::Request<Body>) -> Option<Arc<Activity>> {
    let ext = req.extensions();
    let info = ext.get::<ConnInfo>().or_else(|| ext.get::<TlsConnectInfo<ConnInfo>>().map(|t| t.get_ref()))?;
    Some(info.activity.clone())
}

/// Everything a call holds until its response body is dropped.
struct Held {
    _slot: Option<OwnedSemaphorePermit>,
    _conn: Option<CallOnConn>,
    _unsent: Option<UnsentAnswer>,
    _active: Option<Active>,
    _memory: Option<Arc<Mutex<Option<OwnedSemaphorePermit>>>>,
}

fn status_response(status: Status) -> http::Response<Body> {
    status.into_http()
}

impl<S> tower::Service<http::Request<Body>> for Front<S>
where
    S: tower::Service<http::Request<Body>, Response = http::Response<Body>> + Clone + Send + 'static,
    S::Future: Send + 'static,
    S::Error: Send + 'static,
{
    type Response = http::Response<Body>;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<http::Response<Body>, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut req: http::Request<Body>) -> Self::Future {
        // The clone that was polled ready serves this call (tower's rule).
        let clone = self.inner.clone();
        let mut inner = std::mem::replace(&mut self.inner, clone);
        let arrived = Instant::now();
        let activity = conn_of(&req);
        let conn = activity.as_ref().map(|a| a.call());
        let path = req.uri().path();
        if path.starts_with(HEALTH_PREFIX) {
            // Health checks must answer while every other slot is taken
            // (liveness would kill a busy pod); they are tiny and bounded
            // per connection by max_concurrent_streams.
            let fut = inner.call(req);
            return Box::pin(async move {
                // Not an unsent answer: a Watch stream stays open by design.
                let response = fut.await?;
                drop(activity);
                Ok(hold(response, Held { _slot: None, _conn: conn, _unsent: None, _active: None, _memory: None }))
            });
        }
        let method = method_of(path);
        let shared = self.shared.clone();
        let Ok(slot) = shared.open_calls.clone().try_acquire_owned() else {
            let status = Status::resource_exhausted(
                "overloaded: too many calls open (server.max_open_calls); retry with backoff",
            );
            if let Some(m) = method {
                telemetry::observe_request(m, status.code(), arrived.elapsed());
            }
            return Box::pin(async move { Ok(status_response(status)) });
        };
        let active = method.map(|_| Active::new(&shared.state));
        let deadline = match req.headers().get("grpc-timeout").map(|v| parse_grpc_timeout(v.as_bytes())) {
            None => None,
            Some(Some(d)) => Some(arrived + d.saturating_sub(DEADLINE_MARGIN)),
            Some(None) => {
                let status = Status::invalid_argument("grpc-timeout header: malformed");
                if let Some(m) = method {
                    telemetry::observe_request(m, status.code(), arrived.elapsed());
                }
                return Box::pin(async move { Ok(status_response(status)) });
            }
        };
        let uploaded = Arc::new(AtomicBool::new(false));
        let info =
            CallInfo { arrived, deadline, answered: Arc::new(AtomicI32::new(UNANSWERED)), uploaded: uploaded.clone() };
        req.extensions_mut().insert(info.clone());
        let memory = Arc::new(Mutex::new(None));
        let req = req.map(|body| {
            Body::new(Metered {
                inner: body,
                semaphore: shared.memory.clone(),
                held: memory.clone(),
                uploaded: uploaded.clone(),
            })
        });
        let fut = inner.call(req);
        let upload_due = arrived + shared.upload_timeout;
        Box::pin(async move {
            let mut held =
                Held { _slot: Some(slot), _conn: conn, _unsent: None, _active: active, _memory: Some(memory) };
            // A body that stops arriving would hold its slot forever.
            let stalled_upload = async {
                tokio::time::sleep_until(upload_due.into()).await;
                if uploaded.load(Ordering::SeqCst) {
                    std::future::pending::<()>().await;
                }
            };
            let deadline_passed = async {
                match deadline {
                    Some(d) => tokio::time::sleep_until(d.into()).await,
                    None => std::future::pending::<()>().await,
                }
            };
            // The handler (if it ran) is dropped when the front answers
            // without it: its cancel guard stops its work on the blocking pool.
            let mut response = tokio::select! {
                r = fut => r?,
                _ = deadline_passed => status_response(Status::deadline_exceeded("deadline exceeded")),
                _ = stalled_upload => status_response(Status::deadline_exceeded(
                    "the request did not arrive within server.stalled_call_timeout_s of its headers",
                )),
            };
            let code = match info.handler_code() {
                Some(code) => code,
                None => before_handler(&mut response, method),
            };
            if let Some(m) = method {
                telemetry::observe_request(m, code, arrived.elapsed());
            }
            held._unsent = activity.map(|a| a.answer());
            Ok(hold(response, held))
        })
    }
}

/// The code of an answer given without the handler (tonic's framing or
/// decoding errors, our deadline), with INTERNAL from framing turned into
/// INVALID_ARGUMENT (the request was malformed) and tonic's OUT_OF_RANGE for
/// an oversized message into RESOURCE_EXHAUSTED, as gRPC specifies.
fn before_handler(response: &mut http::Response<Body>, method: Option<&'static str>) -> Code {
    let Some(status) = Status::from_header_map(response.headers()) else {
        return Code::Unknown;
    };
    let mut code = status.code();
    let fixed = match code {
        Code::Internal => Some(Status::invalid_argument(format!("request framing: {}", status.message()))),
        // gRPC's code for a message over the receiver's limit (tonic says
        // OUT_OF_RANGE).
        Code::OutOfRange => {
            Some(Status::resource_exhausted(format!("{} (server.max_message_bytes)", status.message())))
        }
        _ => None,
    };
    if let Some(fixed) = fixed {
        let headers = response.headers_mut();
        headers.remove("grpc-message");
        if fixed.add_header(headers).is_ok() {
            code = fixed.code();
        }
    }
    if method.is_some() {
        tracing::info!(
            method,
            code = telemetry::code_name(code),
            message = status.message(),
            "refused before the handler"
        );
    }
    code
}

fn hold(response: http::Response<Body>, held: Held) -> http::Response<Body> {
    response.map(|body| Body::new(Holding { inner: body, _held: held }))
}

/// A response body that keeps its call's slots until it is dropped.
struct Holding {
    inner: Body,
    _held: Held,
}

impl HttpBody for Holding {
    type Data = Bytes;
    type Error = Status;

    fn poll_frame(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<Bytes>, Status>>> {
        let polled = Pin::new(&mut self.inner).poll_frame(cx);
        if let (Poll::Ready(Some(_)), Some(unsent)) = (&polled, &self._held._unsent) {
            // HTTP/2 asks for more only once the client made room.
            unsent.progress();
        }
        polled
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

/// A request body that takes its bytes from the server's request memory as
/// they arrive; they are given back when the call ends.
struct Metered {
    inner: Body,
    semaphore: Arc<Semaphore>,
    held: Arc<Mutex<Option<OwnedSemaphorePermit>>>,
    uploaded: Arc<AtomicBool>,
}

impl HttpBody for Metered {
    type Data = Bytes;
    type Error = Status;

    fn poll_frame(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<Bytes>, Status>>> {
        let polled = Pin::new(&mut self.inner).poll_frame(cx);
        if matches!(polled, Poll::Ready(None)) || self.inner.is_end_stream() {
            self.uploaded.store(true, Ordering::SeqCst);
        }
        if let Poll::Ready(Some(Ok(frame))) = &polled
            && let Some(data) = frame.data_ref()
        {
            let this = &mut *self;
            // Rounded up per frame: a little over, never under.
            let units = data.len().div_ceil(MEMORY_UNIT);
            let taken = u32::try_from(units).ok().and_then(|u| this.semaphore.clone().try_acquire_many_owned(u).ok());
            let Some(permit) = taken else {
                metrics::counter!("air2_request_memory_refusals_total").increment(1);
                return Poll::Ready(Some(Err(Status::resource_exhausted(
                    "overloaded: the server's request memory is full (server.max_request_memory_bytes); retry with backoff",
                ))));
            };
            let mut held = this.held.lock().unwrap_or_else(|e| e.into_inner());
            match held.as_mut() {
                Some(p) => p.merge(permit),
                None => *held = Some(permit),
            }
        }
        polled
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

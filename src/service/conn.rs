//! Accepting gRPC connections within bounds.
//!
//! Each connection costs a file descriptor and some memory whether or not it
//! ever sends a request, so the accept loop (instead of tonic's
//! `TcpIncoming`) bounds them: at most `server.max_connections` open (one
//! more is accepted and closed at once, so the client fails fast instead of
//! waiting in the kernel's backlog); a connection must send its first bytes
//! within `server.handshake_timeout_ms`; one with no call open for
//! `server.connection_idle_timeout_s` is closed (the front counts calls per
//! connection through [`ConnInfo`]). An accept error such as EMFILE pauses
//! the loop briefly instead of spinning on it. At start-up
//! [`raise_open_file_limit`] lifts the soft descriptor limit to the hard one.

use std::io;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore, mpsc};
use tokio::time::Sleep;
use tonic::transport::server::{Connected, TcpConnectInfo};

/// Bytes a client must send within the handshake timeout: the HTTP/2
/// connection preface is 24 bytes, a TLS ClientHello more.
const HANDSHAKE_BYTES: u64 = 24;

/// How often a connection with calls open looks at its state again.
const RECHECK: Duration = Duration::from_secs(1);

/// Pause after an accept error (EMFILE, ENFILE, ENOMEM...): retrying at
/// once spins a core while nothing can succeed.
const ACCEPT_ERROR_PAUSE: Duration = Duration::from_millis(100);

#[derive(Clone, Debug)]
pub struct ConnLimits {
    pub max_connections: usize,
    pub handshake_timeout: Duration,
    /// `None`: idle connections stay open.
    pub idle_timeout: Option<Duration>,
    /// Answers waiting unread this long, with none taken meanwhile, close
    /// the connection.
    pub stall_timeout: Duration,
}

/// What one connection shares with the calls on it.
#[derive(Debug)]
pub struct Activity {
    open_calls: AtomicUsize,
    /// Answers handed to HTTP/2 and not yet sent (or dropped).
    unsent_answers: AtomicUsize,
    /// Milliseconds since `epoch` when the last answer was taken by the
    /// client (or the first of the unsent ones became ready).
    answer_progress_ms: AtomicU64,
    /// Milliseconds since `epoch` when the last call ended (or the
    /// connection opened).
    last_change_ms: AtomicU64,
    epoch: Instant,
}

impl Activity {
    fn new() -> Self {
        Self {
            open_calls: AtomicUsize::new(0),
            unsent_answers: AtomicUsize::new(0),
            answer_progress_ms: AtomicU64::new(0),
            last_change_ms: AtomicU64::new(0),
            epoch: Instant::now(),
        }
    }

    fn now_ms(&self) -> u64 {
        self.epoch.elapsed().as_millis() as u64
    }

    fn stamp(&self) {
        self.last_change_ms.store(self.now_ms(), Ordering::Relaxed);
    }

    /// Counts an answer that is ready until the guard is dropped (sent, or
    /// its stream gone).
    pub fn answer(self: &Arc<Self>) -> UnsentAnswer {
        if self.unsent_answers.fetch_add(1, Ordering::SeqCst) == 0 {
            self.answer_progress_ms.store(self.now_ms(), Ordering::Relaxed);
        }
        UnsentAnswer(self.clone())
    }

    /// Since when answers have waited with none taken, if any wait.
    fn stalled_since(&self) -> Option<Instant> {
        (self.unsent_answers.load(Ordering::SeqCst) > 0)
            .then(|| self.epoch + Duration::from_millis(self.answer_progress_ms.load(Ordering::Relaxed)))
    }

    /// Counts a call on this connection until the guard is dropped.
    pub fn call(self: &Arc<Self>) -> CallOnConn {
        self.open_calls.fetch_add(1, Ordering::SeqCst);
        CallOnConn(self.clone())
    }

    /// When the connection counts as idle from, if no call is open.
    fn idle_since(&self) -> Option<Instant> {
        (self.open_calls.load(Ordering::SeqCst) == 0)
            .then(|| self.epoch + Duration::from_millis(self.last_change_ms.load(Ordering::Relaxed)))
    }
}

/// One open call on a connection.
#[derive(Debug)]
pub struct CallOnConn(Arc<Activity>);

impl Drop for CallOnConn {
    fn drop(&mut self) {
        self.0.stamp();
        self.0.open_calls.fetch_sub(1, Ordering::SeqCst);
    }
}

/// One answer not yet taken by the client.
#[derive(Debug)]
pub struct UnsentAnswer(Arc<Activity>);

impl UnsentAnswer {
    /// The client took part of an answer: the connection is not stalled.
    pub fn progress(&self) {
        self.0.answer_progress_ms.store(self.0.now_ms(), Ordering::Relaxed);
    }
}

impl Drop for UnsentAnswer {
    fn drop(&mut self) {
        self.0.answer_progress_ms.store(self.0.now_ms(), Ordering::Relaxed);
        self.0.unsent_answers.fetch_sub(1, Ordering::SeqCst);
    }
}

/// Why a connection is closed.
#[derive(Clone, Copy, Debug)]
enum Expiry {
    Handshake,
    Idle,
    Stalled,
}

/// The connect info tonic puts into every request's extensions.
#[derive(Clone, Debug)]
pub struct ConnInfo {
    pub tcp: TcpConnectInfo,
    pub activity: Arc<Activity>,
}

impl ConnInfo {
    pub fn remote_addr(&self) -> Option<SocketAddr> {
        self.tcp.remote_addr()
    }
}

/// An accepted connection: the socket, its slot, and its timers.
pub struct Conn {
    stream: TcpStream,
    info: ConnInfo,
    _slot: OwnedSemaphorePermit,
    read: u64,
    opened: Instant,
    limits: ConnLimits,
    timer: Pin<Box<Sleep>>,
}

impl Conn {
    fn new(stream: TcpStream, slot: OwnedSemaphorePermit, limits: ConnLimits) -> Self {
        let tcp = TcpConnectInfo { local_addr: stream.local_addr().ok(), remote_addr: stream.peer_addr().ok() };
        let opened = Instant::now();
        let timer = Box::pin(tokio::time::sleep_until((opened + limits.handshake_timeout).into()));
        let activity = Arc::new(Activity::new());
        Self { stream, info: ConnInfo { tcp, activity }, _slot: slot, read: 0, opened, limits, timer }
    }

    /// Whether the connection is past its handshake, stall or idle
    /// deadline; if not, arms the timer for the next one, so a quiet socket
    /// still gets polled when it falls due.
    fn expired(&mut self, cx: &mut Context<'_>) -> Option<Expiry> {
        loop {
            let now = Instant::now();
            let a = &self.info.activity;
            let (due, why) = if self.read < HANDSHAKE_BYTES {
                (self.opened + self.limits.handshake_timeout, Some(Expiry::Handshake))
            } else if let Some(since) = a.stalled_since() {
                (since + self.limits.stall_timeout, Some(Expiry::Stalled))
            } else if let (Some(idle), Some(since)) = (self.limits.idle_timeout, a.idle_since()) {
                (since + idle, Some(Expiry::Idle))
            } else {
                // Calls are open and no answer waits: look again later.
                (now + RECHECK, None)
            };
            if due <= now {
                return why;
            }
            self.timer.as_mut().reset(due.into());
            if self.timer.as_mut().poll(cx).is_pending() {
                return None;
            }
        }
    }
}

impl Drop for Conn {
    fn drop(&mut self) {
        metrics::gauge!("air2_open_connections").decrement(1.0);
    }
}

impl Connected for Conn {
    type ConnectInfo = ConnInfo;

    fn connect_info(&self) -> ConnInfo {
        self.info.clone()
    }
}

impl AsyncRead for Conn {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        let before = buf.filled().len();
        match Pin::new(&mut self.stream).poll_read(cx, buf) {
            Poll::Ready(r) => {
                self.read += (buf.filled().len() - before) as u64;
                Poll::Ready(r)
            }
            Poll::Pending => match self.expired(cx) {
                None => Poll::Pending,
                Some(why) => {
                    let why = match why {
                        Expiry::Handshake => "handshake timeout",
                        Expiry::Idle => "idle timeout",
                        Expiry::Stalled => "answers unread",
                    };
                    tracing::debug!(peer = ?self.info.remote_addr(), why, "closing connection");
                    metrics::counter!("air2_connections_closed_total", "reason" => why).increment(1);
                    // End of stream: the HTTP/2 connection closes itself,
                    // dropping its streams and what they hold.
                    Poll::Ready(Ok(()))
                }
            },
        }
    }
}

impl AsyncWrite for Conn {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &[u8]) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.stream).poll_write(cx, buf)
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.stream).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.stream).poll_shutdown(cx)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.stream).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.stream.is_write_vectored()
    }
}

/// Accepts connections from `listener` within `limits`, on a task of its
/// own; the stream ends when the listener fails for good or the receiver is
/// dropped.
pub fn incoming(listener: TcpListener, limits: ConnLimits) -> tokio_stream::wrappers::ReceiverStream<io::Result<Conn>> {
    let (tx, rx) = mpsc::channel(1);
    let slots = Arc::new(Semaphore::new(limits.max_connections));
    metrics::gauge!("air2_connection_limit").set(limits.max_connections as f64);
    tokio::spawn(async move {
        loop {
            let accepted = tokio::select! {
                a = listener.accept() => a,
                _ = tx.closed() => return,
            };
            match accepted {
                Ok((stream, peer)) => {
                    let Ok(slot) = slots.clone().try_acquire_owned() else {
                        metrics::counter!("air2_connections_refused_total").increment(1);
                        tracing::debug!(?peer, "connection limit reached; closing the new connection");
                        drop(stream);
                        continue;
                    };
                    // A response is several small HTTP/2 frames: Nagle's
                    // algorithm against the client's delayed ACK added ~40 ms.
                    let _ = stream.set_nodelay(true);
                    metrics::gauge!("air2_open_connections").increment(1.0);
                    if tx.send(Ok(Conn::new(stream, slot, limits.clone()))).await.is_err() {
                        return;
                    }
                }
                Err(e) => {
                    metrics::counter!("air2_accept_errors_total").increment(1);
                    tracing::warn!(error = %e, "accepting a connection failed; pausing the accept loop");
                    tokio::time::sleep(ACCEPT_ERROR_PAUSE).await;
                }
            }
        }
    });
    tokio_stream::wrappers::ReceiverStream::new(rx)
}

/// Raises the soft limit of open files to the hard limit, so the connection
/// limit, not the descriptor table, is what bounds connections. Returns the
/// soft limit in force afterwards.
pub fn raise_open_file_limit() -> Option<u64> {
    #[cfg(unix)]
    {
        let mut lim = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
        // SAFETY: getrlimit/setrlimit only read and write the struct passed.
        unsafe {
            if libc::getrlimit(libc::RLIMIT_NOFILE, &mut lim) != 0 {
                return None;
            }
            if lim.rlim_cur < lim.rlim_max {
                let raised = libc::rlimit { rlim_cur: lim.rlim_max, rlim_max: lim.rlim_max };
                if libc::setrlimit(libc::RLIMIT_NOFILE, &raised) == 0 {
                    lim = raised;
                }
            }
        }
        Some(lim.rlim_cur)
    }
    #[cfg(not(unix))]
    None
}

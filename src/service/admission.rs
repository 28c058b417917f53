//! How long a request may wait for a pipeline slot, so that the requests
//! served under overload stay fast while a healthy server rides out bursts.
//!
//! The queue *stands* when more requests wait than the pipeline takes at
//! once. Once it has stood for `server.queue_standing_ms` without a break,
//! the server is overloaded: from then on a waiter that has waited
//! `server.queue_target_ms` while the queue still stands gives up and is
//! shed with RESOURCE_EXHAUSTED, since waiting longer would only make every
//! request behind it late too. Shedding stops once the queue has been short
//! for `queue_standing_ms` again. Otherwise a request waits, up to the hard
//! `server.max_queue_wait_ms` if one is set.
//!
//! Why this rule (measured, README "What we guarantee"): a fixed 10 ms wait
//! limit kept the served p99 near 2x the unloaded p99 at 4x overload but
//! shed 0.4% of requests at 70% load, from ordinary latency spikes (the
//! machine stalling for tens of milliseconds); shedding as soon as the
//! queue stood still shed 0.3% there. A stall is short and overload is
//! not, so the rule waits for the queue to stand for longer than a stall
//! (default 250 ms). It does not ride out the longer stretches in which a
//! shared machine's capacity drops below the load (measured: seconds in
//! which the hypervisor took 20-72% of a core): those it sheds, because
//! riding out seconds would serve the first seconds of every real overload
//! late.
//! The same span is needed to switch shedding off: CoDel's decision at the
//! start of each wait flipped off whenever one waiter was lucky, the queue
//! refilled, and the served p99 at 4x overload was 26x the unloaded one.

use std::future::Future;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

pub struct QueueWait {
    target: Option<Duration>,
    hard: Option<Duration>,
    /// A queue longer than this stands (the pipeline's concurrency).
    standing_above: usize,
    /// How long the queue must stand (or stay short) to switch shedding
    /// on (or off).
    standing_for: Duration,
    waiting: AtomicUsize,
    state: Mutex<Standing>,
}

/// Whether the queue has stood long enough to shed, and since when it has
/// been standing or short.
#[derive(Default)]
struct Standing {
    shedding: bool,
    /// When the queue last became long (`Some` while it is) or short.
    long_since: Option<Instant>,
    short_since: Option<Instant>,
}

impl Standing {
    fn observe(&mut self, standing: bool, now: Instant, span: Duration) {
        if standing {
            self.short_since = None;
            let since = *self.long_since.get_or_insert(now);
            if now - since >= span {
                self.shedding = true;
            }
        } else {
            self.long_since = None;
            let since = *self.short_since.get_or_insert(now);
            if now - since >= span {
                self.shedding = false;
            }
        }
    }
}

/// Counts one waiter for as long as it lives.
struct Waiter<'a>(&'a QueueWait);

impl Drop for Waiter<'_> {
    fn drop(&mut self) {
        let n = self.0.waiting.fetch_sub(1, Ordering::SeqCst) - 1;
        self.0.observe(n);
    }
}

impl QueueWait {
    /// `target`: `None` turns the overload rule off (only `hard` applies).
    pub fn new(
        target: Option<Duration>,
        hard: Option<Duration>,
        standing_above: usize,
        standing_for: Duration,
    ) -> Self {
        Self {
            target,
            hard,
            standing_above,
            standing_for,
            waiting: AtomicUsize::new(0),
            state: Mutex::new(Standing::default()),
        }
    }

    /// Records the queue length `n`; true while the server sheds and the
    /// queue stands.
    fn observe(&self, n: usize) -> bool {
        let standing = n > self.standing_above;
        // A poisoned lock only means a panic elsewhere; the state is a few
        // plain fields that stay consistent.
        let mut s = self.state.lock().unwrap_or_else(|e| e.into_inner());
        s.observe(standing, Instant::now(), self.standing_for);
        s.shedding && standing
    }

    /// Awaits `slot`, or gives up with how long it waited.
    pub async fn wait<T>(&self, slot: impl Future<Output = T>) -> Result<T, Duration> {
        let n = self.waiting.fetch_add(1, Ordering::SeqCst) + 1;
        let _waiter = Waiter(self);
        self.observe(n);
        let started = Instant::now();
        tokio::pin!(slot);
        let mut checks = 1u32;
        loop {
            let next_check = self.target.map(|t| started + t * checks);
            let give_up = self.hard.map(|h| started + h);
            let wake = match (next_check, give_up) {
                (Some(a), Some(b)) => Some(a.min(b)),
                (a, b) => a.or(b),
            };
            let Some(wake) = wake else { return Ok(slot.await) };
            tokio::select! {
                got = &mut slot => return Ok(got),
                _ = tokio::time::sleep_until(wake.into()) => {}
            }
            let now = Instant::now();
            if give_up.is_some_and(|g| now >= g) || self.observe(self.waiting.load(Ordering::SeqCst)) {
                return Err(now - started);
            }
            checks += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    const MS: Duration = Duration::from_millis(1);

    #[tokio::test]
    async fn a_lone_waiter_rides_out_a_burst() {
        let q = QueueWait::new(Some(5 * MS), None, 2, Duration::ZERO);
        let slot = tokio::time::sleep(40 * MS);
        assert!(q.wait(slot).await.is_ok(), "one waiter is no standing queue");
    }

    #[tokio::test]
    async fn the_hard_limit_applies_to_everyone() {
        let q = QueueWait::new(None, Some(10 * MS), 2, Duration::ZERO);
        let waited = q.wait(std::future::pending::<()>()).await.unwrap_err();
        assert!(waited >= 10 * MS && waited < 200 * MS, "{waited:?}");
    }

    /// Three waiters at once, each for a slot that frees after `slot`; how
    /// long each shed one had waited.
    async fn three_waiters(q: &Arc<QueueWait>, slot: Duration) -> Vec<Duration> {
        let tasks: Vec<_> = (0..3)
            .map(|_| {
                let q = q.clone();
                tokio::spawn(async move { q.wait(tokio::time::sleep(slot)).await })
            })
            .collect();
        let mut shed = Vec::new();
        for t in tasks {
            if let Err(waited) = t.await.unwrap() {
                shed.push(waited);
            }
        }
        shed
    }

    #[tokio::test]
    async fn a_standing_queue_sheds_waiters_at_the_target() {
        // Three waiters for a pipeline of two, whose slots free in 100 ms:
        // once the queue has stood 20 ms one is shed, the two that fit keep
        // waiting.
        let q = Arc::new(QueueWait::new(Some(5 * MS), None, 2, 20 * MS));
        let shed = three_waiters(&q, 100 * MS).await;
        assert_eq!(shed.len(), 1, "{shed:?}");
        assert!(shed[0] >= 20 * MS && shed[0] < 90 * MS, "{shed:?}");
        assert_eq!(q.waiting.load(Ordering::SeqCst), 0, "waiters are uncounted when they leave");
    }

    #[tokio::test]
    async fn a_stall_shorter_than_the_standing_span_sheds_nobody() {
        // The same three waiters, but the pipeline frees in 30 ms, before
        // the queue has stood the 60 ms that mean overload.
        let q = Arc::new(QueueWait::new(Some(5 * MS), None, 2, 60 * MS));
        let shed = three_waiters(&q, 30 * MS).await;
        assert!(shed.is_empty(), "a 30 ms stall is no overload: {shed:?}");
    }

    #[test]
    fn shedding_switches_on_and_off_only_after_a_full_span() {
        let span = 100 * MS;
        let t0 = Instant::now();
        let mut s = Standing::default();
        let at = |ms: u32| t0 + ms * MS;
        s.observe(true, at(0), span);
        s.observe(false, at(50), span);
        s.observe(true, at(60), span);
        s.observe(true, at(150), span);
        assert!(!s.shedding, "a break at 50 ms restarts the span");
        s.observe(true, at(160), span);
        assert!(s.shedding, "stood from 60 to 160 ms");
        // Brief dips while shedding (a shed waiter, a lucky one) keep it on.
        for ms in (170..600).step_by(20) {
            s.observe(false, at(ms), span);
            s.observe(true, at(ms + 5), span);
            assert!(s.shedding, "{ms} ms");
        }
        s.observe(false, at(700), span);
        s.observe(false, at(799), span);
        assert!(s.shedding);
        s.observe(false, at(800), span);
        assert!(!s.shedding, "short for a full span");
    }
}

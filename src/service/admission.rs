//! How long a request may wait for a pipeline slot, so that the requests
//! served under overload stay fast while a healthy server rides out bursts.
//!
//! A waiter that has waited `server.queue_target_ms` gives up (and is shed
//! with RESOURCE_EXHAUSTED) only if more requests are waiting than the
//! pipeline can take at once: the queue then *stands*, and waiting longer
//! would only make every request behind it late too. Otherwise it keeps
//! waiting, up to the hard `server.max_queue_wait_ms` if one is set.
//!
//! Why not simpler rules (measured, README "What we guarantee"): a fixed
//! 10 ms wait limit kept the served p99 near 2x the unloaded p99 at 4x
//! overload but shed 0.4% of requests at 70% load, from ordinary latency
//! spikes; CoDel's "shortest wait over 100 ms above target" decided at the
//! start of a wait let the queue refill whenever it flipped off, and the
//! served p99 at 4x overload was 26x the unloaded one.

use std::future::Future;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

pub struct QueueWait {
    target: Option<Duration>,
    hard: Option<Duration>,
    /// A queue longer than this stands (the pipeline's concurrency).
    standing_above: usize,
    waiting: AtomicUsize,
}

/// Counts one waiter for as long as it lives.
struct Waiter<'a>(&'a AtomicUsize);

impl Drop for Waiter<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::SeqCst);
    }
}

impl QueueWait {
    /// `target`: `None` turns the overload rule off (only `hard` applies).
    pub fn new(target: Option<Duration>, hard: Option<Duration>, standing_above: usize) -> Self {
        Self { target, hard, standing_above, waiting: AtomicUsize::new(0) }
    }

    /// Awaits `slot`, or gives up with how long it waited.
    pub async fn wait<T>(&self, slot: impl Future<Output = T>) -> Result<T, Duration> {
        self.waiting.fetch_add(1, Ordering::SeqCst);
        let _waiter = Waiter(&self.waiting);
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
            if give_up.is_some_and(|g| now >= g) || self.waiting.load(Ordering::SeqCst) > self.standing_above {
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
        let q = QueueWait::new(Some(5 * MS), None, 2);
        let slot = tokio::time::sleep(40 * MS);
        assert!(q.wait(slot).await.is_ok(), "one waiter is no standing queue");
    }

    #[tokio::test]
    async fn the_hard_limit_applies_to_everyone() {
        let q = QueueWait::new(None, Some(10 * MS), 2);
        let waited = q.wait(std::future::pending::<()>()).await.unwrap_err();
        assert!(waited >= 10 * MS && waited < 200 * MS, "{waited:?}");
    }

    #[tokio::test]
    async fn a_standing_queue_sheds_waiters_at_the_target() {
        // Three waiters for a pipeline of two, whose slots free in 100 ms:
        // one is shed at the target, the two that fit keep waiting.
        let q = Arc::new(QueueWait::new(Some(5 * MS), None, 2));
        let tasks: Vec<_> = (0..3)
            .map(|_| {
                let q = q.clone();
                tokio::spawn(async move { q.wait(tokio::time::sleep(100 * MS)).await })
            })
            .collect();
        let mut shed = Vec::new();
        for t in tasks {
            if let Err(waited) = t.await.unwrap() {
                shed.push(waited);
            }
        }
        assert_eq!(shed.len(), 1, "{shed:?}");
        assert!(shed[0] >= 5 * MS && shed[0] < 90 * MS, "{shed:?}");
        assert_eq!(q.waiting.load(Ordering::SeqCst), 0, "waiters are uncounted when they leave");
    }
}

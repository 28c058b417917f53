//! How long a request may wait for a pipeline slot, so that the requests
//! served under overload stay fast while a healthy server rides out bursts,
//! stalls and short dips in capacity.
//!
//! The queue is *deep* when more than `server.queue_shed_depth` requests
//! wait for a slot, and *short* when no more wait than the pipeline takes at
//! once (`server.max_concurrent_requests`). Once it has been deep for
//! `server.queue_standing_ms` without a break, the server is overloaded:
//! from then on a waiter that has waited `server.queue_target_ms` while more
//! requests wait than the pipeline takes is shed with RESOURCE_EXHAUSTED,
//! since waiting longer would only make every request behind it late too.
//! Shedding stops once the queue has been short for `queue_standing_ms`.
//! Otherwise a request waits, up to the hard `server.max_queue_wait_ms` if
//! one is set.
//!
//! Why this rule (measured, docs/reliability.md#how-the-defaults-were-chosen):
//! - A fixed 10 ms wait limit kept the served p99 near 2x the unloaded p99
//!   at 4x overload but shed 0.4% of requests at 70% load, from ordinary
//!   latency spikes; shedding as soon as the queue stood still shed 0.3%.
//! - Waiting for a queue of more than the pipeline's concurrency to stand
//!   for 250 ms rode out stalls but still shed 0.14-0.31% at 70% load in
//!   four of six 10-minute soaks: a shared VM's capacity dips below the load
//!   for a second or two (the hypervisor taking 20-72% of a core), the queue
//!   stands a few requests deep, and the rule cut it. Served without the
//!   rule, those dips cost at most ~110 ms of queueing (a dozen requests).
//! - Overload is not a few dozen requests deep: at 4x the queue passes 32
//!   within ~100 ms. So depth, not only time, tells a dip from an overload,
//!   and the depth bounds what a dip costs the requests it serves (32
//!   waiting at ~100 req/s: ~300 ms). A dip whose backlog passes it is shed
//!   like an overload: its answers would be later still. Injected dips
//!   (`scripts/reliability.py --dip-every`, two busy loops for 2 s) were
//!   ridden out in 2 of 13 with the old rule, 2 of 8 with a depth of 16
//!   and 12 of 21 with 32 (docs/reliability.md#dips-in-capacity); a dip that does
//!   pass the depth sheds more than before, since the queue is longer.
//! - The span is needed to switch shedding off too: CoDel's decision at the
//!   start of each wait flipped off whenever one waiter was lucky, the queue
//!   refilled, and the served p99 at 4x overload was 26x the unloaded one.

use std::future::Future;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

pub struct QueueWait {
    target: Option<Duration>,
    hard: Option<Duration>,
    /// Thresholds and span of the rule.
    rule: Rule,
    waiting: AtomicUsize,
    state: Mutex<Standing>,
}

/// When the queue counts as short or deep, and for how long it must be so.
#[derive(Clone, Copy, Debug)]
pub struct Rule {
    /// More waiters than this is more than the pipeline takes at once: a
    /// shedding server sheds them. At most this many is a short queue.
    pub concurrency: usize,
    /// More waiters than this is a deep queue, the sign of overload (never
    /// below `concurrency`).
    pub deep_above: usize,
    /// How long the queue must be deep (or short) to switch shedding on
    /// (or off).
    pub span: Duration,
}

/// Whether the queue has been deep long enough to shed, and since when it
/// has been deep or short.
#[derive(Default)]
struct Standing {
    shedding: bool,
    /// When the queue last became deep (`Some` while it is) or short.
    deep_since: Option<Instant>,
    short_since: Option<Instant>,
}

impl Standing {
    fn observe(&mut self, waiting: usize, now: Instant, rule: &Rule) {
        let deep_above = rule.deep_above.max(rule.concurrency);
        if waiting > deep_above {
            self.short_since = None;
            let since = *self.deep_since.get_or_insert(now);
            if now - since >= rule.span {
                self.shedding = true;
            }
        } else if waiting <= rule.concurrency {
            self.deep_since = None;
            let since = *self.short_since.get_or_insert(now);
            if now - since >= rule.span {
                self.shedding = false;
            }
        } else {
            // Neither: a break in a deep queue, and not yet a short one.
            self.deep_since = None;
            self.short_since = None;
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
    pub fn new(target: Option<Duration>, hard: Option<Duration>, rule: Rule) -> Self {
        Self { target, hard, rule, waiting: AtomicUsize::new(0), state: Mutex::new(Standing::default()) }
    }

    /// Records the queue length `n`; true while the server sheds and more
    /// wait than the pipeline takes.
    fn observe(&self, n: usize) -> bool {
        // A poisoned lock only means a panic elsewhere; the state is a few
        // plain fields that stay consistent.
        let mut s = self.state.lock().unwrap_or_else(|e| e.into_inner());
        s.observe(n, Instant::now(), &self.rule);
        s.shedding && n > self.rule.concurrency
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

    /// A pipeline of two; a queue deeper than `deep_above` for `span` sheds.
    fn rule(deep_above: usize, span: Duration) -> Rule {
        Rule { concurrency: 2, deep_above, span }
    }

    #[tokio::test]
    async fn a_lone_waiter_rides_out_a_burst() {
        let q = QueueWait::new(Some(5 * MS), None, rule(2, Duration::ZERO));
        let slot = tokio::time::sleep(40 * MS);
        assert!(q.wait(slot).await.is_ok(), "one waiter is no standing queue");
    }

    #[tokio::test]
    async fn the_hard_limit_applies_to_everyone() {
        let q = QueueWait::new(None, Some(10 * MS), rule(2, Duration::ZERO));
        let waited = q.wait(std::future::pending::<()>()).await.unwrap_err();
        assert!(waited >= 10 * MS && waited < 200 * MS, "{waited:?}");
    }

    /// `n` waiters at once, each for a slot that frees after `slot`; how
    /// long each shed one had waited.
    async fn waiters(q: &Arc<QueueWait>, n: usize, slot: Duration) -> Vec<Duration> {
        let tasks: Vec<_> = (0..n)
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
        let q = Arc::new(QueueWait::new(Some(5 * MS), None, rule(2, 20 * MS)));
        let shed = waiters(&q, 3, 100 * MS).await;
        assert_eq!(shed.len(), 1, "{shed:?}");
        assert!(shed[0] >= 20 * MS && shed[0] < 90 * MS, "{shed:?}");
        assert_eq!(q.waiting.load(Ordering::SeqCst), 0, "waiters are uncounted when they leave");
    }

    #[tokio::test]
    async fn a_stall_shorter_than_the_standing_span_sheds_nobody() {
        // The same three waiters, but the pipeline frees in 30 ms, before
        // the queue has stood the 60 ms that mean overload.
        let q = Arc::new(QueueWait::new(Some(5 * MS), None, rule(2, 60 * MS)));
        let shed = waiters(&q, 3, 30 * MS).await;
        assert!(shed.is_empty(), "a 30 ms stall is no overload: {shed:?}");
    }

    #[tokio::test]
    async fn a_queue_no_deeper_than_the_depth_is_ridden_out_however_long() {
        // Six waiters for a pipeline of two stand for 150 ms, six times the
        // span, but a queue of six is no deeper than eight: a dip, served.
        let q = Arc::new(QueueWait::new(Some(5 * MS), None, rule(8, 25 * MS)));
        let shed = waiters(&q, 6, 150 * MS).await;
        assert!(shed.is_empty(), "six waiting is no overload: {shed:?}");
    }

    #[tokio::test]
    async fn a_deep_queue_is_shed_down_to_what_the_pipeline_takes() {
        // Twelve waiters, deeper than eight for longer than the span: all
        // but the two the pipeline takes are shed, once the span is over.
        let q = Arc::new(QueueWait::new(Some(5 * MS), None, rule(8, 25 * MS)));
        let shed = waiters(&q, 12, 150 * MS).await;
        assert_eq!(shed.len(), 10, "{shed:?}");
        assert!(shed.iter().all(|w| *w >= 25 * MS && *w < 140 * MS), "{shed:?}");
    }

    #[test]
    fn shedding_switches_on_and_off_only_after_a_full_span() {
        let (span, deep, short, between) = (100 * MS, 9, 0, 5);
        let rule = rule(8, span);
        let t0 = Instant::now();
        let mut s = Standing::default();
        let at = |ms: u32| t0 + ms * MS;
        s.observe(deep, at(0), &rule);
        s.observe(short, at(50), &rule);
        s.observe(deep, at(60), &rule);
        s.observe(deep, at(150), &rule);
        assert!(!s.shedding, "a break at 50 ms restarts the span");
        s.observe(between, at(155), &rule);
        s.observe(deep, at(158), &rule);
        s.observe(deep, at(250), &rule);
        assert!(!s.shedding, "a queue of five at 155 ms is a break in the deep queue too");
        s.observe(deep, at(258), &rule);
        assert!(s.shedding, "deep from 158 to 258 ms");
        // Brief dips while shedding (a shed waiter, a lucky one) keep it on,
        // and so does a queue trimmed to between short and deep.
        for ms in (270..600).step_by(20) {
            s.observe(short, at(ms), &rule);
            s.observe(between, at(ms + 5), &rule);
            assert!(s.shedding, "{ms} ms");
        }
        s.observe(short, at(700), &rule);
        s.observe(short, at(799), &rule);
        assert!(s.shedding);
        s.observe(short, at(800), &rule);
        assert!(!s.shedding, "short for a full span");
        // Between short and deep, however long, never switches it on.
        for ms in (800..2000).step_by(10) {
            s.observe(between, at(ms), &rule);
        }
        assert!(!s.shedding, "a queue of five is no overload");
    }

    #[test]
    fn a_depth_below_the_concurrency_means_the_concurrency() {
        // deep_above 0 with a pipeline of two: three waiting is deep.
        let rule = Rule { concurrency: 2, deep_above: 0, span: Duration::ZERO };
        let mut s = Standing::default();
        s.observe(2, Instant::now(), &rule);
        assert!(!s.shedding, "two waiting fit the pipeline");
        s.observe(3, Instant::now(), &rule);
        assert!(s.shedding);
    }
}

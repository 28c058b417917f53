//! Overload detection for the admission queue, after CoDel (Nichols and
//! Jacobson, "Controlling Queue Delay", 2012) as servers use it (folly's
//! `Codel`): the queue is *standing* when even the shortest wait of the
//! requests that got a pipeline slot in the last interval was above the
//! target. Only then are waits cut short, at the target; a healthy server
//! whose queue fills in a burst and drains lets those requests wait (up to
//! the hard `server.max_queue_wait_ms`, if set).
//!
//! A fixed wait limit cannot do both: 10 ms kept the served requests' p99
//! near 2x the unloaded p99 at 4x overload, but also shed 0.4% of requests
//! at 70% load, from ordinary bursts (README "What we guarantee").

use std::sync::Mutex;
use std::time::{Duration, Instant};

/// CoDel's interval: how long the queue must stand before it counts.
pub const INTERVAL: Duration = Duration::from_millis(100);

pub struct QueueDelay {
    target: Duration,
    hard: Option<Duration>,
    state: Mutex<State>,
}

struct State {
    interval_end: Instant,
    min_wait: Duration,
    standing: bool,
}

impl QueueDelay {
    /// `target`: `None` disables the detection (only `hard` applies).
    pub fn new(target: Option<Duration>, hard: Option<Duration>) -> Self {
        let state = State { interval_end: Instant::now() + INTERVAL, min_wait: Duration::MAX, standing: false };
        Self { target: target.unwrap_or(Duration::MAX), hard, state: Mutex::new(state) }
    }

    /// How long a request that starts waiting now may wait.
    pub fn limit(&self) -> Option<Duration> {
        let standing = self.state.lock().expect("no panic under the lock").standing;
        match (standing, self.hard) {
            (true, Some(h)) => Some(h.min(self.target)),
            (true, None) => Some(self.target),
            (false, h) => h,
        }
    }

    /// Records the wait of a request that got its slot at `now`.
    pub fn record(&self, wait: Duration, now: Instant) {
        let mut s = self.state.lock().expect("no panic under the lock");
        if now >= s.interval_end {
            s.standing = s.min_wait > self.target;
            s.min_wait = wait;
            s.interval_end = now + INTERVAL;
        } else {
            s.min_wait = s.min_wait.min(wait);
        }
    }

    pub fn is_standing(&self) -> bool {
        self.state.lock().expect("no panic under the lock").standing
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: Duration = Duration::from_millis(1);

    #[test]
    fn a_burst_that_drains_is_not_a_standing_queue() {
        let q = QueueDelay::new(Some(5 * MS), None);
        let t0 = Instant::now();
        // Within one interval: long waits, but one request went straight in.
        for (i, w) in [40, 30, 0, 20].into_iter().enumerate() {
            q.record(w * MS, t0 + (i as u32) * 10 * MS);
        }
        q.record(MS, t0 + INTERVAL + MS);
        assert!(!q.is_standing());
        assert_eq!(q.limit(), None, "no limit unless one is configured");
    }

    #[test]
    fn a_queue_that_stands_for_an_interval_cuts_waits_to_the_target_until_it_drains() {
        let q = QueueDelay::new(Some(5 * MS), Some(500 * MS));
        assert_eq!(q.limit(), Some(500 * MS));
        let t0 = Instant::now();
        for i in 0..10u32 {
            q.record((8 + i) * MS, t0 + i * 10 * MS);
        }
        q.record(9 * MS, t0 + INTERVAL + MS);
        assert!(q.is_standing());
        assert_eq!(q.limit(), Some(5 * MS));
        // The next interval sees a request served at once: healthy again.
        q.record(0 * MS, t0 + INTERVAL + 50 * MS);
        q.record(3 * MS, t0 + 2 * INTERVAL + 2 * MS);
        assert!(!q.is_standing());
        assert_eq!(q.limit(), Some(500 * MS));
    }

    #[test]
    fn without_a_target_only_the_hard_limit_applies() {
        let q = QueueDelay::new(None, Some(20 * MS));
        let t0 = Instant::now();
        for i in 0..30u32 {
            q.record(1000 * MS, t0 + i * 10 * MS);
        }
        assert!(!q.is_standing());
        assert_eq!(q.limit(), Some(20 * MS));
    }
}

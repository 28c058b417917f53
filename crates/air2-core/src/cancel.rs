//! Cancellation of a request's CPU work.
//!
//! A request's decode, validation and rasters run on the blocking pool,
//! where dropping the request's future (the client hung up, the deadline
//! passed) cannot reach them. The front holds a [`CancelOnDrop`] for the
//! life of the call; the work holds a [`Cancel`] and checks it between
//! stages and inside its long loops (the rasterizer's), so work nobody
//! waits for stops within a bounded amount of drawing.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

/// A flag the work polls; cheap to clone and to check.
#[derive(Clone, Debug, Default)]
pub struct Cancel(Arc<AtomicBool>);

impl Cancel {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn cancel(&self) {
        self.0.store(true, Ordering::Relaxed);
    }

    pub fn is_cancelled(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }

    /// A guard that cancels this flag when dropped.
    pub fn guard(&self) -> CancelOnDrop {
        CancelOnDrop(self.clone())
    }
}

/// Cancels its [`Cancel`] when dropped: held by the request's future, so
/// the flag goes up whenever that future goes away, finished or not.
#[derive(Debug)]
pub struct CancelOnDrop(Cancel);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.cancel();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dropping_the_guard_cancels_every_clone() {
        let c = Cancel::new();
        let seen_by_work = c.clone();
        let guard = c.guard();
        assert!(!seen_by_work.is_cancelled());
        drop(guard);
        assert!(seen_by_work.is_cancelled());
    }
}

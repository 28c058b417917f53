//! Two halves of one request's CPU work at once: [`join`] runs one closure
//! on a short-lived scoped thread and the other on the caller's, so a
//! request alone on the server draws its two base images on both cores
//! (`tensors`). Where no thread is to be had it runs both on the caller's
//! thread: the answer is the same, only later.
//!
//! A join is not free: on the 2-core VMs measured, an empty one took ~0.1
//! ms (thread start, and waking the idle second core), so only work of
//! several tenths of a millisecond a side gains. Splitting a real scene's
//! decoding (map on one side, tracks on the other, ~0.4 + 0.3 ms) measured
//! slower than decoding it on one thread, and overlays stay on one.
//!
//! Why not rayon: `rayon::join` from outside its pool, the pool idle, took
//! 52-62 µs in the median on the same machine against 39-83 µs for a
//! scoped thread, so it saves nothing here, and its pool is shared by the
//! whole process: the caller waits for a free pool thread, so one
//! request's drawing would queue behind every other's.

use std::sync::Mutex;

/// `(a(), b())`, `b` on a second thread where one can be started.
pub fn join<A, B, RA, RB>(a: A, b: B) -> (RA, RB)
where
    A: FnOnce() -> RA,
    B: FnOnce() -> RB + Send,
    RB: Send,
{
    // `b` for the helper or, if none starts, for this thread: whoever
    // takes it first runs it.
    let job = Mutex::new(Some(b));
    let take = || job.lock().unwrap_or_else(|e| e.into_inner()).take();
    std::thread::scope(|s| {
        let helper = std::thread::Builder::new().spawn_scoped(s, || take().map(|b| b()));
        let ra = a();
        let from_helper = match helper {
            Ok(h) => h.join().unwrap_or_else(|p| std::panic::resume_unwind(p)),
            Err(_) => None,
        };
        let rb = match from_helper {
            Some(rb) => rb,
            None => take().expect("b runs once: on the helper or here")(),
        };
        (ra, rb)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn both_run_once_each_and_in_parallel_where_they_can() {
        let here = std::thread::current().id();
        let (a, b) = join(|| (std::thread::current().id(), 1), || (std::thread::current().id(), 2));
        assert_eq!((a.1, b.1), (1, 2));
        assert_eq!(a.0, here, "a runs on the caller's thread");
        assert_ne!(b.0, here, "b runs on another");
        // Borrowed state is fine: the helper is scoped.
        let mut v = vec![0; 4];
        let (x, y) = v.split_at_mut(2);
        join(|| x.fill(1), || y.fill(2));
        assert_eq!(v, [1, 1, 2, 2]);
    }

    #[test]
    fn a_panic_in_the_helper_reaches_the_caller() {
        let r = std::panic::catch_unwind(|| join(|| 1, || -> i32 { panic!("boom") }));
        assert!(r.is_err());
    }
}

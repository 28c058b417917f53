//! Dynamic batching, as Triton's dynamic batcher does it: the rows (images)
//! of concurrent requests for one model are concatenated into one inference
//! call of up to `max_batch_size` images, waiting at most `max_batch_delay`
//! for others to join, on the batcher's own task.
//!
//! The batcher takes a batch's first job, then waits for a free session,
//! and only then adds the jobs that queued meanwhile, so batches grow
//! under load by themselves and an idle server adds no delay beyond
//! `max_batch_delay`. With batching off a batch is one request's rows. Work
//! whose client has gone (cancelled) or whose deadline has passed is dropped
//! before it reaches ONNX Runtime. A failed or panicking call fails only its
//! own batch.
//!
//! A model may have two kinds of sessions ([`Sessions`]): wide ones, whose
//! intra-op threads span every core, and narrow ones of one thread. A call
//! runs wide only while its request is the only one in the pipeline
//! ([`Occupancy`]): alone, a request's two calls finish sooner on every
//! core; with others in the pipeline, wide calls would fight over the same
//! cores (each thread of one call waits for the slowest), while one-thread
//! calls side by side, and next to other requests' rasters, keep every core
//! busy (docs/benchmarks.md, "Threads per call").

use std::panic::AssertUnwindSafe;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use tokio::sync::{mpsc, oneshot};

use crate::inference::{Backend, Outputs, Rows};

use super::telemetry;

/// Why a submitted job got no outputs.
#[derive(Debug, Clone, thiserror::Error)]
pub enum BatchError {
    #[error("deadline exceeded before inference")]
    DeadlineExceeded,
    #[error("inference failed: {0}")]
    Inference(String),
    #[error("the inference worker stopped")]
    Stopped,
}

struct Job {
    rows: Rows,
    deadline: Option<Instant>,
    enqueued: Instant,
    reply: oneshot::Sender<Result<Outputs, BatchError>>,
}

#[derive(Clone, Debug)]
pub struct BatchPolicy {
    /// Most rows in one call; 0 = no batching (one job per call).
    pub max_batch_size: usize,
    pub max_batch_delay: Duration,
}

/// Requests in the pipeline: counted by the pipeline, read by every
/// model's batcher to size each call.
#[derive(Debug, Default)]
pub struct Occupancy(AtomicUsize);

impl Occupancy {
    pub fn enter(&self) {
        self.0.fetch_add(1, Ordering::Relaxed);
    }

    pub fn leave(&self) {
        self.0.fetch_sub(1, Ordering::Relaxed);
    }

    /// At most one request in the pipeline: the caller's own.
    pub fn alone(&self) -> bool {
        self.0.load(Ordering::Relaxed) <= 1
    }
}

/// One model's sessions (see the module documentation).
pub struct Sessions {
    /// At least one; used while a request is alone, and always when there
    /// are no narrow ones.
    pub wide: Vec<Box<dyn Backend>>,
    /// One intra-op thread each; used while other requests are in the
    /// pipeline. Empty: every call is wide.
    pub narrow: Vec<Box<dyn Backend>>,
    pub occupancy: Arc<Occupancy>,
}

impl Sessions {
    /// Sessions of one kind only (tests, and `models.adaptive_width = false`).
    pub fn uniform(backends: Vec<Box<dyn Backend>>) -> Self {
        Self { wide: backends, narrow: Vec::new(), occupancy: Arc::default() }
    }
}

/// Submits rows of one model; cheap to clone.
#[derive(Clone)]
pub struct Batcher {
    tx: mpsc::UnboundedSender<Job>,
}

impl Batcher {
    /// Starts the batcher task of one model over its sessions. `model` labels
    /// its metrics.
    pub fn spawn(model: &'static str, sessions: Sessions, policy: BatchPolicy) -> Self {
        assert!(!sessions.wide.is_empty(), "a model has at least one wide session");
        // Unbounded because admission control (the request queue) already
        // bounds how many jobs can exist.
        let (tx, rx) = mpsc::unbounded_channel();
        tokio::spawn(run(model, sessions, policy, rx));
        Self { tx }
    }

    /// Queues `rows` now; the returned future yields exactly these rows'
    /// outputs. Dropping it withdraws the job (if not yet running).
    pub fn submit(
        &self,
        rows: Rows,
        deadline: Option<Instant>,
    ) -> impl std::future::Future<Output = Result<Outputs, BatchError>> + Send + 'static {
        let (reply, rx) = oneshot::channel();
        let sent = self.tx.send(Job { rows, deadline, enqueued: Instant::now(), reply }).is_ok();
        async move {
            if !sent {
                return Err(BatchError::Stopped);
            }
            rx.await.map_err(|_| BatchError::Stopped)?
        }
    }
}

/// The free sessions of one kind.
struct Pool {
    tx: mpsc::UnboundedSender<Box<dyn Backend>>,
    rx: mpsc::UnboundedReceiver<Box<dyn Backend>>,
    width: &'static str,
}

impl Pool {
    fn new(backends: Vec<Box<dyn Backend>>, width: &'static str) -> Self {
        let (tx, rx) = mpsc::unbounded_channel();
        for b in backends {
            let _ = tx.send(b);
        }
        Self { tx, rx, width }
    }
}

async fn run(model: &'static str, sessions: Sessions, policy: BatchPolicy, mut rx: mpsc::UnboundedReceiver<Job>) {
    let has_narrow = !sessions.narrow.is_empty();
    let mut wide = Pool::new(sessions.wide, "wide");
    let mut narrow = Pool::new(sessions.narrow, "narrow");
    let occupancy = sessions.occupancy;
    let mut carry: Option<Job> = None;
    loop {
        // The first job of the batch: one left over from the last round, or
        // wait for one.
        let first = match carry.take() {
            Some(j) => j,
            None => match rx.recv().await {
                Some(j) => j,
                None => return,
            },
        };
        // Then a session of the width the pipeline's occupancy asks for; the
        // jobs that queue meanwhile join this batch below.
        let pool = if has_narrow && !occupancy.alone() { &mut narrow } else { &mut wide };
        let Some(mut backend) = pool.rx.recv().await else { return };
        let (free_tx, width) = (pool.tx.clone(), pool.width);
        let mut jobs = vec![first];
        let mut n = jobs[0].rows.n;
        if policy.max_batch_size > 0 && policy.max_batch_delay.is_zero() {
            // Greedy: take what is already queued, never wait (a zero tokio
            // timeout would still wait for the timer's next 1 ms tick).
            while n < policy.max_batch_size {
                match rx.try_recv() {
                    Ok(j) if n + j.rows.n <= policy.max_batch_size => {
                        n += j.rows.n;
                        jobs.push(j);
                    }
                    Ok(j) => {
                        carry = Some(j);
                        break;
                    }
                    Err(_) => break,
                }
            }
        } else if policy.max_batch_size > 0 {
            let until = tokio::time::Instant::now() + policy.max_batch_delay;
            while n < policy.max_batch_size {
                match tokio::time::timeout_at(until, rx.recv()).await {
                    Ok(Some(j)) if n + j.rows.n <= policy.max_batch_size => {
                        n += j.rows.n;
                        jobs.push(j);
                    }
                    Ok(Some(j)) => {
                        carry = Some(j);
                        break;
                    }
                    Ok(None) | Err(_) => break,
                }
            }
        }
        // Drop what nobody waits for any more, before paying for it.
        let now = Instant::now();
        jobs.retain_mut(|j| {
            if j.reply.is_closed() {
                return false;
            }
            if j.deadline.is_some_and(|d| d <= now) {
                let (tx, _) = oneshot::channel();
                let _ = std::mem::replace(&mut j.reply, tx).send(Err(BatchError::DeadlineExceeded));
                return false;
            }
            true
        });
        if jobs.is_empty() {
            let _ = free_tx.send(backend);
            continue;
        }
        for j in &jobs {
            telemetry::observe_stage("batch_wait", j.enqueued.elapsed());
        }
        tokio::task::spawn_blocking(move || {
            let mut jobs = jobs;
            let mut rows = if jobs.len() == 1 { None } else { Some(concat(&jobs)) };
            let batch = rows.as_ref().unwrap_or(&jobs[0].rows);
            telemetry::observe_batch(model, batch.n, width);
            let started = Instant::now();
            let result = std::panic::catch_unwind(AssertUnwindSafe(|| backend.run(batch)))
                .unwrap_or_else(|_| Err(crate::inference::InferenceError::Run("ONNX Runtime call panicked".into())));
            telemetry::observe_stage("inference", started.elapsed());
            rows.take();
            let _ = free_tx.send(backend);
            match result {
                Ok(out) if jobs.len() == 1 => {
                    let _ = jobs.pop().expect("one job").reply.send(Ok(out));
                }
                Ok(out) => {
                    let mut start = 0;
                    for j in jobs {
                        let part = out.slice(start, j.rows.n);
                        start += j.rows.n;
                        let _ = j.reply.send(Ok(part));
                    }
                }
                Err(e) => {
                    tracing::error!(model, error = %e, "inference call failed; failing its batch");
                    let msg = e.to_string();
                    for j in jobs {
                        let _ = j.reply.send(Err(BatchError::Inference(msg.clone())));
                    }
                }
            }
        });
    }
}

fn concat(jobs: &[Job]) -> Rows {
    let mut rows = Rows::new(jobs[0].rows.height, jobs[0].rows.width);
    for j in jobs {
        rows.extend(&j.rows);
    }
    rows
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::inference::InferenceError;
    use air2_core::anchors::K;
    use air2_core::features::FEATURE_LEN;
    use std::sync::{Arc, Mutex};

    /// Echoes each row's first feature into its first logit; records batch
    /// sizes; fails on a row marked -1 and panics on one marked -2.
    struct Fake {
        calls: Arc<Mutex<Vec<usize>>>,
        delay: Duration,
    }

    impl Backend for Fake {
        fn run(&mut self, rows: &Rows) -> Result<Outputs, InferenceError> {
            self.calls.lock().unwrap().push(rows.n);
            std::thread::sleep(self.delay);
            let marks: Vec<f32> = (0..rows.n).map(|r| rows.features[r * FEATURE_LEN]).collect();
            if marks.contains(&-2.0) {
                panic!("fake backend panics");
            }
            if marks.contains(&-1.0) {
                return Err(InferenceError::Run("fake failure".into()));
            }
            let mut logits = vec![0.0; rows.n * K];
            for (r, m) in marks.iter().enumerate() {
                logits[r * K] = *m;
            }
            Ok(Outputs { n: rows.n, logits, trajectories: vec![0.0; rows.n * K * 160], joint_logits: vec![] })
        }
    }

    fn rows(marks: &[f32]) -> Rows {
        let mut r = Rows::new(1, 1);
        r.n = marks.len();
        r.image = vec![0.0; 3 * r.n];
        r.features = marks.iter().flat_map(|&m| std::iter::once(m).chain([0.0; FEATURE_LEN - 1])).collect();
        r.agent_type = vec![0.0; 3 * r.n];
        r
    }

    fn batcher(max: usize, delay: Duration) -> (Batcher, Arc<Mutex<Vec<usize>>>) {
        batcher_with_work(max, delay, Duration::from_millis(20))
    }

    /// A batcher whose fake session takes `work` per call.
    fn batcher_with_work(max: usize, delay: Duration, work: Duration) -> (Batcher, Arc<Mutex<Vec<usize>>>) {
        let calls = Arc::new(Mutex::new(Vec::new()));
        let fake = Fake { calls: calls.clone(), delay: work };
        let b = Batcher::spawn(
            "test",
            Sessions::uniform(vec![Box::new(fake)]),
            BatchPolicy { max_batch_size: max, max_batch_delay: delay },
        );
        (b, calls)
    }

    fn firsts(o: &Outputs) -> Vec<f32> {
        (0..o.n).map(|r| o.row_logits(r)[0]).collect()
    }

    #[tokio::test]
    async fn concurrent_jobs_share_a_call_and_get_their_own_rows_back() {
        // The first job runs alone (nobody joined within 1 ms); the three
        // queued while it runs (300 ms) form the next batch. The 50 ms gap
        // leaves room for a loaded machine's late timers.
        let (b, calls) = batcher_with_work(8, Duration::from_millis(1), Duration::from_millis(300));
        let first = b.submit(rows(&[1.0, 2.0]), None);
        tokio::time::sleep(Duration::from_millis(50)).await;
        let pending: Vec<_> = (0..3).map(|i| b.submit(rows(&[10.0 + i as f32, 20.0 + i as f32]), None)).collect();
        assert_eq!(firsts(&first.await.unwrap()), [1.0, 2.0]);
        for (i, p) in pending.into_iter().enumerate() {
            assert_eq!(firsts(&p.await.unwrap()), [10.0 + i as f32, 20.0 + i as f32]);
        }
        assert_eq!(*calls.lock().unwrap(), [2, 6]);
    }

    #[tokio::test]
    async fn greedy_batching_takes_what_queued_while_the_session_was_busy() {
        let (b, calls) = batcher(8, Duration::ZERO);
        let first = b.submit(rows(&[1.0, 2.0]), None);
        tokio::time::sleep(Duration::from_millis(5)).await;
        let pending: Vec<_> = (0..3).map(|i| b.submit(rows(&[10.0 + i as f32, 0.0]), None)).collect();
        first.await.unwrap();
        for (i, p) in pending.into_iter().enumerate() {
            assert_eq!(firsts(&p.await.unwrap())[0], 10.0 + i as f32);
        }
        assert_eq!(*calls.lock().unwrap(), [2, 6], "no wait for the first, one batch for the queued");
    }

    #[tokio::test]
    async fn batches_stop_at_max_batch_size_and_off_means_one_job_per_call() {
        let (b, calls) = batcher(4, Duration::from_millis(50));
        let p: Vec<_> = (0..3).map(|i| b.submit(rows(&[i as f32, 0.5]), None)).collect();
        for (i, f) in p.into_iter().enumerate() {
            assert_eq!(firsts(&f.await.unwrap())[0], i as f32);
        }
        assert!(calls.lock().unwrap().iter().all(|&n| n <= 4), "{:?}", calls.lock().unwrap());
        let (off, calls) = batcher(0, Duration::ZERO);
        let p: Vec<_> = (0..3).map(|i| off.submit(rows(&[i as f32, 0.5]), None)).collect();
        for f in p {
            f.await.unwrap();
        }
        assert_eq!(*calls.lock().unwrap(), [2, 2, 2]);
    }

    #[tokio::test]
    async fn expired_and_abandoned_work_never_reaches_the_backend() {
        let (b, calls) = batcher(8, Duration::from_millis(1));
        let busy = b.submit(rows(&[1.0, 1.0]), None);
        tokio::time::sleep(Duration::from_millis(5)).await;
        let expired = b.submit(rows(&[7.0, 7.0]), Some(Instant::now() + Duration::from_millis(5)));
        drop(b.submit(rows(&[8.0, 8.0]), None)); // the client went away
        busy.await.unwrap();
        assert!(matches!(expired.await, Err(BatchError::DeadlineExceeded)));
        b.submit(rows(&[3.0, 3.0]), None).await.unwrap();
        assert_eq!(*calls.lock().unwrap(), [2, 2], "only the live jobs ran");
    }

    /// Records which session (by name) ran each call.
    struct Named(&'static str, Arc<Mutex<Vec<&'static str>>>);

    impl Backend for Named {
        fn run(&mut self, rows: &Rows) -> Result<Outputs, InferenceError> {
            self.1.lock().unwrap().push(self.0);
            Ok(Outputs {
                n: rows.n,
                logits: vec![0.0; rows.n * K],
                trajectories: vec![0.0; rows.n * K * 160],
                joint_logits: vec![],
            })
        }
    }

    #[tokio::test]
    async fn a_call_is_wide_while_its_request_is_alone_and_narrow_beside_others() {
        let used = Arc::new(Mutex::new(Vec::new()));
        let occupancy = Arc::new(Occupancy::default());
        let sessions = Sessions {
            wide: vec![Box::new(Named("wide", used.clone()))],
            narrow: vec![Box::new(Named("narrow", used.clone())), Box::new(Named("narrow", used.clone()))],
            occupancy: occupancy.clone(),
        };
        let b = Batcher::spawn("test", sessions, BatchPolicy { max_batch_size: 0, max_batch_delay: Duration::ZERO });
        occupancy.enter();
        b.submit(rows(&[1.0, 1.0]), None).await.unwrap();
        occupancy.enter();
        b.submit(rows(&[1.0, 1.0]), None).await.unwrap();
        occupancy.leave();
        b.submit(rows(&[1.0, 1.0]), None).await.unwrap();
        assert_eq!(*used.lock().unwrap(), ["wide", "narrow", "wide"]);
        // Without narrow sessions every call is wide.
        let used = Arc::new(Mutex::new(Vec::new()));
        let b = Batcher::spawn(
            "test",
            Sessions { occupancy: occupancy.clone(), ..Sessions::uniform(vec![Box::new(Named("wide", used.clone()))]) },
            BatchPolicy { max_batch_size: 0, max_batch_delay: Duration::ZERO },
        );
        occupancy.enter();
        b.submit(rows(&[1.0, 1.0]), None).await.unwrap();
        assert_eq!(*used.lock().unwrap(), ["wide"]);
    }

    #[tokio::test]
    async fn a_failing_or_panicking_call_fails_only_its_batch() {
        let (b, _) = batcher(0, Duration::ZERO);
        for mark in [-1.0, -2.0] {
            let e = b.submit(rows(&[mark, 0.0]), None).await.unwrap_err();
            assert!(matches!(e, BatchError::Inference(_)), "{e:?}");
            assert_eq!(firsts(&b.submit(rows(&[5.0, 6.0]), None).await.unwrap()), [5.0, 6.0]);
        }
    }
}

//! Dynamic batching, as Triton's dynamic batcher does it: the rows (images)
//! of concurrent requests for one model are concatenated into one inference
//! call of up to `max_batch_size` images, waiting at most `max_batch_delay`
//! for others to join, on the batcher's own task.
//!
//! The batcher waits for a free session first and only then forms a batch,
//! so batches grow under load by themselves and an idle server adds no
//! delay beyond `max_batch_delay`. With batching off a batch is one
//! request's rows. Work whose client has gone (cancelled) or whose deadline
//! has passed is dropped before it reaches ONNX Runtime. A failed or
//! panicking call fails only its own batch.

use std::panic::AssertUnwindSafe;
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

/// Submits rows of one model; cheap to clone.
#[derive(Clone)]
pub struct Batcher {
    tx: mpsc::UnboundedSender<Job>,
}

impl Batcher {
    /// Starts the batcher task of one model over its sessions. `model` labels
    /// its metrics.
    pub fn spawn(model: &'static str, backends: Vec<Box<dyn Backend>>, policy: BatchPolicy) -> Self {
        // Unbounded because admission control (the request queue) already
        // bounds how many jobs can exist.
        let (tx, rx) = mpsc::unbounded_channel();
        tokio::spawn(run(model, backends, policy, rx));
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

async fn run(
    model: &'static str,
    backends: Vec<Box<dyn Backend>>,
    policy: BatchPolicy,
    mut rx: mpsc::UnboundedReceiver<Job>,
) {
    let (free_tx, mut free_rx) = mpsc::unbounded_channel::<Box<dyn Backend>>();
    for b in backends {
        let _ = free_tx.send(b);
    }
    let mut carry: Option<Job> = None;
    loop {
        let Some(mut backend) = free_rx.recv().await else { return };
        // The first job of the batch: one left over from the last round, or
        // wait for one.
        let first = match carry.take() {
            Some(j) => j,
            None => match rx.recv().await {
                Some(j) => j,
                None => return,
            },
        };
        let mut jobs = vec![first];
        let mut n = jobs[0].rows.n;
        if policy.max_batch_size > 0 {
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
        let free_tx = free_tx.clone();
        tokio::task::spawn_blocking(move || {
            let mut jobs = jobs;
            let mut rows = if jobs.len() == 1 { None } else { Some(concat(&jobs)) };
            let batch = rows.as_ref().unwrap_or(&jobs[0].rows);
            telemetry::observe_batch(model, batch.n);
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

//! The core of the service: one request in, one response out, through the
//! stages of docs/method.md §8 (the service side: ARCHITECTURE.md). Admission control first (a bounded queue in front of
//! a bounded number of requests in the pipeline; beyond it
//! RESOURCE_EXHAUSTED at once), then decoding, validation and
//! rasterization on a bounded pool of blocking threads, then the models'
//! batchers, then decoding to the API's messages.
//!
//! In re-rasterized mode a pair takes two trips through inference: AIR for
//! both agents (their top-1 futures), then AIR² on the base images with the
//! partner's future drawn on. In green mode one AIR² trip. An ensemble sends
//! the same rows to every member and averages (`JointSpec::decode`).
//! Dropping the request's future (client cancelled, deadline passed)
//! withdraws its queued work and raises its [`Cancel`] flag, which the
//! work on the blocking pool checks between stages and inside the
//! rasterizer's loops. The pipeline slot and the raster permit move into
//! that work and are released when it ends, not when the client leaves, so
//! abandoned requests can never run more work at once than admitted ones.
//!
//! A request arrives still encoded: it is counted in its wire form
//! (`scene::wire`) and decoded after admission on the blocking pool, so no
//! request allocates beyond the limits, and none before it is admitted.

use std::sync::Arc;
use std::time::Instant;

use tokio::sync::Semaphore;

use air2_core::cancel::Cancel;
use air2_core::prepare::{
    PrepareError, PreparedInteraction, PreparedMotion, prepare_interaction, prepare_motion, rerasterize,
};
use air2_core::raster::{DrawBudget, RasterError};

use crate::inference::{AirSpec, InferenceError, JointPrediction, JointSpec, Marginal, Outputs};
use crate::proto::air2::v1 as api;
use air2_core::contract::{ModelKind, ModelMetadata, RasterMode};
use air2_core::scene::{AgentType, Limits, Scene, SceneError};

use super::admission::{QueueWait, Rule};
use super::batcher::{BatchError, Batcher, Occupancy};
use super::codec::Encoded;
use super::telemetry;

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error(transparent)]
    Invalid(#[from] SceneError),
    #[error("{field}: {reason}")]
    InvalidField { field: &'static str, reason: String },
    #[error("overloaded: {0} requests queued; retry with backoff")]
    Overloaded(usize),
    #[error("overloaded: no pipeline slot after {0} ms in a standing queue; retry with backoff")]
    QueueTimeout(u64),
    #[error("deadline exceeded")]
    DeadlineExceeded,
    #[error("request does not decode: {0}")]
    Decode(String),
    /// Nobody waits for the answer any more (the client went away).
    #[error("cancelled")]
    Cancelled,
    #[error("{0}")]
    Internal(String),
}

impl From<BatchError> for PipelineError {
    fn from(e: BatchError) -> Self {
        match e {
            BatchError::DeadlineExceeded => PipelineError::DeadlineExceeded,
            other => PipelineError::Internal(other.to_string()),
        }
    }
}

impl From<InferenceError> for PipelineError {
    fn from(e: InferenceError) -> Self {
        match e {
            // Resolved pairs are predictable; this guards a future caller.
            InferenceError::NotPredicted(id) => {
                PipelineError::InvalidField { field: "agent_ids", reason: format!("agent {id} cannot be predicted") }
            }
            InferenceError::Raster(RasterError::Cancelled) => PipelineError::Cancelled,
            // The request's map (or agents) would cost more drawing than an
            // image may: the client's to fix, not a server fault.
            InferenceError::Raster(e @ RasterError::TooMuchToDraw { .. }) => {
                PipelineError::InvalidField { field: "scene.map_features", reason: e.to_string() }
            }
            other => PipelineError::Internal(other.to_string()),
        }
    }
}

impl From<PrepareError> for PipelineError {
    fn from(e: PrepareError) -> Self {
        match e {
            PrepareError::Invalid(e) => PipelineError::Invalid(e),
            PrepareError::InvalidField { field, reason } => PipelineError::InvalidField { field, reason },
            PrepareError::Decode(e) => PipelineError::Decode(e),
            PrepareError::Cancelled => PipelineError::Cancelled,
            PrepareError::Inference(e) => e.into(),
        }
    }
}

/// Request limits of the pipeline (from `server.*` config).
#[derive(Clone, Debug)]
pub struct PipelineLimits {
    pub scene: Limits,
    pub max_concurrent: usize,
    pub max_queued: usize,
    /// Longest wait for a pipeline slot; `None`: as long as it takes.
    pub max_queue_wait: Option<std::time::Duration>,
    /// Wait after which a request in a standing queue is shed
    /// (`admission`); `None` disables the rule.
    pub queue_target: Option<std::time::Duration>,
    /// How long the queue stands (or stays short) before shedding starts
    /// (or stops).
    pub queue_standing: std::time::Duration,
    /// A queue of more waiters than this is deep: only a deep queue starts
    /// shedding (values below `max_concurrent` mean `max_concurrent`).
    pub queue_shed_depth: usize,
    pub raster_workers: usize,
    /// Images per inference call a motion request is cut into.
    pub motion_chunk: usize,
    pub max_motion_agents: usize,
    /// Pixels one image may draw (`raster::DrawBudget`).
    pub max_drawn_pixels: u64,
}

/// One loaded model with its batcher.
pub struct Served<S> {
    pub spec: Arc<S>,
    pub batcher: Batcher,
}

pub struct Pipeline {
    air: Served<AirSpec>,
    /// One or more AIR² models (an ensemble), sharing raster and anchors.
    joint: Vec<Served<JointSpec>>,
    limits: PipelineLimits,
    /// Admitted requests (running + queued).
    admitted: Arc<Semaphore>,
    /// Requests in the pipeline.
    running: Arc<Semaphore>,
    raster: Arc<Semaphore>,
    queue_wait: QueueWait,
    /// The requests holding slots, as the batchers read them.
    occupancy: Arc<Occupancy>,
}

/// Holds a request's place in the pipeline; released on drop.
struct Slot {
    _admitted: tokio::sync::OwnedSemaphorePermit,
    _running: tokio::sync::OwnedSemaphorePermit,
    occupancy: Arc<Occupancy>,
}

impl Drop for Slot {
    fn drop(&mut self) {
        self.occupancy.leave();
        metrics::gauge!("air2_in_flight_requests").decrement(1.0);
    }
}

/// One request waiting for a pipeline slot, on `air2_queued_requests`.
struct Queued;

impl Queued {
    fn enter() -> Self {
        metrics::gauge!("air2_queued_requests").increment(1.0);
        Queued
    }
}

impl Drop for Queued {
    fn drop(&mut self) {
        metrics::gauge!("air2_queued_requests").decrement(1.0);
    }
}

impl Pipeline {
    /// `occupancy` is the one the models' batchers were given (`Sessions`).
    pub fn new(
        air: Served<AirSpec>,
        joint: Vec<Served<JointSpec>>,
        limits: PipelineLimits,
        occupancy: Arc<Occupancy>,
    ) -> Self {
        assert!(!joint.is_empty(), "the server loads at least one AIR² model");
        Self {
            admitted: Arc::new(Semaphore::new(limits.max_concurrent + limits.max_queued)),
            running: Arc::new(Semaphore::new(limits.max_concurrent)),
            raster: Arc::new(Semaphore::new(limits.raster_workers.max(1))),
            queue_wait: QueueWait::new(
                limits.queue_target,
                limits.max_queue_wait,
                Rule {
                    concurrency: limits.max_concurrent,
                    deep_above: limits.queue_shed_depth,
                    span: limits.queue_standing,
                },
            ),
            air,
            joint,
            limits,
            occupancy,
        }
    }

    /// Requests holding an admission slot (queued or running), including
    /// work on the blocking pool whose client has already gone: it keeps
    /// its slot until it stops.
    pub fn admitted(&self) -> usize {
        (self.limits.max_concurrent + self.limits.max_queued).saturating_sub(self.admitted.available_permits())
    }

    /// Every model's metadata: AIR first, then each AIR² member.
    pub fn models(&self) -> Vec<&ModelMetadata> {
        std::iter::once(&self.air.spec.metadata).chain(self.joint.iter().map(|j| &j.spec.metadata)).collect()
    }

    async fn admit(&self) -> Result<Arc<Slot>, PipelineError> {
        let admitted =
            self.admitted.clone().try_acquire_owned().map_err(|_| PipelineError::Overloaded(self.limits.max_queued))?;
        let started = Instant::now();
        // A guard, not a decrement after the wait: a request dropped while
        // it waits (deadline, hang-up) must leave the queue too.
        let queued = Queued::enter();
        let running = self.queue_wait.wait(self.running.clone().acquire_owned()).await;
        drop(queued);
        let running = running
            .map_err(|waited| PipelineError::QueueTimeout(waited.as_millis() as u64))?
            .map_err(|_| PipelineError::Internal("pipeline closed".into()))?;
        telemetry::observe_stage("admission", started.elapsed());
        metrics::gauge!("air2_in_flight_requests").increment(1.0);
        self.occupancy.enter();
        Ok(Arc::new(Slot { _admitted: admitted, _running: running, occupancy: self.occupancy.clone() }))
    }

    /// Runs `f` on the blocking pool, at most `raster_workers` at once. The
    /// raster permit and the request's `slot` move into the task: they are
    /// released when the work ends, even if the request was dropped before.
    async fn blocking<T: Send + 'static>(
        &self,
        stage: &'static str,
        slot: &Arc<Slot>,
        cancel: &Cancel,
        f: impl FnOnce() -> Result<T, PipelineError> + Send + 'static,
    ) -> Result<T, PipelineError> {
        let permit =
            self.raster.clone().acquire_owned().await.map_err(|_| PipelineError::Internal("pipeline closed".into()))?;
        let (slot, cancel) = (slot.clone(), cancel.clone());
        let joined = tokio::task::spawn_blocking(move || {
            let _held = (permit, slot);
            if cancel.is_cancelled() {
                return Err(PipelineError::Cancelled);
            }
            let t = Instant::now();
            let r = f();
            telemetry::observe_stage(stage, t.elapsed());
            r
        })
        .await;
        joined.unwrap_or_else(|e| {
            tracing::error!(error = %e, "a pipeline task panicked");
            Err(PipelineError::Internal(format!("{stage} failed unexpectedly")))
        })
    }

    fn budget(&self, cancel: &Cancel) -> DrawBudget {
        DrawBudget::new(self.limits.max_drawn_pixels, Some(cancel.clone()))
    }

    pub async fn interaction(
        &self,
        req: Encoded<api::PredictInteractionRequest>,
        deadline: Option<Instant>,
    ) -> Result<api::PredictInteractionResponse, PipelineError> {
        let cancel = Cancel::new();
        let _cancel_on_drop = cancel.guard();
        let slot = self.admit().await?;

        let (scene_limits, air, joint) = (self.limits.scene.clone(), self.air.spec.clone(), self.joint[0].spec.clone());
        let rerasterized = joint.raster_mode() == RasterMode::Rerasterized;
        let budget = self.budget(&cancel);
        let prepared = self
            .blocking("prepare", &slot, &cancel, move || {
                Ok(prepare_interaction(req.bytes(), &air, &joint, &scene_limits, &budget)?)
            })
            .await?;
        let PreparedInteraction { scene, pair, num_modes, include_marginals, rows, bases } = prepared;
        let scene = Arc::new(scene);

        let joint_rows = if rerasterized {
            let out = self.air.batcher.submit(rows, deadline).await?;
            let (air, joint, scene) = (self.air.spec.clone(), self.joint[0].spec.clone(), scene.clone());
            let budget = self.budget(&cancel);
            self.blocking("rerasterize", &slot, &cancel, move || {
                Ok(rerasterize(&air, &joint, &scene, pair, bases, &out, &budget)?)
            })
            .await?
        } else {
            rows
        };

        // Every member gets the rows before any is awaited, so an ensemble's
        // calls run in parallel.
        let last = self.joint.len() - 1;
        let mut pending = Vec::with_capacity(self.joint.len());
        let mut joint_rows = Some(joint_rows);
        for (i, member) in self.joint.iter().enumerate() {
            let rows = if i == last { joint_rows.take().expect("rows") } else { joint_rows.clone().expect("rows") };
            pending.push(member.batcher.submit(rows, deadline));
        }
        let mut outs: Vec<Outputs> = Vec::with_capacity(pending.len());
        for p in pending {
            outs.push(p.await?);
        }

        // Joint decoding (with its collision checks) is CPU work: off the
        // async threads like the rest.
        let joint = self.joint[0].spec.clone();
        self.blocking("postprocess", &slot, &cancel, move || {
            let prediction = joint.decode(&scene, pair, &outs, num_modes);
            let ids = pair.map(|a| scene.agents[a].id);
            let mut response = interaction_response(&joint.metadata, ids, &prediction, include_marginals);
            response.implausible_states_ignored = count_implausible(&scene);
            Ok(response)
        })
        .await
    }

    pub async fn motion(
        &self,
        req: Encoded<api::PredictMotionRequest>,
        deadline: Option<Instant>,
    ) -> Result<api::PredictMotionResponse, PipelineError> {
        let cancel = Cancel::new();
        let _cancel_on_drop = cancel.guard();
        let slot = self.admit().await?;
        let (scene_limits, air, max_agents) =
            (self.limits.scene.clone(), self.air.spec.clone(), self.limits.max_motion_agents);
        let chunk = self.limits.motion_chunk.max(1);
        let budget = self.budget(&cancel);
        let prepared = self
            .blocking("prepare", &slot, &cancel, move || {
                Ok(prepare_motion(req.bytes(), &air, &scene_limits, max_agents, chunk, &budget)?)
            })
            .await?;
        let PreparedMotion { scene, targets, chunks, max_modes } = prepared;
        let pending: Vec<_> = chunks.into_iter().map(|rows| self.air.batcher.submit(rows, deadline)).collect();
        let mut outs = Vec::with_capacity(pending.len());
        for p in pending {
            outs.push(p.await?);
        }
        let air = self.air.spec.clone();
        self.blocking("postprocess", &slot, &cancel, move || {
            let mut marginals: Vec<Marginal> = Vec::with_capacity(targets.len());
            for (out, agents) in outs.iter().zip(targets.chunks(chunk)) {
                marginals.extend(air.decode(&scene, agents, out));
            }
            let agents = targets
                .iter()
                .zip(&marginals)
                .map(|(&a, m)| agent_prediction(scene.agents[a].id, m, max_modes))
                .collect();
            Ok(api::PredictMotionResponse {
                agents,
                model: Some(model_ref(&air.metadata)),
                implausible_states_ignored: count_implausible(&scene),
            })
        })
        .await
    }

    pub fn model_info(&self) -> api::GetModelInfoResponse {
        api::GetModelInfoResponse { models: self.models().into_iter().map(model_info).collect() }
    }
}

/// The scene's physically impossible states (treated as invalid), for the
/// response and `air2_implausible_states_total`.
fn count_implausible(scene: &Scene) -> u32 {
    let n = scene.implausible_count();
    if n > 0 {
        metrics::counter!("air2_implausible_states_total").increment(n as u64);
    }
    u32::try_from(n).unwrap_or(u32::MAX)
}

fn model_ref(m: &ModelMetadata) -> api::ModelRef {
    api::ModelRef { name: m.name.clone(), version: m.version.clone() }
}

fn trajectory(points: &[[f64; 2]]) -> api::Trajectory {
    api::Trajectory { points: points.iter().map(|&[x, y]| api::Point2 { x, y }).collect() }
}

fn agent_prediction(id: i64, m: &Marginal, max_modes: usize) -> api::AgentPrediction {
    api::AgentPrediction {
        agent_id: id,
        modes: m
            .probabilities
            .iter()
            .zip(&m.trajectories)
            .take(max_modes)
            .map(|(&p, t)| api::MarginalMode { confidence: p, trajectory: Some(trajectory(t)) })
            .collect(),
    }
}

fn interaction_response(
    meta: &ModelMetadata,
    ids: [i64; 2],
    p: &JointPrediction,
    include_marginals: bool,
) -> api::PredictInteractionResponse {
    api::PredictInteractionResponse {
        agent_ids: ids.to_vec(),
        modes: p
            .modes
            .iter()
            .map(|m| api::JointMode {
                confidence: m.confidence,
                trajectories: m.trajectories.iter().map(|t| trajectory(t)).collect(),
            })
            .collect(),
        marginals: if include_marginals {
            ids.iter().zip(&p.marginals).map(|(&id, m)| agent_prediction(id, m, usize::MAX)).collect()
        } else {
            Vec::new()
        },
        model: Some(model_ref(meta)),
        implausible_states_ignored: 0,
    }
}

pub fn model_info(m: &ModelMetadata) -> api::ModelInfo {
    let kind = match m.kind {
        ModelKind::Air => api::ModelKind::Air,
        ModelKind::Air2 => api::ModelKind::Air2,
    };
    let raster_mode = match m.raster_mode {
        None => api::RasterMode::Unspecified,
        Some(RasterMode::Green) => api::RasterMode::Green,
        Some(RasterMode::Rerasterized) => api::RasterMode::Rerasterized,
    };
    let anchors = AgentType::PREDICTED
        .iter()
        .map(|&t| api::AnchorCount { agent_type: t.code(), count: m.anchors.get(t).map_or(0, |a| a.count()) as u32 })
        .collect();
    api::ModelInfo {
        model: Some(model_ref(m)),
        kind: kind as i32,
        contract_version: m.contract_version,
        raster_mode: raster_mode as i32,
        raster: Some(api::RasterGeometry {
            width: m.raster.width,
            height: m.raster.height,
            pixels_per_metre: m.raster.pixels_per_metre,
            agent_column: m.raster.agent_column,
            agent_row: m.raster.agent_row,
        }),
        anchors,
        metadata_json: m.to_json(),
    }
}

//! A request's CPU stage, before any model runs: its wire bytes counted
//! against the limits (`scene::wire`), decoded, validated into a
//! [`Scene`], its pair or targets resolved and its images drawn into
//! [`Rows`]. Pure and synchronous, so the server's pipeline runs it on its
//! blocking pool and the fuzz targets (`fuzz/`) drive exactly what the
//! server runs. Every refusal names the request field at fault.

use prost::Message;
use prost::bytes::Bytes;

use crate::anchors::K;
use crate::cancel::Cancel;
use crate::contract::RasterMode;
use crate::proto::air2::v1 as api;
use crate::raster::{DrawBudget, Raster};
use crate::scene::{Limits, Scene, SceneError};
use crate::tensors::{AirSpec, InferenceError, JointSpec, Outputs, Rows};

/// Largest `options.num_modes`.
pub const MAX_JOINT_MODES: u32 = 64;
/// Joint modes when the request says 0.
pub const DEFAULT_JOINT_MODES: u32 = 6;

/// Why a request was refused (or stopped) before inference.
#[derive(Debug, thiserror::Error)]
pub enum PrepareError {
    #[error(transparent)]
    Invalid(#[from] SceneError),
    #[error("{field}: {reason}")]
    InvalidField { field: &'static str, reason: String },
    #[error("request does not decode: {0}")]
    Decode(String),
    /// Nobody waits for the answer any more (the client went away).
    #[error("cancelled")]
    Cancelled,
    /// Drawing or building the rows failed (the caller decides whose fault).
    #[error(transparent)]
    Inference(#[from] InferenceError),
}

/// The CPU stage of an interaction request, before any model runs.
pub struct PreparedInteraction {
    pub scene: Scene,
    pub pair: [usize; 2],
    pub num_modes: usize,
    pub include_marginals: bool,
    /// AIR rows of both agents (re-rasterized mode) or the AIR² rows (green).
    pub rows: Rows,
    /// Both agents' base images (re-rasterized mode), else empty.
    pub bases: Vec<Raster>,
}

/// Counts (`scene::wire`) and decodes a request's bytes. Decoding from
/// `Bytes` leaves a WOMD scenario inside as a slice of them, not a copy.
fn decode<M: Message + Default>(bytes: &Bytes, limits: &Limits) -> Result<M, PrepareError> {
    crate::scene::wire::check_request(bytes, limits)?;
    M::decode(bytes.clone()).map_err(|e| PrepareError::Decode(e.to_string()))
}

fn check_cancel(budget: &DrawBudget) -> Result<(), PrepareError> {
    if budget.cancel.as_ref().is_some_and(Cancel::is_cancelled) { Err(PrepareError::Cancelled) } else { Ok(()) }
}

/// Counts, decodes, validates and rasterizes an interaction request (its
/// wire bytes): everything a client's bytes reach before inference. Pure
/// and synchronous, so the fuzz targets (`fuzz/`) drive exactly what the
/// server runs.
pub fn prepare_interaction(
    bytes: &Bytes,
    air: &AirSpec,
    joint: &JointSpec,
    limits: &Limits,
    budget: &DrawBudget,
) -> Result<PreparedInteraction, PrepareError> {
    let req: api::PredictInteractionRequest = decode(bytes, limits)?;
    let num_modes = match req.options.as_ref().map_or(0, |o| o.num_modes) {
        0 => DEFAULT_JOINT_MODES,
        n if n > MAX_JOINT_MODES => {
            return Err(PrepareError::InvalidField {
                field: "options.num_modes",
                reason: format!("must be at most {MAX_JOINT_MODES}, got {n}"),
            });
        }
        n => n,
    } as usize;
    let include_marginals = req.options.as_ref().is_some_and(|o| o.include_marginals);
    let scene = Scene::from_input(req.scene.as_ref(), limits, "scene")?;
    check_cancel(budget)?;
    let pair = if req.agent_ids.is_empty() && !scene.objects_of_interest.is_empty() {
        scene.resolve_pair(&scene.objects_of_interest, "scene.womd_scenario.objects_of_interest")?
    } else {
        scene.resolve_pair(&req.agent_ids, "agent_ids")?
    };
    let (rows, bases) = if joint.raster_mode() == RasterMode::Rerasterized {
        air.rows_within(&scene, &pair, budget)?
    } else {
        (joint.rows_within(&scene, pair, None, budget)?, Vec::new())
    };
    Ok(PreparedInteraction { scene, pair, num_modes, include_marginals, rows, bases })
}

/// The AIR² rows of a re-rasterized pair: each agent's base image with the
/// partner's top-1 AIR future (from `air_out`) drawn on, in place.
pub fn rerasterize(
    air: &AirSpec,
    joint: &JointSpec,
    scene: &Scene,
    pair: [usize; 2],
    bases: Vec<Raster>,
    air_out: &Outputs,
    budget: &DrawBudget,
) -> Result<Rows, PrepareError> {
    check_cancel(budget)?;
    let m = air.decode(scene, &pair, air_out);
    let futures = [&m[0].trajectories[0][..], &m[1].trajectories[0][..]];
    Ok(joint.rows_within(scene, pair, Some((bases, futures)), budget)?)
}

/// A motion request made ready for inference.
pub struct PreparedMotion {
    pub scene: Scene,
    pub targets: Vec<usize>,
    /// AIR rows of the targets in chunks of `chunk` images.
    pub chunks: Vec<Rows>,
    pub max_modes: usize,
}

/// Counts, decodes, validates and rasterizes a motion request (its wire
/// bytes): the scene, the agents to predict and their AIR rows in chunks of
/// `chunk` images.
pub fn prepare_motion(
    bytes: &Bytes,
    air: &AirSpec,
    limits: &Limits,
    max_agents: usize,
    chunk: usize,
    budget: &DrawBudget,
) -> Result<PreparedMotion, PrepareError> {
    let req: api::PredictMotionRequest = decode(bytes, limits)?;
    if req.max_modes as usize > K {
        return Err(PrepareError::InvalidField {
            field: "max_modes",
            reason: format!("must be at most {K}, got {}", req.max_modes),
        });
    }
    if req.agent_ids.len() > max_agents {
        return Err(PrepareError::InvalidField {
            field: "agent_ids",
            reason: format!("at most {max_agents} agents per request, got {}", req.agent_ids.len()),
        });
    }
    let max_modes = if req.max_modes == 0 { K } else { req.max_modes as usize };
    let scene = Scene::from_input(req.scene.as_ref(), limits, "scene")?;
    check_cancel(budget)?;
    let targets = if req.agent_ids.is_empty() && !scene.tracks_to_predict.is_empty() {
        scene.resolve_targets(&scene.tracks_to_predict, "scene.womd_scenario.tracks_to_predict")?
    } else if req.agent_ids.is_empty() {
        return Err(PrepareError::InvalidField {
            field: "agent_ids",
            reason: "must name at least one agent (or send a WOMD scenario with tracks_to_predict)".into(),
        });
    } else {
        scene.resolve_targets(&req.agent_ids, "agent_ids")?
    };
    if targets.len() > max_agents {
        return Err(PrepareError::InvalidField {
            field: "scene.womd_scenario.tracks_to_predict",
            reason: format!("at most {max_agents} agents per request, got {}", targets.len()),
        });
    }
    let mut chunks = Vec::new();
    for c in targets.chunks(chunk.max(1)) {
        chunks.push(air.rows_within(&scene, c, budget)?.0);
    }
    Ok(PreparedMotion { scene, targets, chunks, max_modes })
}

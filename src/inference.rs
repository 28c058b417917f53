//! Running an exported AIR model on scenes: the input assembly (raster,
//! features, one-hot type) and output decoding (masked softmax, agent frame
//! to world) that the trainer's re-rasterized examples and the server share.

use ort::session::Session;
use ort::value::Tensor;

use crate::contract::{ContractError, METADATA_KEY, ModelKind, ModelMetadata, io};
use crate::features::{FEATURE_LEN, FeatureError, agent_features};
use crate::frame::{AgentFrame, type_one_hot};
use crate::raster::{RasterError, Rasterizer};
use crate::runtime::{RuntimeError, SessionOptions, session_from_memory};
use crate::scene::{FUTURE_STEPS, Scene};

#[derive(Debug, thiserror::Error)]
pub enum InferenceError {
    #[error(transparent)]
    Runtime(#[from] RuntimeError),
    #[error(transparent)]
    Contract(#[from] ContractError),
    #[error("expected an {expected:?} model, the file holds {got:?}")]
    Kind { expected: ModelKind, got: ModelKind },
    #[error(transparent)]
    Raster(#[from] RasterError),
    #[error(transparent)]
    Features(#[from] FeatureError),
    #[error("agent {0} is not of a predicted type")]
    NotPredicted(i64),
    #[error("ONNX Runtime: {0}")]
    Run(String),
}

/// One agent's marginal prediction, most likely mode first.
#[derive(Clone, Debug)]
pub struct Marginal {
    /// Softmax probability per real anchor, sorted descending.
    pub probabilities: Vec<f32>,
    /// Anchor index of each mode (same order).
    pub anchors: Vec<usize>,
    /// World-frame trajectories, 80 points each (same order).
    pub trajectories: Vec<Vec<[f64; 2]>>,
}

/// Softmax over the first `n` logits, descending with their indices.
pub fn ranked_softmax(logits: &[f32], n: usize) -> Vec<(usize, f32)> {
    let real = &logits[..n.min(logits.len())];
    let m = real.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let e: Vec<f32> = real.iter().map(|l| (l - m).exp()).collect();
    let z: f32 = e.iter().sum();
    let mut out: Vec<(usize, f32)> = e.iter().enumerate().map(|(i, v)| (i, v / z)).collect();
    out.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    out
}

/// An exported AIR model with its contract.
pub struct AirModel {
    session: Session,
    pub metadata: ModelMetadata,
    rasterizer: Rasterizer,
}

impl AirModel {
    pub fn load(bytes: &[u8], opts: &SessionOptions) -> Result<Self, InferenceError> {
        let session = session_from_memory(bytes, opts)?;
        let json = session.metadata().map_err(|e| InferenceError::Run(e.to_string()))?.custom(METADATA_KEY);
        let metadata = ModelMetadata::from_json(json.as_deref())?;
        if metadata.kind != ModelKind::Air {
            return Err(InferenceError::Kind { expected: ModelKind::Air, got: metadata.kind });
        }
        let rasterizer = Rasterizer::new(metadata.raster.clone())?;
        Ok(Self { session, metadata, rasterizer })
    }

    /// Predicts `agents` of `scene` in one batch.
    pub fn predict(&mut self, scene: &Scene, agents: &[usize]) -> Result<Vec<Marginal>, InferenceError> {
        let n = agents.len();
        let chw = self.rasterizer.config().chw_len();
        let (h, w) = (self.metadata.raster.height as usize, self.metadata.raster.width as usize);
        let mut image = vec![0f32; n * chw];
        let mut features = Vec::with_capacity(n * FEATURE_LEN);
        let mut onehot = Vec::with_capacity(n * 3);
        let mut counts = Vec::with_capacity(n);
        for (k, &a) in agents.iter().enumerate() {
            let agent = &scene.agents[a];
            let t = type_one_hot(agent.agent_type).ok_or(InferenceError::NotPredicted(agent.id))?;
            self.rasterizer.render(scene, a, None)?.write_chw(&mut image[k * chw..(k + 1) * chw]);
            features.extend_from_slice(agent_features(scene, a)?.as_slice());
            onehot.extend_from_slice(&t);
            counts.push(self.metadata.anchors.get(agent.agent_type).map_or(0, |h| h.count()));
        }
        let err = |e: ort::Error| InferenceError::Run(e.to_string());
        let inputs = ort::inputs![
            io::IMAGE => Tensor::from_array(([n, 3, h, w], image)).map_err(err)?,
            io::FEATURES => Tensor::from_array(([n, FEATURE_LEN], features)).map_err(err)?,
            io::AGENT_TYPE => Tensor::from_array(([n, 3], onehot)).map_err(err)?,
        ];
        let outputs = self.session.run(inputs).map_err(err)?;
        let (_, logits) = outputs[io::LOGITS].try_extract_tensor::<f32>().map_err(err)?;
        let (_, traj) = outputs[io::TRAJECTORIES].try_extract_tensor::<f32>().map_err(err)?;
        let k_all = self.metadata.num_anchors;
        let mut out = Vec::with_capacity(n);
        for (k, &a) in agents.iter().enumerate() {
            let frame = AgentFrame::new(&scene.current_state(a));
            let ranked = ranked_softmax(&logits[k * k_all..(k + 1) * k_all], counts[k]);
            let trajectories = ranked
                .iter()
                .map(|&(m, _)| {
                    let base = (k * k_all + m) * FUTURE_STEPS * 2;
                    (0..FUTURE_STEPS).map(|t| frame.to_world([traj[base + 2 * t], traj[base + 2 * t + 1]])).collect()
                })
                .collect();
            out.push(Marginal {
                probabilities: ranked.iter().map(|r| r.1).collect(),
                anchors: ranked.iter().map(|r| r.0).collect(),
                trajectories,
            });
        }
        Ok(out)
    }

    pub fn rasterizer(&self) -> &Rasterizer {
        &self.rasterizer
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranked_softmax_ignores_padding_and_sorts() {
        let r = ranked_softmax(&[0.0, 2.0, 1.0, 100.0], 3);
        assert_eq!(r.iter().map(|x| x.0).collect::<Vec<_>>(), [1, 2, 0]);
        let s: f32 = r.iter().map(|x| x.1).sum();
        assert!((s - 1.0).abs() < 1e-6);
        assert!(r[0].1 > r[1].1 && r[1].1 > r[2].1);
    }
}

/// One joint outcome of a pair, most likely first.
#[derive(Clone, Debug)]
pub struct JointMode {
    /// Probability under the softmax over all real anchor pairs.
    pub confidence: f32,
    /// Anchor of each agent.
    pub anchors: [usize; 2],
    /// World-frame trajectory of each agent, 80 points.
    pub trajectories: [Vec<[f64; 2]>; 2],
}

#[derive(Clone, Debug)]
pub struct JointPrediction {
    pub modes: Vec<JointMode>,
    /// Each agent's marginal modes (from the joint model's own marginal head).
    pub marginals: [Marginal; 2],
}

/// The joint grid of a pair (DESIGN §6): agent 1's grid transposed and
/// averaged with agent 0's, over the `n0 x n1` real cells, softmaxed;
/// returns (probability, i, j) for every cell, most likely first.
pub fn joint_grid(j0: &[f32], j1: &[f32], k: usize, n0: usize, n1: usize) -> Vec<(f32, usize, usize)> {
    let mut cells: Vec<(f32, usize, usize)> = Vec::with_capacity(n0 * n1);
    for i in 0..n0 {
        for j in 0..n1 {
            cells.push(((j0[i * k + j] + j1[j * k + i]) / 2.0, i, j));
        }
    }
    let m = cells.iter().map(|c| c.0).fold(f32::NEG_INFINITY, f32::max);
    let z: f32 = cells.iter().map(|c| (c.0 - m).exp()).sum();
    for c in cells.iter_mut() {
        c.0 = (c.0 - m).exp() / z;
    }
    cells.sort_by(|a, b| b.0.total_cmp(&a.0).then((a.1, a.2).cmp(&(b.1, b.2))));
    cells
}

/// AIR² as the service runs it (DESIGN §8): in green mode one joint pass;
/// in re-rasterized mode an AIR pass first, whose top-1 futures are drawn
/// into each other's images.
pub struct JointModel {
    session: Session,
    pub metadata: ModelMetadata,
    rasterizer: Rasterizer,
    /// The marginal model that draws partners in re-rasterized mode.
    air: Option<AirModel>,
}

impl JointModel {
    pub fn load(bytes: &[u8], air: Option<AirModel>, opts: &SessionOptions) -> Result<Self, InferenceError> {
        let session = session_from_memory(bytes, opts)?;
        let json = session.metadata().map_err(|e| InferenceError::Run(e.to_string()))?.custom(METADATA_KEY);
        let metadata = ModelMetadata::from_json(json.as_deref())?;
        if metadata.kind != ModelKind::Air2 {
            return Err(InferenceError::Kind { expected: ModelKind::Air2, got: metadata.kind });
        }
        if metadata.raster_mode == Some(crate::contract::RasterMode::Rerasterized) {
            let Some(a) = &air else {
                return Err(InferenceError::Contract(ContractError::Mismatch(
                    "a re-rasterized AIR² model needs its AIR model to draw partners".into(),
                )));
            };
            if a.metadata.raster != metadata.raster {
                return Err(InferenceError::Contract(ContractError::Mismatch(
                    "the AIR and AIR² models were trained with different raster configs".into(),
                )));
            }
        }
        let rasterizer = Rasterizer::new(metadata.raster.clone())?;
        Ok(Self { session, metadata, rasterizer, air })
    }

    /// The joint future of `pair`, up to `num_modes` modes.
    pub fn predict(
        &mut self,
        scene: &Scene,
        pair: [usize; 2],
        num_modes: usize,
    ) -> Result<JointPrediction, InferenceError> {
        let chw = self.rasterizer.config().chw_len();
        let (h, w) = (self.metadata.raster.height as usize, self.metadata.raster.width as usize);
        let mut image = vec![0f32; 2 * chw];
        let futures = match (&mut self.air, self.metadata.raster_mode) {
            (Some(air), Some(crate::contract::RasterMode::Rerasterized)) => {
                let p = air.predict(scene, &pair)?;
                Some([p[0].trajectories[0].clone(), p[1].trajectories[0].clone()])
            }
            _ => None,
        };
        let mut features = Vec::with_capacity(2 * FEATURE_LEN);
        let (mut own, mut partner, mut kind) = (Vec::new(), Vec::new(), Vec::new());
        let mut counts = [0usize; 2];
        for k in 0..2 {
            let (a, b) = (pair[k], pair[1 - k]);
            let img = match &futures {
                Some(f) => {
                    let base = self.rasterizer.render(scene, a, None)?;
                    self.rasterizer.overlay(&base, scene, a, &f[1 - k])?
                }
                None => self.rasterizer.render(scene, a, Some(b))?,
            };
            img.write_chw(&mut image[k * chw..(k + 1) * chw]);
            features.extend_from_slice(agent_features(scene, a)?.as_slice());
            let ta = scene.agents[a].agent_type;
            own.extend_from_slice(&type_one_hot(ta).ok_or(InferenceError::NotPredicted(scene.agents[a].id))?);
            partner.extend_from_slice(
                &type_one_hot(scene.agents[b].agent_type).ok_or(InferenceError::NotPredicted(scene.agents[b].id))?,
            );
            let mut pk = [0f32; crate::frame::PAIR_KINDS];
            pk[crate::frame::pair_kind(scene, a, b)] = 1.0;
            kind.extend_from_slice(&pk);
            counts[k] = self.metadata.anchors.get(ta).map_or(0, |h| h.count());
        }
        let err = |e: ort::Error| InferenceError::Run(e.to_string());
        let inputs = ort::inputs![
            io::IMAGE => Tensor::from_array(([2usize, 3, h, w], image)).map_err(err)?,
            io::FEATURES => Tensor::from_array(([2usize, FEATURE_LEN], features)).map_err(err)?,
            io::AGENT_TYPE => Tensor::from_array(([2usize, 3], own)).map_err(err)?,
            io::PARTNER_TYPE => Tensor::from_array(([2usize, 3], partner)).map_err(err)?,
            io::PAIR_KIND => Tensor::from_array(([2usize, crate::frame::PAIR_KINDS], kind)).map_err(err)?,
        ];
        let outputs = self.session.run(inputs).map_err(err)?;
        let (_, logits) = outputs[io::LOGITS].try_extract_tensor::<f32>().map_err(err)?;
        let (_, traj) = outputs[io::TRAJECTORIES].try_extract_tensor::<f32>().map_err(err)?;
        let (_, joint) = outputs[io::JOINT_LOGITS].try_extract_tensor::<f32>().map_err(err)?;
        let k_all = self.metadata.num_anchors;
        let frames = pair.map(|a| AgentFrame::new(&scene.current_state(a)));
        let world = |agent: usize, m: usize| -> Vec<[f64; 2]> {
            let base = (agent * k_all + m) * FUTURE_STEPS * 2;
            (0..FUTURE_STEPS).map(|t| frames[agent].to_world([traj[base + 2 * t], traj[base + 2 * t + 1]])).collect()
        };
        let cells = joint_grid(&joint[..k_all * k_all], &joint[k_all * k_all..], k_all, counts[0], counts[1]);
        let modes = cells
            .iter()
            .take(num_modes)
            .map(|&(p, i, j)| JointMode { confidence: p, anchors: [i, j], trajectories: [world(0, i), world(1, j)] })
            .collect();
        let marginal = |agent: usize| {
            let ranked = ranked_softmax(&logits[agent * k_all..(agent + 1) * k_all], counts[agent]);
            Marginal {
                probabilities: ranked.iter().map(|r| r.1).collect(),
                anchors: ranked.iter().map(|r| r.0).collect(),
                trajectories: ranked.iter().map(|r| world(agent, r.0)).collect(),
            }
        };
        Ok(JointPrediction { modes, marginals: [marginal(0), marginal(1)] })
    }
}

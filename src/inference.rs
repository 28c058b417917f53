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

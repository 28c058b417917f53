//! The predictions file: joint modes for one pair per scenario, in the world
//! frame, at the full 10 Hz (the reference oracle's input format, see
//! ../shared/womd/README.md "Predictions JSON").

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::{MetricsConfig, MetricsError};

/// A whole predictions file.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Predictions {
    pub scenarios: Vec<ScenarioPrediction>,
}

/// The joint prediction of one scenario's pair.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioPrediction {
    pub scenario_id: String,
    /// The 2 predicted agents (track ids); `trajectories[n]` of every mode
    /// belongs to `object_ids[n]`. Order does not matter to the metrics.
    pub object_ids: Vec<i64>,
    /// Joint modes in any order; only the first `max_predictions` count.
    pub modes: Vec<JointMode>,
}

/// One joint future of the pair.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointMode {
    /// Non-negative score, used as given (not normalised): it ranks this mode
    /// against the modes of every scene for mAP.
    pub confidence: f64,
    /// Per agent, 80 world-frame `[x, y]` positions: point i is scenario step
    /// current + 1 + i (0.1 s ... 8.0 s ahead).
    pub trajectories: Vec<Vec<[f64; 2]>>,
}

impl Predictions {
    pub fn from_json(text: &str) -> Result<Self, MetricsError> {
        serde_json::from_str(text).map_err(|source| MetricsError::Json { what: "predictions".into(), source })
    }

    pub fn load(path: impl AsRef<Path>) -> Result<Self, MetricsError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path)
            .map_err(|source| MetricsError::Io { path: path.display().to_string(), source })?;
        serde_json::from_str(&text).map_err(|source| MetricsError::Json { what: path.display().to_string(), source })
    }
}

/// A joint mode as the op receives it: float32 confidence and the 2 Hz points
/// (float32, widened back for the arithmetic) per agent.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Mode {
    pub confidence: f32,
    pub trajectories: Vec<Vec<[f64; 2]>>,
}

impl ScenarioPrediction {
    /// The service's answer to `PredictInteraction` for scenario
    /// `scenario_id`, as the metrics (and `crate::picture`) take it: the
    /// modes in the answer's order, each agent's points in the world frame.
    pub fn from_interaction(
        scenario_id: &str,
        response: &air2_core::proto::air2::v1::PredictInteractionResponse,
    ) -> Self {
        ScenarioPrediction {
            scenario_id: scenario_id.to_string(),
            object_ids: response.agent_ids.clone(),
            modes: response
                .modes
                .iter()
                .map(|m| JointMode {
                    confidence: f64::from(m.confidence),
                    trajectories: m
                        .trajectories
                        .iter()
                        .map(|t| t.points.iter().map(|p| [p.x, p.y]).collect())
                        .collect(),
                })
                .collect(),
        }
    }

    /// Checks the shapes and numbers of every mode (including the points the
    /// metrics do not use: a file with a NaN anywhere is broken) and keeps
    /// the 2 Hz points. `index` names the entry in errors.
    pub(crate) fn modes(&self, index: usize, config: &MetricsConfig) -> Result<Vec<Mode>, MetricsError> {
        let at = |what: String| format!("scenarios[{index}] (scenario {}).{what}", self.scenario_id);
        if self.modes.is_empty() {
            return Err(MetricsError::Invalid { field: at("modes".into()), reason: "no joint modes".into() });
        }
        let mut out = Vec::with_capacity(self.modes.len());
        for (m, mode) in self.modes.iter().enumerate() {
            let confidence = mode.confidence as f32;
            if !confidence.is_finite() {
                return Err(MetricsError::NonFinite { field: at(format!("modes[{m}].confidence")) });
            }
            if confidence < 0.0 {
                return Err(MetricsError::Invalid {
                    field: at(format!("modes[{m}].confidence")),
                    reason: format!("{} is negative; confidences must be >= 0", mode.confidence),
                });
            }
            if mode.trajectories.len() != self.object_ids.len() {
                return Err(MetricsError::TrajectoryCount {
                    field: at(format!("modes[{m}].trajectories")),
                    count: mode.trajectories.len(),
                    expected: self.object_ids.len(),
                });
            }
            let mut trajectories = Vec::with_capacity(mode.trajectories.len());
            for (n, points) in mode.trajectories.iter().enumerate() {
                if points.len() != config.track_future_samples {
                    return Err(MetricsError::PointCount {
                        field: at(format!("modes[{m}].trajectories[{n}]")),
                        count: points.len(),
                        expected: config.track_future_samples,
                    });
                }
                // Rounded to float32 as the op's input tensor is; a finite
                // double beyond float range is as broken as a NaN.
                let rounded: Vec<[f64; 2]> =
                    points.iter().map(|&[x, y]| [f64::from(x as f32), f64::from(y as f32)]).collect();
                if let Some(i) = rounded.iter().position(|p| !(p[0].is_finite() && p[1].is_finite())) {
                    return Err(MetricsError::NonFinite { field: at(format!("modes[{m}].trajectories[{n}][{i}]")) });
                }
                trajectories.push((0..config.prediction_steps()).map(|j| rounded[config.future_index(j)]).collect());
            }
            out.push(Mode { confidence, trajectories });
        }
        Ok(out)
    }
}

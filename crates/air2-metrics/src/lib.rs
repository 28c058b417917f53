//! air2-metrics: the Waymo Open Motion Dataset joint (interaction) metrics:
//! minADE, minFDE, miss rate, overlap rate and mAP for each object type at
//! 3, 5 and 8 s, their means (the leaderboard's `mAP_averaged`), and soft mAP
//! and per-bucket AP.
//!
//! This is how a model's joint predictions are judged offline: the trainer's
//! `air2-train score` feeds a predictions file (one pair per scenario, up to K
//! joint modes in the world frame, see [`Predictions`]) and the recorded
//! scenes ([`air2_core::scene::Scene`] from WOMD TFRecords) to [`score`], and gets
//! a [`MetricsReport`] in the layout of the official tooling's output.
//!
//! The numbers are the official ones: this reimplements the
//! `waymo-open-dataset` C++ metric (`motion_metrics.cc`, through its
//! TensorFlow op `py_metrics_ops.motion_metrics`) and the reference oracle
//! that fed it, and `tests/womd_metrics.rs` checks every value of
//! ../shared/womd/metrics against it. Where the official arithmetic is
//! float32 (inputs, confidences, precision/recall, reported values) it is
//! float32 here too, so results agree to about 1e-7 rather than "roughly".
//!
//! What the official metric does, briefly (the submodules say why):
//! - a pair's breakdown type is its rarer agent type (cyclist > pedestrian >
//!   vehicle); only the first `max_predictions` modes count, in file order;
//! - a joint mode is one unit: displacement errors are averaged over both
//!   agents, a mode "matches" only if both agents are inside the
//!   speed-scaled lateral / longitudinal thresholds (in the ground-truth
//!   heading frame at the measurement step), and invalid ground-truth steps
//!   make a mode unmeasurable rather than wrong;
//! - the overlap rate looks at the most confident mode only; the SDC gets no
//!   special treatment (it may be one of the pair, and is an obstacle like
//!   any agent valid now);
//! - mAP pools the modes of all scenes per trajectory-shape bucket, ranks
//!   them by raw confidence and allows one true positive per scene.

mod config;
mod ground_truth;
mod joint;
mod precision;
mod predictions;
mod report;
mod trajectory_type;

pub mod picture;

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

pub use air2_core::geometry::paths_overlap;
pub use config::{MetricsConfig, StepConfig};
pub use predictions::{JointMode, Predictions, ScenarioPrediction};
pub use report::{Breakdown, Inputs, MetricValues, MetricsReport, ScenarioInput};
pub use trajectory_type::TrajectoryType;

use air2_core::scene::{AgentType, Limits, Scene, SceneError};
use air2_core::tfrecord::{TfRecordError, read_scenarios};
use joint::JointPrediction;
use precision::{Buckets, mean_average_precision};

/// Why a set of predictions could not be scored. Fields are paths into the
/// predictions file (`scenarios[3] (scenario 115f478b7a4239ad).modes[2]`).
#[derive(Debug, thiserror::Error)]
pub enum MetricsError {
    #[error("invalid metrics config: {0}")]
    Config(String),
    #[error("{path}: {source}")]
    Io { path: String, source: std::io::Error },
    #[error("{what}: not a valid predictions / metrics JSON: {source}")]
    Json { what: String, source: serde_json::Error },
    #[error(transparent)]
    TfRecord(#[from] TfRecordError),
    #[error(transparent)]
    Scene(#[from] SceneError),
    #[error("scenarios[{index}]: scenario {scenario_id} is not among the scenes")]
    UnknownScenario { index: usize, scenario_id: String },
    #[error("scenarios[{index}]: scenario {scenario_id} was already predicted by scenarios[{first}]")]
    DuplicateScenario { index: usize, first: usize, scenario_id: String },
    #[error("the scenes hold scenario {0} twice")]
    DuplicateScene(String),
    #[error("{field}: names {count} objects; a joint prediction is of exactly 2")]
    ObjectCount { field: String, count: usize },
    #[error("{field}: the scenario has no agent with id {object_id}")]
    UnknownObject { field: String, object_id: i64 },
    #[error("{field}: {count} trajectories, expected one per object ({expected})")]
    TrajectoryCount { field: String, count: usize, expected: usize },
    #[error("{field}: {count} points, expected {expected} (10 Hz, 0.1 s to 8.0 s ahead)")]
    PointCount { field: String, count: usize, expected: usize },
    #[error("{field}: not a finite float32")]
    NonFinite { field: String },
    #[error("{field}: {reason}")]
    Invalid { field: String, reason: String },
}

/// Decodes every scenario of a WOMD TFRecord into scenes (default limits).
pub fn load_scenes(path: impl AsRef<Path>) -> Result<Vec<Scene>, MetricsError> {
    read_scenarios(path)?
        .iter()
        .enumerate()
        .map(|(i, s)| Scene::from_womd(s, &Limits::default(), &format!("scenario[{i}]")).map_err(MetricsError::from))
        .collect()
}

/// The object type a joint prediction is scored under: the pair's rarest
/// type (cyclist, then pedestrian, then vehicle), as the official op does.
pub fn pair_object_type(types: impl IntoIterator<Item = AgentType>) -> Option<AgentType> {
    types.into_iter().max_by_key(|&t| type_priority(t))
}

/// The type order that picks a pair's breakdown (the official
/// `GetObjectTypePriority`; `Other` covers the proto's unset type too).
fn type_priority(t: AgentType) -> u8 {
    match t {
        AgentType::Other => 1,
        AgentType::Vehicle => 2,
        AgentType::Pedestrian => 3,
        AgentType::Cyclist => 4,
    }
}

fn type_name(t: AgentType) -> &'static str {
    match t {
        AgentType::Vehicle => "TYPE_VEHICLE",
        AgentType::Pedestrian => "TYPE_PEDESTRIAN",
        AgentType::Cyclist => "TYPE_CYCLIST",
        AgentType::Other => "TYPE_OTHER",
    }
}

/// Sum and count of per-scene measurements (the official `Accumulator`).
#[derive(Clone, Copy, Debug, Default)]
struct Accumulator {
    total: f64,
    count: usize,
}

impl Accumulator {
    fn add(&mut self, v: Option<f64>) {
        if let Some(v) = v {
            self.total += v;
            self.count += 1;
        }
    }

    /// 0 without measurements, as the official `Mean`.
    fn mean(&self) -> f64 {
        if self.count == 0 { 0.0 } else { self.total / self.count as f64 }
    }
}

/// Everything accumulated for one (object type, measurement step).
#[derive(Clone, Default)]
struct Stats {
    min_ade: Accumulator,
    min_fde: Accumulator,
    miss_rate: Accumulator,
    overlap_rate: Accumulator,
    hard: Buckets,
    soft: Buckets,
}

impl Stats {
    /// Adds what `other` accumulated, as if its scenes had been scored here.
    fn merge(&mut self, other: &Stats) {
        for (mine, theirs) in [
            (&mut self.min_ade, &other.min_ade),
            (&mut self.min_fde, &other.min_fde),
            (&mut self.miss_rate, &other.miss_rate),
            (&mut self.overlap_rate, &other.overlap_rate),
        ] {
            mine.total += theirs.total;
            mine.count += theirs.count;
        }
        for (mine, theirs) in self.hard.iter_mut().zip(&other.hard).chain(self.soft.iter_mut().zip(&other.soft)) {
            mine.extend(theirs.clone());
        }
    }
}

/// Each scored entry's share of the metrics, kept apart: [`score`] sums all
/// of them, and [`SceneScores::average`] any multiset of them, which is
/// what a bootstrap over the scenes needs (`air2-train eval` draws one to
/// say how far a score on a few dozen scenes can be trusted).
pub struct SceneScores {
    /// Per entry, in the predictions' order: its breakdown's object type and
    /// one [`Stats`] per step configuration.
    entries: Vec<(AgentType, Vec<Stats>)>,
    /// The step configurations' measurement steps, in order.
    steps: Vec<usize>,
}

impl SceneScores {
    /// Scored entries.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// The stats of the entries at `indices` (an index may repeat: it then
    /// counts again), by (object type, measurement step).
    fn sum(&self, indices: impl IntoIterator<Item = usize>) -> BTreeMap<(AgentType, usize), Stats> {
        let mut stats: BTreeMap<(AgentType, usize), Stats> = BTreeMap::new();
        for i in indices {
            let (object_type, per_step) = &self.entries[i];
            for (&step, s) in self.steps.iter().zip(per_step) {
                stats.entry((*object_type, step)).or_default().merge(s);
            }
        }
        stats
    }

    /// The metrics of the entries at `indices`, repeats counted again,
    /// averaged over the breakdowns they make present: what [`score`]
    /// reports as `average_over_present_breakdowns` for all entries.
    pub fn average(&self, indices: impl IntoIterator<Item = usize>) -> MetricValues {
        let stats = self.sum(indices);
        MetricValues::mean(stats.values().map(|s| summarize(s).0).collect::<Vec<_>>().iter())
    }

    /// `mAP_averaged` of the entries at `indices` ([`SceneScores::average`]'s mAP).
    pub fn map_averaged(&self, indices: impl IntoIterator<Item = usize>) -> f64 {
        self.average(indices).map
    }
}

/// The checks and per-entry work of [`score`]; also the modes per entry
/// after padding and the most tracks of a scored scene (for its inputs).
fn score_entries(
    scenes: &[Scene],
    predictions: &Predictions,
    config: &MetricsConfig,
) -> Result<(SceneScores, usize, usize), MetricsError> {
    config.validate()?;
    let mut by_id = HashMap::with_capacity(scenes.len());
    for (i, s) in scenes.iter().enumerate() {
        if by_id.insert(s.scenario_id.as_str(), i).is_some() {
            return Err(MetricsError::DuplicateScene(s.scenario_id.clone()));
        }
    }
    let num_modes = predictions.scenarios.iter().map(|p| p.modes.len()).max().unwrap_or(0);

    let mut entries = Vec::with_capacity(predictions.scenarios.len());
    let mut seen: HashMap<&str, usize> = HashMap::new();
    let mut max_tracks = 0;
    for (index, entry) in predictions.scenarios.iter().enumerate() {
        let id = entry.scenario_id.as_str();
        if let Some(&first) = seen.get(id) {
            return Err(MetricsError::DuplicateScenario { index, first, scenario_id: id.to_string() });
        }
        seen.insert(id, index);
        let scene = &scenes
            [*by_id.get(id).ok_or_else(|| MetricsError::UnknownScenario { index, scenario_id: id.to_string() })?];
        max_tracks = max_tracks.max(scene.agents.len());
        let agents = resolve_agents(scene, entry, index, config)?;
        let mut modes = entry.modes(index, config)?;
        let last_mode = modes.last().expect("modes() refuses an empty list").clone();
        modes.resize_with(num_modes, || predictions::Mode { confidence: 0.0, ..last_mode.clone() });

        let tracks = ground_truth::tracks(scene);
        let object_type =
            pair_object_type(agents.iter().map(|&a| scene.agents[a].agent_type)).expect("a pair has agents");
        let joint = JointPrediction { config, tracks: &tracks, agents, modes };
        let mut per_step = Vec::with_capacity(config.step_configurations.len());
        for step in &config.step_configurations {
            let mut s = Stats::default();
            let last = step.measurement_step;
            s.min_ade.add(joint.min_displacement(last, false));
            s.min_fde.add(joint.min_displacement(last, true));
            s.miss_rate.add(joint.miss(step));
            s.overlap_rate.add(Some(joint.overlap(last)));
            if let Some(p) = joint.precision_samples(step) {
                s.hard[p.bucket as usize].extend(p.hard);
                s.soft[p.bucket as usize].extend(p.soft);
            }
            per_step.push(s);
        }
        entries.push((object_type, per_step));
    }
    let steps = config.step_configurations.iter().map(|s| s.measurement_step).collect();
    Ok((SceneScores { entries, steps }, num_modes, max_tracks))
}

/// Scores joint predictions against the scenes they were made for.
///
/// Every prediction entry must name a scene by `scenario_id` (scenes that no
/// entry names are not scored) and 2 distinct agents of it with full-length
/// tracks. As the reference oracle did, entries with fewer modes than the
/// largest entry are padded by repeating their last mode at confidence 0.
pub fn score(
    scenes: &[Scene],
    predictions: &Predictions,
    config: &MetricsConfig,
) -> Result<MetricsReport, MetricsError> {
    Ok(score_by_scene(scenes, predictions, config)?.0)
}

/// [`score`]'s report, and each entry's share of it, from one pass over the
/// entries: for re-aggregating over resamples of the scenes.
pub fn score_by_scene(
    scenes: &[Scene],
    predictions: &Predictions,
    config: &MetricsConfig,
) -> Result<(MetricsReport, SceneScores), MetricsError> {
    let (scores, num_modes, max_tracks) = score_entries(scenes, predictions, config)?;
    let stats = scores.sum(0..scores.len());

    let mut breakdowns = Vec::new();
    for object_type in AgentType::PREDICTED {
        for step in &config.step_configurations {
            let s = stats.get(&(object_type, step.measurement_step));
            let (metrics, ap_by_trajectory_type) = s.map_or((MetricValues::ABSENT, BTreeMap::new()), summarize);
            breakdowns.push(Breakdown {
                name: format!("{}_{}", type_name(object_type), step.measurement_step),
                object_type: type_name(object_type).to_string(),
                measurement_step: step.measurement_step,
                horizon_s: config.horizon_s(step.measurement_step),
                lateral_miss_threshold: f64::from(step.lateral_miss_threshold),
                longitudinal_miss_threshold: f64::from(step.longitudinal_miss_threshold),
                present: s.is_some(),
                metrics,
                ap_by_trajectory_type,
            });
        }
    }
    let horizons: Vec<(usize, f64)> =
        config.step_configurations.iter().map(|s| (s.measurement_step, config.horizon_s(s.measurement_step))).collect();
    let inputs = Inputs {
        num_scenarios: predictions.scenarios.len(),
        prediction_trajectory_shape: vec![predictions.scenarios.len(), 1, num_modes, 2, config.prediction_steps(), 2],
        ground_truth_trajectory_shape: vec![predictions.scenarios.len(), max_tracks, config.track_len(), 7],
        scenarios: predictions
            .scenarios
            .iter()
            .map(|p| ScenarioInput {
                scenario_id: p.scenario_id.clone(),
                object_ids: p.object_ids.clone(),
                num_modes: p.modes.len(),
            })
            .collect(),
    };
    Ok((MetricsReport::new(breakdowns, &horizons, config.to_text(), inputs), scores))
}

/// One scene's displacement errors at one measurement step, mode by mode:
/// what [`score`] averages over scenes as minADE and minFDE.
#[derive(Clone, Debug, PartialEq)]
pub struct SceneDisplacements {
    pub measurement_step: usize,
    /// Seconds ahead (3, 5, 8 by default).
    pub horizon_s: f64,
    /// Per counted mode (the first `max_predictions`, in the given order):
    /// the mean over the pair of each agent's average displacement up to
    /// the step; `None` where a ground-truth step is invalid for an agent.
    pub ade: Vec<Option<f64>>,
    /// The same for each agent's final displacement, at the step.
    pub fde: Vec<Option<f64>>,
}

impl SceneDisplacements {
    /// This scene's minADE: the best measurable mode's, `None` when no mode
    /// is measurable (the scene is then not counted in the mean).
    pub fn min_ade(&self) -> Option<f64> {
        self.ade.iter().flatten().copied().min_by(f64::total_cmp)
    }

    /// This scene's minFDE, as [`SceneDisplacements::min_ade`].
    pub fn min_fde(&self) -> Option<f64> {
        self.fde.iter().flatten().copied().min_by(f64::total_cmp)
    }
}

/// The displacement errors [`score`] computes for one scene's prediction,
/// one entry per step configuration, with the same checks and the same
/// arithmetic (float32 inputs, 2 Hz steps, joint modes averaged over the
/// pair): the per-scene number behind minADE and minFDE, for tools that
/// explain a score scene by scene (`air2 predict`, `air2-train eval --png`).
pub fn scene_displacements(
    scene: &Scene,
    prediction: &ScenarioPrediction,
    config: &MetricsConfig,
) -> Result<Vec<SceneDisplacements>, MetricsError> {
    config.validate()?;
    let agents = resolve_agents(scene, prediction, 0, config)?;
    let modes = prediction.modes(0, config)?;
    let tracks = ground_truth::tracks(scene);
    let joint = JointPrediction { config, tracks: &tracks, agents, modes };
    Ok(config
        .step_configurations
        .iter()
        .map(|step| {
            let last = step.measurement_step;
            let per_mode = |final_only| {
                joint.counted().iter().map(|m| joint.mode_displacement(m, last, final_only)).collect::<Vec<_>>()
            };
            SceneDisplacements {
                measurement_step: last,
                horizon_s: config.horizon_s(last),
                ade: per_mode(false),
                fde: per_mode(true),
            }
        })
        .collect())
}

/// The op's outputs for one breakdown: float32 values (widened back), so
/// that the report holds what the official op would print.
fn summarize(s: &Stats) -> (MetricValues, BTreeMap<String, f64>) {
    let f32_value = |v: f64| f64::from(v as f32);
    let (map, per_bucket) = mean_average_precision(&s.hard);
    let (soft_map, _) = mean_average_precision(&s.soft);
    let metrics = MetricValues {
        min_ade: f32_value(s.min_ade.mean()),
        min_fde: f32_value(s.min_fde.mean()),
        miss_rate: f32_value(s.miss_rate.mean()),
        overlap_rate: f32_value(s.overlap_rate.mean()),
        map: f32_value(map),
        soft_map: f32_value(soft_map),
    };
    (metrics, per_bucket.into_iter().map(|(t, ap)| (t.name().to_string(), ap)).collect())
}

/// Rows of the entry's agents in the scene, checked as the official
/// validation does (known ids, full-length tracks) plus what would make the
/// op misbehave rather than refuse.
fn resolve_agents(
    scene: &Scene,
    entry: &ScenarioPrediction,
    index: usize,
    config: &MetricsConfig,
) -> Result<Vec<usize>, MetricsError> {
    let field = || format!("scenarios[{index}] (scenario {}).object_ids", entry.scenario_id);
    if entry.object_ids.len() != 2 {
        return Err(MetricsError::ObjectCount { field: field(), count: entry.object_ids.len() });
    }
    if scene.current_index != config.track_history_samples {
        return Err(MetricsError::Invalid {
            field: format!("scenarios[{index}] (scenario {})", entry.scenario_id),
            reason: format!(
                "the scene's current step is {}, the metrics config expects {}",
                scene.current_index, config.track_history_samples
            ),
        });
    }
    let mut agents = Vec::with_capacity(2);
    for (n, &object_id) in entry.object_ids.iter().enumerate() {
        let at = || format!("{}[{n}]", field());
        let a = scene.agent_index(object_id).ok_or_else(|| MetricsError::UnknownObject { field: at(), object_id })?;
        if agents.contains(&a) {
            return Err(MetricsError::Invalid { field: at(), reason: format!("agent {object_id} is named twice") });
        }
        let states = &scene.agents[a].states;
        if states.len() != config.track_len() {
            return Err(MetricsError::Invalid {
                field: at(),
                reason: format!("agent {object_id} has {} states, expected {}", states.len(), config.track_len()),
            });
        }
        if !states.iter().any(|s| s.valid) {
            return Err(MetricsError::Invalid { field: at(), reason: format!("agent {object_id} is never valid") });
        }
        agents.push(a);
    }
    Ok(agents)
}

#[cfg(test)]
mod tests;

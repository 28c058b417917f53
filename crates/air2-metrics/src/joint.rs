//! The metrics of one joint prediction (one pair in one scene), as the
//! official `ComputeAllMetrics` computes them for one `MultimodalPrediction`.
//!
//! A joint mode is one unit: its displacement is the mean over the agents,
//! it matches only if every agent is within the thresholds, and it is
//! unmeasurable (skipped) if any agent's ground truth is invalid where it is
//! measured. Steps are prediction steps (2 Hz, 0 = 0.5 s ahead).

use super::MetricsConfig;
use super::StepConfig;
use super::ground_truth::Track;
use super::precision::{Bucket, Sample};
use super::predictions::Mode;
use super::trajectory_type::{TrajectoryType, classify};
use air2_core::geometry::{OrientedBox, path_heading};

/// One scene's joint prediction, resolved against its ground truth.
pub(crate) struct JointPrediction<'a> {
    pub config: &'a MetricsConfig,
    /// Every agent of the scene (overlap tests against all of them).
    pub tracks: &'a [Track],
    /// Row in `tracks` of each predicted agent, in trajectory order.
    pub agents: Vec<usize>,
    /// All modes as given (after the oracle's padding).
    pub modes: Vec<Mode>,
}

/// One (object type, horizon) contribution of one scene to the mAP stats:
/// the bucket it goes to and its samples.
pub(crate) struct PrecisionSamples {
    pub bucket: TrajectoryType,
    pub hard: Bucket,
    pub soft: Bucket,
}

impl JointPrediction<'_> {
    /// The modes that count: the first `max_predictions`, in the given order.
    pub fn counted(&self) -> &[Mode] {
        &self.modes[..self.modes.len().min(self.config.max_predictions)]
    }

    /// Prediction minus ground truth of agent `n` at a step; `None` where the
    /// ground truth is invalid.
    fn error(&self, mode: &Mode, n: usize, step: usize) -> Option<[f64; 2]> {
        let gt = self.tracks[self.agents[n]].at(self.config.track_step(step));
        let p = mode.trajectories[n][step];
        gt.valid.then(|| [p[0] - f64::from(gt.x), p[1] - f64::from(gt.y)])
    }

    /// ADE of agent `n` over steps 0..=last (valid steps only), or its FDE at
    /// `last`.
    fn agent_displacement(&self, mode: &Mode, n: usize, last: usize, final_only: bool) -> Option<f64> {
        if final_only {
            return self.error(mode, n, last).map(|[dx, dy]| dx.hypot(dy));
        }
        let (total, count) = (0..=last)
            .filter_map(|i| self.error(mode, n, i))
            .fold((0.0, 0usize), |(t, c), [dx, dy]| (t + dx.hypot(dy), c + 1));
        (count > 0).then(|| total / count as f64)
    }

    /// The joint ADE (`final_only` false) or FDE of one mode: the mean over
    /// the agents; `None` when it is not measurable for every agent.
    pub fn mode_displacement(&self, mode: &Mode, last: usize, final_only: bool) -> Option<f64> {
        let per_agent: Option<Vec<f64>> =
            (0..self.agents.len()).map(|n| self.agent_displacement(mode, n, last, final_only)).collect();
        per_agent.map(|v| v.iter().sum::<f64>() / v.len() as f64)
    }

    /// minADE (`final_only` false) or minFDE over the counted modes; `None`
    /// when no mode is measurable for every agent.
    pub fn min_displacement(&self, last: usize, final_only: bool) -> Option<f64> {
        self.counted().iter().filter_map(|mode| self.mode_displacement(mode, last, final_only)).min_by(f64::total_cmp)
    }

    /// Whether every agent of the mode is within the speed-scaled lateral and
    /// longitudinal thresholds at the measurement step, measured in the
    /// ground truth's heading frame there; `None` if any agent's ground truth
    /// is invalid at that step.
    fn is_match(&self, mode: &Mode, step: &StepConfig) -> Option<bool> {
        let mut hit = true;
        for n in 0..self.agents.len() {
            let track = &self.tracks[self.agents[n]];
            let gt = track.at(self.config.track_step(step.measurement_step));
            let [dx, dy] = self.error(mode, n, step.measurement_step)?;
            let (sin, cos) = (-f64::from(gt.heading)).sin_cos();
            let longitudinal = dx * cos - dy * sin;
            let lateral = dx * sin + dy * cos;
            // Dividing the error by the scale is the same test as scaling the
            // threshold, and is how the official code does it.
            let scale = self.config.speed_scale(f64::from(track.at(self.config.track_history_samples).speed()));
            if (lateral / scale).abs() > f64::from(step.lateral_miss_threshold)
                || (longitudinal / scale).abs() > f64::from(step.longitudinal_miss_threshold)
            {
                hit = false;
            }
        }
        Some(hit)
    }

    /// 1 if no counted mode matches, 0 if one does; `None` if none is
    /// measurable.
    pub fn miss(&self, step: &StepConfig) -> Option<f64> {
        let mut measured = false;
        for mode in self.counted() {
            match self.is_match(mode, step) {
                Some(true) => return Some(0.0),
                Some(false) => measured = true,
                None => {}
            }
        }
        measured.then_some(1.0)
    }

    /// The mode the overlap rate looks at: the highest confidence among the
    /// counted ones (first on ties). Confidences are normalised over all
    /// modes first, in float, as the official code does; that only matters
    /// when they sum to zero (then every mode ties and the first is taken).
    fn top_mode(&self) -> &Mode {
        let sum = self.modes.iter().fold(0.0f32, |s, m| s + m.confidence);
        let nominal = 1.0 / self.modes.len() as f32;
        let normalized = |m: &Mode| if sum == 0.0 { nominal } else { m.confidence / sum };
        let mut best = 0;
        for (i, m) in self.counted().iter().enumerate() {
            if normalized(m) > normalized(&self.counted()[best]) {
                best = i;
            }
        }
        &self.modes[best]
    }

    /// 1 if the top mode's box of any predicted agent intersects, at any step
    /// up to `last`, the ground-truth box of another agent that is valid now
    /// and at that step; else 0. The predicted box has the agent's
    /// ground-truth size at that step and the heading of the predicted path.
    pub fn overlap(&self, last: usize) -> f64 {
        let now = self.config.track_history_samples;
        let others: Vec<usize> = (0..self.tracks.len()).filter(|&t| self.tracks[t].at(now).valid).collect();
        let mode = self.top_mode();
        for (n, &agent) in self.agents.iter().enumerate() {
            let path = &mode.trajectories[n];
            if path.len() < 2 {
                continue;
            }
            for step in 0..=last {
                let track_step = self.config.track_step(step);
                let size = self.tracks[agent].at(track_step);
                let predicted = OrientedBox::new(
                    path[step],
                    path_heading(path, step),
                    f64::from(size.length),
                    f64::from(size.width),
                );
                for &t in &others {
                    let gt = self.tracks[t].at(track_step);
                    if t == agent || !gt.valid {
                        continue;
                    }
                    let actual = OrientedBox::new(
                        [f64::from(gt.x), f64::from(gt.y)],
                        f64::from(gt.heading),
                        f64::from(gt.length),
                        f64::from(gt.width),
                    );
                    if predicted.overlaps(&actual) {
                        return 1.0;
                    }
                }
            }
        }
        0.0
    }

    /// The mAP samples of this scene at one horizon: the counted modes by
    /// descending confidence, the first matching one a true positive and the
    /// others false positives (hard), or with later matches dropped instead
    /// (soft mAP, which does not punish several modes near the truth).
    /// `None` if no agent's ground-truth shape can be classified.
    pub fn precision_samples(&self, step: &StepConfig) -> Option<PrecisionSamples> {
        let mut shape = TrajectoryType::Stationary;
        let mut classified = false;
        for &agent in &self.agents {
            if let Some(t) = classify(&self.tracks[agent], self.config.track_history_samples) {
                if t.priority() > shape.priority() {
                    shape = t;
                }
                classified = true;
            }
        }
        if !classified {
            return None;
        }
        let mut order: Vec<&Mode> = self.counted().iter().collect();
        // Stable, so equal confidences keep the given order; either order
        // gives the same samples.
        order.sort_by(|a, b| b.confidence.partial_cmp(&a.confidence).unwrap_or(std::cmp::Ordering::Equal));
        let (mut hard, mut soft) = (Bucket::default(), Bucket::default());
        let mut found = false;
        for mode in order {
            let Some(is_match) = self.is_match(mode, step) else { continue };
            hard.samples.push(Sample { confidence: mode.confidence, true_positive: is_match && !found });
            if !(is_match && found) {
                soft.samples.push(Sample { confidence: mode.confidence, true_positive: is_match });
            }
            found |= is_match;
        }
        if !hard.samples.is_empty() {
            hard.num_ground_truth = 1;
            soft.num_ground_truth = 1;
        }
        Some(PrecisionSamples { bucket: shape.bucket(), hard, soft })
    }
}

#[cfg(test)]
mod tests {
    use super::super::ground_truth::State;
    use super::*;
    use air2_core::scene::AgentType;

    /// A vehicle driving along +x at `speed` from x0, valid at every step.
    fn driving(x0: f32, y: f32, speed: f32) -> Track {
        Track {
            agent_type: AgentType::Vehicle,
            states: (0..91)
                .map(|t| State {
                    x: x0 + speed * (t as f32 - 10.0) * 0.1,
                    y,
                    length: 4.0,
                    width: 2.0,
                    heading: 0.0,
                    velocity_x: speed,
                    velocity_y: 0.0,
                    valid: true,
                })
                .collect(),
        }
    }

    /// The 2 Hz ground-truth path of a track, shifted by (dx, dy).
    fn path(config: &MetricsConfig, t: &Track, dx: f64, dy: f64) -> Vec<[f64; 2]> {
        (0..16).map(|j| t.at(config.track_step(j))).map(|s| [f64::from(s.x) + dx, f64::from(s.y) + dy]).collect()
    }

    #[test]
    fn joint_modes_match_only_when_both_agents_do() {
        let config = MetricsConfig::default();
        let tracks = vec![driving(0.0, 0.0, 12.0), driving(0.0, 10.0, 1.0)];
        let step = &config.step_configurations[0];
        let mode = |a: (f64, f64), b: (f64, f64), confidence| Mode {
            confidence,
            trajectories: vec![path(&config, &tracks[0], a.0, a.1), path(&config, &tracks[1], b.0, b.1)],
        };
        // Agent 0 is fast (full thresholds 1 m / 2 m), agent 1 slow (halved:
        // 0.5 m / 1 m).
        let jp = |modes| JointPrediction { config: &config, tracks: &tracks, agents: vec![0, 1], modes };
        assert_eq!(jp(vec![mode((1.9, 0.9), (0.9, 0.4), 1.0)]).miss(step), Some(0.0));
        assert_eq!(jp(vec![mode((1.9, 0.9), (1.1, 0.0), 1.0)]).miss(step), Some(1.0));
        assert_eq!(jp(vec![mode((0.0, 1.1), (0.0, 0.0), 1.0)]).miss(step), Some(1.0));
        // minFDE is the mean over the agents of the best joint mode.
        let j = jp(vec![mode((3.0, 0.0), (1.0, 0.0), 0.5), mode((0.0, 4.0), (0.0, 0.0), 0.5)]);
        assert_eq!(j.min_displacement(5, true), Some(2.0));
        assert_eq!(j.min_displacement(5, false), Some(2.0));
        // Only the first max_predictions modes count, whatever their score.
        let mut modes = vec![mode((5.0, 0.0), (0.0, 0.0), 0.1); 6];
        modes.push(mode((0.0, 0.0), (0.0, 0.0), 0.9));
        assert_eq!(jp(modes).miss(step), Some(1.0));
    }

    #[test]
    fn invalid_ground_truth_is_not_measured() {
        let config = MetricsConfig::default();
        let mut tracks = vec![driving(0.0, 0.0, 12.0), driving(0.0, 10.0, 12.0)];
        let step = &config.step_configurations[0];
        let m = Mode {
            confidence: 1.0,
            trajectories: vec![path(&config, &tracks[0], 0.0, 0.0), path(&config, &tracks[1], 0.0, 0.0)],
        };
        tracks[1].states[40].valid = false;
        let j = JointPrediction { config: &config, tracks: &tracks, agents: vec![0, 1], modes: vec![m] };
        assert_eq!(j.miss(step), None);
        assert_eq!(j.min_displacement(5, true), None);
        // ADE skips the invalid step but still measures.
        assert_eq!(j.min_displacement(5, false), Some(0.0));
        assert!(j.precision_samples(step).unwrap().hard.samples.is_empty());
    }

    #[test]
    fn overlap_uses_the_top_mode_and_other_agents() {
        let config = MetricsConfig::default();
        // Agent 1 drives 3 m to the side of agent 0 (no overlap); a third
        // agent parks ahead of agent 0's path.
        let mut parked = driving(40.0, 0.0, 0.0);
        parked.agent_type = AgentType::Vehicle;
        let tracks = vec![driving(0.0, 0.0, 10.0), driving(0.0, 3.0, 10.0), parked];
        let exact = |c| Mode {
            confidence: c,
            trajectories: vec![path(&config, &tracks[0], 0.0, 0.0), path(&config, &tracks[1], 0.0, 0.0)],
        };
        let swerve = |c| Mode {
            confidence: c,
            trajectories: vec![path(&config, &tracks[0], 0.0, 3.0), path(&config, &tracks[1], 0.0, 0.0)],
        };
        let jp = |modes| JointPrediction { config: &config, tracks: &tracks, agents: vec![0, 1], modes };
        // The truth drives into the parked car at x = 40 m after 4 s: not
        // before 3 s (step 5), but by 5 s.
        assert_eq!(jp(vec![exact(1.0)]).overlap(5), 0.0);
        assert_eq!(jp(vec![exact(1.0)]).overlap(9), 1.0);
        // Swerving onto agent 1's lane overlaps agent 1's ground truth.
        assert_eq!(jp(vec![exact(0.4), swerve(0.6)]).overlap(5), 1.0);
        assert_eq!(jp(vec![exact(0.6), swerve(0.4)]).overlap(5), 0.0);
    }

    #[test]
    fn soft_samples_drop_repeated_matches() {
        let config = MetricsConfig::default();
        let tracks = vec![driving(0.0, 0.0, 12.0), driving(0.0, 10.0, 12.0)];
        let m = |dx, c| Mode {
            confidence: c,
            trajectories: vec![path(&config, &tracks[0], dx, 0.0), path(&config, &tracks[1], 0.0, 0.0)],
        };
        let j = JointPrediction {
            config: &config,
            tracks: &tracks,
            agents: vec![0, 1],
            modes: vec![m(0.5, 0.2), m(5.0, 0.5), m(0.0, 0.3)],
        };
        let s = j.precision_samples(&config.step_configurations[0]).unwrap();
        assert_eq!(s.bucket, TrajectoryType::Straight);
        let flags = |b: &Bucket| b.samples.iter().map(|s| (s.confidence, s.true_positive)).collect::<Vec<_>>();
        assert_eq!(flags(&s.hard), [(0.5, false), (0.3, true), (0.2, false)]);
        assert_eq!(flags(&s.soft), [(0.5, false), (0.3, true)]);
        assert_eq!((s.hard.num_ground_truth, s.soft.num_ground_truth), (1, 1));
    }

    #[test]
    fn headings_follow_the_path() {
        let p = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]];
        assert_eq!(path_heading(&p, 0), 0.0);
        assert!((path_heading(&p, 1) - std::f64::consts::FRAC_PI_4).abs() < 1e-12);
        assert!((path_heading(&p, 2) - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        // Around ±pi the circular mean does not flip to 0.
        let q = [[0.0, 0.0], [-1.0, 0.01], [-2.0, 0.0]];
        assert!((path_heading(&q, 1).abs() - std::f64::consts::PI).abs() < 1e-9);
    }
}

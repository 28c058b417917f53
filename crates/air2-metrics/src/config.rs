//! The metric configuration: the official `MotionMetricsConfig` with the 2021
//! interaction challenge's values as defaults.
//!
//! Thresholds and speed bounds are `f32` because the official proto stores
//! them as `float`: the op compares against `1.8f` widened to double
//! (1.7999999523162842), and the reference files print exactly that.

use serde::{Deserialize, Serialize};

use super::MetricsError;

/// One measurement horizon: the metrics are computed as if the prediction
/// ended at `measurement_step` (0-based, at `prediction_steps_per_second`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StepConfig {
    pub measurement_step: usize,
    /// Metres, in the ground-truth heading frame, before speed scaling.
    pub lateral_miss_threshold: f32,
    pub longitudinal_miss_threshold: f32,
}

/// The official `MotionMetricsConfig`; [`Default`] is the challenge config
/// (docs/method.md §9).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MetricsConfig {
    pub track_steps_per_second: usize,
    pub prediction_steps_per_second: usize,
    /// Index of the current step in every track (history before it).
    pub track_history_samples: usize,
    /// Future steps in every track and points in every predicted trajectory.
    pub track_future_samples: usize,
    /// m/s; below it the miss thresholds scale by `speed_scale_lower`.
    pub speed_lower_bound: f32,
    /// m/s; above it the miss thresholds scale by `speed_scale_upper`.
    pub speed_upper_bound: f32,
    pub speed_scale_lower: f32,
    pub speed_scale_upper: f32,
    pub step_configurations: Vec<StepConfig>,
    /// Only the first this many joint modes of a prediction count (K of minADE@K).
    pub max_predictions: usize,
}

impl Default for MetricsConfig {
    fn default() -> Self {
        let step = |measurement_step, lateral_miss_threshold, longitudinal_miss_threshold| StepConfig {
            measurement_step,
            lateral_miss_threshold,
            longitudinal_miss_threshold,
        };
        Self {
            track_steps_per_second: 10,
            prediction_steps_per_second: 2,
            track_history_samples: 10,
            track_future_samples: 80,
            speed_lower_bound: 1.4,
            speed_upper_bound: 11.0,
            speed_scale_lower: 0.5,
            speed_scale_upper: 1.0,
            step_configurations: vec![step(5, 1.0, 2.0), step(9, 1.8, 3.6), step(15, 3.0, 6.0)],
            max_predictions: 6,
        }
    }
}

impl MetricsConfig {
    /// The checks of the official `ValidateConfig`, plus what would make this
    /// implementation divide by zero or index out of range.
    pub fn validate(&self) -> Result<(), MetricsError> {
        let bad = |reason: String| Err(MetricsError::Config(reason));
        if self.track_steps_per_second == 0 || self.prediction_steps_per_second == 0 {
            return bad("track_steps_per_second and prediction_steps_per_second must be positive".into());
        }
        if self.prediction_steps_per_second > self.track_steps_per_second
            || !self.track_steps_per_second.is_multiple_of(self.prediction_steps_per_second)
        {
            return bad(format!(
                "track_steps_per_second ({}) must be an integer multiple of prediction_steps_per_second ({})",
                self.track_steps_per_second, self.prediction_steps_per_second
            ));
        }
        if self.prediction_steps() == 0 {
            return bad("track_future_samples leaves no prediction step".into());
        }
        if self.max_predictions == 0 {
            return bad("max_predictions must be positive".into());
        }
        let finite = [self.speed_lower_bound, self.speed_upper_bound, self.speed_scale_lower, self.speed_scale_upper];
        if finite.iter().any(|v| !v.is_finite()) || self.speed_lower_bound >= self.speed_upper_bound {
            return bad("speed bounds must be finite with speed_lower_bound < speed_upper_bound".into());
        }
        if self.step_configurations.is_empty() {
            return bad("step_configurations is empty".into());
        }
        for (i, s) in self.step_configurations.iter().enumerate() {
            if s.measurement_step >= self.prediction_steps() {
                return bad(format!(
                    "step_configurations[{i}].measurement_step {} is not a prediction step (0..{})",
                    s.measurement_step,
                    self.prediction_steps()
                ));
            }
            if self.step_configurations[..i].iter().any(|o| o.measurement_step == s.measurement_step) {
                return bad(format!("step_configurations[{i}]: measurement_step {} repeats", s.measurement_step));
            }
            if !(s.lateral_miss_threshold.is_finite() && s.longitudinal_miss_threshold.is_finite()) {
                return bad(format!("step_configurations[{i}]: thresholds must be finite"));
            }
        }
        Ok(())
    }

    /// Track steps per prediction step (5).
    pub fn ratio(&self) -> usize {
        self.track_steps_per_second / self.prediction_steps_per_second
    }

    /// Points of a trajectory the op evaluates (16).
    pub fn prediction_steps(&self) -> usize {
        self.track_future_samples * self.prediction_steps_per_second / self.track_steps_per_second
    }

    /// States every track must have (91).
    pub fn track_len(&self) -> usize {
        self.track_history_samples + self.track_future_samples + 1
    }

    /// The track step a prediction step refers to (the official
    /// `PredictionToTrackStep`): 0 -> 15, 15 -> 90.
    pub fn track_step(&self, prediction_step: usize) -> usize {
        (prediction_step + 1) * self.ratio() + self.track_history_samples
    }

    /// Index into a full-rate (10 Hz) predicted trajectory of a prediction
    /// step: 0 -> 4, 15 -> 79.
    pub fn future_index(&self, prediction_step: usize) -> usize {
        (prediction_step + 1) * self.ratio() - 1
    }

    /// Seconds from now to a measurement step (3, 5, 8).
    pub fn horizon_s(&self, measurement_step: usize) -> f64 {
        (measurement_step + 1) as f64 / self.prediction_steps_per_second as f64
    }

    /// The miss-threshold scale for an agent moving at `speed` m/s now (the
    /// official `SpeedScaleFactor`): slow agents get tighter thresholds.
    pub fn speed_scale(&self, speed: f64) -> f64 {
        let (lo, hi) = (f64::from(self.speed_lower_bound), f64::from(self.speed_upper_bound));
        let (scale_lo, scale_hi) = (f64::from(self.speed_scale_lower), f64::from(self.speed_scale_upper));
        if speed < lo {
            scale_lo
        } else if speed > hi {
            scale_hi
        } else {
            scale_lo + (scale_hi - scale_lo) * ((speed - lo) / (hi - lo))
        }
    }

    /// The config in protobuf text format, as the official tools print it
    /// (the reference `.metrics.json` files carry this string).
    pub fn to_text(&self) -> String {
        let mut s = format!(
            "track_steps_per_second: {}\nprediction_steps_per_second: {}\ntrack_history_samples: {}\n\
             track_future_samples: {}\nspeed_lower_bound: {}\nspeed_upper_bound: {}\nspeed_scale_lower: {}\n\
             speed_scale_upper: {}\n",
            self.track_steps_per_second,
            self.prediction_steps_per_second,
            self.track_history_samples,
            self.track_future_samples,
            text_float(self.speed_lower_bound),
            text_float(self.speed_upper_bound),
            text_float(self.speed_scale_lower),
            text_float(self.speed_scale_upper),
        );
        for step in &self.step_configurations {
            s += &format!(
                "step_configurations {{\n  measurement_step: {}\n  lateral_miss_threshold: {}\n  \
                 longitudinal_miss_threshold: {}\n}}\n",
                step.measurement_step,
                text_float(step.lateral_miss_threshold),
                text_float(step.longitudinal_miss_threshold),
            );
        }
        s + &format!("max_predictions: {}\n", self.max_predictions)
    }
}

/// A float as protobuf text format prints it: the shortest decimal that
/// round-trips as f32, always with a fractional part ("11.0", "1.8").
fn text_float(v: f32) -> String {
    let s = v.to_string();
    if s.contains(['.', 'e', 'E', 'i', 'N']) { s } else { s + ".0" }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The joint decoding checks collisions at `geometry::metric_steps`; the
    /// metric's own default steps must be that list.
    #[test]
    fn the_default_steps_are_the_ones_the_decoding_checks() {
        let c = MetricsConfig::default();
        let ours: Vec<usize> = (0..c.prediction_steps()).map(|p| c.future_index(p)).collect();
        assert_eq!(ours, air2_core::geometry::metric_steps().collect::<Vec<_>>());
    }

    #[test]
    fn defaults_are_the_challenge_config() {
        let c = MetricsConfig::default();
        c.validate().unwrap();
        assert_eq!(c.prediction_steps(), 16);
        assert_eq!(c.track_len(), 91);
        assert_eq!((c.track_step(0), c.track_step(5), c.track_step(15)), (15, 40, 90));
        assert_eq!((c.future_index(0), c.future_index(15)), (4, 79));
        assert_eq!(
            c.step_configurations.iter().map(|s| c.horizon_s(s.measurement_step)).collect::<Vec<_>>(),
            [3.0, 5.0, 8.0]
        );
        assert!(c.to_text().starts_with("track_steps_per_second: 10\nprediction_steps_per_second: 2\n"));
        assert!(c.to_text().contains("speed_upper_bound: 11.0\n"));
        assert!(c.to_text().contains("  lateral_miss_threshold: 1.8\n"));
        assert!(c.to_text().ends_with("}\nmax_predictions: 6\n"));
    }

    #[test]
    fn miss_thresholds_scale_with_speed() {
        let c = MetricsConfig::default();
        // Below 1.4 m/s: half the thresholds; above 11 m/s: the full ones.
        assert_eq!(c.speed_scale(0.0), 0.5);
        assert_eq!(c.speed_scale(1.3), 0.5);
        assert_eq!(c.speed_scale(11.5), 1.0);
        assert_eq!(c.speed_scale(40.0), 1.0);
        // Linear in between: halfway (6.2 m/s) gives 0.75.
        let lo = f64::from(1.4f32);
        let hi = f64::from(11.0f32);
        assert!((c.speed_scale((lo + hi) / 2.0) - 0.75).abs() < 1e-12);
        assert!((c.speed_scale(hi) - 1.0).abs() < 1e-12);
        assert!((c.speed_scale(lo) - 0.5).abs() < 1e-12);
    }

    #[test]
    fn invalid_configs_are_named() {
        let mut c = MetricsConfig { prediction_steps_per_second: 3, ..MetricsConfig::default() };
        assert!(c.validate().unwrap_err().to_string().contains("integer multiple"));
        c = MetricsConfig::default();
        c.step_configurations[2].measurement_step = 16;
        assert!(c.validate().unwrap_err().to_string().contains("measurement_step 16"));
        c = MetricsConfig { speed_upper_bound: 1.0, ..MetricsConfig::default() };
        assert!(c.validate().is_err());
        c = MetricsConfig { max_predictions: 0, ..MetricsConfig::default() };
        assert!(c.validate().is_err());
    }
}

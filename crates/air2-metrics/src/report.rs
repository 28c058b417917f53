//! The metrics file: the layout of the reference `.metrics.json` (what the
//! official op reports per breakdown, and the oracle's averages), plus soft
//! mAP and the per-bucket APs, which the op computes but does not output.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// The five official metrics of a breakdown or an average, and soft mAP.
/// A breakdown that received no prediction has -1 everywhere, as the op
/// reports it; so has an average over no present breakdown.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MetricValues {
    #[serde(rename = "minADE")]
    pub min_ade: f64,
    #[serde(rename = "minFDE")]
    pub min_fde: f64,
    #[serde(rename = "MissRate")]
    pub miss_rate: f64,
    #[serde(rename = "OverlapRate")]
    pub overlap_rate: f64,
    #[serde(rename = "mAP")]
    pub map: f64,
    /// Not in the official output: mAP that ignores a scene's second and
    /// later matching modes instead of counting them as false positives.
    /// Reads as -1 from a file without it (an official one).
    #[serde(rename = "softmAP", default = "absent")]
    pub soft_map: f64,
}

fn absent() -> f64 {
    -1.0
}

impl MetricValues {
    pub const ABSENT: MetricValues =
        MetricValues { min_ade: -1.0, min_fde: -1.0, miss_rate: -1.0, overlap_rate: -1.0, map: -1.0, soft_map: -1.0 };

    /// Plain means (the leaderboard's averaging); [`Self::ABSENT`] when empty.
    pub fn mean<'a>(values: impl IntoIterator<Item = &'a MetricValues>) -> MetricValues {
        let v: Vec<&MetricValues> = values.into_iter().collect();
        if v.is_empty() {
            return Self::ABSENT;
        }
        let mean = |f: fn(&MetricValues) -> f64| v.iter().map(|m| f(m)).sum::<f64>() / v.len() as f64;
        MetricValues {
            min_ade: mean(|m| m.min_ade),
            min_fde: mean(|m| m.min_fde),
            miss_rate: mean(|m| m.miss_rate),
            overlap_rate: mean(|m| m.overlap_rate),
            map: mean(|m| m.map),
            soft_map: mean(|m| m.soft_map),
        }
    }
}

/// One (object type, horizon) breakdown.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Breakdown {
    /// `TYPE_VEHICLE_5` and so on: type and measurement step.
    pub name: String,
    pub object_type: String,
    pub measurement_step: usize,
    pub horizon_s: f64,
    /// The configured thresholds (float32, widened).
    pub lateral_miss_threshold: f64,
    pub longitudinal_miss_threshold: f64,
    #[serde(flatten)]
    pub metrics: MetricValues,
    /// False iff no pair of this type was scored (all metrics -1).
    pub present: bool,
    /// Not in the official output: AP of each trajectory-shape bucket that
    /// received samples (mAP is their mean), by official bucket name.
    #[serde(rename = "AP_by_trajectory_type", default)]
    pub ap_by_trajectory_type: BTreeMap<String, f64>,
}

/// What was scored.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Inputs {
    pub num_scenarios: usize,
    /// [B, 1, K, N, 16, 2] of the op's input.
    pub prediction_trajectory_shape: Vec<usize>,
    /// [B, A, 91, 7] of the op's input.
    pub ground_truth_trajectory_shape: Vec<usize>,
    pub scenarios: Vec<ScenarioInput>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ScenarioInput {
    pub scenario_id: String,
    pub object_ids: Vec<i64>,
    pub num_modes: usize,
}

/// The whole metrics file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MetricsReport {
    /// Vehicle, pedestrian, cyclist, each at every configured horizon.
    pub breakdowns: Vec<Breakdown>,
    pub average_over_present_breakdowns: MetricValues,
    /// "3s", "5s", "8s": mean over the types present at that horizon.
    pub per_horizon_average_over_types: BTreeMap<String, MetricValues>,
    /// "TYPE_VEHICLE", ...: mean over the horizons present for that type.
    pub per_type_average_over_horizons: BTreeMap<String, MetricValues>,
    /// The headline number: `average_over_present_breakdowns.mAP`.
    #[serde(rename = "mAP_averaged")]
    pub map_averaged: f64,
    pub note: String,
    /// The configuration in protobuf text format.
    pub config: String,
    pub inputs: Inputs,
    /// What computed the numbers.
    pub package: BTreeMap<String, String>,
}

pub(crate) const NOTE: &str = "Averages are plain means over the (object type, horizon) breakdowns that are present \
                               (op value != -1), as on the leaderboard where all 9 are present.";

impl MetricsReport {
    /// Fills in the averages from the breakdowns.
    pub(crate) fn new(breakdowns: Vec<Breakdown>, horizons: &[(usize, f64)], config: String, inputs: Inputs) -> Self {
        let present: Vec<&Breakdown> = breakdowns.iter().filter(|b| b.present).collect();
        let average = MetricValues::mean(present.iter().map(|b| &b.metrics));
        let per_horizon = horizons
            .iter()
            .map(|&(step, horizon)| {
                let of = present.iter().filter(|b| b.measurement_step == step).map(|b| &b.metrics);
                (format!("{horizon}s"), MetricValues::mean(of))
            })
            .collect();
        let mut per_type = BTreeMap::new();
        for b in &breakdowns {
            per_type.entry(b.object_type.clone()).or_insert_with(|| {
                MetricValues::mean(present.iter().filter(|o| o.object_type == b.object_type).map(|o| &o.metrics))
            });
        }
        let package = BTreeMap::from([
            ("air2".to_string(), env!("CARGO_PKG_VERSION").to_string()),
            ("reference".to_string(), "waymo-open-dataset-tf-2-12-0 1.6.7 py_metrics_ops.motion_metrics".to_string()),
        ]);
        MetricsReport {
            map_averaged: average.map,
            breakdowns,
            average_over_present_breakdowns: average,
            per_horizon_average_over_types: per_horizon,
            per_type_average_over_horizons: per_type,
            note: NOTE.to_string(),
            config,
            inputs,
            package,
        }
    }

    /// Pretty JSON (one-space indent like the reference files) and a newline.
    pub fn to_json(&self) -> String {
        let mut out = Vec::new();
        let mut ser =
            serde_json::Serializer::with_formatter(&mut out, serde_json::ser::PrettyFormatter::with_indent(b" "));
        self.serialize(&mut ser).expect("a report serializes");
        String::from_utf8(out).expect("JSON is UTF-8") + "\n"
    }
}

//! `air2-train score`: the official WOMD joint metrics (docs/method.md §9) of a
//! predictions file against the TFRecord of scenarios it was made for, as
//! JSON in the layout of the official tooling's `.metrics.json` (see
//! `air2_metrics`).

use std::path::Path;

use anyhow::Context;

use air2_metrics::{MetricsConfig, Predictions, load_scenes, score};

/// Scores `predictions` against `scenarios`; writes the metrics JSON to
/// `out`, or to stdout without one.
pub fn run(scenarios: &Path, predictions_path: &Path, out: Option<&Path>) -> anyhow::Result<()> {
    let scenes = load_scenes(scenarios).with_context(|| format!("reading {}", scenarios.display()))?;
    let predictions = Predictions::load(predictions_path)?;
    let report = score(&scenes, &predictions, &MetricsConfig::default())
        .with_context(|| format!("scoring {} against {}", predictions_path.display(), scenarios.display()))?;
    let json = report.to_json();
    match out {
        Some(path) => std::fs::write(path, &json).with_context(|| format!("writing {}", path.display()))?,
        None => print!("{json}"),
    }
    tracing::info!(
        scenarios = report.inputs.num_scenarios,
        map_averaged = report.map_averaged,
        min_ade = report.average_over_present_breakdowns.min_ade,
        miss_rate = report.average_over_present_breakdowns.miss_rate,
        "scored"
    );
    Ok(())
}

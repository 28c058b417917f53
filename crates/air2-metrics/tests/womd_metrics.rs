//! Conformance with the official WOMD joint metrics: every
//! `../shared/womd/metrics/*.predictions.json` is scored against its TFRecord
//! and every value of the matching `.metrics.json` (written by the official
//! op through the reference oracle) is compared: numbers to 1e-4 absolute,
//! strings and booleans exactly. Only `package` (which software wrote the
//! file) may differ; our own extra fields (soft mAP, per-bucket AP) are not in
//! the reference and are not compared.
//!
//! ../shared exists on the project's machines, not in a user's clone: there
//! the test prints why it skips and passes; under `CI` it fails.

use std::collections::HashMap;
use std::path::PathBuf;

use air2_core::scene::Scene;
use air2_metrics::{MetricsConfig, MetricsReport, Predictions, load_scenes, score};
use serde_json::Value;

const TOLERANCE: f64 = 1e-4;

fn shared_metrics() -> Option<PathBuf> {
    air2_core::fixture::shared_data("womd/metrics")
}

/// What a comparison found.
#[derive(Default)]
struct Found {
    numbers: usize,
    max_diff: f64,
    mismatches: Vec<String>,
}

/// Compares `want` (reference) with `got` at `path`.
fn compare(path: &str, want: &Value, got: &Value, found: &mut Found) {
    match (want, got) {
        (Value::Number(w), Value::Number(g)) => {
            let (w, g) = (w.as_f64().unwrap(), g.as_f64().unwrap());
            let d = (w - g).abs();
            found.numbers += 1;
            found.max_diff = found.max_diff.max(d);
            // NaN fails too.
            if d.is_nan() || d > TOLERANCE {
                found.mismatches.push(format!("{path}: reference {w}, got {g} (diff {d:.3e})"));
            }
        }
        (Value::Object(w), Value::Object(g)) => {
            for (k, wv) in w {
                if path.is_empty() && k == "package" {
                    continue;
                }
                let p = if path.is_empty() { k.clone() } else { format!("{path}.{k}") };
                match g.get(k) {
                    Some(gv) => compare(&p, wv, gv, found),
                    None => found.mismatches.push(format!("{p}: missing")),
                }
            }
        }
        (Value::Array(w), Value::Array(g)) => {
            if w.len() != g.len() {
                found.mismatches.push(format!("{path}: {} elements, reference has {}", g.len(), w.len()));
            }
            for (i, (wv, gv)) in w.iter().zip(g).enumerate() {
                compare(&format!("{path}[{i}]"), wv, gv, found);
            }
        }
        (w, g) => {
            if w != g {
                found.mismatches.push(format!("{path}: reference {w}, got {g}"));
            }
        }
    }
}

#[test]
fn every_reference_metric_is_matched() {
    let Some(dir) = shared_metrics() else { return };
    let mut files: Vec<PathBuf> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.to_string_lossy().ends_with(".predictions.json"))
        .collect();
    files.sort();
    assert!(!files.is_empty(), "no predictions files in {}", dir.display());

    let config = MetricsConfig::default();
    let mut scenes: HashMap<String, Vec<Scene>> = HashMap::new();
    let mut failures = Vec::new();
    for predictions_path in &files {
        let name = predictions_path.file_name().unwrap().to_string_lossy().to_string();
        let stem = name.trim_end_matches(".predictions.json");
        let data = stem.split('.').next().unwrap().to_string();
        let scenes = scenes.entry(data.clone()).or_insert_with(|| {
            load_scenes(dir.join(format!("../{data}.tfrecord"))).unwrap_or_else(|e| panic!("{data}.tfrecord: {e}"))
        });
        let predictions = Predictions::load(predictions_path).unwrap();
        let report = score(scenes, &predictions, &config).unwrap_or_else(|e| panic!("{name}: {e}"));

        let reference_path = dir.join(format!("{stem}.metrics.json"));
        let text = std::fs::read_to_string(&reference_path).unwrap();
        // The official file reads as a MetricsReport: same layout.
        let _: MetricsReport = serde_json::from_str(&text).unwrap_or_else(|e| panic!("{stem}.metrics.json: {e}"));
        let want: Value = serde_json::from_str(&text).unwrap();
        let got: Value = serde_json::from_str(&report.to_json()).unwrap();
        let mut found = Found::default();
        compare("", &want, &got, &mut found);
        eprintln!(
            "{stem}: {} numbers, max abs diff {:.3e}, mAP_averaged {}",
            found.numbers, found.max_diff, report.map_averaged
        );
        assert!(found.numbers > 100, "{stem}: only {} numbers compared", found.numbers);
        failures.extend(found.mismatches.into_iter().map(|b| format!("{stem}: {b}")));
    }
    assert!(failures.is_empty(), "{} mismatches:\n{}", failures.len(), failures.join("\n"));
}

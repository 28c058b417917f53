//! `air2-train eval` on the fixture with the built-in models: every method's
//! predictions file is written in the metrics' JSON format and scores to
//! what metrics.json says; an ensemble of one model twice scores like it.

use std::process::Command;

use air2_metrics::{MetricsConfig, Predictions, load_scenes, scene_displacements, score};

const FIXTURE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../tests/fixtures/intersections.tfrecord");
const MODELS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../models");

#[test]
fn eval_writes_scoreable_predictions_for_every_method() {
    let dir = tempfile::tempdir().unwrap();
    let models = dir.path().join("models");
    std::fs::create_dir_all(&models).unwrap();
    std::fs::copy(format!("{MODELS}/air.onnx"), models.join("air.onnx")).unwrap();
    std::fs::copy(format!("{MODELS}/air2.onnx"), models.join("air2-a.onnx")).unwrap();
    std::fs::copy(format!("{MODELS}/air2.onnx"), models.join("air2-b.onnx")).unwrap();
    let out = dir.path().join("eval");
    let png = dir.path().join("worst");
    let o = Command::new(env!("CARGO_BIN_EXE_air2-train"))
        .args(["eval", "--scenarios", FIXTURE, "--concurrency", "2", "--worst", "1", "--models"])
        .arg(&models)
        .arg("--out")
        .arg(&out)
        .arg("--png")
        .arg(&png)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let metrics: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    let scenes = load_scenes(FIXTURE).unwrap();
    for method in ["const_velocity", "marginal_product", "air2", "ensemble"] {
        let p = Predictions::load(out.join(format!("{method}.predictions.json"))).unwrap();
        assert_eq!(p.scenarios.len(), 2, "{method}");
        for s in &p.scenarios {
            assert_eq!(s.modes.len(), 6, "{method}");
            assert!(s.modes.windows(2).all(|w| w[0].confidence >= w[1].confidence), "{method}: sorted");
            assert!(s.modes.iter().all(|m| m.trajectories.len() == 2 && m.trajectories.iter().all(|t| t.len() == 80)));
        }
        let report = score(&scenes, &p, &MetricsConfig::default()).unwrap();
        let written = metrics[method]["mAP_averaged"].as_f64().unwrap();
        assert!((report.map_averaged - written).abs() < 1e-12, "{method}: {} vs {written}", report.map_averaged);
    }
    let (a, e) = (&metrics["air2"], &metrics["ensemble"]);
    for k in ["minADE", "minFDE", "MissRate", "OverlapRate", "mAP"] {
        let (x, y) = (&a["average_over_present_breakdowns"][k], &e["average_over_present_breakdowns"][k]);
        assert!((x.as_f64().unwrap() - y.as_f64().unwrap()).abs() < 1e-6, "{k}: an ensemble of one model twice");
    }
    bootstrap_agrees_with_the_scores(&metrics, &std::fs::read_to_string(out.join("metrics.md")).unwrap());
    worst_is_the_scene_air2_loses_most_on(&png, &out, &scenes);
    let md = std::fs::read_to_string(out.join("metrics.md")).unwrap();
    for method in ["const_velocity", "marginal_product", "air2", "ensemble"] {
        assert!(md.contains(&format!("| `{method}` |")), "{md}");
    }
    // The per-type table: a row per method and type present, with that
    // type's mean over horizons from metrics.json.
    let types = md.split("Per object type").nth(1).expect("a per-type table");
    for (t, key) in [("vehicle", "TYPE_VEHICLE"), ("pedestrian", "TYPE_PEDESTRIAN"), ("cyclist", "TYPE_CYCLIST")] {
        // Absent types are listed with -1 everywhere.
        let Some(v) =
            metrics["air2"]["per_type_average_over_horizons"].get(key).filter(|v| v["mAP"].as_f64() >= Some(0.0))
        else {
            assert!(!types.contains(&format!("| {t} (")), "{t} has no pairs: {types}");
            continue;
        };
        let row = types.lines().find(|l| l.starts_with(&format!("| {t} (")) && l.contains("| `air2` |"));
        let row = row.unwrap_or_else(|| panic!("no {t} row for air2: {types}"));
        assert!(row.contains(&format!("| {:.4} |", v["mAP"].as_f64().unwrap())), "{row} vs {v}");
    }
}

/// The bootstrap's full-set mAPs are the methods' scores; the ensemble of
/// one model twice predicts what `air2` does, so on every draw the two tie:
/// differences of exactly 0, never ahead in mAP, never above in overlap. Intervals are ordered and the
/// markdown has both tables.
fn bootstrap_agrees_with_the_scores(metrics: &serde_json::Value, md: &str) {
    let b = &metrics["bootstrap"];
    assert_eq!((b["resamples"].as_u64(), b["scenes"].as_u64()), (Some(1000), Some(2)), "{b}");
    assert_eq!(b["reference"], "air2");
    let average = |name: &str, key: &str| metrics[name]["average_over_present_breakdowns"][key].as_f64().unwrap();
    for m in b["methods"].as_array().unwrap() {
        let name = m["method"].as_str().unwrap();
        assert!((m["map"].as_f64().unwrap() - metrics[name]["mAP_averaged"].as_f64().unwrap()).abs() < 1e-12, "{m}");
        assert!((m["overlap_rate"].as_f64().unwrap() - average(name, "OverlapRate")).abs() < 1e-12, "{m}");
        for i in ["map_interval", "overlap_rate_interval"] {
            assert!(m[i]["low"].as_f64() <= m[i]["high"].as_f64(), "{m}");
        }
    }
    let leads = b["leads"].as_array().unwrap();
    assert_eq!(leads.len(), 3, "air2 against the three other methods: {b}");
    let ensemble = leads.iter().find(|l| l["over"] == "ensemble").unwrap();
    for (d, i) in [("map_difference", "map_interval"), ("overlap_rate_difference", "overlap_rate_interval")] {
        assert_eq!(ensemble[d], 0.0, "{ensemble}");
        assert_eq!((ensemble[i]["low"].as_f64(), ensemble[i]["high"].as_f64()), (Some(0.0), Some(0.0)), "{ensemble}");
    }
    assert_eq!((&ensemble["share_ahead"], &ensemble["share_overlap_no_higher"]), (&0.0.into(), &1.0.into()));
    for l in leads {
        let over = l["over"].as_str().unwrap();
        let want = metrics["air2"]["mAP_averaged"].as_f64().unwrap() - metrics[over]["mAP_averaged"].as_f64().unwrap();
        assert!((l["map_difference"].as_f64().unwrap() - want).abs() < 1e-12, "{l}");
        let want = average("air2", "OverlapRate") - average(over, "OverlapRate");
        assert!((l["overlap_rate_difference"].as_f64().unwrap() - want).abs() < 1e-12, "{l}");
    }
    assert!(md.contains("| `air2` against | mAP difference |") && md.contains("| `ensemble` | +0.0000 |"), "{md}");
}

/// `--png DIR --worst 1`: DIR/worst.md names the scene with the largest
/// per-scene minFDE at 8 s of `air2` minus `const_velocity`, recomputed here
/// from the predictions files by the metric's own per-scene function, and
/// its picture is there.
fn worst_is_the_scene_air2_loses_most_on(
    png: &std::path::Path,
    out: &std::path::Path,
    scenes: &[air2_core::scene::Scene],
) {
    let config = MetricsConfig::default();
    let fde = |method: &str| -> Vec<(String, f64)> {
        let p = Predictions::load(out.join(format!("{method}.predictions.json"))).unwrap();
        p.scenarios
            .iter()
            .map(|s| {
                let scene = scenes.iter().find(|c| c.scenario_id == s.scenario_id).unwrap();
                let d = scene_displacements(scene, s, &config).unwrap();
                (s.scenario_id.clone(), d[2].min_fde().expect("the fixture's tracks reach 8 s"))
            })
            .collect()
    };
    let (air2, cv) = (fde("air2"), fde("const_velocity"));
    let worst = air2.iter().zip(&cv).max_by(|a, b| (a.0.1 - a.1.1).total_cmp(&(b.0.1 - b.1.1))).unwrap();
    let md = std::fs::read_to_string(png.join("worst.md")).unwrap();
    let rows: Vec<&str> = md.lines().filter(|l| l.starts_with("| 1 ") || l.starts_with("| 2 ")).collect();
    assert_eq!(rows.len(), 1, "--worst 1: one row\n{md}");
    let ((id, fa), (_, fv)) = worst;
    let want = format!("| 1 | `{id}` |");
    assert!(rows[0].starts_with(&want), "{want} in\n{md}");
    let numbers = format!("| 8 | {fa:.3} | {fv:.3} | {:+.3} | [1-{id}.png](1-{id}.png) |", fa - fv);
    assert!(rows[0].ends_with(&numbers), "{numbers} in\n{md}");
    let picture = tiny_skia::Pixmap::load_png(png.join(format!("1-{id}.png"))).unwrap();
    assert_eq!((picture.width(), picture.height()), (800, 800));
}

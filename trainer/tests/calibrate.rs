//! `air2-train calibrate` and `air2-train sensitivity` on the fixture with the
//! built-in models: the calibrated copy carries the grid's best decoding and
//! the same weights, and the sensitivity blends lower the losses by exactly
//! what the blend implies.

use std::path::Path;
use std::process::Command;

use air2_core::contract::{Decoding, ModelMetadata};

const FIXTURE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../tests/fixtures/intersections.tfrecord");
const MODELS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../models");

fn run(args: &[&str]) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_air2-train")).args(args).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8(o.stdout).unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn calibrate_writes_the_best_decoding_of_its_grid_into_a_copy_of_the_model() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("cal").join("air2.onnx");
    let printed = run(&[
        "calibrate",
        "--models",
        MODELS,
        "--scenarios",
        FIXTURE,
        "--out",
        s(&out),
        "--temperatures",
        "0.5,2",
        "--penalties",
        "1,0",
        "--version",
        "test-cal",
        "--concurrency",
        "2",
    ]);
    assert!(printed.contains("(chosen)"), "{printed}");
    let original = std::fs::read(format!("{MODELS}/air2.onnx")).unwrap();
    let written = std::fs::read(&out).unwrap();
    let (before, after) = (ModelMetadata::from_onnx(&original).unwrap(), ModelMetadata::from_onnx(&written).unwrap());
    assert_eq!(after.version, "test-cal");
    assert_eq!((after.raster.clone(), after.anchors.clone()), (before.raster.clone(), before.anchors.clone()));
    let grid = after.training["calibration"]["grid"].as_array().unwrap().clone();
    assert_eq!(grid.len(), 4, "every point of the grid is recorded");
    let best = grid.iter().map(|t| t["map"].as_f64().unwrap()).fold(f64::NEG_INFINITY, f64::max);
    let chosen = grid
        .iter()
        .find(|t| {
            t["temperature"].as_f64().unwrap() as f32 == after.decoding.temperature
                && t["collision_penalty"].as_f64().unwrap() as f32 == after.decoding.collision_penalty
        })
        .expect("the written decoding is a grid point");
    assert_eq!(chosen["map"].as_f64().unwrap(), best, "the best mAP of the grid is kept");
    assert_ne!(after.decoding, Decoding::default(), "T = 1 with no penalty was not in the grid");
    // Only the metadata changed: the same graph and weights, and ONNX
    // Runtime loads it as an AIR² model.
    use prost::Message;
    let graph = |b: &[u8]| air2_core::proto::onnx::ModelProto::decode(b).unwrap().graph;
    assert_eq!(graph(&original), graph(&written));
    let opts = air2::runtime::SessionOptions::default();
    assert_eq!(air2::inference::read_metadata(&written, &opts).unwrap().decoding, after.decoding);
}

#[test]
fn sensitivity_blends_lower_each_loss_and_suggest_a_weight_ratio() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("sensitivity.json");
    let printed = run(&["sensitivity", "--models", MODELS, "--scenarios", FIXTURE, "--out", s(&json)]);
    assert!(printed.contains("Suggested w_cls / w_reg"), "{printed}");
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let f = |a: &str, b: &str| r[a][b].as_f64().unwrap();
    // Moving every assigned trajectory 10% of the way to the truth scales
    // each error by 0.9, so the squared error by 0.81 exactly.
    let (reg, reg_blended) = (f("as_predicted", "reg_loss"), f("trajectories_blended", "reg_loss"));
    assert!(reg > 0.0);
    assert!((reg_blended / reg - 0.81).abs() < 1e-9, "{reg_blended} / {reg}");
    // Mass moved onto the true cell raises it and its row and column.
    assert!(f("confidences_blended", "cls_loss") < f("as_predicted", "cls_loss"));
    let (g_cls, g_reg) = (r["map_gain_per_cls_loss"].as_f64().unwrap(), r["map_gain_per_reg_loss"].as_f64().unwrap());
    let expected_cls = (f("confidences_blended", "map") - f("as_predicted", "map"))
        / (f("as_predicted", "cls_loss") - f("confidences_blended", "cls_loss"));
    assert!((g_cls - expected_cls).abs() < 1e-12);
    // The grid diagnostics count every agent of both fixture scenes.
    let confusion = &r["grid_medians"]["manoeuvre_confusion_true_by_top_cell"];
    let counted: u64 =
        confusion.as_array().unwrap().iter().flat_map(|row| row.as_array().unwrap()).map(|v| v.as_u64().unwrap()).sum();
    assert_eq!(counted, 4, "{confusion}");
    let rank = r["grid_medians"]["true_cell_rank"].as_f64().unwrap();
    assert!(rank >= 0.0 && rank < r["grid_medians"]["cells"].as_f64().unwrap());
    if g_reg != 0.0 {
        assert!(
            (r["suggested_w_cls_over_w_reg"].as_f64().unwrap() - g_cls / g_reg).abs() < 1e-9 * (g_cls / g_reg).abs()
        );
    }
}

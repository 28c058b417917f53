//! Every command that reads scenario files copes with scenes it cannot use:
//! on a TFRecord of generated fixture scenes with a perception glitch on a
//! background track (read as invalid and counted), a scene whose pair has one
//! in its history (refused, so skipped), one without a predictable pair, one
//! whose `objects_of_interest` is empty (the pair then comes from
//! `tracks_to_predict`) and one malformed record, each command succeeds,
//! names every skipped scene with its reason in a warning, and prints (and
//! writes into its JSON or markdown output) how many scenes it used and
//! skipped and how many impossible states it ignored.

use std::path::Path;
use std::process::Command;

use air2_core::fixture::{FixtureSpec, scenario};
use air2_core::proto::waymo::Scenario;

const MODELS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../models");

/// Writes the mixed file; returns its path.
fn mixed_file(dir: &Path) -> std::path::PathBuf {
    let with = |seed: u64, id: &str, f: &dyn Fn(&mut Scenario)| {
        let mut s = scenario(&FixtureSpec::small(seed));
        s.scenario_id = Some(id.into());
        f(&mut s);
        s
    };
    // Tracks 0 and 1 are the pair and the tracks to predict; track 3 is a
    // background agent valid throughout.
    let scenes = [
        with(1, "good-1", &|_| {}),
        with(2, "good-2", &|_| {}),
        with(3, "good-3", &|_| {}),
        with(4, "background-glitch", &|s| s.tracks[3].states[6].velocity_x = Some(108.0)),
        with(5, "no-objects-of-interest", &|s| s.objects_of_interest.clear()),
        with(6, "one-of-interest", &|s| s.objects_of_interest.truncate(1)),
        with(7, "pair-glitch", &|s| s.tracks[1].states[8].velocity_x = Some(108.0)),
        with(8, "malformed", &|s| s.tracks[3].states[5].velocity_x = Some(f32::NAN)),
    ];
    let path = dir.join("mixed.tfrecord");
    let mut w = air2_core::tfrecord::RecordWriter::create(&path).unwrap();
    for s in &scenes {
        w.write_scenario(s).unwrap();
    }
    w.into_inner().unwrap();
    path
}

/// Runs the trainer; it must succeed. Returns (stdout, stderr).
fn run(args: &[&str]) -> (String, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_air2-train")).args(args).env("NO_COLOR", "1").output().unwrap();
    let (out, err) = (String::from_utf8(o.stdout).unwrap(), String::from_utf8_lossy(&o.stderr).into_owned());
    assert!(o.status.success(), "{args:?}:\n{err}");
    (out, err)
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The skipped scenes are named in warnings with their reasons.
fn assert_warned(err: &str, scenes: &[(&str, &str)]) {
    for (id, reason) in scenes {
        assert!(
            err.lines().any(|l| l.contains("scene skipped") && l.contains(id) && l.contains(reason)),
            "no warning naming {id} ({reason}):\n{err}"
        );
    }
}

const PAIR_SKIPS: [(&str, &str); 3] =
    [("one-of-interest", "must name exactly 2 agents"), ("pair-glitch", "108"), ("malformed", "not a valid scene")];

fn models(dir: &Path) -> std::path::PathBuf {
    let m = dir.join("models");
    std::fs::create_dir_all(&m).unwrap();
    for f in ["air.onnx", "air2.onnx"] {
        std::fs::copy(format!("{MODELS}/{f}"), m.join(f)).unwrap();
    }
    m
}

#[test]
fn inspect_reports_every_record_and_skips_only_the_malformed_one() {
    let dir = tempfile::tempdir().unwrap();
    let file = mixed_file(dir.path());
    let (out, err) = run(&["inspect", "--scenarios", s(&file)]);
    let lines: Vec<serde_json::Value> = out.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines.len(), 9, "a line per record and the summary:\n{out}");
    assert_eq!(lines[8], serde_json::json!({"scenes_used": 7, "scenes_skipped": 1, "implausible_states_ignored": 2}));
    assert_eq!(lines[3]["implausible_states"][0]["field"], "scenario.tracks[3].states[6].velocity_x");
    assert!(lines[4]["pair"].is_array(), "from tracks_to_predict: {}", lines[4]);
    assert!(lines[5]["pair_error"].as_str().unwrap().contains("exactly 2"), "{}", lines[5]);
    assert!(lines[6]["pair_error"].as_str().unwrap().contains("108"), "{}", lines[6]);
    assert_eq!((lines[7]["index"].as_u64(), lines[7]["scenario_id"].as_str()), (Some(7), Some("malformed")));
    assert!(lines[7]["skipped"].as_str().unwrap().contains("velocity_x"), "{}", lines[7]);
    assert_warned(&err, &PAIR_SKIPS[2..]);
}

#[test]
fn stats_and_simulate_count_what_they_use() {
    let dir = tempfile::tempdir().unwrap();
    let file = mixed_file(dir.path());
    let json = dir.path().join("stats.json");
    let (out, err) = run(&["stats", "--scenarios", s(&file), "--json", s(&json)]);
    assert!(out.contains("scenes: 5 used, 3 skipped, 1 implausible states ignored"), "{out}");
    assert!(out.contains("| scenes used / skipped | 5 / 3 |"), "{out}");
    assert_warned(&err, &PAIR_SKIPS);
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let scenes = &v["files"][0]["scenes"];
    assert_eq!((scenes["used"].as_u64(), scenes["skipped"].as_u64()), (Some(5), Some(3)));
    assert_eq!(scenes["implausible_states_ignored"], 1);
    assert_eq!(v["files"][0]["pair_agents"], 10);

    // simulate checks what it writes as a reader will read it.
    let sim = dir.path().join("sim.tfrecord");
    let (out, _) = run(&["simulate", "--scenarios", "3", "--seed", "4", "--out", s(&sim)]);
    assert!(out.contains("scenes: 3 used, 0 skipped, 0 implausible states ignored (of 3 written)"), "{out}");
    let (out, _) = run(&["simulate", "--scenarios", "3", "--seed", "4", "--out", s(&sim), "--stats"]);
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!((v["scenes"]["used"].as_u64(), v["scenes"]["skipped"].as_u64()), (Some(3), Some(0)), "{out}");
}

#[test]
fn examples_skip_the_scenes_that_give_no_example() {
    let dir = tempfile::tempdir().unwrap();
    let file = mixed_file(dir.path());
    let meta = |name: &str| -> serde_json::Value {
        serde_json::from_str(&std::fs::read_to_string(dir.path().join(name).join("meta.json")).unwrap()).unwrap()
    };
    // Marginal: every track to predict of each valid scene, except the one
    // with the glitch in its history.
    let (out, err) = run(&["examples", "--scenarios", s(&file), "--out", s(&dir.path().join("m"))]);
    assert!(out.contains("scenes: 7 used, 1 skipped, 2 implausible states ignored"), "{out}");
    assert_warned(&err, &PAIR_SKIPS[2..]);
    let m = meta("m");
    assert_eq!((m["rows"].as_u64(), m["dropped_corrupt"].as_u64()), (Some(13), Some(1)), "{m}");
    assert_eq!((m["scenes"]["used"].as_u64(), m["scenes"]["skipped"].as_u64()), (Some(7), Some(1)));
    // Interaction: objects_of_interest pairs only.
    let (out, err) =
        run(&["examples", "--scenarios", s(&file), "--out", s(&dir.path().join("p")), "--kind", "interaction-green"]);
    assert!(out.contains("scenes: 4 used, 4 skipped, 1 implausible states ignored"), "{out}");
    assert_warned(&err, &PAIR_SKIPS);
    assert_warned(&err, &[("no-objects-of-interest", "no predictable pair")]);
    let p = meta("p");
    assert_eq!((p["rows"].as_u64(), p["dropped_corrupt"].as_u64()), (Some(8), Some(1)), "{p}");
    assert_eq!(p["scenes"]["skipped_scenes"].as_array().unwrap().len(), 4);
}

#[test]
fn eval_calibrate_and_sensitivity_use_the_same_scenes() {
    let dir = tempfile::tempdir().unwrap();
    let file = mixed_file(dir.path());
    let models = models(dir.path());
    let line = "scenes: 5 used, 3 skipped, 1 implausible states ignored";

    let out_dir = dir.path().join("eval");
    let (out, err) =
        run(&["eval", "--models", s(&models), "--scenarios", s(&file), "--out", s(&out_dir), "--concurrency", "2"]);
    assert!(out.contains(line), "{out}");
    assert!(out.contains("skipped `pair-glitch` (record 6"), "{out}");
    assert_warned(&err, &PAIR_SKIPS);
    assert!(std::fs::read_to_string(out_dir.join("metrics.md")).unwrap().contains(line));
    let metrics: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out_dir.join("metrics.json")).unwrap()).unwrap();
    assert_eq!(metrics["scenes"]["used"], 5);
    assert_eq!(metrics["air2"]["inputs"]["num_scenarios"], 5, "{}", metrics["air2"]["inputs"]);
    let predicted = air2_metrics::Predictions::load(out_dir.join("air2.predictions.json")).unwrap();
    let ids: Vec<&str> = predicted.scenarios.iter().map(|p| p.scenario_id.as_str()).collect();
    assert_eq!(ids, ["good-1", "good-2", "good-3", "background-glitch", "no-objects-of-interest"]);

    let cal = dir.path().join("cal.onnx");
    let (out, err) = run(&[
        "calibrate",
        "--models",
        s(&models),
        "--scenarios",
        s(&file),
        "--out",
        s(&cal),
        "--temperatures",
        "1",
        "--penalties",
        "1",
        "--concurrency",
        "2",
    ]);
    assert!(out.contains(line), "{out}");
    assert_warned(&err, &PAIR_SKIPS);
    let meta = air2_core::contract::ModelMetadata::from_onnx(&std::fs::read(&cal).unwrap()).unwrap();
    let fit = &meta.training["calibration"];
    assert_eq!((fit["scenes"].as_u64(), fit["scenes_skipped"].as_u64()), (Some(5), Some(3)), "{fit}");

    let json = dir.path().join("sensitivity.json");
    let (out, err) = run(&["sensitivity", "--models", s(&models), "--scenarios", s(&file), "--out", s(&json)]);
    assert!(out.contains(line), "{out}");
    assert_warned(&err, &PAIR_SKIPS);
    let r: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!((r["scenes"].as_u64(), r["scenes_skipped"].as_u64()), (Some(5), Some(3)), "{r}");
    assert_eq!(r["implausible_states_ignored"], 1);
}

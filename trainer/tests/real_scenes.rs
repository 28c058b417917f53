//! Every command that reads scenario files goes through the scenes of
//! ../shared/womd (real-dev-62: 62 real WOMD scenes; random-64; real-1, a
//! real scene without `objects_of_interest`) and through a copy of
//! real-dev-62 with docs/service.md's kind of perception glitch (108 m/s) put on
//! a background track of one scene and on the pair of another. The files are
//! only read (the copy lives in a temporary folder): nothing derived from
//! them may be committed. Where ../shared is absent the tests say so and
//! pass, unless CI is set.

use std::path::{Path, PathBuf};
use std::process::Command;

const MODELS: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../models");

fn shared(name: &str) -> Option<PathBuf> {
    air2_core::fixture::shared_data(&format!("womd/{name}"))
}

fn run(args: &[&str]) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_air2-train")).args(args).env("NO_COLOR", "1").output().unwrap();
    assert!(o.status.success(), "{args:?}:\n{}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8(o.stdout).unwrap()
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn line(used: usize, skipped: usize, implausible: usize) -> String {
    format!("scenes: {used} used, {skipped} skipped, {implausible} implausible states ignored")
}

/// The implausible states of the file as recorded, from `inspect`'s summary.
fn recorded_implausible(file: &Path) -> usize {
    let out = run(&["inspect", "--scenarios", s(file)]);
    let summary: serde_json::Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    summary["implausible_states_ignored"].as_u64().unwrap() as usize
}

/// Every command on `file`: `used` scenes of a pair each, none skipped;
/// interaction examples use `with_interest` of them (those with
/// `objects_of_interest`).
fn every_command(file: &Path, used: usize, with_interest: usize) {
    let dir = tempfile::tempdir().unwrap();
    let d = |p: &str| dir.path().join(p).to_str().unwrap().to_string();
    let implausible = recorded_implausible(file);
    let expected = line(used, 0, implausible);
    let out = run(&["inspect", "--scenarios", s(file)]);
    assert_eq!(out.lines().count(), used + 1);
    let out = run(&["stats", "--scenarios", s(file)]);
    assert!(out.contains(&expected), "{out}");
    let out = run(&["examples", "--scenarios", s(file), "--out", &d("m")]);
    assert!(out.contains(&expected), "{out}");
    let out = run(&["examples", "--scenarios", s(file), "--out", &d("p"), "--kind", "interaction-green"]);
    assert!(out.contains(&line(with_interest, used - with_interest, implausible)), "{out}");
    let out = run(&["eval", "--models", MODELS, "--scenarios", s(file), "--out", &d("eval"), "--concurrency", "2"]);
    assert!(out.contains(&expected), "{out}");
    let out = run(&[
        "calibrate",
        "--models",
        MODELS,
        "--scenarios",
        s(file),
        "--out",
        &d("cal.onnx"),
        "--temperatures",
        "1",
        "--penalties",
        "1",
        "--concurrency",
        "2",
    ]);
    assert!(out.contains(&expected), "{out}");
    let out = run(&["sensitivity", "--models", MODELS, "--scenarios", s(file)]);
    assert!(out.contains(&expected), "{out}");
}

#[test]
fn every_command_reads_real_dev_62() {
    if let Some(f) = shared("real-dev-62.tfrecord.gz") {
        every_command(&f, 62, 62);
    }
}

#[test]
fn every_command_reads_random_64() {
    if let Some(f) = shared("random-64.tfrecord") {
        every_command(&f, 64, 64);
    }
}

/// real-1 names no `objects_of_interest`: its pair is the first two
/// `tracks_to_predict`, and interaction examples skip it.
#[test]
fn every_command_reads_real_1() {
    if let Some(f) = shared("real-1.tfrecord") {
        every_command(&f, 1, 0);
    }
}

#[test]
fn a_glitch_on_a_real_background_track_is_ignored_and_one_on_the_pair_skips_the_scene() {
    use prost::Message;
    let Some(file) = shared("real-dev-62.tfrecord.gz") else { return };
    let limits = air2_core::scene::Limits::default();
    let dir = tempfile::tempdir().unwrap();
    let copy = dir.path().join("glitched.tfrecord");
    let mut w = air2_core::tfrecord::RecordWriter::create(&copy).unwrap();
    let mut glitched_pair_id = String::new();
    for (i, rec) in air2_core::tfrecord::RecordReader::open(&file).unwrap().enumerate() {
        let mut s = air2_core::proto::waymo::Scenario::decode(&rec.unwrap()[..]).unwrap();
        let scene = air2_core::scene::Scene::from_womd(&s, &limits, "scenario").unwrap();
        let pair = scene.resolve_pair(&scene.objects_of_interest, "objects_of_interest").unwrap();
        let now = scene.current_index;
        let target = match i {
            0 => (0..scene.agents.len()).find(|&t| !pair.contains(&t) && scene.current_state(t).valid),
            1 => Some(pair[0]),
            _ => None,
        };
        if let Some(t) = target {
            s.tracks[t].states[now].velocity_x = Some(108.0);
            s.tracks[t].states[now].velocity_y = Some(0.0);
        }
        if i == 1 {
            glitched_pair_id = scene.scenario_id.clone();
        }
        w.write_scenario(&s).unwrap();
    }
    w.into_inner().unwrap();
    let recorded = recorded_implausible(&file);
    let expected = line(61, 1, recorded + 1);
    let out = run(&["stats", "--scenarios", s(&copy)]);
    assert!(out.contains(&expected), "{out}");
    let eval = dir.path().join("eval");
    let out = run(&["eval", "--models", MODELS, "--scenarios", s(&copy), "--out", s(&eval), "--concurrency", "2"]);
    assert!(out.contains(&expected), "{out}");
    assert!(out.contains(&format!("skipped `{glitched_pair_id}` (record 1")) && out.contains("108"), "{out}");
}

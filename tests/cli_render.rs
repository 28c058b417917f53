//! `air2 render` end to end on the shipped fixture.

use std::process::Command;

const FIXTURE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/intersections.tfrecord");

fn air2(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_air2")).args(args).output().unwrap()
}

#[test]
fn renders_each_agent_of_the_pair_in_every_mode() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().to_str().unwrap();
    for mode in ["base", "green", "rerasterized"] {
        let o = air2(&["render", "--scenario", FIXTURE, "--index", "1", "--mode", mode, "--out", out]);
        assert!(o.status.success(), "{mode}: {}", String::from_utf8_lossy(&o.stderr));
        let written: Vec<_> = String::from_utf8(o.stdout).unwrap().lines().map(String::from).collect();
        assert_eq!(written.len(), 2, "one image per agent of the pair");
        for path in written {
            assert!(path.ends_with(&format!(".{mode}.png")), "{path}");
            let png = tiny_skia::Pixmap::load_png(&path).unwrap();
            assert_eq!((png.width(), png.height()), (448, 224));
            let centre = png.pixel(112, 112).unwrap();
            assert_eq!(centre.green(), 255, "the agent is green at its pixel");
        }
    }
}

#[test]
fn bad_arguments_are_clear_errors() {
    let o = air2(&["render", "--scenario", FIXTURE, "--agents", "424242", "--out", "/tmp"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--agents[0]") && err.contains("no agent with id 424242"), "{err}");

    let o = air2(&["render", "--scenario", FIXTURE, "--index", "9", "--out", "/tmp"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("has no record 9"));

    let o = air2(&["render", "--scenario", "/nonexistent.tfrecord", "--out", "/tmp"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("/nonexistent.tfrecord"));
}

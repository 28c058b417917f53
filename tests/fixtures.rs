//! The committed fixture files are what `air2::fixture` generates: anyone can
//! regenerate them (`AIR2_REGENERATE_FIXTURES=1 cargo test --test fixtures`)
//! and this test fails if code and file drift apart.

use std::path::Path;

use air2::fixture::{FixtureSpec, scenario};
use air2::scene::{Limits, Scene};
use air2::tfrecord::{RecordWriter, read_scenarios};

fn fixture_bytes() -> Vec<u8> {
    let mut w = RecordWriter::new(Vec::new());
    for seed in [1, 2] {
        w.write_scenario(&scenario(&FixtureSpec::small(seed))).unwrap();
    }
    w.into_inner().unwrap()
}

#[test]
fn committed_fixture_matches_the_generator() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/intersections.tfrecord");
    let bytes = fixture_bytes();
    if std::env::var_os("AIR2_REGENERATE_FIXTURES").is_some() {
        std::fs::write(&path, &bytes).unwrap();
    }
    let committed = std::fs::read(&path).expect("tests/fixtures/intersections.tfrecord is committed");
    assert!(committed == bytes, "fixture drifted from air2::fixture; regenerate with AIR2_REGENERATE_FIXTURES=1");
}

#[test]
fn fixtures_read_back_as_valid_scenes_of_the_promised_size() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/intersections.tfrecord");
    let scenarios = read_scenarios(&path).unwrap();
    assert_eq!(scenarios.len(), 2);
    for s in &scenarios {
        let scene = Scene::from_womd(s, &Limits::default(), "scenario").unwrap();
        assert_eq!(scene.objects_of_interest.len(), 2);
        scene.resolve_pair(&scene.objects_of_interest, "objects_of_interest").unwrap();
        assert!(!scene.signals.is_empty());
    }
}

#[test]
fn womd_sized_fixture_is_womd_sized() {
    let big = Scene::from_womd(&scenario(&FixtureSpec::womd_sized(3)), &Limits::default(), "scenario").unwrap();
    let points: usize = big.map_features.iter().map(|f| f.points.len()).sum();
    eprintln!("{} features, {points} points, {} agents", big.map_features.len(), big.agents.len());
    assert!((250..=400).contains(&big.map_features.len()), "{} features", big.map_features.len());
    assert!((15_000..=30_000).contains(&points), "{points} points");
    assert_eq!(big.agents.len(), 80);
}

#[test]
fn generation_is_deterministic_for_a_seed() {
    assert_eq!(scenario(&FixtureSpec::small(7)), scenario(&FixtureSpec::small(7)));
    assert_ne!(scenario(&FixtureSpec::small(7)), scenario(&FixtureSpec::small(8)));
}

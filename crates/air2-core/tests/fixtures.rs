//! The committed fixture files are what `air2_core::fixture` generates: anyone can
//! regenerate them (`AIR2_REGENERATE_FIXTURES=1 cargo test --test fixtures`)
//! and this test fails if code and file drift apart.

use std::path::Path;

use air2_core::fixture::{FixtureSpec, scenario};
use air2_core::scene::{Limits, Scene};
use air2_core::tfrecord::{RecordWriter, read_scenarios};

fn fixture_bytes() -> Vec<u8> {
    let mut w = RecordWriter::new(Vec::new());
    for seed in [1, 2] {
        w.write_scenario(&scenario(&FixtureSpec::small(seed))).unwrap();
    }
    w.into_inner().unwrap()
}

#[test]
fn committed_fixture_matches_the_generator() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/intersections.tfrecord");
    let bytes = fixture_bytes();
    if std::env::var_os("AIR2_REGENERATE_FIXTURES").is_some() {
        std::fs::write(&path, &bytes).unwrap();
    }
    let committed = std::fs::read(&path).expect("tests/fixtures/intersections.tfrecord is committed");
    assert!(committed == bytes, "fixture drifted from air2_core::fixture; regenerate with AIR2_REGENERATE_FIXTURES=1");
}

#[test]
fn fixtures_read_back_as_valid_scenes_of_the_promised_size() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/fixtures/intersections.tfrecord");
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

/// The example requests of the README (`docs/requests/`, sent with
/// `grpcurl -d @`): one scene of the demo fixture as a snapshot, and the same
/// scene as WOMD `Scenario` bytes, in the proto3 JSON that grpcurl reads.
/// Regenerate with `AIR2_REGENERATE_FIXTURES=1 cargo test -p air2-core --test fixtures`.
#[test]
fn committed_example_requests_match_the_generator() {
    use air2_core::proto::air2::v1 as api;
    use prost::Message;
    let scenario = scenario(&FixtureSpec::small(1));
    let pair: Vec<i64> = scenario.objects_of_interest.iter().map(|&id| i64::from(id)).collect();
    assert_eq!(pair.len(), 2);
    let options = Some(api::InteractionOptions { num_modes: 6, include_marginals: false });
    let snapshot = api::PredictInteractionRequest {
        scene: Some(api::SceneInput {
            scene: Some(api::scene_input::Scene::Snapshot(
                air2_core::scene::womd_to_snapshot(&scenario, "scenario").unwrap(),
            )),
        }),
        agent_ids: pair.clone(),
        options,
    };
    let womd = api::PredictInteractionRequest {
        scene: Some(api::SceneInput {
            scene: Some(api::scene_input::Scene::WomdScenario(scenario.encode_to_vec().into())),
        }),
        agent_ids: Vec::new(),
        options,
    };
    let pool = prost_reflect::DescriptorPool::decode(air2_core::proto::FILE_DESCRIPTOR_SET).unwrap();
    let desc = pool.get_message_by_name("air2.v1.PredictInteractionRequest").unwrap();
    let json = |m: &api::PredictInteractionRequest| {
        let dynamic = prost_reflect::DynamicMessage::decode(desc.clone(), m.encode_to_vec().as_slice()).unwrap();
        let mut out = Vec::new();
        let mut ser = serde_json::Serializer::pretty(&mut out);
        dynamic.serialize_with_options(&mut ser, &prost_reflect::SerializeOptions::new()).unwrap();
        out.push(b'\n');
        out
    };
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../docs/requests");
    for (name, m) in [("interaction-snapshot.json", &snapshot), ("interaction-womd.json", &womd)] {
        let bytes = json(m);
        if std::env::var_os("AIR2_REGENERATE_FIXTURES").is_some() {
            std::fs::create_dir_all(&dir).unwrap();
            std::fs::write(dir.join(name), &bytes).unwrap();
        }
        let committed = std::fs::read(dir.join(name)).unwrap_or_else(|e| panic!("docs/requests/{name}: {e}"));
        assert!(
            committed == bytes,
            "docs/requests/{name} drifted from the fixture; regenerate with AIR2_REGENERATE_FIXTURES=1"
        );
        // The committed JSON decodes back to the very request.
        let parsed = prost_reflect::DynamicMessage::deserialize(
            desc.clone(),
            &mut serde_json::Deserializer::from_slice(&committed),
        )
        .unwrap();
        assert_eq!(api::PredictInteractionRequest::decode(parsed.encode_to_vec().as_slice()).unwrap(), *m);
    }
}

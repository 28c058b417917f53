//! Writes the fuzz targets' seed corpora (`fuzz/seeds/<target>/`) from the
//! deterministic fixture generator, so the committed seeds can be remade and
//! reviewed: `cargo run -p air2-core --example fuzz_seeds`.
//!
//! Seeds are small on purpose (one intersection, few agents): libFuzzer
//! mutates small inputs far faster, and a short history of valid structure
//! is what lets mutations reach validation and rasterization instead of
//! failing protobuf decoding.

use std::fs;
use std::path::Path;

use air2_core::fixture::{FixtureSpec, scenario};
use air2_core::proto::air2::v1 as api;
use air2_core::scene::womd_to_snapshot;
use air2_core::tfrecord::RecordWriter;
use prost::Message;

fn request(scene: api::scene_input::Scene, ids: Vec<i64>) -> Vec<u8> {
    api::PredictInteractionRequest {
        scene: Some(api::SceneInput { scene: Some(scene) }),
        agent_ids: ids,
        options: Some(api::InteractionOptions { num_modes: 6, include_marginals: true }),
    }
    .encode_to_vec()
}

fn main() -> anyhow::Result<()> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fuzz/seeds");
    let (req_dir, rec_dir) = (root.join("request"), root.join("tfrecord"));
    for d in [&req_dir, &rec_dir] {
        let _ = fs::remove_dir_all(d);
        fs::create_dir_all(d)?;
    }
    for seed in 0..3u64 {
        let spec = FixtureSpec { seed, grid: 1, background_agents: 2 };
        let mut s = scenario(&spec);
        // Keep the seeds small: the first map features and 20 steps
        // (history and a little future) are plenty of structure.
        s.map_features.truncate(12);
        for f in &mut s.map_features {
            use air2_core::proto::waymo::map_feature::FeatureData;
            match &mut f.feature_data {
                Some(FeatureData::Lane(l)) => l.polyline.truncate(16),
                Some(FeatureData::RoadLine(l)) => l.polyline.truncate(16),
                Some(FeatureData::RoadEdge(l)) => l.polyline.truncate(16),
                _ => {}
            }
        }
        for t in &mut s.tracks {
            t.states.truncate(20);
        }
        s.timestamps_seconds.truncate(20);
        s.dynamic_map_states.truncate(20);
        let ids: Vec<i64> = s.objects_of_interest.iter().map(|&i| i64::from(i)).collect();
        let bytes = s.encode_to_vec();
        fs::write(
            req_dir.join(format!("womd-{seed}.pb")),
            request(api::scene_input::Scene::WomdScenario(bytes.clone().into()), vec![]),
        )?;
        let snap = womd_to_snapshot(&s, "scenario")?;
        fs::write(req_dir.join(format!("snapshot-{seed}.pb")), request(api::scene_input::Scene::Snapshot(snap), ids))?;

        let mut w = RecordWriter::new(Vec::new());
        w.write_record(&bytes)?;
        fs::write(rec_dir.join(format!("record-{seed}.tfrecord")), w.into_inner()?)?;
        // The target frames an input whose first byte is odd itself.
        fs::write(rec_dir.join(format!("payload-{seed}.bin")), [&[1u8][..], &bytes].concat())?;
    }
    for d in [&req_dir, &rec_dir] {
        let n = fs::read_dir(d)?.count();
        println!("{}: {n} seeds", d.display());
    }
    Ok(())
}

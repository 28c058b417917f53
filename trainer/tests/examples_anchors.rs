//! `examples` and `anchors` end to end on simulated scenarios: the shard
//! holds what the library computes for each agent, and the anchors load as
//! the model metadata's `AnchorSet`.

use std::path::Path;
use std::process::Command;

use air2_core::anchors::{AnchorBase, AnchorSet};
use air2_core::features::{FEATURE_LEN, agent_features};
use air2_core::frame::future_in_agent_frame;
use air2_core::raster::{RasterConfig, Rasterizer};
use air2_core::scene::{Limits, Scene};

fn run(args: &[&str]) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_air2-train")).args(args).output().unwrap();
    assert!(o.status.success(), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8(o.stdout).unwrap()
}

fn read_f32(path: &Path) -> Vec<f32> {
    std::fs::read(path).unwrap().chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect()
}

#[test]
fn shards_hold_the_library_computation_and_anchors_fit() {
    let dir = tempfile::tempdir().unwrap();
    let d = |p: &str| dir.path().join(p).to_str().unwrap().to_string();
    run(&["simulate", "--scenarios", "40", "--seed", "9", "--out", &d("s.tfrecord")]);
    run(&["examples", "--scenarios", &d("s.tfrecord"), "--out", &d("shard")]);
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d("shard/meta.json")).unwrap()).unwrap();
    let rows = meta["rows"].as_u64().unwrap() as usize;
    assert_eq!(rows, 80, "two tracks_to_predict per scenario");

    // Row 0 is the first scenario's first track to predict, made again here.
    let scenarios = air2_core::tfrecord::read_scenarios(d("s.tfrecord")).unwrap();
    let scene = Scene::from_womd(&scenarios[0], &Limits::default(), "s").unwrap();
    let agent = scene.agent_index(scene.tracks_to_predict[0]).unwrap();
    let r = Rasterizer::new(RasterConfig::default()).unwrap();
    let mut image = vec![0u8; r.config().chw_len()];
    r.render(&scene, agent, None).unwrap().write_chw_u8(&mut image);
    let images = std::fs::read(d("shard/images.u8")).unwrap();
    assert_eq!(images.len(), rows * image.len());
    assert!(images[..image.len()] == image[..], "row 0 image is the library's raster");
    let features = read_f32(&dir.path().join("shard/features.f32"));
    assert_eq!(&features[..FEATURE_LEN], agent_features(&scene, agent).unwrap().as_slice());
    let future = read_f32(&dir.path().join("shard/future.f32"));
    let (gt, _) = future_in_agent_frame(&scene, agent);
    assert_eq!(&future[..160], gt.iter().flatten().copied().collect::<Vec<_>>().as_slice());

    let out = run(&["anchors", "--shards", &d("shard"), "--out", &d("anchors.json"), "--png", &d("png")]);
    assert!(out.contains("vehicle:"), "{out}");
    let set: AnchorSet = serde_json::from_str(&std::fs::read_to_string(d("anchors.json")).unwrap()).unwrap();
    let vehicles = meta["rows_per_type"][0].as_u64().unwrap() as usize;
    assert_eq!(set.vehicle.count(), vehicles.min(32));
    assert!(set.pedestrian.count() <= 8 && set.cyclist.count() <= 30);
    for t in ["vehicle", "pedestrian", "cyclist"] {
        assert!(dir.path().join(format!("png/{t}.png")).is_file());
    }
    // Deterministic for a seed.
    run(&["anchors", "--shards", &d("shard"), "--out", &d("anchors2.json")]);
    assert_eq!(std::fs::read(d("anchors.json")).unwrap(), std::fs::read(d("anchors2.json")).unwrap());
    // By default the anchors are deviations from constant velocity, which
    // end much nearer the origin than the futures themselves (the paper's
    // anchors, `--base origin`).
    assert_eq!(set.base, AnchorBase::LastVelocity);
    run(&["anchors", "--shards", &d("shard"), "--out", &d("anchors-origin.json"), "--base", "origin"]);
    let origin: AnchorSet = serde_json::from_str(&std::fs::read_to_string(d("anchors-origin.json")).unwrap()).unwrap();
    assert_eq!(origin.base, AnchorBase::Origin);
    let reach = |s: &AnchorSet| {
        let ends: Vec<f32> = s.vehicle.real().iter().map(|a| a[79][0].hypot(a[79][1])).collect();
        ends.iter().sum::<f32>() / ends.len() as f32
    };
    assert!(reach(&set) < 0.5 * reach(&origin), "deviations {} m vs futures {} m at 8 s", reach(&set), reach(&origin));

    run(&["examples", "--scenarios", &d("s.tfrecord"), "--out", &d("pairs"), "--kind", "interaction-green"]);
    let meta: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d("pairs/meta.json")).unwrap()).unwrap();
    assert_eq!(meta["rows"].as_u64().unwrap() % 2, 0, "pairs are two rows");
    assert!(meta["rows"].as_u64().unwrap() >= 70);
    let kinds = std::fs::read(d("pairs/pair_kind.u8")).unwrap();
    assert!(kinds.iter().all(|&k| k < 4));
}

//! The whole pipeline, tiny: simulate -> examples -> anchors -> train-air
//! (a few steps, then resumed) -> export -> train-air2 from it -> ONNX
//! Runtime loads both models, their metadata passes the library's contract
//! check, and they answer with the promised shapes.

use std::process::Command;

use air2_core::contract::{METADATA_KEY, ModelKind, ModelMetadata, io};

fn run(args: &[&str]) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_air2-train")).args(args).output().unwrap();
    assert!(o.status.success(), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
    String::from_utf8(o.stdout).unwrap()
}

#[test]
fn simulate_to_onnx_in_miniature() {
    let dir = tempfile::tempdir().unwrap();
    let d = |p: &str| dir.path().join(p).to_str().unwrap().to_string();
    run(&["simulate", "--scenarios", "30", "--seed", "4", "--out", &d("s.tfrecord")]);
    run(&["examples", "--scenarios", &d("s.tfrecord"), "--out", &d("shard")]);
    run(&["anchors", "--shards", &d("shard"), "--out", &d("anchors.json")]);
    let config = format!(
        "shards = [{:?}]\nanchors = {:?}\nout = {:?}\nname = \"tiny\"\nversion = \"test\"\nsteps = 4\nbatch_size = 2\nwarmup_steps = 1\ncheckpoint_every = 2\n",
        d("shard"),
        d("anchors.json"),
        d("run")
    );
    std::fs::write(d("air.toml"), &config).unwrap();
    // Stop after 2 steps (a config with steps = 2), then resume to 4.
    std::fs::write(d("air2.toml"), config.replace("steps = 4", "steps = 2")).unwrap();
    run(&["train-air", "--config", &d("air2.toml")]);
    let model_path = run(&["train-air", "--config", &d("air.toml"), "--resume"]);
    let log = std::fs::read_to_string(d("run/log.jsonl")).unwrap();
    let steps: Vec<u64> =
        log.lines().map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["step"].as_u64().unwrap()).collect();
    assert_eq!(steps, [0, 1, 2, 3], "resumed where it stopped");
    assert!(dir.path().join("run/loss.png").is_file());
    assert!(dir.path().join("run/config.toml").is_file());

    let bytes = std::fs::read(model_path.trim()).unwrap();
    let mut session = air2::runtime::session_from_memory(&bytes, &air2::runtime::SessionOptions::default()).unwrap();
    let meta = ModelMetadata::from_json(session.metadata().unwrap().custom(METADATA_KEY).as_deref()).unwrap();
    assert_eq!(meta.kind, ModelKind::Air);
    assert_eq!((meta.name.as_str(), meta.version.as_str()), ("tiny", "test"));
    let (h, w) = (meta.raster.height as usize, meta.raster.width as usize);
    let outputs = session
        .run(ort::inputs![
            io::IMAGE => ort::value::Tensor::from_array(([1usize, 3, h, w], vec![0.5f32; 3 * h * w])).unwrap(),
            io::FEATURES => ort::value::Tensor::from_array(([1usize, meta.features.len()], vec![0.0f32; meta.features.len()])).unwrap(),
            io::AGENT_TYPE => ort::value::Tensor::from_array(([1usize, 3], vec![1.0f32, 0.0, 0.0])).unwrap(),
        ])
        .unwrap();
    let (shape, logits) = outputs[io::LOGITS].try_extract_tensor::<f32>().unwrap();
    assert_eq!(&shape[..], &[1, 32]);
    assert!(logits.iter().all(|v| v.is_finite()));
    let (shape, _) = outputs[io::TRAJECTORIES].try_extract_tensor::<f32>().unwrap();
    assert_eq!(&shape[..], &[1, 32, 80, 2]);

    // Resuming gives the model an uninterrupted run gives.
    std::fs::write(
        d("straight.toml"),
        config.replace(&format!("out = {:?}", d("run")), &format!("out = {:?}", d("straight"))),
    )
    .unwrap();
    let straight = run(&["train-air", "--config", &d("straight.toml")]);
    let outputs_of = |path: &str, air2: bool| {
        let bytes = std::fs::read(path.trim()).unwrap();
        let mut s = air2::runtime::session_from_memory(&bytes, &air2::runtime::SessionOptions::default()).unwrap();
        let n = meta.features.len();
        let image = ort::value::Tensor::from_array(([1usize, 3, h, w], vec![0.3f32; 3 * h * w])).unwrap();
        let features = ort::value::Tensor::from_array(([1usize, n], vec![0.2f32; n])).unwrap();
        let agent_type = ort::value::Tensor::from_array(([1usize, 3], vec![1.0f32, 0.0, 0.0])).unwrap();
        let out = if air2 {
            s.run(ort::inputs![
                io::IMAGE => image, io::FEATURES => features, io::AGENT_TYPE => agent_type,
                io::PARTNER_TYPE => ort::value::Tensor::from_array(([1usize, 3], vec![1.0f32, 0.0, 0.0])).unwrap(),
                io::PAIR_KIND => ort::value::Tensor::from_array(([1usize, 4], vec![1.0f32, 0.0, 0.0, 0.0])).unwrap(),
            ])
        } else {
            s.run(ort::inputs![io::IMAGE => image, io::FEATURES => features, io::AGENT_TYPE => agent_type])
        }
        .unwrap();
        let get = |k: &str| out[k].try_extract_tensor::<f32>().unwrap().1.to_vec();
        (get(io::LOGITS), get(io::TRAJECTORIES), if air2 { get(io::JOINT_LOGITS) } else { Vec::new() })
    };
    assert_eq!(outputs_of(&model_path, false), outputs_of(&straight, false), "resume is exact");

    // export re-writes the same model from the run folder.
    run(&["export", "--run", &d("run"), "--out", &d("again.onnx")]);
    assert_eq!(std::fs::read(d("again.onnx")).unwrap(), bytes);

    // AIR² from the AIR run, on pair examples.
    run(&["examples", "--scenarios", &d("s.tfrecord"), "--out", &d("pairs"), "--kind", "interaction-green"]);
    std::fs::write(
        d("joint.toml"),
        format!(
            "shards = [{:?}]\nanchors = {:?}\nair_run = {:?}\nout = {:?}\nsteps = 3\nbatch_size = 2\nwarmup_steps = 1\n",
            d("pairs"),
            d("anchors.json"),
            d("run"),
            d("joint")
        ),
    )
    .unwrap();
    let joint_path = run(&["train-air2", "--config", &d("joint.toml")]);
    let log = std::fs::read_to_string(d("joint/log.jsonl")).unwrap();
    let first: serde_json::Value = serde_json::from_str(log.lines().next().unwrap()).unwrap();
    for k in ["loss", "cls", "marginal", "reg"] {
        assert!(first[k].as_f64().unwrap().is_finite(), "{k}");
    }
    let bytes = std::fs::read(joint_path.trim()).unwrap();
    let mut session = air2::runtime::session_from_memory(&bytes, &air2::runtime::SessionOptions::default()).unwrap();
    let meta = ModelMetadata::from_json(session.metadata().unwrap().custom(METADATA_KEY).as_deref()).unwrap();
    assert_eq!(meta.kind, ModelKind::Air2);
    assert_eq!(meta.raster_mode, Some(air2_core::contract::RasterMode::Green));
    let outputs = session
        .run(ort::inputs![
            io::IMAGE => ort::value::Tensor::from_array(([1usize, 3, h, w], vec![0.5f32; 3 * h * w])).unwrap(),
            io::FEATURES => ort::value::Tensor::from_array(([1usize, meta.features.len()], vec![0.0f32; meta.features.len()])).unwrap(),
            io::AGENT_TYPE => ort::value::Tensor::from_array(([1usize, 3], vec![1.0f32, 0.0, 0.0])).unwrap(),
            io::PARTNER_TYPE => ort::value::Tensor::from_array(([1usize, 3], vec![0.0f32, 1.0, 0.0])).unwrap(),
            io::PAIR_KIND => ort::value::Tensor::from_array(([1usize, 4], vec![0.0f32, 0.0, 1.0, 0.0])).unwrap(),
        ])
        .unwrap();
    let (shape, joint) = outputs[io::JOINT_LOGITS].try_extract_tensor::<f32>().unwrap();
    assert_eq!(&shape[..], &[1, 32, 32]);
    // A vehicle (32 anchors) with a pedestrian partner (8 anchors here: at
    // most 8) has its padded columns masked.
    let peds = meta.anchors.pedestrian.count();
    assert!(joint[peds] < -1e8 && joint[0].is_finite() && joint[0] > -1e8);

    // freeze_backbone: the heads learn, the backbone stays the AIR model's
    // (same marginal logits and trajectories), where the unfrozen run moves it.
    std::fs::write(
        d("frozen.toml"),
        std::fs::read_to_string(d("joint.toml")).unwrap().replace(&d("joint"), &d("frozen"))
            + "learning_rate = 0.01\nfreeze_backbone = true\n",
    )
    .unwrap();
    let frozen_path = run(&["train-air2", "--config", &d("frozen.toml")]);
    let max_diff = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
    let (air_logits, air_traj, _) = outputs_of(&model_path, false);
    let (f_logits, f_traj, f_joint) = outputs_of(&frozen_path, true);
    let (u_logits, _, _) = outputs_of(&joint_path, true);
    assert!(max_diff(&air_logits, &f_logits) < 1e-5, "frozen backbone: the AIR's logits");
    assert!(max_diff(&air_traj, &f_traj) < 1e-4, "frozen backbone: the AIR's trajectories");
    assert!(max_diff(&air_logits, &u_logits) > 1e-5, "an unfrozen run moves the backbone");
    // The heads moved: the joint grid is no longer twice the row's logit.
    let k = air2_core::anchors::K;
    let moved = (0..k * k)
        .filter(|&c| f_joint[c] > -1e8)
        .map(|c| (f_joint[c] - 2.0 * f_logits[c / k]).abs())
        .fold(0.0f32, f32::max);
    assert!(moved > 1e-4, "the joint heads trained ({moved})");

    // Re-rasterized pairs: the partner's top-1 AIR prediction, drawn in
    // orange over the base raster, through ONNX Runtime.
    run(&[
        "examples",
        "--scenarios",
        &d("s.tfrecord"),
        "--out",
        &d("rr"),
        "--kind",
        "interaction-rerasterized",
        "--air",
        model_path.trim(),
    ]);
    let rr: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(d("rr/meta.json")).unwrap()).unwrap();
    assert_eq!(rr["air_model"][0], "tiny");
    let green: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d("pairs/meta.json")).unwrap()).unwrap();
    assert_eq!(rr["rows"], green["rows"]);
    let (a, b) = (std::fs::read(d("rr/images.u8")).unwrap(), std::fs::read(d("pairs/images.u8")).unwrap());
    assert_eq!(a.len(), b.len());
    assert_ne!(a, b, "partners are drawn differently");
    let joint_rr = std::fs::read_to_string(d("joint.toml"))
        .unwrap()
        .replace(&d("pairs"), &d("rr"))
        .replace(&d("joint"), &d("joint-rr"));
    std::fs::write(d("joint-rr.toml"), joint_rr).unwrap();
    let rr_model = run(&["train-air2", "--config", &d("joint-rr.toml")]);
    let bytes = std::fs::read(rr_model.trim()).unwrap();
    let session = air2::runtime::session_from_memory(&bytes, &air2::runtime::SessionOptions::default()).unwrap();
    let meta = ModelMetadata::from_json(session.metadata().unwrap().custom(METADATA_KEY).as_deref()).unwrap();
    assert_eq!(meta.raster_mode, Some(air2_core::contract::RasterMode::Rerasterized));
}

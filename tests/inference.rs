//! `inference::AirModel` on a contract-conformant test model whose outputs
//! are known in closed form (logits fixed per type, trajectories = the
//! anchors), so its decoding can be checked exactly: metadata check, masked
//! softmax over the type's real anchors, ranking, agent frame -> world. Also
//! `air2 render --air`.

use std::process::Command;

use air2::anchors::{AnchorSet, K, TypeAnchors};
use air2::contract::{METADATA_KEY, ModelKind, ModelMetadata, io};
use air2::features::FEATURE_LEN;
use air2::frame::AgentFrame;
use air2::inference::{AirModel, InferenceError};
use air2::onnx::{Dim, GraphBuilder};
use air2::raster::RasterConfig;
use air2::runtime::SessionOptions;
use air2::scene::{FUTURE_STEPS, Limits, Scene};

const FIXTURE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/intersections.tfrecord");

fn anchors() -> AnchorSet {
    // Anchor k of every head goes straight at k + 1 m/s, slightly left for odd k.
    let head = |n: usize| {
        TypeAnchors::new(
            (0..n)
                .map(|k| {
                    std::array::from_fn(|t| {
                        [(k + 1) as f32 * 0.1 * (t + 1) as f32, if k % 2 == 1 { 0.05 * t as f32 } else { 0.0 }]
                    })
                })
                .collect(),
        )
        .unwrap()
    };
    AnchorSet { vehicle: head(32), pedestrian: head(8), cyclist: head(30) }
}

/// Logit of anchor k for type t: a fixed permutation, so the ranking is known.
fn logit(t: usize, k: usize) -> f32 {
    ((k * 7 + t * 3) % K) as f32 * 0.1
}

fn model(kind: ModelKind) -> Vec<u8> {
    let set = anchors();
    let raster = RasterConfig::default();
    let mut g = GraphBuilder::new("closed_form_air");
    let batch = Dim::Named("batch");
    let _image = g.input(
        io::IMAGE,
        &[batch.clone(), Dim::Fixed(3), Dim::Fixed(raster.height as i64), Dim::Fixed(raster.width as i64)],
    );
    let _features = g.input(io::FEATURES, &[batch.clone(), Dim::Fixed(FEATURE_LEN as i64)]);
    let agent_type = g.input(io::AGENT_TYPE, &[batch.clone(), Dim::Fixed(3)]);
    let table: Vec<f32> = (0..3).flat_map(|t| (0..K).map(move |k| logit(t, k))).collect();
    let table = g.constant("logits", &[3, K as i64], &table);
    let logits = g.op("MatMul", &[&agent_type, &table], vec![]);
    let flat: Vec<f32> = [&set.vehicle, &set.pedestrian, &set.cyclist].iter().flat_map(|h| h.to_flat()).collect();
    let flat = g.constant("anchors", &[3, (K * FUTURE_STEPS * 2) as i64], &flat);
    let traj = g.op("MatMul", &[&agent_type, &flat], vec![]);
    let traj = g.reshape(&traj, &[-1, K as i64, FUTURE_STEPS as i64, 2]);
    g.output(io::LOGITS, &logits, &[batch.clone(), Dim::Fixed(K as i64)]);
    g.output(io::TRAJECTORIES, &traj, &[batch, Dim::Fixed(K as i64), Dim::Fixed(FUTURE_STEPS as i64), Dim::Fixed(2)]);
    let mut meta = ModelMetadata::new(kind, "closed-form", "test", raster, set);
    if kind == ModelKind::Air2 {
        meta.raster_mode = Some(air2::contract::RasterMode::Green);
    }
    g.finish("test", &[(METADATA_KEY, meta.to_json())])
}

#[test]
fn predictions_decode_exactly() {
    let mut m = AirModel::load(&model(ModelKind::Air), &SessionOptions::default()).unwrap();
    let scenario = &air2::tfrecord::read_scenarios(FIXTURE).unwrap()[0];
    let scene = Scene::from_womd(scenario, &Limits::default(), "s").unwrap();
    let targets: Vec<usize> = (0..scene.agents.len())
        .filter(|&a| scene.current_state(a).valid && scene.agents[a].agent_type.is_predicted())
        .collect();
    let out = m.predict(&scene, &targets).unwrap();
    let set = anchors();
    for (p, &a) in out.iter().zip(&targets) {
        let t = air2::scene::AgentType::PREDICTED.iter().position(|&x| x == scene.agents[a].agent_type).unwrap();
        let n = set.get(scene.agents[a].agent_type).unwrap().count();
        assert_eq!(p.probabilities.len(), n, "only real anchors");
        let total: f32 = p.probabilities.iter().sum();
        assert!((total - 1.0).abs() < 1e-5);
        assert!(p.probabilities.windows(2).all(|w| w[0] >= w[1]), "sorted");
        let best = (0..n).max_by(|&x, &y| logit(t, x).total_cmp(&logit(t, y))).unwrap();
        assert_eq!(p.anchors[0], best);
        // The top mode is that anchor, carried into the world frame.
        let frame = AgentFrame::new(&scene.current_state(a));
        let anchor = set.get(scene.agents[a].agent_type).unwrap().slots()[best];
        for step in [0, 39, 79] {
            let want = frame.to_world(anchor[step]);
            let got = p.trajectories[0][step];
            assert!((want[0] - got[0]).abs() < 1e-6 && (want[1] - got[1]).abs() < 1e-6, "step {step}");
        }
    }
}

#[test]
fn a_joint_model_or_garbage_is_refused_as_an_air_model() {
    let err = AirModel::load(&model(ModelKind::Air2), &SessionOptions::default()).err().unwrap();
    assert!(matches!(err, InferenceError::Kind { .. }), "{err}");
    assert!(AirModel::load(b"nope", &SessionOptions::default()).is_err());
}

#[test]
fn render_draws_the_models_prediction_of_the_partner() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("air.onnx");
    std::fs::write(&path, model(ModelKind::Air)).unwrap();
    let out = dir.path().join("png");
    let render = |extra: &[&str]| {
        let o = Command::new(env!("CARGO_BIN_EXE_air2"))
            .args(["render", "--scenario", FIXTURE, "--mode", "rerasterized", "--out", out.to_str().unwrap()])
            .args(extra)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let first = String::from_utf8(o.stdout).unwrap().lines().next().unwrap().to_string();
        std::fs::read(first).unwrap()
    };
    let with_model = render(&["--air", path.to_str().unwrap()]);
    let constant_velocity = render(&[]);
    assert_ne!(with_model, constant_velocity, "the overlay comes from the model");
}

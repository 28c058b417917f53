//! `inference::AirModel` on a contract-conformant test model whose outputs
//! are known in closed form (logits fixed per type, trajectories = the
//! anchors), so its decoding can be checked exactly: metadata check, masked
//! softmax over the type's real anchors, ranking, agent frame -> world. Also
//! `air2 render --air`.

use std::process::Command;

use air2::inference::{AirModel, InferenceError, JointModel};
use air2::runtime::SessionOptions;
use air2_core::anchors::{AnchorSet, K, TypeAnchors};
use air2_core::contract::{METADATA_KEY, ModelKind, ModelMetadata, io};
use air2_core::features::FEATURE_LEN;
use air2_core::frame::AgentFrame;
use air2_core::raster::RasterConfig;
use air2_core::scene::{FUTURE_STEPS, Limits, Scene};
use air2_onnx::{Dim, GraphBuilder};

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
    AnchorSet { vehicle: head(32), pedestrian: head(8), cyclist: head(30), base: Default::default() }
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
        meta.raster_mode = Some(air2_core::contract::RasterMode::Green);
    }
    g.finish("test", &[(METADATA_KEY, meta.to_json())])
}

#[test]
fn predictions_decode_exactly() {
    let mut m = AirModel::load(&model(ModelKind::Air), &SessionOptions::default()).unwrap();
    let scenario = &air2_core::tfrecord::read_scenarios(FIXTURE).unwrap()[0];
    let scene = Scene::from_womd(scenario, &Limits::default(), "s").unwrap();
    let targets: Vec<usize> = (0..scene.agents.len())
        .filter(|&a| scene.current_state(a).valid && scene.agents[a].agent_type.is_predicted())
        .collect();
    let out = m.predict(&scene, &targets).unwrap();
    let set = anchors();
    for (p, &a) in out.iter().zip(&targets) {
        let t = air2_core::scene::AgentType::PREDICTED.iter().position(|&x| x == scene.agents[a].agent_type).unwrap();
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

/// Joint logit of cell (i, j) from the point of view of an agent of type t
/// whose partner has type u: fixed, so the expected grid is known.
fn joint_logit(t: usize, u: usize, i: usize, j: usize) -> f32 {
    (((i * 5 + j * 3 + t * 7 + u) % 11) as f32 - 5.0) * 0.3
}

fn joint_model(mode: air2_core::contract::RasterMode) -> Vec<u8> {
    let set = anchors();
    let raster = RasterConfig::default();
    let mut g = GraphBuilder::new("closed_form_air2");
    let batch = Dim::Named("batch");
    let _image = g.input(
        io::IMAGE,
        &[batch.clone(), Dim::Fixed(3), Dim::Fixed(raster.height as i64), Dim::Fixed(raster.width as i64)],
    );
    let _features = g.input(io::FEATURES, &[batch.clone(), Dim::Fixed(FEATURE_LEN as i64)]);
    let agent_type = g.input(io::AGENT_TYPE, &[batch.clone(), Dim::Fixed(3)]);
    let partner_type = g.input(io::PARTNER_TYPE, &[batch.clone(), Dim::Fixed(3)]);
    let _pair_kind = g.input(io::PAIR_KIND, &[batch.clone(), Dim::Fixed(4)]);
    let table: Vec<f32> = (0..3).flat_map(|t| (0..K).map(move |k| logit(t, k))).collect();
    let table = g.constant("logits", &[3, K as i64], &table);
    let logits = g.op("MatMul", &[&agent_type, &table], vec![]);
    let flat: Vec<f32> = [&set.vehicle, &set.pedestrian, &set.cyclist].iter().flat_map(|h| h.to_flat()).collect();
    let flat = g.constant("anchors", &[3, (K * FUTURE_STEPS * 2) as i64], &flat);
    let traj = g.op("MatMul", &[&agent_type, &flat], vec![]);
    let traj = g.reshape(&traj, &[-1, K as i64, FUTURE_STEPS as i64, 2]);
    // joint = sum over (t, u) of own[t] * partner[u] * table[t][u]: an outer
    // product of the one-hots picks the (t, u) table.
    let own = g.reshape(&agent_type, &[-1, 3, 1]);
    let other = g.reshape(&partner_type, &[-1, 1, 3]);
    let both = g.op("MatMul", &[&own, &other], vec![]);
    let both = g.reshape(&both, &[-1, 9]);
    let tables: Vec<f32> = (0..3)
        .flat_map(|t| (0..3).flat_map(move |u| (0..K).flat_map(move |i| (0..K).map(move |j| joint_logit(t, u, i, j)))))
        .collect();
    let tables = g.constant("joint", &[9, (K * K) as i64], &tables);
    let joint = g.op("MatMul", &[&both, &tables], vec![]);
    let joint = g.reshape(&joint, &[-1, K as i64, K as i64]);
    g.output(io::LOGITS, &logits, &[batch.clone(), Dim::Fixed(K as i64)]);
    g.output(
        io::TRAJECTORIES,
        &traj,
        &[batch.clone(), Dim::Fixed(K as i64), Dim::Fixed(FUTURE_STEPS as i64), Dim::Fixed(2)],
    );
    g.output(io::JOINT_LOGITS, &joint, &[batch, Dim::Fixed(K as i64), Dim::Fixed(K as i64)]);
    let mut meta = ModelMetadata::new(ModelKind::Air2, "closed-form-joint", "test", raster, set);
    meta.raster_mode = Some(mode);
    g.finish("test", &[(METADATA_KEY, meta.to_json())])
}

#[test]
fn joint_predictions_average_the_transposed_grids_and_decode_exactly() {
    use air2_core::contract::RasterMode;
    let scenario = &air2_core::tfrecord::read_scenarios(FIXTURE).unwrap()[0];
    let scene = Scene::from_womd(scenario, &Limits::default(), "s").unwrap();
    let pair = scene.resolve_pair(&scene.objects_of_interest, "objects_of_interest").unwrap();
    let set = anchors();
    let ty = |a: usize| {
        air2_core::scene::AgentType::PREDICTED.iter().position(|&x| x == scene.agents[a].agent_type).unwrap()
    };
    let (t0, t1) = (ty(pair[0]), ty(pair[1]));
    let (n0, n1) = (
        set.get(scene.agents[pair[0]].agent_type).unwrap().count(),
        set.get(scene.agents[pair[1]].agent_type).unwrap().count(),
    );
    // Expected, in f64: G[i][j] = (J0[i][j] + J1[j][i]) / 2, softmax over real cells.
    let mut cells: Vec<(f64, usize, usize)> = Vec::new();
    for i in 0..n0 {
        for j in 0..n1 {
            let g = (f64::from(joint_logit(t0, t1, i, j)) + f64::from(joint_logit(t1, t0, j, i))) / 2.0;
            cells.push((g, i, j));
        }
    }
    let z: f64 = cells.iter().map(|c| c.0.exp()).sum();
    cells.sort_by(|a, b| b.0.total_cmp(&a.0).then((a.1, a.2).cmp(&(b.1, b.2))));

    for mode in [RasterMode::Green, RasterMode::Rerasterized] {
        let bytes = joint_model(mode);
        if mode == RasterMode::Rerasterized {
            let err = JointModel::load(&bytes, None, &SessionOptions::default()).err().unwrap();
            assert!(err.to_string().contains("needs its AIR model"), "{err}");
        }
        let air = AirModel::load(&model(ModelKind::Air), &SessionOptions::default()).unwrap();
        let mut m = JointModel::load(&bytes, Some(air), &SessionOptions::default()).unwrap();
        let p = m.predict(&scene, pair, 6).unwrap();
        assert_eq!(p.modes.len(), 6);
        for (k, mode) in p.modes.iter().enumerate() {
            let (g, i, j) = cells[k];
            assert_eq!(mode.anchors, [i, j], "mode {k}");
            assert!((f64::from(mode.confidence) - g.exp() / z).abs() < 1e-5, "mode {k} confidence");
            for (agent, anchor) in [(0, i), (1, j)] {
                let frame = AgentFrame::new(&scene.current_state(pair[agent]));
                let a = set.get(scene.agents[pair[agent]].agent_type).unwrap().slots()[anchor];
                let want = frame.to_world(a[79]);
                let got = mode.trajectories[agent][79];
                assert!((want[0] - got[0]).abs() < 1e-6 && (want[1] - got[1]).abs() < 1e-6);
            }
        }
        assert!(p.modes.windows(2).all(|w| w[0].confidence >= w[1].confidence));
        assert_eq!(p.marginals[0].probabilities.len(), n0);
    }
}

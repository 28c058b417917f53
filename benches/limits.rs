//! What one request can cost the server's CPU at the default limits: the
//! figures behind docs/resource-bounds.md's worst case per request.
//! - `limits/wire_check_16mib_refused`: `scene::wire::check_request` on a
//!   16 MiB snapshot of empty agent states (the memory-amplification
//!   attack), refused at the count before anything is decoded;
//! - `limits/prepare_16mib_map_outside_view`: counting, decoding, validating
//!   and rasterizing a valid 16 MiB request (the largest message) whose
//!   map lies outside the view: the cost of size alone;
//! - `limits/prepare_refused_at_drawing_budget`: a lane zig-zagging across
//!   the first agent's view, refused once its image has plotted
//!   `limits.max_drawn_pixels`: the most one image can cost; a request has
//!   at most 4 images (interaction) or 64 (motion, `server.max_motion_agents`).
//!
//! cargo bench --bench limits

use air2::inference::{AirSpec, JointSpec};
use air2::proto::air2::v1 as api;
use air2::service::server::{DEFAULT_AIR, DEFAULT_AIR2};
use air2_core::prepare::prepare_interaction;
use air2_core::raster::DrawBudget;
use air2_core::scene::Limits;
use criterion::{Criterion, criterion_group, criterion_main};
use prost::Message;

fn state(x: f64, y: f64) -> api::AgentState {
    api::AgentState { x, y, heading: 0.0, velocity_x: 10.0, velocity_y: 0.0, length: 4.5, width: 2.0, valid: true }
}

fn scene(map: Vec<api::Point2>) -> api::Scene {
    let agent = |id, y| api::Agent {
        id,
        r#type: api::AgentType::Vehicle as i32,
        is_sdc: id == 1,
        history: (0..11).map(|t| state(-10.0 + t as f64, y)).collect(),
    };
    api::Scene {
        agents: vec![agent(1, 0.0), agent(2, 20.0)],
        map_features: vec![api::MapFeature {
            id: 10,
            kind: api::MapFeatureKind::Lane as i32,
            womd_type: Some(api::map_feature::WomdType::LaneType(api::LaneType::SurfaceStreet as i32)),
            points: map,
        }],
        traffic_signals: vec![],
    }
}

fn request(scene: api::Scene) -> prost::bytes::Bytes {
    api::PredictInteractionRequest {
        scene: Some(api::SceneInput { scene: Some(api::scene_input::Scene::Snapshot(scene)) }),
        agent_ids: vec![1, 2],
        options: None,
    }
    .encode_to_vec()
    .into()
}

fn bench(c: &mut Criterion) {
    let limits = Limits::default();
    let air = AirSpec::new(air2_core::contract::ModelMetadata::from_onnx(DEFAULT_AIR).unwrap()).unwrap();
    let joint = JointSpec::new(air2_core::contract::ModelMetadata::from_onnx(DEFAULT_AIR2).unwrap()).unwrap();
    let budget = DrawBudget::new(limits.max_drawn_pixels, None);
    let mut g = c.benchmark_group("limits");
    g.sample_size(10);

    let mut amplifying = scene(vec![api::Point2 { x: 0.0, y: 0.0 }]);
    amplifying.agents[0].history = vec![api::AgentState::default(); 8 << 20];
    let amplifying = request(amplifying);
    assert!(amplifying.len() >= 16 << 20);
    g.bench_function("wire_check_16mib_refused", |b| {
        b.iter(|| air2_core::scene::wire::check_request(&amplifying, &limits).unwrap_err())
    });

    // ~20 bytes a point: the largest message holds ~800k, 5 km away.
    let far: Vec<_> = (0..800_000).map(|i| api::Point2 { x: 5000.0 + i as f64 * 0.01, y: 5000.0 }).collect();
    let large = request(scene(far));
    assert!(large.len() <= 16 << 20, "{} bytes", large.len());
    g.bench_function("prepare_16mib_map_outside_view", |b| {
        b.iter(|| prepare_interaction(&large, &air, &joint, &limits, &budget).map(|_| ()).unwrap())
    });

    let zigzag: Vec<_> = (0..200_000)
        .map(|i| api::Point2 { x: -30.0 + (i % 2) as f64 * 60.0, y: -10.0 + (i % 200) as f64 * 0.1 })
        .collect();
    let costly = request(scene(zigzag));
    g.bench_function("prepare_refused_at_drawing_budget", |b| {
        b.iter(|| assert!(prepare_interaction(&costly, &air, &joint, &limits, &budget).is_err()))
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);

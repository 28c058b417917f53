//! A request's CPU stage as the server runs it (`air2_core::prepare`):
//! counting, decoding and validating its bytes, the two base images and,
//! after the AIR call, the two re-rasterized overlays, single-threaded.
//!
//! (a) `real-1/*`: the real WOMD scene of ../shared/womd/real-1.tfrecord
//!     (19,636 map points) where present, in WOMD form, stage by stage and
//!     whole (`prepare+rerasterize`, what `air2_stage_duration_seconds`
//!     calls "raster").
//! (b) `map_outside_view/{1x,10x,100x}`: one fixture intersection (80 agents)
//!     with 10x and 100x its map points added as copies of its map shifted
//!     far outside the view, from the request's bytes (`bytes/*`) and, for
//!     the same scene decoded, the two base images alone (`draw/*`). What is
//!     drawn must cost the same whatever lies outside the view; reading the
//!     bytes is linear in them.
//!
//! cargo bench -p air2-core --bench prepare

use air2_core::anchors::K;
use air2_core::contract::ModelMetadata;
use air2_core::fixture::{FixtureSpec, SHIPPED_AIR, SHIPPED_AIR2, scenario};
use air2_core::prepare::{prepare_interaction, rerasterize};
use air2_core::proto::air2::v1 as api;
use air2_core::proto::waymo;
use air2_core::raster::DrawBudget;
use air2_core::scene::decode::Horizon;
use air2_core::scene::{FUTURE_STEPS, Limits, Scene};
use air2_core::tensors::{AirSpec, JointSpec, Outputs};
use criterion::{BatchSize, BenchmarkId, Criterion, criterion_group, criterion_main};
use prost::Message;
use std::hint::black_box;

/// A PredictInteraction request for `s`'s interacting pair, WOMD form.
fn request(s: &waymo::Scenario) -> prost::bytes::Bytes {
    let scene = Scene::from_womd(s, &Limits::default(), "s").unwrap();
    let pair = scene.interacting_pair().unwrap();
    api::PredictInteractionRequest {
        scene: Some(api::SceneInput { scene: Some(api::scene_input::Scene::WomdScenario(s.encode_to_vec().into())) }),
        agent_ids: pair.iter().map(|&i| scene.agents[i].id).collect(),
        options: None,
    }
    .encode_to_vec()
    .into()
}

/// AIR outputs for two rows: every anchor's residual a gentle curve, so
/// the overlays draw a real stroke across the image.
fn air_outputs() -> Outputs {
    let mut trajectories = Vec::with_capacity(2 * K * FUTURE_STEPS * 2);
    for _ in 0..2 * K {
        for t in 0..FUTURE_STEPS {
            let s = (t + 1) as f32 * 0.1;
            trajectories.extend_from_slice(&[8.0 * s, 0.2 * s * s]);
        }
    }
    Outputs { n: 2, logits: vec![0.0; 2 * K], trajectories, joint_logits: Vec::new() }
}

/// `s` with `copies` more copies of its map, each shifted 10 km further east:
/// as many points again per copy, none of them in any agent's view.
fn with_far_map(s: &waymo::Scenario, copies: usize) -> waymo::Scenario {
    let mut out = s.clone();
    let mut next_id = s.map_features.iter().filter_map(|f| f.id).max().unwrap_or(0) + 1;
    for c in 1..=copies {
        let dx = 10_000.0 * c as f64;
        for f in &s.map_features {
            let mut f = f.clone();
            f.id = Some(next_id);
            next_id += 1;
            shift(&mut f, dx);
            out.map_features.push(f);
        }
    }
    out
}

fn shift(f: &mut waymo::MapFeature, dx: f64) {
    use waymo::map_feature::FeatureData::*;
    let move_all = |pts: &mut Vec<waymo::MapPoint>| pts.iter_mut().for_each(|p| p.x = p.x.map(|x| x + dx));
    match &mut f.feature_data {
        Some(Lane(l)) => move_all(&mut l.polyline),
        Some(RoadLine(l)) => move_all(&mut l.polyline),
        Some(RoadEdge(l)) => move_all(&mut l.polyline),
        Some(StopSign(p)) => {
            if let Some(q) = p.position.as_mut() {
                q.x = q.x.map(|x| x + dx)
            }
        }
        Some(Crosswalk(p)) => move_all(&mut p.polygon),
        Some(SpeedBump(p)) => move_all(&mut p.polygon),
        Some(Driveway(p)) => move_all(&mut p.polygon),
        None => {}
    }
}

fn map_points(s: &waymo::Scenario) -> usize {
    Scene::from_womd(s, &Limits::default(), "s").unwrap().map_features.iter().map(|f| f.points.len()).sum()
}

fn bench(c: &mut Criterion) {
    // As the server does (air2_core::memory), so these are its numbers.
    air2_core::memory::retain_freed_memory();
    let air = AirSpec::new(ModelMetadata::from_onnx(SHIPPED_AIR).unwrap()).unwrap();
    let joint = JointSpec::new(ModelMetadata::from_onnx(SHIPPED_AIR2).unwrap()).unwrap();
    let limits = Limits::default();
    let budget = DrawBudget::default();
    let out = air_outputs();

    // Everything the server's "raster" stage runs for one request, twice.
    let whole = |bytes: &prost::bytes::Bytes| {
        let p = prepare_interaction(bytes, &air, &joint, &limits, &budget).unwrap();
        rerasterize(&air, &joint, &p.scene, p.pair, p.bases, &out, &budget).unwrap()
    };

    if let Some(real) = air2_core::fixture::shared_data("womd/real-1.tfrecord") {
        let rec = air2_core::tfrecord::RecordReader::open(&real).unwrap().next().unwrap().unwrap();
        let s = waymo::Scenario::decode(&rec[..]).unwrap();
        let bytes = request(&s);
        let scene = Scene::from_womd_bytes(&rec, &limits, "s").unwrap();
        let pair = scene.interacting_pair().unwrap();
        let p = prepare_interaction(&bytes, &air, &joint, &limits, &budget).unwrap();
        let mut g = c.benchmark_group("real-1");
        g.bench_function("decode+validate", |b| b.iter(|| Scene::from_womd_bytes(black_box(&rec), &limits, "s")));
        // The walk that counts every repeated field before anything is
        // decoded (scene::wire), part of both decodes.
        g.bench_function("wire_check", |b| {
            b.iter(|| air2_core::scene::wire::check_scenario(black_box(&rec), &limits, "s").unwrap())
        });
        // What a request's scenario costs: the history only (scene::decode).
        g.bench_function("decode+validate_history", |b| {
            b.iter(|| Scene::from_womd_bytes_to(black_box(&rec), Horizon::History, &limits, "s"))
        });
        g.bench_function("base_image", |b| {
            b.iter(|| air.rasterizer().render_within(black_box(&scene), pair[0], None, &budget).unwrap())
        });
        g.bench_function("prepare_interaction", |b| {
            b.iter(|| prepare_interaction(black_box(&bytes), &air, &joint, &limits, &budget).unwrap())
        });
        g.bench_function("rerasterize", |b| {
            // The server draws on the bases it owns; the copy is setup here.
            b.iter_batched(
                || p.bases.clone(),
                |bases| rerasterize(&air, &joint, black_box(&p.scene), p.pair, bases, &out, &budget).unwrap(),
                BatchSize::SmallInput,
            )
        });
        g.bench_function("prepare+rerasterize", |b| b.iter(|| whole(black_box(&bytes))));
        g.finish();
    } else {
        eprintln!("../shared/womd/real-1.tfrecord is absent: skipping the real-1 benchmarks");
    }

    // One intersection with 80 agents: its 100x (220k points) is within the
    // server's default limits, which a real scene's 100x would not be.
    let base = scenario(&FixtureSpec { grid: 1, ..FixtureSpec::womd_sized(3) });
    let mut g = c.benchmark_group("map_outside_view");
    for factor in [1usize, 10, 100] {
        let s = with_far_map(&base, factor - 1);
        let bytes = request(&s);
        eprintln!("map_outside_view/{factor}x: {} map points, {} request bytes", map_points(&s), bytes.len());
        g.bench_with_input(BenchmarkId::new("bytes", format!("{factor}x")), &bytes, |b, bytes| {
            b.iter(|| whole(black_box(bytes)))
        });
        // The same scene decoded: the two base images alone, to tell what
        // grows with the map (reading its bytes) from what must not (drawing).
        let scene = Scene::from_womd(&s, &limits, "s").unwrap();
        let pair = scene.interacting_pair().unwrap();
        g.bench_with_input(BenchmarkId::new("draw", format!("{factor}x")), &scene, |b, scene| {
            b.iter(|| air.rows_within(black_box(scene), &pair, &budget).unwrap())
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);

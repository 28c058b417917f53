//! One 224x448 raster: (a) a WOMD-sized scene (~300 map features, ~20k
//! points, 80 agents; `fixture::FixtureSpec::womd_sized`), (b) a small scene,
//! (c) the re-rasterization overlay on a base image, (d) the real WOMD scene
//! of ../shared/womd/real-1.tfrecord where present, (e) how soon a lane of
//! a million points zig-zagging across the view is refused by the default
//! `DrawBudget` (unbudgeted it takes seconds). Single-threaded.
//!
//! cargo bench --bench raster

use air2_core::fixture::{FixtureSpec, scenario};
use air2_core::raster::{DrawBudget, RasterConfig, RasterError, Rasterizer};
use air2_core::scene::{FeatureKind, LaneType, Limits, MapFeature, Scene};
use criterion::{Criterion, criterion_group, criterion_main};
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    let r = Rasterizer::new(RasterConfig::default()).unwrap();
    let big = Scene::from_womd(&scenario(&FixtureSpec::womd_sized(3)), &Limits::default(), "s").unwrap();
    let small = Scene::from_womd(&scenario(&FixtureSpec::small(1)), &Limits::default(), "s").unwrap();
    let mut chw = Vec::with_capacity(RasterConfig::default().chw_len());

    let mut g = c.benchmark_group("raster");
    g.bench_function("womd_sized/base", |b| b.iter(|| r.render(black_box(&big), 0, None).unwrap()));
    g.bench_function("womd_sized/base+chw", |b| {
        b.iter(|| {
            chw.clear();
            r.render(black_box(&big), 0, None).unwrap().append_chw(&mut chw);
        })
    });
    g.bench_function("womd_sized/green", |b| b.iter(|| r.render(black_box(&big), 0, Some(1)).unwrap()));
    g.bench_function("small/base", |b| b.iter(|| r.render(black_box(&small), 0, None).unwrap()));
    let base = r.render(&big, 0, None).unwrap();
    let future = big.current_state(1).constant_velocity_future();
    g.bench_function("womd_sized/overlay", |b| b.iter(|| r.overlay(black_box(&base), &big, 0, &future).unwrap()));

    if let Some(real) = air2_core::fixture::shared_data("womd/real-1.tfrecord") {
        let rec = air2_core::tfrecord::RecordReader::open(&real).unwrap().next().unwrap().unwrap();
        let scene = Scene::from_womd_bytes(&rec, &Limits::default(), "s").unwrap();
        let agent = scene.agent_index(1676).unwrap();
        g.bench_function("real-1/base", |b| b.iter(|| r.render(black_box(&scene), agent, None).unwrap()));
    }

    let mut zigzag = small.clone();
    let view = r.view(&zigzag, 0).unwrap();
    let points = (0..1_000_000)
        .map(|i| {
            let (x, y) = view.to_world(if i % 2 == 0 { 0.0 } else { 447.0 }, (i * 37 % 224) as f64);
            [x, y]
        })
        .collect();
    zigzag.map_features.push(MapFeature::new(-1, FeatureKind::Lane(LaneType::SurfaceStreet), points));
    let budget = DrawBudget::default();
    g.bench_function("zigzag_1e6_budget", |b| {
        b.iter(|| {
            let refused = r.render_within(black_box(&zigzag), 0, None, &budget);
            assert!(matches!(refused, Err(RasterError::TooMuchToDraw { .. })));
        })
    });
    g.finish();

    let bytes = prost::Message::encode_to_vec(&scenario(&FixtureSpec::womd_sized(3)));
    c.bench_function("scene/womd_sized_decode_and_validate", |b| {
        b.iter(|| Scene::from_womd_bytes(black_box(&bytes), &Limits::default(), "s").unwrap())
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);

//! The bare ONNX Runtime cost of one PredictInteraction with the built-in
//! default models, on the fixture's first pair, with the session options the
//! server uses by default (intra-op threads = cores, no spinning): the
//! baseline the service's end-to-end latency is compared with (docs/benchmarks.md#service-benchmarks,
//! "Service benchmarks").
//! - `ort/air_2_images`, `ort/air2_2_images`: one `Backend::run` of each
//!   model on the request's two rows (re-rasterized mode makes both calls);
//! - `ort/air_2_images_1_thread`, `ort/air2_2_images_1_thread`: the same on
//!   one intra-op thread (the narrow sessions of `models.adaptive_width`);
//! - `ort/air_1_image_x2_parallel`, `ort/air2_1_image_x2_parallel`: each
//!   image on its own one-thread session, the two calls at once;
//! - `ort/air2_batch_{4,8,16}`: the AIR² call on 2, 4, 8 pairs at once, for
//!   the per-image cost of batching;
//! - `library/joint_predict`: `JointModel::predict` (rasters, both calls,
//!   decoding) without gRPC;
//! - `decode/plain`, `decode/collision_penalty_{0.5,0}`: `JointSpec::decode`
//!   of the AIR² outputs into 6 modes with the plain softmax and with the
//!   collision test of a calibrated model (0 demotes every colliding pair,
//!   the most checks).
//!
//! cargo bench --bench inference

use air2::inference::{AirModel, AirSpec, Backend, JointModel, JointSpec, Rows, load_backend};
use air2::runtime::SessionOptions;
use air2::service::server::{DEFAULT_AIR, DEFAULT_AIR2};
use air2_core::scene::{Limits, Scene};
use criterion::{Criterion, criterion_group, criterion_main};

fn bench(c: &mut Criterion) {
    // The server's allocator settings (air2_core::memory).
    air2_core::memory::retain_freed_memory();
    let opts = SessionOptions { intra_threads: air2::service::Config::cores(), spinning: false };
    let fixture = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/intersections.tfrecord");
    let record = air2_core::tfrecord::RecordReader::open(fixture).unwrap().next().unwrap().unwrap();
    let scene = Scene::from_womd_bytes(&record, &Limits::default(), "s").unwrap();
    let pair = scene.resolve_pair(&scene.objects_of_interest, "pair").unwrap();

    let (air_meta, mut air) = load_backend(DEFAULT_AIR, air2_core::contract::ModelKind::Air, &opts).unwrap();
    let (joint_meta, mut joint) = load_backend(DEFAULT_AIR2, air2_core::contract::ModelKind::Air2, &opts).unwrap();
    let air_spec = AirSpec::new(air_meta).unwrap();
    let joint_spec = JointSpec::new(joint_meta.clone()).unwrap();
    let (air_rows, bases) = air_spec.rows(&scene, &pair).unwrap();
    let m = air_spec.decode(&scene, &pair, &air.run(&air_rows).unwrap());
    let futures = [&m[0].trajectories[0][..], &m[1].trajectories[0][..]];
    let joint_rows = joint_spec.rows(&scene, pair, Some((bases.clone(), futures))).unwrap();

    let mut g = c.benchmark_group("ort");
    g.bench_function("air_2_images", |b| b.iter(|| air.run(&air_rows).unwrap()));
    g.bench_function("air2_2_images", |b| b.iter(|| joint.run(&joint_rows).unwrap()));
    // The narrow sessions of `models.adaptive_width`: one intra-op thread.
    let one = SessionOptions { intra_threads: 1, spinning: false };
    let (_, mut air_1) = load_backend(DEFAULT_AIR, air2_core::contract::ModelKind::Air, &one).unwrap();
    let (_, mut joint_1) = load_backend(DEFAULT_AIR2, air2_core::contract::ModelKind::Air2, &one).unwrap();
    g.bench_function("air_2_images_1_thread", |b| b.iter(|| air_1.run(&air_rows).unwrap()));
    g.bench_function("air2_2_images_1_thread", |b| b.iter(|| joint_1.run(&joint_rows).unwrap()));
    // Each image on its own one-thread session, the two calls at once.
    let (_, mut air_1b) = load_backend(DEFAULT_AIR, air2_core::contract::ModelKind::Air, &one).unwrap();
    let (_, mut joint_1b) = load_backend(DEFAULT_AIR2, air2_core::contract::ModelKind::Air2, &one).unwrap();
    let air_halves = [air_rows.row(0), air_rows.row(1)];
    let joint_halves = [joint_rows.row(0), joint_rows.row(1)];
    g.bench_function("air_1_image_x2_parallel", |b| b.iter(|| both_at_once([&mut air_1, &mut air_1b], &air_halves)));
    g.bench_function("air2_1_image_x2_parallel", |b| {
        b.iter(|| both_at_once([&mut joint_1, &mut joint_1b], &joint_halves))
    });
    for pairs in [2usize, 4, 8] {
        let mut rows = Rows::new(joint_rows.height, joint_rows.width);
        for _ in 0..pairs {
            rows.extend(&joint_rows);
        }
        g.bench_function(format!("air2_batch_{}", 2 * pairs), |b| b.iter(|| joint.run(&rows).unwrap()));
    }
    g.finish();

    let out = joint.run(&joint_rows).unwrap();
    let mut g = c.benchmark_group("decode");
    for (name, penalty) in [("plain", 1.0), ("collision_penalty_0.5", 0.5), ("collision_penalty_0", 0.0)] {
        let mut meta = joint_meta.clone();
        meta.decoding = air2_core::contract::Decoding { temperature: 1.0, collision_penalty: penalty };
        let spec = JointSpec::new(meta).unwrap();
        g.bench_function(name, |b| b.iter(|| spec.decode(&scene, pair, std::slice::from_ref(&out), 6)));
    }
    g.finish();

    let air_model = AirModel::load(DEFAULT_AIR, &opts).unwrap();
    let mut model = JointModel::load(DEFAULT_AIR2, Some(air_model), &opts).unwrap();
    c.bench_function("library/joint_predict", |b| b.iter(|| model.predict(&scene, pair, 6).unwrap()));
}

/// Row k on session k, the two calls at once.
fn both_at_once<B: Backend + Send>(sessions: [&mut B; 2], rows: &[Rows; 2]) {
    let [a, b] = sessions;
    std::thread::scope(|s| {
        let other = s.spawn(|| b.run(&rows[1]).unwrap());
        a.run(&rows[0]).unwrap();
        other.join().unwrap();
    });
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(30).measurement_time(std::time::Duration::from_secs(4));
    targets = bench
}
criterion_main!(benches);

//! The bodies of the fuzz targets (`fuzz/`, cargo-fuzz): each takes
//! arbitrary bytes, runs them through the code a client's request or a data
//! file reaches, and panics on any violated invariant. They live in the
//! library so that `tests/fuzz_regressions.rs` replays the committed seeds
//! and every input a fuzzer once crashed on, on every `cargo test`, with the
//! very checks the fuzzer ran.
//!
//! [`request`]: protobuf decode of a `PredictInteractionRequest` (its scene
//! in either form: a snapshot or serialized WOMD `Scenario` bytes),
//! validation, pair resolution, rasterization and feature building in both
//! raster modes, the re-rasterized second trip and the joint decoding on
//! stand-in model outputs, and the same scene as a `PredictMotionRequest`:
//! the functions the server runs (`prepare`, `tensors`). Beyond "no panic",
//! whatever passes validation must give the models only finite inputs
//! (images in [0, 1]) and the client only finite, sorted confidences: a NaN
//! that reaches ONNX Runtime is a silently wrong answer.
//!
//! [`tfrecord`]: TFRecord framing (plain or GZIP, as `RecordReader::open`
//! sniffs it), then each record as a WOMD `Scenario` through both scene
//! converters. Random bytes rarely carry valid CRCs, so an input whose first
//! byte is odd is instead taken as one record's payload and framed here:
//! that half of the runs reaches the protobuf and scene code behind the
//! framing.

use std::io::{Cursor, Read};
use std::sync::LazyLock;

use prost::Message;

use crate::anchors::K;
use crate::contract::{ModelMetadata, RasterMode};
use crate::prepare::{prepare_interaction, prepare_motion, rerasterize};
use crate::proto::air2::v1 as api;
use crate::proto::waymo::Scenario;
use crate::raster::DrawBudget;
use crate::scene::decode::{Horizon, decode_scenario, reference_decode};
use crate::scene::{FUTURE_STEPS, Limits, Scene, womd_to_snapshot};
use crate::tensors::{AirSpec, JointSpec, Outputs, Rows};
use crate::tfrecord::{RecordReader, RecordWriter};

// The shipped models, whose contracts (not weights) shape the inputs here.
use crate::fixture::{SHIPPED_AIR as DEFAULT_AIR, SHIPPED_AIR2 as DEFAULT_AIR2};

struct Specs {
    air: AirSpec,
    green: JointSpec,
    rerasterized: JointSpec,
    limits: Limits,
}

static SPECS: LazyLock<Specs> = LazyLock::new(|| {
    let air = AirSpec::new(ModelMetadata::from_onnx(DEFAULT_AIR).unwrap()).unwrap();
    let mut meta = ModelMetadata::from_onnx(DEFAULT_AIR2).unwrap();
    meta.raster_mode = Some(RasterMode::Rerasterized);
    let rerasterized = JointSpec::new(meta.clone()).unwrap();
    meta.raster_mode = Some(RasterMode::Green);
    let green = JointSpec::new(meta).unwrap();
    Specs { air, green, rerasterized, limits: Limits::default() }
});

/// Model outputs that a real model could give: zero residuals (the anchors
/// themselves) and logits derived from the input, so the ranking varies.
fn outputs(n: usize, seed: u8, joint: bool) -> Outputs {
    let logit = |i: usize| ((i * 31 + seed as usize) % 17) as f32 - 8.0;
    Outputs {
        n,
        logits: (0..n * K).map(logit).collect(),
        trajectories: vec![0.0; n * K * FUTURE_STEPS * 2],
        joint_logits: if joint { (0..n * K * K).map(logit).collect() } else { Vec::new() },
    }
}

fn check_rows(rows: &Rows, n: usize) {
    assert_eq!(rows.n, n);
    assert_eq!(rows.image.len(), n * rows.chw);
    assert!(rows.image.iter().all(|v| (0.0..=1.0).contains(v)), "image values outside [0, 1]");
    assert!(rows.features.iter().all(|v| v.is_finite()), "a non-finite feature");
}

/// The request target. Returns whether the bytes got past validation (in
/// either raster mode), for tests that want their seeds to be meaningful.
pub fn request(data: &[u8]) -> bool {
    let Ok(req) = api::PredictInteractionRequest::decode(data) else { return false };
    let mut valid = false;
    let s = &*SPECS;
    let seed = data.first().copied().unwrap_or(0);
    // The server's budget: whatever the bytes, an image's work is bounded.
    let budget = DrawBudget::new(crate::raster::DEFAULT_MAX_DRAWN_PIXELS, None);
    let bytes = prost::bytes::Bytes::copy_from_slice(data);
    for joint in [&s.green, &s.rerasterized] {
        let Ok(p) = prepare_interaction(&bytes, &s.air, joint, &s.limits, &budget) else { continue };
        valid = true;
        check_rows(&p.rows, 2);
        let rows = if joint.raster_mode() == RasterMode::Rerasterized {
            let rows = rerasterize(&s.air, joint, &p.scene, p.pair, p.bases, &outputs(2, seed, false), &budget)
                .expect("a validated pair re-rasterizes");
            check_rows(&rows, 2);
            rows
        } else {
            p.rows
        };
        let prediction = joint.decode(&p.scene, p.pair, &[outputs(rows.n, seed, true)], p.num_modes);
        assert!(!prediction.modes.is_empty());
        for w in prediction.modes.windows(2) {
            assert!(w[0].confidence >= w[1].confidence, "joint modes out of order");
        }
        for m in &prediction.modes {
            assert!(m.confidence.is_finite() && (0.0..=1.0).contains(&m.confidence));
            assert!(m.trajectories.iter().flatten().flatten().all(|v| v.is_finite()), "a non-finite point");
        }
    }
    let motion = api::PredictMotionRequest { scene: req.scene.clone(), agent_ids: req.agent_ids.clone(), max_modes: 0 };
    if let Ok(p) = prepare_motion(&motion.encode_to_vec().into(), &s.air, &s.limits, 64, 8, &budget) {
        assert_eq!(p.chunks.iter().map(|c| c.n).sum::<usize>(), p.targets.len());
        for c in &p.chunks {
            check_rows(c, c.n);
        }
    }
    valid
}

fn records(file: &[u8]) -> Vec<Vec<u8>> {
    let inner: Box<dyn Read> = if file.starts_with(&[0x1f, 0x8b]) {
        Box::new(flate2::read::MultiGzDecoder::new(Cursor::new(file)))
    } else {
        Box::new(Cursor::new(file))
    };
    RecordReader::new(inner).with_max_record_bytes(1 << 22).take(64).map_while(Result::ok).collect()
}

/// The TFRecord target. Returns the number of records that decoded as a
/// `Scenario`.
pub fn tfrecord(data: &[u8]) -> usize {
    let recs = match data.split_first() {
        Some((flag, payload)) if flag & 1 == 1 && payload.len() < 1 << 22 => {
            let mut w = RecordWriter::new(Vec::new());
            w.write_record(payload).unwrap();
            let framed = w.into_inner().unwrap();
            let back = records(&framed);
            assert_eq!(back, vec![payload.to_vec()], "a framed record reads back");
            back
        }
        _ => records(data),
    };
    let limits = Limits::default();
    let mut decoded = 0;
    for r in recs {
        // The scene decoder reads what prost reads, at both horizons, and
        // the whole scene path through it never panics.
        for horizon in [Horizon::Full, Horizon::History] {
            if let Ok(want) = reference_decode(&r, horizon) {
                // Compared encoded: bit for bit, so a NaN equals itself.
                let got = decode_scenario(&r, horizon).expect("prost decodes it, so must we");
                assert!(got.encode_to_vec() == want.encode_to_vec(), "{horizon:?}: {got:?} != {want:?}");
            }
            let _ = Scene::from_womd_bytes_to(&r, horizon, &limits, "record");
        }
        let Ok(scenario) = Scenario::decode(&r[..]) else { continue };
        decoded += 1;
        let direct = Scene::from_womd(&scenario, &limits, "record");
        if let Ok(snapshot) = womd_to_snapshot(&scenario, "record") {
            let via = Scene::from_snapshot(&snapshot, &limits, "record");
            // Where both forms are valid, they hold the same agents.
            if let (Ok(a), Ok(b)) = (&direct, &via) {
                assert_eq!(a.agents.len(), b.agents.len());
            }
        }
    }
    decoded
}

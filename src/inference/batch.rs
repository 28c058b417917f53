//! The tensors that cross the backend boundary: [`Rows`] (a batch of model
//! inputs, one row per image) and [`Outputs`] (the same rows' outputs), and
//! the [`Backend`] trait that turns one into the other.
//!
//! Pre-processing builds rows, the service's batcher concatenates the rows
//! of concurrent requests and splits the outputs back, and decoding reads
//! them; only the backend knows about ONNX Runtime. Keeping rows flat (the
//! exact tensor layout) makes batching a memcpy and the backend trivial.

use ort::session::Session;
use ort::value::TensorRef;

use crate::anchors::K;
use crate::contract::{ModelKind, io};
use crate::features::FEATURE_LEN;
use crate::frame::PAIR_KINDS;
use crate::scene::FUTURE_STEPS;

use super::InferenceError;

/// Model inputs for `n` images, in the contract's tensor layouts.
#[derive(Clone, Debug, Default)]
pub struct Rows {
    pub n: usize,
    /// The length of one image (3 * H * W).
    pub chw: usize,
    pub height: usize,
    pub width: usize,
    pub image: Vec<f32>,
    pub features: Vec<f32>,
    pub agent_type: Vec<f32>,
    /// AIR² only (empty for AIR).
    pub partner_type: Vec<f32>,
    /// AIR² only (empty for AIR).
    pub pair_kind: Vec<f32>,
}

impl Rows {
    pub fn new(height: usize, width: usize) -> Self {
        Self { height, width, chw: 3 * height * width, ..Self::default() }
    }

    /// Appends `other`'s rows (same geometry) after these.
    pub fn extend(&mut self, other: &Rows) {
        debug_assert_eq!(self.chw, other.chw);
        self.n += other.n;
        self.image.extend_from_slice(&other.image);
        self.features.extend_from_slice(&other.features);
        self.agent_type.extend_from_slice(&other.agent_type);
        self.partner_type.extend_from_slice(&other.partner_type);
        self.pair_kind.extend_from_slice(&other.pair_kind);
    }

    pub fn is_joint(&self) -> bool {
        !self.pair_kind.is_empty()
    }
}

/// Model outputs for `n` rows.
#[derive(Clone, Debug, Default)]
pub struct Outputs {
    pub n: usize,
    /// [n, K]
    pub logits: Vec<f32>,
    /// [n, K, 80, 2]
    pub trajectories: Vec<f32>,
    /// [n, K, K] for AIR², empty for AIR.
    pub joint_logits: Vec<f32>,
}

const TRAJ_ROW: usize = K * FUTURE_STEPS * 2;

impl Outputs {
    /// Rows `start..start + n` as their own outputs (splitting a batch).
    pub fn slice(&self, start: usize, n: usize) -> Outputs {
        let joint = if self.joint_logits.is_empty() {
            Vec::new()
        } else {
            self.joint_logits[start * K * K..(start + n) * K * K].to_vec()
        };
        Outputs {
            n,
            logits: self.logits[start * K..(start + n) * K].to_vec(),
            trajectories: self.trajectories[start * TRAJ_ROW..(start + n) * TRAJ_ROW].to_vec(),
            joint_logits: joint,
        }
    }

    pub fn row_logits(&self, row: usize) -> &[f32] {
        &self.logits[row * K..(row + 1) * K]
    }

    /// Anchor `m`'s trajectory of `row`, agent frame, 80 (x, y) pairs flat.
    pub fn row_trajectory(&self, row: usize, m: usize) -> &[f32] {
        let base = row * TRAJ_ROW + m * FUTURE_STEPS * 2;
        &self.trajectories[base..base + FUTURE_STEPS * 2]
    }

    pub fn row_joint(&self, row: usize) -> &[f32] {
        &self.joint_logits[row * K * K..(row + 1) * K * K]
    }
}

/// Runs a batch of rows. Implementations are used from one thread at a time
/// (ONNX Runtime's `Session::run` takes `&mut self`); the service keeps a
/// pool of them.
pub trait Backend: Send {
    fn run(&mut self, rows: &Rows) -> Result<Outputs, InferenceError>;
}

/// ONNX Runtime session of an exported model.
pub struct OrtBackend {
    session: Session,
    kind: ModelKind,
}

impl OrtBackend {
    pub fn new(session: Session, kind: ModelKind) -> Self {
        Self { session, kind }
    }
}

fn check_len(name: &str, got: usize, want: usize) -> Result<(), InferenceError> {
    if got == want { Ok(()) } else { Err(InferenceError::Run(format!("input {name}: {got} values, expected {want}"))) }
}

impl Backend for OrtBackend {
    fn run(&mut self, rows: &Rows) -> Result<Outputs, InferenceError> {
        let n = rows.n;
        check_len(io::IMAGE, rows.image.len(), n * rows.chw)?;
        check_len(io::FEATURES, rows.features.len(), n * FEATURE_LEN)?;
        check_len(io::AGENT_TYPE, rows.agent_type.len(), n * 3)?;
        let err = |e: ort::Error| InferenceError::Run(e.to_string());
        // Views, not copies: a batch of 16 images is 19 MB.
        let image = TensorRef::from_array_view(([n, 3, rows.height, rows.width], &rows.image[..])).map_err(err)?;
        let features = TensorRef::from_array_view(([n, FEATURE_LEN], &rows.features[..])).map_err(err)?;
        let agent_type = TensorRef::from_array_view(([n, 3], &rows.agent_type[..])).map_err(err)?;
        let outputs = match self.kind {
            ModelKind::Air => self
                .session
                .run(ort::inputs![io::IMAGE => image, io::FEATURES => features, io::AGENT_TYPE => agent_type])
                .map_err(err)?,
            ModelKind::Air2 => {
                check_len(io::PARTNER_TYPE, rows.partner_type.len(), n * 3)?;
                check_len(io::PAIR_KIND, rows.pair_kind.len(), n * PAIR_KINDS)?;
                let partner = TensorRef::from_array_view(([n, 3], &rows.partner_type[..])).map_err(err)?;
                let kind = TensorRef::from_array_view(([n, PAIR_KINDS], &rows.pair_kind[..])).map_err(err)?;
                self.session
                    .run(ort::inputs![
                        io::IMAGE => image,
                        io::FEATURES => features,
                        io::AGENT_TYPE => agent_type,
                        io::PARTNER_TYPE => partner,
                        io::PAIR_KIND => kind,
                    ])
                    .map_err(err)?
            }
        };
        let take = |name: &str, want: usize| -> Result<Vec<f32>, InferenceError> {
            let (_, v) = outputs[name].try_extract_tensor::<f32>().map_err(err)?;
            check_len(name, v.len(), want)?;
            Ok(v.to_vec())
        };
        Ok(Outputs {
            n,
            logits: take(io::LOGITS, n * K)?,
            trajectories: take(io::TRAJECTORIES, n * TRAJ_ROW)?,
            joint_logits: if self.kind == ModelKind::Air2 { take(io::JOINT_LOGITS, n * K * K)? } else { Vec::new() },
        })
    }
}

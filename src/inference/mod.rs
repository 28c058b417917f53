//! Running exported AIR and AIR² models: the ONNX Runtime [`Backend`]
//! ([`OrtBackend`]), loading a model's contract with its session, and
//! [`AirModel`] / [`JointModel`], which chain pre-processing, a backend call
//! and decoding (`air2_core::tensors`) for one scene at a time (the
//! trainer's examples and checks; the service batches through its own
//! pipeline instead). This is the only module that knows ONNX Runtime.

use ort::session::Session;
use ort::value::TensorRef;

use air2_core::anchors::K;
use air2_core::contract::{METADATA_KEY, ModelKind, ModelMetadata, RasterMode, io};
use air2_core::features::FEATURE_LEN;
use air2_core::frame::PAIR_KINDS;
use air2_core::raster::{Raster, Rasterizer};
use air2_core::scene::Scene;
use air2_core::tensors::TRAJ_ROW;
pub use air2_core::tensors::{
    AirSpec, Backend, InferenceError, JointMode, JointPrediction, JointSpec, Marginal, Outputs, Rerasterized, Rows,
    joint_grid, ranked_softmax,
};

use crate::runtime::{RuntimeError, SessionOptions, session_from_memory};

impl From<RuntimeError> for InferenceError {
    fn from(e: RuntimeError) -> Self {
        InferenceError::Runtime(e.to_string())
    }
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
        let err = |e: ort::Error| InferenceError::Run(format!("ONNX Runtime: {e}"));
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

/// Reads an exported model's contract and opens its session.
pub fn load_backend(
    bytes: &[u8],
    expected: ModelKind,
    opts: &SessionOptions,
) -> Result<(ModelMetadata, OrtBackend), InferenceError> {
    let session = session_from_memory(bytes, opts)?;
    let json = session.metadata().map_err(|e| InferenceError::Run(e.to_string()))?.custom(METADATA_KEY);
    let metadata = ModelMetadata::from_json(json.as_deref())?;
    if metadata.kind != expected {
        return Err(InferenceError::Kind { expected, got: metadata.kind });
    }
    Ok((metadata, OrtBackend::new(session, expected)))
}

/// The contract of an exported model of either kind (opens a session).
pub fn read_metadata(bytes: &[u8], opts: &SessionOptions) -> Result<ModelMetadata, InferenceError> {
    let session = session_from_memory(bytes, opts)?;
    let json = session.metadata().map_err(|e| InferenceError::Run(e.to_string()))?.custom(METADATA_KEY);
    Ok(ModelMetadata::from_json(json.as_deref())?)
}

/// An exported AIR model with its session: [`AirSpec`] + [`OrtBackend`].
pub struct AirModel {
    pub spec: AirSpec,
    backend: OrtBackend,
    pub metadata: ModelMetadata,
}

impl AirModel {
    pub fn load(bytes: &[u8], opts: &SessionOptions) -> Result<Self, InferenceError> {
        let (metadata, backend) = load_backend(bytes, ModelKind::Air, opts)?;
        Ok(Self { spec: AirSpec::new(metadata.clone())?, backend, metadata })
    }

    /// Predicts `agents` of `scene` in one batch.
    pub fn predict(&mut self, scene: &Scene, agents: &[usize]) -> Result<Vec<Marginal>, InferenceError> {
        self.predict_keeping_images(scene, agents).map(|(m, _)| m)
    }

    fn predict_keeping_images(
        &mut self,
        scene: &Scene,
        agents: &[usize],
    ) -> Result<(Vec<Marginal>, Vec<Raster>), InferenceError> {
        let (rows, images) = self.spec.rows(scene, agents)?;
        let out = self.backend.run(&rows)?;
        Ok((self.spec.decode(scene, agents, &out), images))
    }

    pub fn rasterizer(&self) -> &Rasterizer {
        self.spec.rasterizer()
    }
}

/// AIR² as the service runs it (docs/method.md §8.1): in green mode one joint pass;
/// in re-rasterized mode an AIR pass first, whose top-1 futures are drawn
/// into each other's images.
pub struct JointModel {
    pub spec: JointSpec,
    backend: OrtBackend,
    pub metadata: ModelMetadata,
    /// The marginal model that draws partners in re-rasterized mode.
    air: Option<AirModel>,
}

impl JointModel {
    pub fn load(bytes: &[u8], air: Option<AirModel>, opts: &SessionOptions) -> Result<Self, InferenceError> {
        let (metadata, backend) = load_backend(bytes, ModelKind::Air2, opts)?;
        let spec = JointSpec::new(metadata.clone())?;
        spec.check_air(air.as_ref().map(|a| &a.spec), None)?;
        Ok(Self { spec, backend, metadata, air })
    }

    /// The joint future of `pair`, up to `num_modes` modes.
    pub fn predict(
        &mut self,
        scene: &Scene,
        pair: [usize; 2],
        num_modes: usize,
    ) -> Result<JointPrediction, InferenceError> {
        let rows = match (&mut self.air, self.spec.raster_mode()) {
            (Some(air), RasterMode::Rerasterized) => {
                let (m, bases) = air.predict_keeping_images(scene, &pair)?;
                let futures = [&m[0].trajectories[0][..], &m[1].trajectories[0][..]];
                self.spec.rows(scene, pair, Some((bases, futures)))?
            }
            _ => self.spec.rows(scene, pair, None)?,
        };
        let out = self.backend.run(&rows)?;
        Ok(self.spec.decode(scene, pair, &[out], num_modes))
    }
}

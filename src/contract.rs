//! The model contract: what an exported AIR or AIR² model promises about its
//! inputs and outputs, and every constant it was trained with, as JSON in the
//! ONNX file's metadata (key [`METADATA_KEY`]).
//!
//! Train/serve skew is the classic bug of this field, so nothing the server
//! needs to feed or read a model is configured on the server: raster
//! geometry and colours, the feature layout and the anchors come from here.
//! [`ModelMetadata::check`] refuses what this build cannot honour (another
//! contract version, another feature layout, wrong shapes), and the server
//! refuses to start with such a model.

use serde::{Deserialize, Serialize};

use crate::anchors::{AnchorSet, K};
use crate::features::FeatureLayout;
use crate::raster::{RasterConfig, RasterError};
use crate::scene::{FUTURE_STEPS, HISTORY_STEPS};
use crate::spline::NUM_CONTROL_POINTS;

/// Bumped on any change to the tensors or their meaning.
pub const CONTRACT_VERSION: u32 = 1;
/// The ONNX `metadata_props` key holding the JSON metadata.
pub const METADATA_KEY: &str = "air2.metadata";

/// Input and output tensor names and layouts (fixed by the contract
/// version). N is the dynamic batch axis; K = [`K`]; types are one-hot in
/// the order vehicle, pedestrian, cyclist.
pub mod io {
    /// float32 [N, 3, H, W]: the raster, CHW in [0, 1].
    pub const IMAGE: &str = "image";
    /// float32 [N, F]: `features::agent_features` of the image's agent.
    pub const FEATURES: &str = "features";
    /// float32 [N, 3]: one-hot type of the image's agent; selects the expert
    /// head, its anchors and its anchor mask.
    pub const AGENT_TYPE: &str = "agent_type";
    /// float32 [N, K]: anchor logits; the padded anchors of the agent's type
    /// are -1e9, so a softmax gives them zero.
    pub const LOGITS: &str = "logits";
    /// float32 [N, K, 80, 2]: each anchor's future (anchor + B-spline
    /// residual), agent frame, metres, t = 0.1 … 8.0 s.
    pub const TRAJECTORIES: &str = "trajectories";
    /// AIR² only. float32 [N, 3]: one-hot type of the partner (masks columns).
    pub const PARTNER_TYPE: &str = "partner_type";
    /// AIR² only. float32 [N, 4]: one-hot pair kind (vehicle–vehicle, with
    /// the SDC, vehicle–pedestrian, other) selecting the joint head.
    pub const PAIR_KIND: &str = "pair_kind";
    /// AIR² only. float32 [N, K, K]: joint logits from this agent's point of
    /// view (row = own anchor, column = partner's); padded rows and columns
    /// are -1e9.
    pub const JOINT_LOGITS: &str = "joint_logits";
    /// Value of masked logits.
    pub const MASKED: f32 = -1e9;
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelKind {
    /// Marginal model.
    Air,
    /// Joint model.
    Air2,
}

/// How AIR²'s input image shows the partner.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RasterMode {
    Green,
    Rerasterized,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelMetadata {
    pub contract_version: u32,
    pub kind: ModelKind,
    pub name: String,
    pub version: String,
    pub raster: RasterConfig,
    /// AIR² only.
    pub raster_mode: Option<RasterMode>,
    pub features: FeatureLayout,
    pub anchors: AnchorSet,
    /// Anchors per head (padded), future steps, control points per axis.
    pub num_anchors: usize,
    pub future_steps: usize,
    pub control_points: usize,
    /// AIR² only: how the joint grid becomes ranked modes, fitted on
    /// validation scenes after training (`air2-train calibrate`). Absent in
    /// older models: the plain softmax.
    #[serde(default, skip_serializing_if = "Decoding::is_plain")]
    pub decoding: Decoding,
    /// Free-form provenance (data, seeds, commands, wall time).
    #[serde(default)]
    pub training: serde_json::Value,
}

/// Post-processing of an AIR² model's joint grid. It travels with the model
/// because it is fitted to that model's confidences (DESIGN §7: a per-scene
/// softmax is not calibrated across scenes, and mAP ranks modes across
/// scenes).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Decoding {
    /// The averaged joint logits are divided by this before the softmax:
    /// above 1 flattens each scene's distribution, below 1 sharpens it,
    /// which moves confident and unsure scenes apart or together in mAP's
    /// cross-scene ranking. In (0, 100].
    pub temperature: f32,
    /// A joint mode whose two predicted boxes overlap (at the metric's 2 Hz
    /// steps, `motion_metrics::paths_overlap`) has its confidence multiplied
    /// by this, so colliding futures rank below ones that pass each other.
    /// In [0, 1]; 1 = off.
    pub collision_penalty: f32,
}

impl Default for Decoding {
    fn default() -> Self {
        Self { temperature: 1.0, collision_penalty: 1.0 }
    }
}

impl Decoding {
    pub fn is_plain(&self) -> bool {
        *self == Self::default()
    }

    pub fn validate(&self) -> Result<(), String> {
        if !(self.temperature > 0.0 && self.temperature <= 100.0) {
            return Err(format!("decoding.temperature {} is not in (0, 100]", self.temperature));
        }
        if !(0.0..=1.0).contains(&self.collision_penalty) {
            return Err(format!("decoding.collision_penalty {} is not in [0, 1]", self.collision_penalty));
        }
        Ok(())
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ContractError {
    #[error("model metadata: no `{METADATA_KEY}` entry (not an air2 model?)")]
    Missing,
    #[error("model metadata is not valid JSON for this contract: {0}")]
    Json(#[from] serde_json::Error),
    #[error("model contract version {got}, this build speaks {CONTRACT_VERSION}")]
    Version { got: u32 },
    #[error("model metadata: {0}")]
    Mismatch(String),
    #[error("model metadata: {0}")]
    Raster(#[from] RasterError),
    #[error("not an ONNX model file: {0}")]
    NotOnnx(String),
}

impl ModelMetadata {
    /// Metadata for a model trained now, with this build's constants.
    pub fn new(kind: ModelKind, name: &str, version: &str, raster: RasterConfig, anchors: AnchorSet) -> Self {
        Self {
            contract_version: CONTRACT_VERSION,
            kind,
            name: name.into(),
            version: version.into(),
            raster,
            raster_mode: None,
            features: FeatureLayout::current(),
            anchors,
            num_anchors: K,
            future_steps: FUTURE_STEPS,
            control_points: NUM_CONTROL_POINTS,
            decoding: Decoding::default(),
            training: serde_json::Value::Null,
        }
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("metadata serializes")
    }

    /// Parses and checks the metadata of a model file.
    pub fn from_json(json: Option<&str>) -> Result<Self, ContractError> {
        let m: ModelMetadata = serde_json::from_str(json.ok_or(ContractError::Missing)?)?;
        m.check()?;
        Ok(m)
    }

    /// `bytes` (an ONNX model) with this metadata in place of its own:
    /// the weights and graph are untouched (a calibrated copy of a model).
    pub fn write_into_onnx(&self, bytes: &[u8]) -> Result<Vec<u8>, ContractError> {
        use prost::Message;
        self.check()?;
        let mut model =
            crate::proto::onnx::ModelProto::decode(bytes).map_err(|e| ContractError::NotOnnx(e.to_string()))?;
        model.metadata_props.retain(|p| p.key.as_deref() != Some(METADATA_KEY));
        model.metadata_props.push(crate::proto::onnx::StringStringEntryProto {
            key: Some(METADATA_KEY.into()),
            value: Some(self.to_json()),
        });
        Ok(model.encode_to_vec())
    }

    /// Reads and checks the contract of an ONNX model file without opening
    /// an ONNX Runtime session (for tools and fuzz targets that never run it).
    pub fn from_onnx(bytes: &[u8]) -> Result<Self, ContractError> {
        use prost::Message;
        let model = crate::proto::onnx::ModelProto::decode(bytes).map_err(|e| ContractError::NotOnnx(e.to_string()))?;
        let json = model.metadata_props.iter().find(|p| p.key.as_deref() == Some(METADATA_KEY));
        Self::from_json(json.and_then(|p| p.value.as_deref()))
    }

    /// Refuses what this build cannot feed or decode.
    pub fn check(&self) -> Result<(), ContractError> {
        if self.contract_version != CONTRACT_VERSION {
            return Err(ContractError::Version { got: self.contract_version });
        }
        let mismatch = |what: String| Err(ContractError::Mismatch(what));
        self.raster.validate()?;
        if self.raster.history_frames != HISTORY_STEPS {
            return mismatch(format!(
                "raster.history_frames {} (this build draws {HISTORY_STEPS})",
                self.raster.history_frames
            ));
        }
        if self.features != FeatureLayout::current() {
            return mismatch("feature layout differs from this build's".into());
        }
        if (self.num_anchors, self.future_steps, self.control_points) != (K, FUTURE_STEPS, NUM_CONTROL_POINTS) {
            return mismatch(format!(
                "shapes K={} steps={} controls={} (this build: {K}, {FUTURE_STEPS}, {NUM_CONTROL_POINTS})",
                self.num_anchors, self.future_steps, self.control_points
            ));
        }
        for t in crate::scene::AgentType::PREDICTED {
            let a = self.anchors.get(t).expect("predicted types have anchors");
            if a.count() == 0 {
                return mismatch(format!("no anchors for {}", t.name()));
            }
        }
        self.decoding.validate().map_err(ContractError::Mismatch)?;
        if self.kind == ModelKind::Air && !self.decoding.is_plain() {
            return mismatch("an AIR model has no joint decoding".into());
        }
        match (self.kind, self.raster_mode) {
            (ModelKind::Air2, None) => mismatch("an AIR² model must say its raster_mode".into()),
            (ModelKind::Air, Some(_)) => mismatch("an AIR model has no raster_mode".into()),
            _ => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::anchors::TypeAnchors;
    use crate::scene::FUTURE_STEPS;

    fn anchors() -> AnchorSet {
        let straight: Vec<[[f32; 2]; FUTURE_STEPS]> =
            (1..=3).map(|v| std::array::from_fn(|t| [v as f32 * 0.1 * (t + 1) as f32, 0.0])).collect();
        let head = TypeAnchors::new(straight).unwrap();
        AnchorSet { vehicle: head.clone(), pedestrian: head.clone(), cyclist: head }
    }

    #[test]
    fn metadata_round_trips_and_passes_its_own_check() {
        let mut m = ModelMetadata::new(ModelKind::Air2, "t", "1", RasterConfig::default(), anchors());
        m.raster_mode = Some(RasterMode::Rerasterized);
        let back = ModelMetadata::from_json(Some(&m.to_json())).unwrap();
        assert_eq!(back, m);
    }

    #[test]
    fn what_this_build_cannot_honour_is_refused() {
        let ok = ModelMetadata::new(ModelKind::Air, "t", "1", RasterConfig::default(), anchors());
        assert!(matches!(ModelMetadata::from_json(None), Err(ContractError::Missing)));
        assert!(matches!(ModelMetadata::from_json(Some("{")), Err(ContractError::Json(_))));
        let refused = |m: ModelMetadata| ModelMetadata::from_json(Some(&m.to_json())).unwrap_err().to_string();
        assert!(refused(ModelMetadata { contract_version: 99, ..ok.clone() }).contains("version 99"));
        let mut bad_layout = ok.clone();
        bad_layout.features.past_steps += 1;
        assert!(refused(bad_layout).contains("feature layout"));
        assert!(refused(ModelMetadata { num_anchors: 16, ..ok.clone() }).contains("K=16"));
        assert!(refused(ModelMetadata { kind: ModelKind::Air2, ..ok.clone() }).contains("raster_mode"));
        let raster = RasterConfig { history_frames: 5, ..RasterConfig::default() };
        assert!(refused(ModelMetadata { raster, ..ok.clone() }).contains("history_frames"));
        let raster = RasterConfig { pixels_per_metre: -1.0, ..RasterConfig::default() };
        assert!(refused(ModelMetadata { raster, ..ok.clone() }).contains("pixels_per_metre"));
        let mut no_peds = ok.clone();
        no_peds.anchors.pedestrian = TypeAnchors::new(vec![]).unwrap();
        assert!(refused(no_peds).contains("no anchors for pedestrian"));
        let mut extra: serde_json::Value = serde_json::from_str(&ok.to_json()).unwrap();
        extra["surprise"] = 1.into();
        assert!(ModelMetadata::from_json(Some(&extra.to_string())).is_err(), "unknown keys are refused");
    }

    #[test]
    fn joint_decoding_is_optional_checked_and_only_for_air2() {
        let mut joint = ModelMetadata::new(ModelKind::Air2, "t", "1", RasterConfig::default(), anchors());
        joint.raster_mode = Some(RasterMode::Green);
        assert!(!joint.to_json().contains("decoding"), "a plain softmax is written as before");
        // `check` directly: JSON cannot carry NaN or infinity at all.
        let refused = |m: &ModelMetadata| m.check().unwrap_err().to_string();
        for (t, c, field) in [
            (0.0, 1.0, "temperature"),
            (f32::NAN, 1.0, "temperature"),
            (f32::INFINITY, 1.0, "temperature"),
            (1.0, 1.5, "collision_penalty"),
            (1.0, -0.1, "collision_penalty"),
        ] {
            joint.decoding = Decoding { temperature: t, collision_penalty: c };
            assert!(refused(&joint).contains(field), "{t} {c}");
        }
        joint.decoding = Decoding { temperature: 1.7, collision_penalty: 0.25 };
        assert_eq!(ModelMetadata::from_json(Some(&joint.to_json())).unwrap().decoding, joint.decoding);
        let mut air = ModelMetadata::new(ModelKind::Air, "t", "1", RasterConfig::default(), anchors());
        air.decoding.temperature = 2.0;
        assert!(refused(&air).contains("no joint decoding"));
    }

    #[test]
    fn new_metadata_replaces_the_old_in_an_onnx_file() {
        use crate::service::server::DEFAULT_AIR2;
        let mut m = ModelMetadata::from_onnx(DEFAULT_AIR2).unwrap();
        m.decoding = Decoding { temperature: 2.0, collision_penalty: 0.5 };
        m.version = "calibrated".into();
        let rewritten = m.write_into_onnx(DEFAULT_AIR2).unwrap();
        assert_eq!(ModelMetadata::from_onnx(&rewritten).unwrap(), m);
        use prost::Message;
        let (a, b) = (
            crate::proto::onnx::ModelProto::decode(DEFAULT_AIR2).unwrap(),
            crate::proto::onnx::ModelProto::decode(rewritten.as_slice()).unwrap(),
        );
        assert_eq!(a.graph, b.graph, "weights and graph untouched");
        assert_eq!(b.metadata_props.iter().filter(|p| p.key.as_deref() == Some(METADATA_KEY)).count(), 1);
        m.decoding.temperature = -1.0;
        assert!(m.write_into_onnx(DEFAULT_AIR2).is_err(), "what the server would refuse is never written");
    }

    #[test]
    fn the_contract_is_read_from_onnx_bytes_without_a_session() {
        use crate::service::server::{DEFAULT_AIR, DEFAULT_AIR2};
        assert_eq!(ModelMetadata::from_onnx(DEFAULT_AIR).unwrap().kind, ModelKind::Air);
        assert_eq!(ModelMetadata::from_onnx(DEFAULT_AIR2).unwrap().kind, ModelKind::Air2);
        assert!(matches!(ModelMetadata::from_onnx(b"\xff\xff not onnx"), Err(ContractError::NotOnnx(_))));
        let no_contract = crate::onnx::GraphBuilder::new("g").finish("test", &[]);
        assert!(matches!(ModelMetadata::from_onnx(&no_contract), Err(ContractError::Missing)));
    }
}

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
//!
//! A re-rasterized AIR² also depends on one particular AIR model: its inputs
//! show the partner's future as that AIR predicts it. Its metadata records
//! that model ([`ModelMetadata::partner_air`]) and the server refuses to pair
//! it with any other ([`ModelMetadata::check_partner_air`]). What the graph
//! bakes in never changes after export: [`ModelMetadata::write_into_onnx`]
//! only rewrites what is fitted or recorded afterwards.

use serde::{Deserialize, Serialize};

use crate::anchors::{AnchorSet, K};
use crate::features::FeatureLayout;
use crate::raster::{RasterConfig, RasterError};
use crate::scene::{FUTURE_STEPS, HISTORY_STEPS};
use crate::spline::NUM_CONTROL_POINTS;

/// Bumped on any change to the tensors or their meaning. Optional metadata
/// that an older build cannot honour (`decoding`, `partner_air`) needs no
/// bump: `deny_unknown_fields` makes that build refuse the model anyway,
/// while older models stay readable here.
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
    /// Re-rasterized AIR² only: the AIR model whose top-1 predictions drew
    /// the partners of its training images. Served with any other AIR, the
    /// partners' futures would come from a model it never saw, however well
    /// the raster configs match. Absent in older models, which the server
    /// then refuses to pair ([`ModelMetadata::check_partner_air`]); set at
    /// export, or afterwards only by [`ModelMetadata::record_partner_air`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub partner_air: Option<AirIdentity>,
    /// Free-form provenance (data, seeds, commands, wall time).
    #[serde(default)]
    pub training: serde_json::Value,
}

/// Post-processing of an AIR² model's joint grid. It travels with the model
/// because it is fitted to that model's confidences (docs/method.md §10: a per-scene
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

/// Which AIR model, exactly: the name and version of its contract and the
/// sha256 of its ONNX file, so that a re-exported or re-calibrated file
/// under the same name and version still counts as another model.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AirIdentity {
    pub name: String,
    pub version: String,
    /// [`sha256_hex`] of the AIR model's .onnx file.
    pub sha256: String,
}

impl AirIdentity {
    /// The identity of the AIR model `air` (its contract) whose file has
    /// digest `sha256` (hex, either case).
    pub fn new(air: &ModelMetadata, sha256: &str) -> Self {
        Self { name: air.name.clone(), version: air.version.clone(), sha256: sha256.to_ascii_lowercase() }
    }

    /// The identity of an AIR model file; refuses anything but an AIR model
    /// whose contract this build can honour.
    pub fn of_onnx(bytes: &[u8]) -> Result<Self, ContractError> {
        let air = ModelMetadata::from_onnx(bytes)?;
        if air.kind != ModelKind::Air {
            return Err(ContractError::Mismatch(format!(
                "`{}` {} is an AIR² model, not an AIR model",
                air.name, air.version
            )));
        }
        Ok(Self::new(&air, &sha256_hex(bytes)))
    }

    fn validate(&self) -> Result<(), String> {
        if self.name.is_empty() || self.version.is_empty() {
            return Err("partner_air needs the AIR model's name and version".into());
        }
        let hex = |c: char| c.is_ascii_digit() || ('a'..='f').contains(&c);
        if self.sha256.len() != 64 || !self.sha256.chars().all(hex) {
            return Err(format!("partner_air.sha256 {:?} is not 64 lowercase hex digits", self.sha256));
        }
        Ok(())
    }
}

impl std::fmt::Display for AirIdentity {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "AIR `{}` version {} (sha256 {})", self.name, self.version, self.sha256)
    }
}

/// Lowercase hex sha256 of `bytes`: how [`AirIdentity`] names a model file.
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::{Digest, Sha256};
    format!("{:x}", Sha256::digest(bytes))
}

/// The metadata fields that [`ModelMetadata::write_into_onnx`] may change:
/// nothing in the graph depends on them. `decoding` is fitted after training
/// (`air2-train calibrate`), `version` names the new file, and `training` is
/// free-form provenance (the calibration records its grid there) that the
/// server never reads.
const REWRITABLE: [&str; 3] = ["decoding", "version", "training"];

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
            partner_air: None,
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
    ///
    /// Only `decoding`, `version` and `training` may differ from the
    /// metadata already in `bytes`: the rest describes what the graph bakes
    /// in (kind, raster config, anchors, shapes) or what it was trained on
    /// (`partner_air`, see [`Self::record_partner_air`]), and rewriting it
    /// would make the metadata lie about the graph. `name` stays too: it is
    /// half of the identity a re-rasterized AIR² records of its AIR.
    pub fn write_into_onnx(&self, bytes: &[u8]) -> Result<Vec<u8>, ContractError> {
        self.check()?;
        let current = Self::from_onnx(bytes)?;
        let changed: Vec<String> =
            changed_fields(&current, self).into_iter().filter(|f| !REWRITABLE.contains(&f.as_str())).collect();
        if !changed.is_empty() {
            return Err(ContractError::Mismatch(format!(
                "write_into_onnx may change only {}; refusing to change {} of `{}` {}",
                REWRITABLE.join(", "),
                changed.join(", "),
                current.name,
                current.version
            )));
        }
        self.replace_in_onnx(bytes)
    }

    /// `bytes` (a re-rasterized AIR² model) with `air_onnx` (the AIR model
    /// file that drew its training images) recorded as its `partner_air`,
    /// and `version` as its version: for a model exported before the record
    /// existed. Nothing else changes. The AIR model must be able to draw
    /// this model's partners (the same raster config). The record is a fact
    /// of training, so a different one already there is refused, and the
    /// same one is kept (running it again only sets the version).
    pub fn record_partner_air(bytes: &[u8], air_onnx: &[u8], version: &str) -> Result<Vec<u8>, ContractError> {
        let mut meta = Self::from_onnx(bytes)?;
        let air = Self::from_onnx(air_onnx)?;
        if air.raster != meta.raster {
            return Err(ContractError::Mismatch(format!(
                "AIR `{}` {} has another raster config than AIR² `{}` {}, so it cannot have drawn its images",
                air.name, air.version, meta.name, meta.version
            )));
        }
        meta.set_partner_air(AirIdentity::of_onnx(air_onnx)?)?;
        meta.version = version.into();
        meta.check()?;
        meta.replace_in_onnx(bytes)
    }

    /// Records `air` as the AIR model that drew this re-rasterized AIR²'s
    /// training images (the trainer, at export). Refuses any other model,
    /// and a record that differs from one already set.
    pub fn set_partner_air(&mut self, air: AirIdentity) -> Result<(), ContractError> {
        if (self.kind, self.raster_mode) != (ModelKind::Air2, Some(RasterMode::Rerasterized)) {
            return Err(ContractError::Mismatch(format!(
                "`{}` {} is not a re-rasterized AIR² model: no AIR model drew its images",
                self.name, self.version
            )));
        }
        air.validate().map_err(ContractError::Mismatch)?;
        match &self.partner_air {
            Some(p) if *p != air => Err(ContractError::Mismatch(format!(
                "AIR² `{}` {} already records {p} as the AIR model of its training images, not {air}",
                self.name, self.version
            ))),
            _ => {
                self.partner_air = Some(air);
                Ok(())
            }
        }
    }

    /// Refuses to serve this model with the AIR model `air` (its contract)
    /// whose file has digest `air_sha256` ([`sha256_hex`]) unless it is the
    /// AIR model this model was trained with. Only a re-rasterized AIR²
    /// depends on one: green-mode AIR² and AIR models pass.
    pub fn check_partner_air(&self, air: &ModelMetadata, air_sha256: &str) -> Result<(), ContractError> {
        if (self.kind, self.raster_mode) != (ModelKind::Air2, Some(RasterMode::Rerasterized)) {
            return Ok(());
        }
        if air.kind != ModelKind::Air {
            return Err(ContractError::Mismatch(format!("`{}` {} is not an AIR model", air.name, air.version)));
        }
        let given = AirIdentity::new(air, air_sha256);
        match &self.partner_air {
            None => Err(ContractError::Mismatch(format!(
                "re-rasterized AIR² `{}` {} records no AIR model for its training images, so it cannot be served \
                 with {given}; record the one that drew them with `air2-train record-air`",
                self.name, self.version
            ))),
            Some(p) if *p != given => Err(ContractError::Mismatch(format!(
                "re-rasterized AIR² `{}` {} was trained on images drawn by {p}, not by {given}",
                self.name, self.version
            ))),
            Some(_) => Ok(()),
        }
    }

    /// `bytes` with this metadata in place of its own, unchecked against it.
    fn replace_in_onnx(&self, bytes: &[u8]) -> Result<Vec<u8>, ContractError> {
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
            (ModelKind::Air2, None) => return mismatch("an AIR² model must say its raster_mode".into()),
            (ModelKind::Air, Some(_)) => return mismatch("an AIR model has no raster_mode".into()),
            _ => {}
        }
        if let Some(p) = &self.partner_air {
            if self.raster_mode != Some(RasterMode::Rerasterized) {
                return mismatch("only a re-rasterized AIR² model has a partner_air".into());
            }
            p.validate().map_err(ContractError::Mismatch)?;
        }
        Ok(())
    }
}

/// The top-level metadata fields whose JSON differs between `a` and `b`.
fn changed_fields(a: &ModelMetadata, b: &ModelMetadata) -> Vec<String> {
    let object = |m: &ModelMetadata| match serde_json::to_value(m) {
        Ok(serde_json::Value::Object(o)) => o,
        _ => unreachable!("metadata serializes to an object"),
    };
    let (a, b) = (object(a), object(b));
    let mut keys: Vec<&String> = a.keys().chain(b.keys()).collect();
    keys.sort();
    keys.dedup();
    keys.into_iter().filter(|k| a.get(*k) != b.get(*k)).cloned().collect()
}

#[cfg(test)]
mod tests {
    use crate::fixture::{SHIPPED_AIR as DEFAULT_AIR, SHIPPED_AIR2 as DEFAULT_AIR2};

    /// An ONNX file with an empty graph and no metadata.
    fn bare_onnx() -> Vec<u8> {
        use prost::Message;
        crate::proto::onnx::ModelProto { ir_version: Some(8), ..Default::default() }.encode_to_vec()
    }

    use super::*;
    use crate::anchors::TypeAnchors;
    use crate::scene::FUTURE_STEPS;

    fn anchors() -> AnchorSet {
        let straight: Vec<[[f32; 2]; FUTURE_STEPS]> =
            (1..=3).map(|v| std::array::from_fn(|t| [v as f32 * 0.1 * (t + 1) as f32, 0.0])).collect();
        let head = TypeAnchors::new(straight).unwrap();
        AnchorSet { vehicle: head.clone(), pedestrian: head.clone(), cyclist: head, base: Default::default() }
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
    fn write_into_onnx_refuses_to_change_what_the_graph_bakes_in() {
        let shipped = ModelMetadata::from_onnx(DEFAULT_AIR2).unwrap();
        let refused = |m: &ModelMetadata| m.write_into_onnx(DEFAULT_AIR2).unwrap_err().to_string();
        let mut m = shipped.clone();
        m.anchors.vehicle = m.anchors.cyclist.clone();
        assert!(refused(&m).contains("refusing to change anchors"), "{}", refused(&m));
        let mut m = shipped.clone();
        m.raster.pixels_per_metre *= 2.0;
        assert!(refused(&m).contains("refusing to change raster"), "{}", refused(&m));
        let mut m = shipped.clone();
        m.raster_mode = Some(RasterMode::Green);
        m.partner_air = None;
        let e = refused(&m);
        assert!(e.contains("partner_air") && e.contains("raster_mode"), "{e}");
        let mut m = shipped.clone();
        (m.kind, m.raster_mode, m.decoding, m.partner_air) = (ModelKind::Air, None, Decoding::default(), None);
        assert!(refused(&m).contains("kind"), "{}", refused(&m));
        let mut m = shipped.clone();
        m.name = "someone-else".into();
        assert!(refused(&m).contains("refusing to change name"));
        let mut m = shipped.clone();
        m.partner_air.as_mut().expect("the shipped AIR² records its AIR").version = "other".into();
        assert!(refused(&m).contains("refusing to change partner_air"));
        // What the server checks first is still checked first.
        let m = ModelMetadata { num_anchors: 16, ..shipped.clone() };
        assert!(refused(&m).contains("K=16"));
        // Decoding, version and provenance may change.
        let mut m = shipped.clone();
        m.decoding = Decoding { temperature: 3.0, collision_penalty: 0.1 };
        m.version = "recalibrated".into();
        m.training = serde_json::json!({ "note": "refit" });
        assert_eq!(ModelMetadata::from_onnx(&m.write_into_onnx(DEFAULT_AIR2).unwrap()).unwrap(), m);
        // A file without a contract has nothing to keep: refused.
        let bare = bare_onnx();
        assert!(matches!(shipped.write_into_onnx(&bare), Err(ContractError::Missing)));
    }

    #[test]
    fn a_rerasterized_air2_runs_only_with_the_air_that_drew_its_images() {
        let joint = ModelMetadata::from_onnx(DEFAULT_AIR2).unwrap();
        let air = ModelMetadata::from_onnx(DEFAULT_AIR).unwrap();
        let sha = sha256_hex(DEFAULT_AIR);
        assert_eq!(joint.partner_air, Some(AirIdentity::new(&air, &sha)), "the shipped pair belongs together");
        joint.check_partner_air(&air, &sha).unwrap();
        joint.check_partner_air(&air, &sha.to_ascii_uppercase()).unwrap();

        let refused =
            |j: &ModelMetadata, a: &ModelMetadata, sha: &str| j.check_partner_air(a, sha).unwrap_err().to_string();
        let other_sha = sha256_hex(b"another file");
        let e = refused(&joint, &air, &other_sha);
        assert!(e.contains(&sha) && e.contains(&other_sha) && e.contains("air2-joint"), "names both: {e}");
        let newer = ModelMetadata { version: "2027-01-01".into(), ..air.clone() };
        let e = refused(&joint, &newer, &sha);
        assert!(e.contains(&format!("version {} ", air.version)) && e.contains("version 2027-01-01 "), "{e}");
        let renamed = ModelMetadata { name: "other-air".into(), ..air.clone() };
        assert!(refused(&joint, &renamed, &sha).contains("`other-air`"));
        let unrecorded = ModelMetadata { partner_air: None, ..joint.clone() };
        let e = refused(&unrecorded, &air, &sha);
        assert!(e.contains("records no AIR model") && e.contains(&sha) && e.contains("record-air"), "{e}");
        assert!(refused(&joint, &joint, &sha).contains("not an AIR model"));

        // Green mode and AIR models depend on no particular AIR.
        let green = ModelMetadata { raster_mode: Some(RasterMode::Green), partner_air: None, ..joint.clone() };
        green.check_partner_air(&newer, &other_sha).unwrap();
        air.check_partner_air(&newer, &other_sha).unwrap();
    }

    #[test]
    fn partner_air_belongs_to_rerasterized_air2_and_names_a_file() {
        let id = AirIdentity { name: "a".into(), version: "1".into(), sha256: sha256_hex(b"a") };
        let mut rr = ModelMetadata::new(ModelKind::Air2, "t", "1", RasterConfig::default(), anchors());
        rr.raster_mode = Some(RasterMode::Rerasterized);
        assert!(!rr.to_json().contains("partner_air"), "absent, it is not written");
        rr.set_partner_air(id.clone()).unwrap();
        assert_eq!(ModelMetadata::from_json(Some(&rr.to_json())).unwrap(), rr);
        rr.set_partner_air(id.clone()).expect("the same record again is kept");
        let other = AirIdentity { version: "2".into(), ..id.clone() };
        assert!(rr.set_partner_air(other).unwrap_err().to_string().contains("already records"));

        let refused = |m: &ModelMetadata| m.check().unwrap_err().to_string();
        let green = ModelMetadata { raster_mode: Some(RasterMode::Green), ..rr.clone() };
        assert!(refused(&green).contains("only a re-rasterized AIR²"));
        let mut air = ModelMetadata::new(ModelKind::Air, "t", "1", RasterConfig::default(), anchors());
        air.partner_air = Some(id.clone());
        assert!(refused(&air).contains("only a re-rasterized AIR²"));
        for bad in ["abc".to_string(), sha256_hex(b"a").to_ascii_uppercase(), "g".repeat(64)] {
            let m = ModelMetadata { partner_air: Some(AirIdentity { sha256: bad, ..id.clone() }), ..rr.clone() };
            assert!(refused(&m).contains("64 lowercase hex"));
        }
        let mut plain = ModelMetadata::new(ModelKind::Air2, "t", "1", RasterConfig::default(), anchors());
        plain.raster_mode = Some(RasterMode::Green);
        assert!(plain.set_partner_air(id).unwrap_err().to_string().contains("not a re-rasterized"));
        assert_eq!(sha256_hex(b"abc"), "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad");
    }

    #[test]
    fn record_partner_air_adds_only_the_record_and_the_version() {
        use prost::Message;
        let shipped = ModelMetadata::from_onnx(DEFAULT_AIR2).unwrap();
        // The shipped model as it was before the record existed.
        let mut old = shipped.clone();
        old.partner_air = None;
        let old_bytes = old.replace_in_onnx(DEFAULT_AIR2).unwrap();
        let recorded = ModelMetadata::record_partner_air(&old_bytes, DEFAULT_AIR, "v-next").unwrap();
        let got = ModelMetadata::from_onnx(&recorded).unwrap();
        assert_eq!(got.partner_air, Some(AirIdentity::of_onnx(DEFAULT_AIR).unwrap()));
        assert_eq!(ModelMetadata { partner_air: None, version: old.version.clone(), ..got.clone() }, old);
        let graph = |b: &[u8]| crate::proto::onnx::ModelProto::decode(b).unwrap().graph;
        assert_eq!(graph(&recorded), graph(DEFAULT_AIR2), "weights and graph untouched");
        // Again with the same AIR: kept; with another AIR: refused.
        ModelMetadata::record_partner_air(&recorded, DEFAULT_AIR, "v-next").unwrap();
        let mut air = ModelMetadata::from_onnx(DEFAULT_AIR).unwrap();
        air.version = "retrained".into();
        let other_air = air.write_into_onnx(DEFAULT_AIR).unwrap();
        let e = ModelMetadata::record_partner_air(&recorded, &other_air, "v").unwrap_err().to_string();
        assert!(e.contains("already records"), "{e}");
        // An AIR that cannot draw its images, an AIR² in its place, a green AIR².
        air.raster.pixels_per_metre *= 2.0;
        let other_raster = air.replace_in_onnx(DEFAULT_AIR).unwrap();
        let e = ModelMetadata::record_partner_air(&old_bytes, &other_raster, "v").unwrap_err().to_string();
        assert!(e.contains("raster config"), "{e}");
        let e = ModelMetadata::record_partner_air(&old_bytes, DEFAULT_AIR2, "v").unwrap_err().to_string();
        assert!(e.contains("not an AIR model"), "{e}");
        let green = ModelMetadata { raster_mode: Some(RasterMode::Green), ..old.clone() };
        let green = green.replace_in_onnx(DEFAULT_AIR2).unwrap();
        let e = ModelMetadata::record_partner_air(&green, DEFAULT_AIR, "v").unwrap_err().to_string();
        assert!(e.contains("not a re-rasterized"), "{e}");
    }

    #[test]
    fn the_contract_is_read_from_onnx_bytes_without_a_session() {
        assert_eq!(ModelMetadata::from_onnx(DEFAULT_AIR).unwrap().kind, ModelKind::Air);
        assert_eq!(ModelMetadata::from_onnx(DEFAULT_AIR2).unwrap().kind, ModelKind::Air2);
        assert!(matches!(ModelMetadata::from_onnx(b"\xff\xff not onnx"), Err(ContractError::NotOnnx(_))));
        let no_contract = bare_onnx();
        assert!(matches!(ModelMetadata::from_onnx(&no_contract), Err(ContractError::Missing)));
    }
}

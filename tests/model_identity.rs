//! A re-rasterized AIR² is served only with the AIR model that drew its
//! training images: `load_pipeline` (what `air2 serve` runs) refuses any
//! other AIR model, even one whose raster config matches, and names both
//! models; the shipped pair loads.

use air2::inference::{AirSpec, JointSpec};
use air2::service::server::{DEFAULT_AIR, DEFAULT_AIR2, ModelSource, ModelSources, load_pipeline};
use air2::service::{Config, ServeError};
use air2_core::contract::{AirIdentity, ModelKind, ModelMetadata, RasterMode, sha256_hex};

fn config() -> Config {
    let mut c = Config::default();
    c.models.warmup_runs = 0;
    c
}

fn builtin() -> ModelSources {
    ModelSources {
        air: ModelSource::builtin("models/air.onnx", DEFAULT_AIR),
        air2: vec![ModelSource::builtin("models/air2.onnx", DEFAULT_AIR2)],
    }
}

/// The shipped AIR model with `change` applied to its contract, through
/// `write_into_onnx`: the same graph and weights, another file.
fn other_air(change: impl FnOnce(&mut ModelMetadata)) -> ModelSource {
    let mut m = ModelMetadata::from_onnx(DEFAULT_AIR).unwrap();
    change(&mut m);
    ModelSource { name: "other-air.onnx".into(), bytes: m.write_into_onnx(DEFAULT_AIR).unwrap().into() }
}

fn refusal(sources: &ModelSources) -> String {
    match load_pipeline(&config(), sources) {
        Ok(_) => panic!("{} was served with {}", sources.air2[0].name, sources.air.name),
        Err(e @ ServeError::Model { .. }) => e.to_string(),
        Err(e) => panic!("refused for another reason: {e}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_shipped_pair_is_served_together() {
    let joint = ModelMetadata::from_onnx(DEFAULT_AIR2).unwrap();
    assert_eq!(joint.raster_mode, Some(RasterMode::Rerasterized));
    assert_eq!(joint.partner_air, Some(AirIdentity::of_onnx(DEFAULT_AIR).unwrap()));
    let pipeline = load_pipeline(&config(), &builtin()).unwrap();
    assert!(pipeline.models().iter().any(|m| m.kind == ModelKind::Air2));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rerasterized_air2_is_refused_with_another_air() {
    let shipped_sha = sha256_hex(DEFAULT_AIR);
    let shipped_version = format!("version {} ", ModelMetadata::from_onnx(DEFAULT_AIR).unwrap().version);
    // Another version of the AIR model, raster config and all else equal.
    let newer = ModelSources { air: other_air(|m| m.version = "2027-01-01".into()), ..builtin() };
    let e = refusal(&newer);
    let newer_sha = sha256_hex(&newer.air.bytes);
    for want in [
        "models/air2.onnx",
        "air2-joint",
        shipped_version.as_str(),
        shipped_sha.as_str(),
        "version 2027-01-01 ",
        newer_sha.as_str(),
    ] {
        assert!(e.contains(want), "names both models ({want}): {e}");
    }
    // The same name and version in another file (here: other provenance):
    // the digest tells them apart.
    let same_name = ModelSources { air: other_air(|m| m.training = serde_json::json!("re-exported")), ..builtin() };
    let e = refusal(&same_name);
    assert!(e.contains(&shipped_sha) && e.contains(&sha256_hex(&same_name.air.bytes)), "{e}");
}

#[test]
fn check_air_compares_the_identity_when_given_the_digest() {
    let air = AirSpec::new(ModelMetadata::from_onnx(DEFAULT_AIR).unwrap()).unwrap();
    let joint = JointSpec::new(ModelMetadata::from_onnx(DEFAULT_AIR2).unwrap()).unwrap();
    joint.check_air(Some(&air), Some(&sha256_hex(DEFAULT_AIR))).unwrap();
    let e = joint.check_air(Some(&air), Some(&sha256_hex(b"other bytes"))).unwrap_err().to_string();
    assert!(e.contains("was trained on images drawn by") && e.contains(&sha256_hex(DEFAULT_AIR)), "{e}");
    // Without a digest (`JointModel::load`) only the raster config counts.
    joint.check_air(Some(&air), None).unwrap();
    assert!(joint.check_air(None, Some(&sha256_hex(DEFAULT_AIR))).is_err(), "it still needs an AIR model");
    // A green-mode AIR² draws its partners itself.
    let mut green = ModelMetadata::from_onnx(DEFAULT_AIR2).unwrap();
    (green.raster_mode, green.partner_air) = (Some(RasterMode::Green), None);
    JointSpec::new(green).unwrap().check_air(None, Some("not even a digest")).unwrap();
}

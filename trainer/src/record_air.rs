//! `air2-train record-air`: records in a re-rasterized AIR² model which AIR
//! model drew its training images, for a model exported before the trainer
//! recorded it (`contract::ModelMetadata::partner_air`). The server refuses
//! to pair a re-rasterized AIR² with any AIR model but that one, and one
//! without the record with any at all.
//!
//! Only the record and the version change: the graph and weights are
//! checked to be the same bytes before the file is written.

use std::path::PathBuf;

use anyhow::{Context, bail};
use prost::Message;

use air2_core::contract::ModelMetadata;
use air2_core::proto::onnx::ModelProto;

pub struct RecordAirArgs {
    /// The re-rasterized AIR² model.
    pub air2: PathBuf,
    /// The AIR model that drew its training images.
    pub air: PathBuf,
    pub version: String,
    /// May be `air2` itself.
    pub out: PathBuf,
}

pub fn run(args: &RecordAirArgs) -> anyhow::Result<()> {
    let read = |p: &PathBuf| std::fs::read(p).with_context(|| format!("reading {}", p.display()));
    let (joint, air) = (read(&args.air2)?, read(&args.air)?);
    let written = ModelMetadata::record_partner_air(&joint, &air, &args.version)
        .with_context(|| format!("{} with {}", args.air2.display(), args.air.display()))?;
    let graph = |b: &[u8]| ModelProto::decode(b).map(|m| m.graph);
    if graph(&joint)? != graph(&written)? {
        bail!("the graph changed while recording the AIR model (a bug): nothing written");
    }
    let (before, after) = (ModelMetadata::from_onnx(&joint)?, ModelMetadata::from_onnx(&written)?);
    std::fs::write(&args.out, &written).with_context(|| format!("writing {}", args.out.display()))?;
    let air_id = after.partner_air.as_ref().expect("recorded");
    println!("{}: `{}` {} -> {}, trained with {air_id}", args.out.display(), after.name, before.version, after.version);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use air2::service::server::{DEFAULT_AIR, DEFAULT_AIR2};
    use air2_core::contract::{AirIdentity, sha256_hex};

    #[test]
    fn records_the_air_model_and_the_version_in_place() {
        let dir = tempfile::tempdir().unwrap();
        let (air2, air) = (dir.path().join("air2.onnx"), dir.path().join("air.onnx"));
        std::fs::write(&air2, DEFAULT_AIR2).unwrap();
        std::fs::write(&air, DEFAULT_AIR).unwrap();
        let args = RecordAirArgs { air2: air2.clone(), air: air.clone(), version: "next".into(), out: air2.clone() };
        run(&args).unwrap();
        let written = std::fs::read(&air2).unwrap();
        let meta = ModelMetadata::from_onnx(&written).unwrap();
        assert_eq!(meta.version, "next");
        let id = meta.partner_air.clone().unwrap();
        assert_eq!(id, AirIdentity::of_onnx(DEFAULT_AIR).unwrap());
        assert_eq!(id.sha256, sha256_hex(DEFAULT_AIR));
        let graph = |b: &[u8]| ModelProto::decode(b).unwrap().graph;
        assert_eq!(graph(&written), graph(DEFAULT_AIR2));

        // Another AIR model (here: the same weights, another version) is
        // refused, and nothing is written.
        let mut other = ModelMetadata::from_onnx(DEFAULT_AIR).unwrap();
        other.version = "retrained".into();
        std::fs::write(&air, other.write_into_onnx(DEFAULT_AIR).unwrap()).unwrap();
        let out = dir.path().join("out.onnx");
        let e = run(&RecordAirArgs { out: out.clone(), version: "v".into(), ..args }).unwrap_err();
        assert!(format!("{e:#}").contains("already records"), "{e:#}");
        assert!(!out.exists());
    }
}

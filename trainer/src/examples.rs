//! `air2-train examples`: training examples from WOMD-format files, written
//! as compact, memory-mappable shards.
//!
//! Every example is what the served network sees for one agent, made by the
//! root library's code (scene conversion, rasterizer, features, agent frame),
//! plus the ground truth the losses need. A shard is a folder of flat
//! little-endian arrays, one row per example, and a `meta.json` that says
//! how many rows there are and with which raster config and feature layout
//! they were made (a trainer refuses shards made with other constants).

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use serde::{Deserialize, Serialize};

use air2::inference::AirModel;
use air2::runtime::SessionOptions;
use air2_core::anchors::{MaskedTrajectory, is_corrupt};
use air2_core::contract::{AirIdentity, sha256_hex};
use air2_core::features::{FEATURE_LEN, FeatureLayout, agent_features};
use air2_core::frame::{future_in_agent_frame, pair_kind};
use air2_core::raster::{RasterConfig, Rasterizer};
use air2_core::scene::{AgentType, FUTURE_STEPS, Scene};

use crate::eval::{SceneTally, read_scenes};

/// Which examples a shard holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ShardKind {
    /// One agent of `tracks_to_predict`, base raster.
    Marginal,
    /// Both agents of `objects_of_interest`, rows 2i and 2i+1, partner green.
    InteractionGreen,
    /// Both agents of the pair, each image its base raster plus the
    /// partner's top-1 AIR prediction (re-rasterization).
    InteractionRerasterized,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct ShardMeta {
    pub kind: ShardKind,
    pub rows: usize,
    pub raster: RasterConfig,
    pub features: FeatureLayout,
    /// Per predicted type (vehicle, pedestrian, cyclist): rows.
    pub rows_per_type: [usize; 3],
    pub dropped_corrupt: usize,
    pub sources: Vec<String>,
    /// The AIR model (name, version) that drew re-rasterized partners.
    #[serde(default)]
    pub air_model: Option<(String, String)>,
    /// `contract::sha256_hex` of that AIR model's file: with `air_model`
    /// the identity an AIR² trained on this shard records
    /// (`contract::AirIdentity`), so the server pairs it with no other AIR.
    /// Absent in shards made before it was recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub air_sha256: Option<String>,
}

impl ShardMeta {
    /// Reads a shard folder's `meta.json` and checks what every reader
    /// relies on: the feature layout is the library's, and each column file
    /// holds `rows` rows.
    pub fn open(dir: &Path) -> anyhow::Result<Self> {
        let meta: ShardMeta = serde_json::from_str(
            &std::fs::read_to_string(dir.join("meta.json")).with_context(|| format!("{}/meta.json", dir.display()))?,
        )
        .with_context(|| format!("{}/meta.json", dir.display()))?;
        if meta.features != FeatureLayout::current() {
            bail!("{}: made with another feature layout", dir.display());
        }
        for (name, row) in columns(&meta.raster) {
            let len = std::fs::metadata(dir.join(name)).with_context(|| format!("{}/{name}", dir.display()))?.len();
            if len != (row * meta.rows) as u64 {
                bail!("{}/{name}: {len} bytes, expected {} rows of {row}", dir.display(), meta.rows);
            }
        }
        Ok(meta)
    }

    /// The AIR model that drew this shard's partners, if it is recorded
    /// in full.
    pub fn air_identity(&self) -> Option<AirIdentity> {
        let ((name, version), sha256) = (self.air_model.clone()?, self.air_sha256.clone()?);
        Some(AirIdentity { name, version, sha256 })
    }
}

/// One example, before it is written.
pub struct Example {
    pub image: Vec<u8>,
    pub features: [f32; FEATURE_LEN],
    pub agent_type: u8,
    pub future: [[f32; 2]; FUTURE_STEPS],
    pub valid: [bool; FUTURE_STEPS],
    /// Interaction rows: partner type and pair kind; 255 otherwise.
    pub partner_type: u8,
    pub pair_kind: u8,
}

fn type_index(t: AgentType) -> Option<u8> {
    AgentType::PREDICTED.iter().position(|&p| p == t).map(|i| i as u8)
}

/// How the partner appears in an interaction image.
enum PartnerDrawing<'a> {
    None,
    Green(usize),
    /// The partner and its predicted future (80 world points).
    Overlay(usize, &'a [[f64; 2]]),
}

fn example(r: &Rasterizer, scene: &Scene, agent: usize, drawing: PartnerDrawing) -> anyhow::Result<Option<Example>> {
    let Some(agent_type) = type_index(scene.agents[agent].agent_type) else { return Ok(None) };
    let (future, valid) = future_in_agent_frame(scene, agent);
    if !valid.iter().any(|&v| v) {
        return Ok(None);
    }
    let (image, partner) = match drawing {
        PartnerDrawing::None => (r.render(scene, agent, None)?, None),
        PartnerDrawing::Green(p) => (r.render(scene, agent, Some(p))?, Some(p)),
        PartnerDrawing::Overlay(p, future) => {
            let base = r.render(scene, agent, None)?;
            (r.overlay(&base, scene, agent, future)?, Some(p))
        }
    };
    let mut bytes = vec![0u8; r.config().chw_len()];
    image.write_chw_u8(&mut bytes);
    let f = agent_features(scene, agent)?;
    let mut features = [0f32; FEATURE_LEN];
    features.copy_from_slice(f.as_slice());
    let (partner_type, kind) = match partner {
        Some(p) => (type_index(scene.agents[p].agent_type).unwrap_or(255), pair_kind(scene, agent, p) as u8),
        None => (255, 255),
    };
    Ok(Some(Example { image: bytes, features, agent_type, future, valid, partner_type, pair_kind: kind }))
}

/// The examples of one scene.
pub struct SceneExamples {
    pub examples: Vec<Example>,
    /// Trajectories (pairs, for interaction shards) dropped as corrupt: a
    /// corrupt future, or a physically impossible state in the history (see
    /// `air2_core::scene`).
    pub dropped: usize,
    /// Why each agent (or the pair) that gave no example gave none.
    pub reasons: Vec<String>,
}

/// Examples of one scene. Re-rasterized pairs need the AIR model.
pub fn scene_examples(
    r: &Rasterizer,
    scene: &Scene,
    kind: ShardKind,
    air: Option<&mut AirModel>,
) -> anyhow::Result<SceneExamples> {
    let corrupt = |a: usize| {
        let (points, valid) = future_in_agent_frame(scene, a);
        is_corrupt(&MaskedTrajectory { points, valid })
    };
    let mut out = SceneExamples { examples: Vec::new(), dropped: 0, reasons: Vec::new() };
    match kind {
        ShardKind::Marginal => {
            if scene.tracks_to_predict.is_empty() {
                out.reasons.push("no tracks_to_predict".into());
            }
            for &id in &scene.tracks_to_predict {
                let Some(a) = scene.agent_index(id) else {
                    out.reasons.push(format!("agent {id}: not in the scene"));
                    continue;
                };
                // The server refuses to predict an agent with a perception
                // glitch in its history, so no example is drawn from one.
                // Checked first: a glitch now also makes the state invalid.
                if let Some(g) = scene.implausible_in_history(a) {
                    tracing::warn!(scenario = %scene.scenario_id, agent = id, field = %g.field, reason = %g.reason,
                        "dropped: physically impossible state in the history");
                    out.dropped += 1;
                    out.reasons.push(format!("agent {id}: physically impossible state in the history: {}", g.reason));
                    continue;
                }
                if !scene.current_state(a).valid {
                    out.reasons.push(format!("agent {id}: no valid state at the current time"));
                    continue;
                }
                if corrupt(a) {
                    out.dropped += 1;
                    out.reasons.push(format!("agent {id}: corrupt future (a jump between valid steps)"));
                    continue;
                }
                match example(r, scene, a, PartnerDrawing::None)? {
                    Some(e) => out.examples.push(e),
                    None => out.reasons.push(format!("agent {id}: not of a predicted type, or no valid future step")),
                }
            }
        }
        ShardKind::InteractionGreen | ShardKind::InteractionRerasterized => {
            let [a, b] = match scene.resolve_pair(&scene.objects_of_interest, "objects_of_interest") {
                Ok(pair) => pair,
                Err(e) => {
                    // Refused as the server refuses it. A glitch in the
                    // pair's history (the error names the state) is a
                    // dropped pair; a scene without a predictable pair just
                    // has none.
                    let glitch = scene.implausible.iter().any(|g| g.field == e.field());
                    if glitch {
                        tracing::warn!(scenario = %scene.scenario_id, error = %e,
                            "dropped: physically impossible state in the pair's history");
                    }
                    out.dropped = usize::from(glitch);
                    out.reasons.push(format!("no predictable pair: {e}"));
                    return Ok(out);
                }
            };
            if corrupt(a) || corrupt(b) {
                out.dropped = 1;
                out.reasons.push("the pair has a corrupt future (a jump between valid steps)".into());
                return Ok(out);
            }
            let pair = if kind == ShardKind::InteractionGreen {
                (example(r, scene, a, PartnerDrawing::Green(b))?, example(r, scene, b, PartnerDrawing::Green(a))?)
            } else {
                let air = air.context("re-rasterized examples need an AIR model (--air)")?;
                let p = air.predict(scene, &[a, b])?;
                (
                    example(r, scene, a, PartnerDrawing::Overlay(b, &p[1].trajectories[0]))?,
                    example(r, scene, b, PartnerDrawing::Overlay(a, &p[0].trajectories[0]))?,
                )
            };
            match pair {
                (Some(ea), Some(eb)) => out.examples.extend([ea, eb]),
                _ => out.reasons.push("an agent of the pair has no valid future step".into()),
            }
        }
    }
    Ok(out)
}

/// The arrays of a shard, by file name and bytes per row.
pub fn columns(raster: &RasterConfig) -> [(&'static str, usize); 7] {
    [
        ("images.u8", raster.chw_len()),
        ("features.f32", 4 * FEATURE_LEN),
        ("agent_type.u8", 1),
        ("future.f32", 4 * 2 * FUTURE_STEPS),
        ("valid.u8", FUTURE_STEPS),
        ("partner_type.u8", 1),
        ("pair_kind.u8", 1),
    ]
}

/// Reads `inputs` (in parallel over files; order fixed by file order) and
/// writes one shard folder; returns its metadata and what was done with the
/// scenes (also written into `meta.json` under `scenes`). A scene that gives
/// no example (not a valid scene, no usable agent or pair, an error drawing
/// it) is skipped with a warning naming it and counted. `air` (an exported AIR model's bytes) draws the
/// partners of re-rasterized pairs, through ONNX Runtime as the server does;
/// its raster config is then the shard's.
pub fn write_shard(
    inputs: &[PathBuf],
    out: &Path,
    kind: ShardKind,
    raster: RasterConfig,
    air: Option<&[u8]>,
) -> anyhow::Result<(ShardMeta, SceneTally)> {
    use rayon::prelude::*;
    let opts = SessionOptions { intra_threads: 1, spinning: false };
    let (raster, air_model, air_sha256) = match air {
        Some(bytes) => {
            let m = AirModel::load(bytes, &opts)?;
            let id = (m.metadata.name.clone(), m.metadata.version.clone());
            (m.metadata.raster.clone(), Some(id), Some(sha256_hex(bytes)))
        }
        None if kind == ShardKind::InteractionRerasterized => bail!("re-rasterized examples need --air MODEL.onnx"),
        None => (raster, None, None),
    };
    let r = Rasterizer::new(raster.clone())?;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut files: Vec<BufWriter<File>> = columns(&raster)
        .iter()
        .map(|(name, _)| File::create(out.join(name)).map(BufWriter::new))
        .collect::<Result<_, _>>()?;
    let bar = crate::train::progress(inputs.len() as u64, "files");
    let mut meta = ShardMeta {
        kind,
        rows: 0,
        raster: raster.clone(),
        features: FeatureLayout::current(),
        rows_per_type: [0; 3],
        dropped_corrupt: 0,
        sources: inputs.iter().map(|p| p.display().to_string()).collect(),
        air_model,
        air_sha256,
    };
    // Files in chunks of 2 x cores: parallel reading and drawing, sequential
    // writing in file order, bounded memory.
    let chunk = 2 * rayon::current_num_threads();
    let mut tally = SceneTally::default();
    for group in inputs.chunks(chunk) {
        let results: Vec<anyhow::Result<(Vec<Example>, usize, SceneTally)>> = group
            .par_iter()
            .map(|path| {
                // One session per file: sessions are not shared across threads.
                let mut model = match (air, kind) {
                    (Some(bytes), ShardKind::InteractionRerasterized) => Some(AirModel::load(bytes, &opts)?),
                    _ => None,
                };
                let mut all = Vec::new();
                let mut dropped = 0;
                let mut tally = SceneTally::default();
                read_scenes(path, &mut tally, |tally, i, _, scene| {
                    match scene_examples(&r, &scene, kind, model.as_mut()) {
                        Ok(se) => {
                            dropped += se.dropped;
                            if se.examples.is_empty() {
                                tally.skip(
                                    path,
                                    i,
                                    &scene.scenario_id,
                                    format!("no example: {}", se.reasons.join("; ")),
                                );
                            } else {
                                tally.use_scene(&scene);
                                all.extend(se.examples);
                            }
                        }
                        Err(e) => tally.skip(path, i, &scene.scenario_id, format!("{e:#}")),
                    }
                    Ok(())
                })?;
                Ok((all, dropped, tally))
            })
            .collect();
        for res in results {
            let (examples, dropped, file_tally) = res?;
            tally.merge(file_tally);
            meta.dropped_corrupt += dropped;
            for e in examples {
                files[0].write_all(&e.image)?;
                files[1].write_all(&e.features.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>())?;
                files[2].write_all(&[e.agent_type])?;
                files[3].write_all(&e.future.iter().flatten().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>())?;
                files[4].write_all(&e.valid.map(u8::from))?;
                files[5].write_all(&[e.partner_type])?;
                files[6].write_all(&[e.pair_kind])?;
                meta.rows += 1;
                meta.rows_per_type[e.agent_type as usize] += 1;
            }
            bar.inc(1);
            bar.set_message(format!("{} examples", meta.rows));
        }
    }
    for f in files.iter_mut() {
        f.flush()?;
    }
    bar.finish_and_clear();
    // `ShardMeta` and what was used and skipped (which readers ignore).
    let mut json = serde_json::to_value(&meta)?;
    json["scenes"] = serde_json::to_value(&tally)?;
    std::fs::write(out.join("meta.json"), serde_json::to_string_pretty(&json)?)?;
    Ok((meta, tally))
}

/// A shard opened for reading, its arrays memory-mapped: `anchors` reads
/// every row's future here. Training streams shards instead
/// (`crate::data::ShardSet`), reading only the rows it draws.
// Not every column accessor has a caller outside the tests.
#[allow(dead_code)]
pub struct Shard {
    pub meta: ShardMeta,
    maps: Vec<memmap2::Mmap>,
}

#[allow(dead_code)]
impl Shard {
    pub fn open(dir: &Path) -> anyhow::Result<Self> {
        let meta = ShardMeta::open(dir)?;
        let mut maps = Vec::new();
        for (name, _) in columns(&meta.raster) {
            let f = File::open(dir.join(name)).with_context(|| format!("{}/{name}", dir.display()))?;
            // SAFETY: shards are written once and only read afterwards; a
            // concurrent writer would be a misuse we cannot guard against.
            // `ShardMeta::open` checked each file's length.
            maps.push(unsafe { memmap2::Mmap::map(&f)? });
        }
        Ok(Self { meta, maps })
    }

    fn row(&self, column: usize, i: usize) -> &[u8] {
        let size = columns(&self.meta.raster)[column].1;
        &self.maps[column][i * size..(i + 1) * size]
    }

    pub fn image(&self, i: usize) -> &[u8] {
        self.row(0, i)
    }

    pub fn features(&self, i: usize) -> Vec<f32> {
        self.row(1, i).chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect()
    }

    pub fn agent_type(&self, i: usize) -> usize {
        self.row(2, i)[0] as usize
    }

    pub fn future(&self, i: usize) -> Vec<f32> {
        self.row(3, i).chunks_exact(4).map(|b| f32::from_le_bytes(b.try_into().unwrap())).collect()
    }

    pub fn valid(&self, i: usize) -> Vec<bool> {
        self.row(4, i).iter().map(|&v| v != 0).collect()
    }

    pub fn partner_type(&self, i: usize) -> Option<usize> {
        let v = self.row(5, i)[0];
        (v != 255).then_some(v as usize)
    }

    pub fn pair_kind(&self, i: usize) -> Option<usize> {
        let v = self.row(6, i)[0];
        (v != 255).then_some(v as usize)
    }

    /// Ground-truth trajectory of row `i` as anchors take it.
    pub fn trajectory(&self, i: usize) -> MaskedTrajectory {
        let f = self.future(i);
        let v = self.valid(i);
        MaskedTrajectory {
            points: std::array::from_fn(|t| [f[2 * t], f[2 * t + 1]]),
            valid: std::array::from_fn(|t| v[t]),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use air2_core::scene::Limits;

    /// A perception glitch in the history of an agent to predict drops its
    /// examples, as the server refuses to predict it; one on another track
    /// only makes that state invalid.
    #[test]
    fn a_glitch_in_a_predicted_history_drops_the_example_and_is_counted() {
        let r = Rasterizer::new(RasterConfig::default()).unwrap();
        let base = air2_core::fixture::scenario(&air2_core::fixture::FixtureSpec::small(5));
        let run = |t: Option<usize>, kind| {
            let mut s = base.clone();
            if let Some(t) = t {
                s.tracks[t].states[6].velocity_x = Some(108.0);
            }
            let scene = Scene::from_womd(&s, &Limits::default(), "s").unwrap();
            let se = scene_examples(&r, &scene, kind, None).unwrap();
            assert_eq!(se.reasons.is_empty(), se.dropped == 0, "{kind:?}: a reason per drop: {:?}", se.reasons);
            (se.examples.len(), se.dropped)
        };
        // Tracks 0 and 1 are the pair and the tracks to predict.
        for kind in [ShardKind::Marginal, ShardKind::InteractionGreen] {
            assert_eq!(run(None, kind), (2, 0), "{kind:?}");
            assert_eq!(run(Some(3), kind), (2, 0), "{kind:?}: a background glitch");
        }
        assert_eq!(run(Some(0), ShardKind::Marginal), (1, 1));
        assert_eq!(run(Some(1), ShardKind::InteractionGreen), (0, 1));
    }
}

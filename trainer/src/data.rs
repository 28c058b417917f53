//! Where a training step's examples come from, streamed: the `train-air` and
//! `train-air2` loops read batches from here, built on a background thread a
//! bounded number of steps ahead, so a GPU does not wait on disk or rasters
//! and memory does not grow with the size of the data set.
//!
//! Two sources, the same batches out:
//! - **Shards** (`shards = [...]`, the Indexed Job's `part-i` folders). Each
//!   shard keeps only its folder, its row count and its units per class in
//!   memory; a drawn unit's rows are read from the column files with
//!   positioned reads, so nothing is memory-mapped or loaded whole. A step's
//!   draws come from an RNG seeded by (seed, step, slot), so a resumed run
//!   sees the batches an uninterrupted one would, without replaying.
//! - **Scenes** (`scenarios = [...]`, WOMD TFRecord files), rasterized on the
//!   fly by the same code as `air2-train examples`, through a bounded
//!   shuffle buffer. Memory is the buffer plus one group of scenes being
//!   drawn. A resumed run starts the stream again, seeded by its step.
//!
//! A *unit* is what the loss sees as one sample: one agent for AIR, both
//! agents of a pair (two consecutive rows) for AIR². Units are drawn with
//! equal probability per class (AIR: the agent's type; AIR²: the pair's
//! rarer type), since WOMD is mostly vehicles.

use std::collections::VecDeque;
use std::fs::File;
use std::os::unix::fs::FileExt;
use std::path::PathBuf;
use std::sync::mpsc::{Receiver, sync_channel};

use anyhow::{Context, bail};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use air2_core::anchors::{AnchorSet, MaskedTrajectory};
use air2_core::features::FEATURE_LEN;
use air2_core::raster::{RasterConfig, Rasterizer};
use air2_core::scene::{AgentType, FUTURE_STEPS};

use crate::examples::{Example, ShardKind, ShardMeta, columns, scene_examples};

/// What the loss takes as one sample.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum UnitKind {
    /// One agent (AIR).
    Agent,
    /// The two agents of a pair, rows 2i and 2i+1 (AIR²).
    Pair,
}

impl UnitKind {
    fn rows(self) -> usize {
        match self {
            Self::Agent => 1,
            Self::Pair => 2,
        }
    }

    /// The examples a scene gives for this unit (`examples --kind`), when
    /// scenes are rasterized while training.
    pub fn scene_kind(self) -> ShardKind {
        match self {
            Self::Agent => ShardKind::Marginal,
            Self::Pair => ShardKind::InteractionGreen,
        }
    }

    /// `rows` grouped into units, in order (a short tail is dropped).
    pub fn group(self, rows: Vec<Example>) -> Vec<Vec<Example>> {
        let mut rows = rows.into_iter();
        std::iter::from_fn(|| {
            let unit: Vec<Example> = rows.by_ref().take(self.rows()).collect();
            (unit.len() == self.rows()).then_some(unit)
        })
        .collect()
    }

    /// The sampling class of a unit from its rows' agent types.
    fn class(self, types: &[u8]) -> usize {
        types.iter().copied().max().unwrap_or(0) as usize
    }
}

/// One sample: its rows and each row's ground-truth anchor.
pub struct Unit {
    pub rows: Vec<Example>,
    pub anchors: Vec<usize>,
}

/// The nearest anchor of each row (in the anchors' own terms: minus the
/// anchor base), or `None` when a row has none (e.g. a non-finite future).
pub fn assign_anchors(anchors: &AnchorSet, rows: &[Example]) -> Option<Vec<usize>> {
    rows.iter()
        .map(|e| {
            let traj = MaskedTrajectory { points: e.future, valid: e.valid };
            let t = anchors.base.deviation(&traj, &e.features);
            let agent_type = *AgentType::PREDICTED.get(e.agent_type as usize)?;
            anchors.nearest_anchor(agent_type, &t.points, &t.valid).ok()
        })
        .collect()
}

/// Tries to draw a usable unit of a class before giving up: a class whose
/// rows all lack an anchor would otherwise loop for ever.
const DRAW_TRIES: usize = 1000;

/// A set of shard folders opened for streaming.
pub struct ShardSet {
    unit: UnitKind,
    /// Each shard's metadata, without its list of source files.
    pub metas: Vec<ShardMeta>,
    /// Each shard's folder: no rows are kept.
    dirs: Vec<PathBuf>,
    /// Per class: cumulative unit counts over shards, for weighted choice.
    cumulative: [Vec<usize>; 3],
}

impl ShardSet {
    /// Opens `dirs`: reads each `meta.json`, checks the column files' sizes
    /// and counts the units per class (one pass over the 1-byte type column,
    /// not kept). All shards must share the raster config and kind.
    pub fn open(dirs: &[PathBuf], unit: UnitKind) -> anyhow::Result<Self> {
        let mut metas: Vec<ShardMeta> = Vec::with_capacity(dirs.len());
        let mut cumulative: [Vec<usize>; 3] = Default::default();
        for dir in dirs {
            let mut meta = ShardMeta::open(dir)?;
            if let Some(first) = metas.first()
                && (first.raster != meta.raster || first.kind != meta.kind)
            {
                bail!(
                    "{} and {}: shards of one run need one kind and one raster config",
                    dirs[0].display(),
                    dir.display()
                );
            }
            if unit == UnitKind::Pair && !meta.rows.is_multiple_of(2) {
                bail!("{}: an interaction shard holds pairs, but it has {} rows", dir.display(), meta.rows);
            }
            let types = std::fs::read(dir.join("agent_type.u8"))?;
            let mut counts = [0; 3];
            for u in types.chunks_exact(unit.rows()) {
                if u.iter().any(|&t| t > 2) {
                    bail!("{}/agent_type.u8: a type outside 0..3", dir.display());
                }
                counts[unit.class(u)] += 1;
            }
            meta.sources = Vec::new();
            metas.push(meta);
            for (c, sums) in cumulative.iter_mut().enumerate() {
                sums.push(sums.last().copied().unwrap_or(0) + counts[c]);
            }
        }
        if metas.is_empty() {
            bail!("no shards");
        }
        Ok(Self { unit, metas, dirs: dirs.to_vec(), cumulative })
    }

    pub fn raster(&self) -> &RasterConfig {
        &self.metas[0].raster
    }

    pub fn kind(&self) -> ShardKind {
        self.metas[0].kind
    }

    fn classes(&self) -> Vec<usize> {
        (0..3).filter(|&c| self.cumulative[c].last().is_some_and(|&n| n > 0)).collect()
    }

    /// Rows `first..first + n` of shard `s`.
    fn read_rows(&self, s: usize, first: usize, n: usize) -> anyhow::Result<Vec<Example>> {
        let dir = &self.dirs[s];
        let cols = columns(self.raster());
        let mut bytes: Vec<Vec<u8>> = Vec::with_capacity(cols.len());
        for (name, size) in cols {
            let mut buf = vec![0u8; size * n];
            File::open(dir.join(name))
                .and_then(|f| f.read_exact_at(&mut buf, (size * first) as u64))
                .with_context(|| format!("reading rows {first}.. of {}/{name}", dir.display()))?;
            bytes.push(buf);
        }
        let f32s = |b: &[u8]| -> Vec<f32> {
            b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
        };
        Ok((0..n)
            .map(|i| {
                let row = |c: usize| &bytes[c][i * cols[c].1..(i + 1) * cols[c].1];
                let features = f32s(row(1));
                let future = f32s(row(3));
                Example {
                    image: row(0).to_vec(),
                    features: std::array::from_fn(|k| features[k]),
                    agent_type: row(2)[0],
                    future: std::array::from_fn(|t| [future[2 * t], future[2 * t + 1]]),
                    valid: std::array::from_fn(|t| row(4)[t] != 0),
                    partner_type: row(5)[0],
                    pair_kind: row(6)[0],
                }
            })
            .collect())
    }

    /// The `k`-th unit of class `c` in shard `s`: its first row. Scans the
    /// shard's type column (one byte per row, read and dropped).
    fn find_unit(&self, s: usize, c: usize, k: usize) -> anyhow::Result<usize> {
        let dir = &self.dirs[s];
        let types = std::fs::read(dir.join("agent_type.u8")).with_context(|| format!("{}", dir.display()))?;
        let per = self.unit.rows();
        types
            .chunks_exact(per)
            .enumerate()
            .filter(|(_, u)| self.unit.class(u) == c)
            .nth(k)
            .map(|(i, _)| i * per)
            .with_context(|| format!("{}: changed while training (fewer units of class {c})", dir.display()))
    }

    /// One unit drawn with `rng`: a class uniformly, then a unit of it
    /// uniformly over all shards.
    fn draw(&self, classes: &[usize], anchors: &AnchorSet, rng: &mut ChaCha8Rng) -> anyhow::Result<Unit> {
        let c = classes[rng.random_range(0..classes.len())];
        let total = *self.cumulative[c].last().expect("a class with units");
        for _ in 0..DRAW_TRIES {
            let g = rng.random_range(0..total);
            let s = self.cumulative[c].partition_point(|&n| n <= g);
            let k = g - if s == 0 { 0 } else { self.cumulative[c][s - 1] };
            let first = self.find_unit(s, c, k)?;
            let rows = self.read_rows(s, first, self.unit.rows())?;
            if let Some(a) = assign_anchors(anchors, &rows) {
                return Ok(Unit { rows, anchors: a });
            }
        }
        bail!("class {c}: no unit with a nearest anchor in {DRAW_TRIES} draws")
    }

    /// The first `n` units of the first shard (for checking an export).
    pub fn first_units(&self, n: usize, anchors: &AnchorSet) -> anyhow::Result<Vec<Unit>> {
        let per = self.unit.rows();
        let count = (self.metas[0].rows / per).min(n);
        Ok(self
            .unit
            .group(self.read_rows(0, 0, count * per)?)
            .into_iter()
            .map(|rows| Unit { anchors: assign_anchors(anchors, &rows).unwrap_or_else(|| vec![0; per]), rows })
            .collect())
    }
}

/// WOMD TFRecord files rasterized while training.
pub struct SceneStream {
    files: Vec<PathBuf>,
    unit: UnitKind,
    raster: RasterConfig,
    /// Units held for shuffling (the memory bound, with `GROUP`).
    buffer: usize,
}

/// Scenes rasterized together (in parallel) before they enter the buffer.
const GROUP: usize = 16;

impl SceneStream {
    /// Re-rasterized pairs need an AIR model's predictions, so a stream of
    /// pairs draws green partners (`UnitKind::scene_kind`).
    pub fn new(files: Vec<PathBuf>, unit: UnitKind, raster: RasterConfig, buffer: usize) -> anyhow::Result<Self> {
        if files.is_empty() {
            bail!("no scenario files");
        }
        for f in &files {
            if !f.is_file() {
                bail!("{}: not a file", f.display());
            }
        }
        Ok(Self { files, unit, raster, buffer: buffer.max(1) })
    }
}

/// The stream's state on the producer thread.
struct SceneReader<'a> {
    stream: &'a SceneStream,
    rasterizer: Rasterizer,
    rng: ChaCha8Rng,
    order: VecDeque<PathBuf>,
    records: Option<air2_core::tfrecord::RecordReader<Box<dyn std::io::Read + Send>>>,
    /// Units by class.
    pool: [Vec<Unit>; 3],
    /// Passes over the files started, and units the current one gave.
    passes: usize,
    passed_units: usize,
}

impl<'a> SceneReader<'a> {
    fn new(stream: &'a SceneStream, seed: u64) -> anyhow::Result<Self> {
        Ok(Self {
            stream,
            rasterizer: Rasterizer::new(stream.raster.clone())?,
            rng: ChaCha8Rng::seed_from_u64(seed),
            order: VecDeque::new(),
            records: None,
            pool: Default::default(),
            passes: 0,
            passed_units: 0,
        })
    }

    fn held(&self) -> usize {
        self.pool.iter().map(Vec::len).sum()
    }

    /// The next `GROUP` records, in stream order (files in a seeded order per
    /// pass).
    fn next_records(&mut self) -> anyhow::Result<Vec<Vec<u8>>> {
        let mut out = Vec::with_capacity(GROUP);
        while out.len() < GROUP {
            if self.records.is_none() {
                if self.order.is_empty() {
                    if self.passes > 0 && self.passed_units == 0 {
                        bail!("the scenario files hold no usable example");
                    }
                    self.passes += 1;
                    self.passed_units = 0;
                    let mut files = self.stream.files.clone();
                    for i in (1..files.len()).rev() {
                        files.swap(i, self.rng.random_range(0..=i));
                    }
                    self.order = files.into();
                    if !out.is_empty() {
                        break;
                    }
                }
                let path = self.order.pop_front().expect("refilled");
                self.records = Some(air2_core::tfrecord::RecordReader::open(&path)?);
            }
            match self.records.as_mut().and_then(Iterator::next) {
                Some(rec) => out.push(rec?),
                None => self.records = None,
            }
        }
        Ok(out)
    }

    /// Fills the pool to its bound.
    fn fill(&mut self, anchors: &AnchorSet) -> anyhow::Result<()> {
        use rayon::prelude::*;
        while self.held() < self.stream.buffer {
            let records = self.next_records()?;
            let (r, unit) = (&self.rasterizer, self.stream.unit);
            let per_scene: Vec<Vec<Unit>> = records
                .par_iter()
                .map(|rec| {
                    let Ok(scene) = air2_core::scene::Scene::from_womd_bytes(rec, &Default::default(), "scenario")
                    else {
                        return Vec::new();
                    };
                    let Ok(se) = scene_examples(r, &scene, unit.scene_kind(), None) else { return Vec::new() };
                    unit.group(se.examples)
                        .into_iter()
                        .filter_map(|rows| Some(Unit { anchors: assign_anchors(anchors, &rows)?, rows }))
                        .collect()
                })
                .collect();
            for u in per_scene.into_iter().flatten() {
                self.passed_units += 1;
                let types: Vec<u8> = u.rows.iter().map(|e| e.agent_type).collect();
                self.pool[unit.class(&types)].push(u);
            }
        }
        Ok(())
    }

    fn draw(&mut self, anchors: &AnchorSet, rng: &mut ChaCha8Rng) -> anyhow::Result<Unit> {
        self.fill(anchors)?;
        let classes: Vec<usize> = (0..3).filter(|&c| !self.pool[c].is_empty()).collect();
        let c = classes[rng.random_range(0..classes.len())];
        let i = rng.random_range(0..self.pool[c].len());
        Ok(self.pool[c].swap_remove(i))
    }
}

/// A step's units, built ahead of the step.
pub struct HostBatch {
    pub step: usize,
    pub units: Vec<Unit>,
}

/// A training run's examples.
pub enum Source {
    Shards(ShardSet),
    Scenes(SceneStream),
}

/// Batches for steps `start..end`, built on a background thread at most
/// `depth` steps ahead of the consumer (the memory bound: `depth + 1`
/// batches). Dropping it stops the thread.
pub struct Prefetch {
    rx: Receiver<anyhow::Result<HostBatch>>,
    _thread: std::thread::JoinHandle<()>,
}

impl Prefetch {
    pub fn next(&self) -> anyhow::Result<HostBatch> {
        self.rx.recv().context("the example reader stopped")?
    }
}

/// The RNG of step `step`'s slot `slot`: independent of every other draw,
/// so draws can run in parallel and a resumed run needs no replay.
fn slot_rng(seed: u64, step: usize, slot: usize) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ (step as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15));
    rng.set_stream(slot as u64);
    rng
}

impl Source {
    pub fn raster(&self) -> &RasterConfig {
        match self {
            Self::Shards(s) => s.raster(),
            Self::Scenes(s) => &s.raster,
        }
    }

    /// Starts the reader thread.
    pub fn prefetch(
        self: std::sync::Arc<Self>,
        steps: std::ops::Range<usize>,
        batch: usize,
        seed: u64,
        depth: usize,
        anchors: std::sync::Arc<AnchorSet>,
    ) -> Prefetch {
        let (tx, rx) = sync_channel(depth.max(1));
        let thread = std::thread::Builder::new()
            .name("examples".into())
            .spawn(move || {
                use rayon::prelude::*;
                let mut scenes = None;
                for step in steps.clone() {
                    let units: anyhow::Result<Vec<Unit>> = match &*self {
                        Self::Shards(set) => {
                            let classes = set.classes();
                            if classes.is_empty() {
                                Err(anyhow::anyhow!("the shards hold no usable examples"))
                            } else {
                                (0..batch)
                                    .into_par_iter()
                                    .map(|slot| set.draw(&classes, &anchors, &mut slot_rng(seed, step, slot)))
                                    .collect()
                            }
                        }
                        Self::Scenes(stream) => {
                            if scenes.is_none() {
                                scenes = Some(SceneReader::new(stream, seed ^ steps.start as u64));
                            }
                            match scenes.as_mut().expect("set") {
                                Ok(reader) => {
                                    let mut rng = slot_rng(seed, step, 0);
                                    (0..batch).map(|_| reader.draw(&anchors, &mut rng)).collect()
                                }
                                Err(e) => Err(anyhow::anyhow!("{e:#}")),
                            }
                        }
                    };
                    let failed = units.is_err();
                    if tx.send(units.map(|units| HostBatch { step, units })).is_err() || failed {
                        return;
                    }
                }
            })
            .expect("spawning the example reader");
        Prefetch { rx, _thread: thread }
    }
}

/// Row-major f32 columns of a list of rows, as the networks take them.
pub struct Columns {
    pub image: Vec<f32>,
    pub features: Vec<f32>,
    pub agent_type: Vec<f32>,
    pub partner_type: Vec<f32>,
    pub pair_kind: Vec<f32>,
    pub future: Vec<f32>,
    pub valid: Vec<f32>,
}

impl Columns {
    pub fn of<'a>(rows: impl ExactSizeIterator<Item = &'a Example>, pair_kinds: usize) -> Self {
        let n = rows.len();
        let mut c = Columns {
            image: Vec::new(),
            features: Vec::with_capacity(n * FEATURE_LEN),
            agent_type: vec![0.0; n * 3],
            partner_type: vec![0.0; n * 3],
            pair_kind: vec![0.0; n * pair_kinds],
            future: Vec::with_capacity(n * FUTURE_STEPS * 2),
            valid: Vec::with_capacity(n * FUTURE_STEPS),
        };
        for (i, e) in rows.enumerate() {
            if i == 0 {
                c.image.reserve(n * e.image.len());
            }
            c.image.extend(e.image.iter().map(|&b| air2_core::raster::unit(b)));
            c.features.extend(e.features);
            c.agent_type[i * 3 + e.agent_type as usize] = 1.0;
            c.partner_type[i * 3 + if e.partner_type == 255 { 0 } else { e.partner_type as usize }] = 1.0;
            if pair_kinds > 0 {
                let k = if e.pair_kind == 255 { pair_kinds - 1 } else { e.pair_kind as usize };
                c.pair_kind[i * pair_kinds + k] = 1.0;
            }
            c.future.extend(e.future.iter().flatten());
            c.valid.extend(e.valid.map(|v| if v { 1.0f32 } else { 0.0 }));
        }
        c
    }
}

/// The raster config of a run's examples: the first shard's, or with no
/// shards (scenes rasterized while training) the library's default.
pub fn raster_of(shards: &[PathBuf]) -> anyhow::Result<RasterConfig> {
    Ok(match shards.first() {
        Some(dir) => ShardMeta::open(dir)?.raster,
        None => RasterConfig::default(),
    })
}

/// The source a config names: shard folders or scenario files, not both.
pub fn open(shards: &[PathBuf], scenarios: &[PathBuf], unit: UnitKind, buffer: usize) -> anyhow::Result<Source> {
    match (shards.is_empty(), scenarios.is_empty()) {
        (false, true) => Ok(Source::Shards(ShardSet::open(shards, unit)?)),
        (true, false) => Ok(Source::Scenes(SceneStream::new(scenarios.to_vec(), unit, raster_of(shards)?, buffer)?)),
        (false, false) => bail!("give `shards` or `scenarios`, not both"),
        (true, true) => bail!(
            "no training data: give `shards` (folders from `air2-train examples`) or `scenarios` (TFRecord files)"
        ),
    }
}

/// The first units a source gives, for checking an export.
pub fn first_units(source: &Source, n: usize, anchors: &AnchorSet) -> anyhow::Result<Vec<Unit>> {
    match source {
        Source::Shards(set) => set.first_units(n, anchors),
        Source::Scenes(stream) => {
            let mut reader = SceneReader::new(stream, 0)?;
            let mut rng = ChaCha8Rng::seed_from_u64(0);
            (0..n).map(|_| reader.draw(anchors, &mut rng)).collect()
        }
    }
}

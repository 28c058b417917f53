//! AIR² (docs/method.md §6.2, §7.3): the AIR network plus a joint head, its loss, its
//! training loop (`air2-train train-air2`) and its ONNX export.
//!
//! The joint head reads concat(shared features, pooled image embedding) ->
//! Dropout(0.2) -> Dense(300, ReLU) -> one K x K head per pair kind (selected
//! by the one-hot pair kind), from this agent's point of view (row = own
//! anchor, column = partner's). Padded rows (own type) and columns (partner
//! type) are masked in the graph. Training runs both agents of a pair; the
//! second grid is transposed and averaged with the first, as the server
//! will do, and the AIR² loss is applied to the averaged grid.
//!
//! The heads predict a residual on the marginal product: each agent's grid
//! is `2 * own marginal logit (row) + head`, so after the server's averaging
//! the grid is `logit_a[i] + logit_b[j] + mean of the two heads`, the
//! product of the marginals times a learned interaction term. The heads
//! start at zero, so an untrained AIR² is exactly the marginal product of
//! its AIR backbone. Without this, a 1024-way joint classification learned
//! from scratch on ~10^4 pairs stayed near chance (cross-entropy 5.5 against
//! ln 1024 = 6.9) and ranked worse than the marginal product it should
//! refine (models/README.md, 2026-12-12 interim models).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, bail};
use burn::module::Module;
use burn::nn::{Dropout, DropoutConfig, Initializer, Linear, LinearConfig};
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::activation::{log_softmax, relu};
use burn::tensor::{Device, Int, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use air2_core::anchors::{AnchorSet, K};
use air2_core::contract::{AirIdentity, METADATA_KEY, ModelKind, ModelMetadata, RasterMode, io};
use air2_core::features::FEATURE_LEN;
use air2_core::frame::PAIR_KINDS;
use air2_core::scene::FUTURE_STEPS;
use air2_onnx::{Dim, GraphBuilder};

use crate::data::{Columns, Source, Unit, UnitKind};
use crate::examples::{ShardKind, ShardMeta};
use crate::model::{AirNet, AirOutput, Constants, SHARED, linear, onnx_select};
use crate::train::{TouchParams, checkpoint, learning_rate, masked_sq_error, pick_mode, progress, resume_from};

/// Width of the joint head's hidden layer (the paper's 300).
pub const JOINT_HIDDEN: usize = 300;

#[derive(Module, Debug)]
pub struct Air2Net {
    pub air: AirNet,
    dropout: Dropout,
    hidden: Linear,
    heads: Vec<Linear>,
}

pub struct Air2Output {
    pub air: AirOutput,
    /// [N, K, K], padded rows and columns masked.
    pub joint: Tensor<3>,
    /// [N, K, K]: the heads' interaction term alone (what `joint` adds to
    /// the marginal product), for the loss's shrinkage of it.
    pub interaction: Tensor<3>,
}

impl Air2Net {
    /// A joint head on top of `air`, which is typically a trained AIR.
    pub fn new(air: AirNet, device: &Device) -> Self {
        let pooled = air.pooled_channels();
        Self {
            air,
            dropout: DropoutConfig::new(0.2).init(),
            hidden: LinearConfig::new(SHARED + pooled, JOINT_HIDDEN).init(device),
            heads: (0..PAIR_KINDS)
                .map(|_| LinearConfig::new(JOINT_HIDDEN, K * K).with_initializer(Initializer::Zeros).init(device))
                .collect(),
        }
    }

    #[allow(clippy::too_many_arguments)]
    pub fn forward(
        &self,
        image: Tensor<4>,
        features: Tensor<2>,
        agent_type: Tensor<2>,
        partner_type: Tensor<2>,
        pair_kind: Tensor<2>,
        c: &Constants,
    ) -> Air2Output {
        let device = image.device();
        let n = image.dims()[0];
        let air = self.air.forward(image, features, agent_type.clone(), c);
        let x = Tensor::cat(vec![air.shared.clone(), air.pooled.clone()], 1);
        let h = relu(self.hidden.forward(self.dropout.forward(x)));
        let outs: Vec<Tensor<2>> = self.heads.iter().map(|l| l.forward(h.clone())).collect();
        let joint = crate::model::select(&pair_kind, outs).reshape([n, K, K]);
        let mask = Tensor::<2>::from_data(TensorData::new(c.mask.clone(), [3, K]), &device);
        let rows: Tensor<3> = agent_type.matmul(mask.clone()).reshape([n, K, 1]);
        let cols: Tensor<3> = partner_type.matmul(mask).reshape([n, 1, K]);
        let own: Tensor<3> = (air.logits.clone() * 2.0).reshape([n, K, 1]);
        Air2Output { air, interaction: joint.clone(), joint: joint + own + rows + cols }
    }

    pub fn to_onnx(&self, c: &Constants, height: usize, width: usize, metadata: &[(&str, String)]) -> Vec<u8> {
        let mut g = GraphBuilder::new("air2");
        let batch = Dim::Named("batch");
        let image =
            g.input(io::IMAGE, &[batch.clone(), Dim::Fixed(3), Dim::Fixed(height as i64), Dim::Fixed(width as i64)]);
        let features = g.input(io::FEATURES, &[batch.clone(), Dim::Fixed(FEATURE_LEN as i64)]);
        let agent_type = g.input(io::AGENT_TYPE, &[batch.clone(), Dim::Fixed(3)]);
        let partner_type = g.input(io::PARTNER_TYPE, &[batch.clone(), Dim::Fixed(3)]);
        let pair_kind = g.input(io::PAIR_KIND, &[batch.clone(), Dim::Fixed(PAIR_KINDS as i64)]);
        let out = self.air.onnx_body(&mut g, &image, &features, &agent_type, c);
        let x = g.concat(&[&out.shared, &out.pooled], 1);
        let h = linear(&mut g, &self.hidden, &x);
        let h = g.relu(&h);
        let heads: Vec<String> = self.heads.iter().map(|l| linear(&mut g, l, &h)).collect();
        let joint = onnx_select(&mut g, &pair_kind, &heads);
        let joint = g.reshape(&joint, &[-1, K as i64, K as i64]);
        let mask = g.constant("anchor_mask", &[3, K as i64], &c.mask);
        let rows = g.op("MatMul", &[&agent_type, &mask], vec![]);
        let rows = g.reshape(&rows, &[-1, K as i64, 1]);
        let cols = g.op("MatMul", &[&partner_type, &mask], vec![]);
        let cols = g.reshape(&cols, &[-1, 1, K as i64]);
        let joint = g.add(&joint, &rows);
        let joint = g.add(&joint, &cols);
        // The residual on the marginal product (see the module comment).
        let two = g.constant("two", &[1], &[2.0]);
        let own = g.mul(&out.logits, &two);
        let own = g.reshape(&own, &[-1, K as i64, 1]);
        let joint = g.add(&joint, &own);
        g.output(io::LOGITS, &out.logits, &[batch.clone(), Dim::Fixed(K as i64)]);
        g.output(
            io::TRAJECTORIES,
            &out.trajectories,
            &[batch.clone(), Dim::Fixed(K as i64), Dim::Fixed(FUTURE_STEPS as i64), Dim::Fixed(2)],
        );
        g.output(io::JOINT_LOGITS, &joint, &[batch, Dim::Fixed(K as i64), Dim::Fixed(K as i64)]);
        g.finish("air2-train", metadata)
    }
}

/// log Σ exp over `dim`, stable.
fn log_sum_exp<const D: usize>(x: Tensor<D>, dim: usize) -> Tensor<D> {
    let m = x.clone().max_dim(dim);
    m.clone() + (x - m).exp().sum_dim(dim).log()
}

/// A batch of B pairs as 2B rows: rows 0..B are agent 0 of each pair,
/// rows B..2B agent 1.
pub struct PairBatch {
    pub image: Tensor<4>,
    pub features: Tensor<2>,
    pub agent_type: Tensor<2>,
    pub partner_type: Tensor<2>,
    pub pair_kind: Tensor<2>,
    /// [2B]: each row's ground-truth anchor.
    pub anchor: Tensor<1, Int>,
    pub future: Tensor<3>,
    pub valid: Tensor<2>,
}

/// The AIR² loss (docs/method.md §7.3) of a pair batch: (total, cls, marginal, reg).
pub fn air2_loss(out: &Air2Output, b: &PairBatch, w: &Weights) -> [Tensor<1>; 4] {
    let n2 = b.anchor.dims()[0];
    let n = n2 / 2;
    // Agent 1's grid, transposed into agent 0's orientation, averaged.
    let g0 = out.joint.clone().narrow(0, 0, n);
    let g1 = out.joint.clone().narrow(0, n, n).swap_dims(1, 2);
    let grid = (g0 + g1) * 0.5;
    let logp: Tensor<3> = log_softmax(grid.reshape([n, K * K]), 1).reshape([n, K, K]);
    let i_star = b.anchor.clone().narrow(0, 0, n);
    let j_star = b.anchor.clone().narrow(0, n, n);
    let row_idx = i_star.clone().reshape([n, 1, 1]).repeat(&[1, 1, K]);
    let row: Tensor<3> = logp.clone().gather(1, row_idx); // [n, 1, K]
    let cell: Tensor<3> = row.clone().gather(2, j_star.clone().reshape([n, 1, 1])); // [n, 1, 1]
    let col_idx = j_star.reshape([n, 1, 1]).repeat(&[1, K, 1]);
    let col: Tensor<3> = logp.gather(2, col_idx); // [n, K, 1]
    let cls = -cell.reshape([n]).mean();
    let marginal = -(log_sum_exp(row, 2).reshape([n]) + log_sum_exp(col, 1).reshape([n])).mean();
    let reg =
        masked_sq_error(pick_mode(out.air.trajectories.clone(), b.anchor.clone()), b.future.clone(), b.valid.clone())
            .reshape([2, n])
            .sum_dim(0)
            .mean();
    let mut total = reg.clone() * w.w_reg + (cls.clone() + marginal.clone() * w.w_m) * w.w_cls;
    if w.w_int > 0.0 {
        // Shrinks the interaction towards 0, i.e. the joint grid towards the
        // marginal product, wherever the data does not pay for it: on scenes
        // unlike the training ones the heads then add little, not noise.
        total = total + out.interaction.clone().square().mean() * w.w_int;
    }
    [total, cls, marginal, reg]
}

#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
pub struct Weights {
    pub w_cls: f32,
    pub w_reg: f32,
    pub w_m: f32,
    /// Weight of the mean squared interaction logit (0: none, the paper's).
    pub w_int: f32,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Air2Config {
    /// Interaction shards (`examples --kind interaction-green` or
    /// `interaction-rerasterized`), read as a stream.
    #[serde(default)]
    pub shards: Vec<PathBuf>,
    /// Or WOMD TFRecord files, rasterized while training (green partners).
    #[serde(default)]
    pub scenarios: Vec<PathBuf>,
    /// `flex`, `vulkan:N`, ...; several, comma-separated, train data parallel.
    #[serde(default = "crate::train::default_device")]
    pub device: String,
    #[serde(default = "crate::train::default_prefetch")]
    pub prefetch: usize,
    #[serde(default = "crate::train::default_shuffle_buffer")]
    pub shuffle_buffer: usize,
    /// The anchors the AIR model was trained with.
    pub anchors: PathBuf,
    /// The AIR run folder to start from (its checkpoint).
    pub air_run: PathBuf,
    pub out: PathBuf,
    #[serde(default = "default_name")]
    pub name: String,
    #[serde(default = "crate::train::default_version")]
    pub version: String,
    #[serde(default = "crate::train::default_steps")]
    pub steps: usize,
    /// Pairs per step (each is two rows).
    #[serde(default = "default_batch")]
    pub batch_size: usize,
    #[serde(default = "default_lr")]
    pub learning_rate: f64,
    #[serde(default = "crate::train::default_warmup")]
    pub warmup_steps: usize,
    #[serde(default = "crate::train::default_wd")]
    pub weight_decay: f32,
    #[serde(default = "crate::train::default_w_cls")]
    pub w_cls: f32,
    #[serde(default = "default_one")]
    pub w_reg: f32,
    #[serde(default = "default_one")]
    pub w_m: f32,
    /// Weight of the penalty on the squared interaction logits (`Weights::w_int`).
    #[serde(default)]
    pub w_interaction: f32,
    /// Train the joint heads only: the backbone (marginal logits and
    /// trajectories) stays the AIR run's. Fine-tuning it on simulated pairs
    /// halved the real-traffic mAP (models/README.md, "What changed the
    /// real-traffic score").
    #[serde(default)]
    pub freeze_backbone: bool,
    #[serde(default)]
    pub seed: u64,
    #[serde(default = "crate::train::default_checkpoint")]
    pub checkpoint_every: usize,
}

fn default_name() -> String {
    "air2-joint".into()
}
fn default_batch() -> usize {
    8
}
fn default_lr() -> f64 {
    5e-4
}
fn default_one() -> f32 {
    1.0
}

/// The tensors of `pairs` (two rows each) on `device`: agent 0 of every
/// pair first, then agent 1.
pub fn pair_batch(pairs: &[&Unit], raster: &air2_core::raster::RasterConfig, device: &Device) -> PairBatch {
    let n = pairs.len();
    let (h, w) = (raster.height as usize, raster.width as usize);
    let rows = (0..2).flat_map(|k| pairs.iter().map(move |p| &p.rows[k]));
    let c = Columns::of(rows.collect::<Vec<_>>().into_iter(), PAIR_KINDS);
    let anchor: Vec<i64> = (0..2).flat_map(|k| pairs.iter().map(move |p| p.anchors[k] as i64)).collect();
    let m = 2 * n;
    PairBatch {
        image: Tensor::from_data(TensorData::new(c.image, [m, 3, h, w]), device),
        features: Tensor::from_data(TensorData::new(c.features, [m, FEATURE_LEN]), device),
        agent_type: Tensor::from_data(TensorData::new(c.agent_type, [m, 3]), device),
        partner_type: Tensor::from_data(TensorData::new(c.partner_type, [m, 3]), device),
        pair_kind: Tensor::from_data(TensorData::new(c.pair_kind, [m, PAIR_KINDS]), device),
        anchor: Tensor::from_data(TensorData::new(anchor, [m]), device),
        future: Tensor::from_data(TensorData::new(c.future, [m, FUTURE_STEPS, 2]), device),
        valid: Tensor::from_data(TensorData::new(c.valid, [m, FUTURE_STEPS]), device),
    }
}

/// Trains (or resumes) an AIR² run; returns the exported model's path.
pub fn train_air2(cfg: &Air2Config, resume: bool) -> anyhow::Result<PathBuf> {
    let devices = crate::parallel::Devices::new(crate::device::open_list(&cfg.device)?);
    let source = crate::data::open(&cfg.shards, &cfg.scenarios, UnitKind::Pair, cfg.shuffle_buffer)?;
    let out = &cfg.out;
    std::fs::create_dir_all(out.join("checkpoint"))?;
    std::fs::write(out.join("config.toml"), toml::to_string_pretty(cfg)?)?;
    let anchors: AnchorSet = serde_json::from_str(
        &std::fs::read_to_string(&cfg.anchors).with_context(|| cfg.anchors.display().to_string())?,
    )?;
    let consts = Constants::new(&anchors);
    let raster = source.raster().clone();
    let (raster_mode, partner_air) = match &source {
        Source::Scenes(_) => (RasterMode::Green, None),
        Source::Shards(set) => match set.kind() {
            ShardKind::InteractionGreen => (RasterMode::Green, None),
            // Which AIR model drew the partners: the model records it, and
            // the server serves it with that AIR model only.
            ShardKind::InteractionRerasterized => {
                (RasterMode::Rerasterized, Some(shards_air(set.metas.iter(), &cfg.shards)?))
            }
            ShardKind::Marginal => {
                bail!("train-air2 needs interaction shards of one kind (green or re-rasterized) and one raster config")
            }
        },
    };
    let source = Arc::new(source);

    let device = devices.main();
    device.seed(cfg.seed);
    // The backbone is the AIR run's.
    let air_cfg: crate::train::TrainConfig = toml::from_str(
        &std::fs::read_to_string(cfg.air_run.join("config.toml"))
            .with_context(|| format!("{}/config.toml", cfg.air_run.display()))?,
    )?;
    let air = crate::train::init_model(device, cfg.seed, air_cfg.backbone_kind()?)
        .try_load_file(crate::train::checkpoint_file(&cfg.air_run, "model")?)
        .map_err(|e| anyhow::anyhow!("loading the AIR checkpoint of {}: {e:?}", cfg.air_run.display()))?;
    let model = Air2Net::new(air, device);
    model.visit(&mut TouchParams);
    let optim = AdamWConfig::new().with_weight_decay(cfg.weight_decay).init();
    let (mut model, mut optim, start) = resume_from(out, model, optim, resume)?;
    let weights = Weights { w_cls: cfg.w_cls, w_reg: cfg.w_reg, w_m: cfg.w_m, w_int: cfg.w_interaction };
    let batches = source.clone().prefetch(
        start..cfg.steps,
        cfg.batch_size,
        cfg.seed ^ 0x0a1e2,
        cfg.prefetch,
        Arc::new(anchors.clone()),
    );
    let mut log = std::fs::OpenOptions::new().create(true).append(true).open(out.join("log.jsonl"))?;
    let bar = progress(cfg.steps as u64, "steps");
    bar.set_position(start as u64);
    let started = Instant::now();
    tracing::info!(device = %cfg.device, replicas = devices.len(), start, "training AIR²");
    for step in start..cfg.steps {
        let t0 = Instant::now();
        let host = batches.next()?;
        let waited = t0.elapsed().as_secs_f64();
        let (grads, v) = crate::parallel::gradients(&model, &devices, &host.units, |m: &Air2Net, pairs, device| {
            let b = pair_batch(pairs, &raster, device);
            let o = m.forward(
                b.image.clone(),
                b.features.clone(),
                b.agent_type.clone(),
                b.partner_type.clone(),
                b.pair_kind.clone(),
                &consts,
            );
            air2_loss(&o, &b, &weights).into()
        });
        let grads = if cfg.freeze_backbone { without_backbone(&model, grads) } else { grads };
        let lr = learning_rate(cfg.learning_rate, cfg.warmup_steps, cfg.steps, step);
        model = optim.step(lr, model, grads);
        if !v[0].is_finite() {
            bail!("loss is {} at step {step}", v[0]);
        }
        writeln!(
            log,
            "{}",
            serde_json::json!({"step": step, "loss": v[0], "cls": v[1], "marginal": v[2], "reg": v[3], "lr": lr, "seconds": t0.elapsed().as_secs_f64(), "data_wait_seconds": waited, "peak_rss_bytes": crate::train::peak_rss_bytes()})
        )?;
        bar.inc(1);
        bar.set_message(format!("loss {:.2} (cls {:.3}, m {:.3}, reg {:.2})", v[0], v[1], v[2], v[3]));
        if (step + 1) % cfg.checkpoint_every == 0 || step + 1 == cfg.steps {
            checkpoint(&model, &optim, out, step + 1)?;
        }
    }
    drop(batches);
    bar.finish_and_clear();
    tracing::info!(steps = cfg.steps - start, seconds = started.elapsed().as_secs_f64(), "trained");
    crate::plot::loss_curves(&out.join("log.jsonl"), &out.join("loss.png"))?;
    let valid = model.valid();
    let path = out.join("air2.onnx");
    export(cfg, &valid, &anchors, &raster, raster_mode, partner_air.as_ref(), &path)?;
    let first = crate::data::first_units(&source, 2, &anchors)?;
    let diff = verify_export(&valid, &consts, &std::fs::read(&path)?, &first, &raster, &devices.inner[0])?;
    tracing::info!(max_abs_diff = diff, "burn vs ONNX Runtime joint logits on the first pairs");
    if diff > 1e-4 {
        bail!("exported model differs from burn by {diff} (> 1e-4)");
    }
    Ok(path)
}

/// `grads` less the AIR backbone's, so that the optimizer step moves the
/// joint heads only (AdamW leaves a parameter without a gradient as it is,
/// weight decay included). The backbone's gradients are still computed:
/// detaching its outputs instead leaves burn 0.22 an autodiff graph no
/// backward pass frees, and the process grew by ~100 MB a step.
fn without_backbone(model: &Air2Net, mut grads: GradientsParams) -> GradientsParams {
    struct RemoveGrads<'a>(&'a mut GradientsParams);
    impl burn::module::ModuleVisitor for RemoveGrads<'_> {
        fn visit_float<const D: usize>(&mut self, p: &burn::module::Param<Tensor<D>>) {
            let _ = self.0.remove::<D>(p.id);
        }
    }
    model.air.visit(&mut RemoveGrads(&mut grads));
    grads
}

/// The largest difference between burn's and ONNX Runtime's joint logits
/// (unmasked cells) on `pairs`, burn computing on `device`.
fn verify_export(
    model: &Air2Net,
    consts: &Constants,
    onnx: &[u8],
    pairs: &[Unit],
    raster: &air2_core::raster::RasterConfig,
    device: &Device,
) -> anyhow::Result<f32> {
    use ort::value::Tensor as OrtTensor;
    if pairs.is_empty() {
        return Ok(0.0);
    }
    let refs: Vec<&Unit> = pairs.iter().collect();
    let b = pair_batch(&refs, raster, device);
    use crate::model::tensor_vec as v;
    let out = model.forward(
        b.image.clone(),
        b.features.clone(),
        b.agent_type.clone(),
        b.partner_type.clone(),
        b.pair_kind.clone(),
        consts,
    );
    let burn_joint = v(out.joint);
    let n = 2 * pairs.len();
    let (h, w) = (raster.height as usize, raster.width as usize);
    let mut session = air2::runtime::session_from_memory(onnx, &air2::runtime::SessionOptions::default())?;
    let err = |e: ort::Error| anyhow::anyhow!("ONNX Runtime: {e}");
    let outputs = session
        .run(ort::inputs![
            io::IMAGE => OrtTensor::from_array(([n, 3, h, w], v(b.image))).map_err(err)?,
            io::FEATURES => OrtTensor::from_array(([n, FEATURE_LEN], v(b.features))).map_err(err)?,
            io::AGENT_TYPE => OrtTensor::from_array(([n, 3], v(b.agent_type))).map_err(err)?,
            io::PARTNER_TYPE => OrtTensor::from_array(([n, 3], v(b.partner_type))).map_err(err)?,
            io::PAIR_KIND => OrtTensor::from_array(([n, PAIR_KINDS], v(b.pair_kind))).map_err(err)?,
        ])
        .map_err(err)?;
    let (_, ort_joint) = outputs[io::JOINT_LOGITS].try_extract_tensor::<f32>().map_err(err)?;
    Ok(burn_joint
        .iter()
        .zip(ort_joint)
        .filter(|(a, b)| **a > -1e8 && **b > -1e8)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f32::max))
}

/// The one AIR model that drew the partners of every re-rasterized shard
/// (`paths`, in the same order, for errors).
fn shards_air<'a>(shards: impl IntoIterator<Item = &'a ShardMeta>, paths: &[PathBuf]) -> anyhow::Result<AirIdentity> {
    let mut found: Option<(AirIdentity, &PathBuf)> = None;
    for (meta, path) in shards.into_iter().zip(paths) {
        let Some(id) = meta.air_identity() else {
            bail!(
                "{}: the shard does not record the sha256 of the AIR model that drew its partners (made by an older \
                 air2-train); make it again with `examples --kind interaction-rerasterized --air AIR.onnx`",
                path.display()
            );
        };
        match &found {
            Some((first, p)) if *first != id => bail!(
                "{} and {} were drawn by different AIR models ({first}; {id}): an AIR² is served with one",
                p.display(),
                path.display()
            ),
            Some(_) => {}
            None => found = Some((id, path)),
        }
    }
    Ok(found.context("no shards")?.0)
}

/// Writes the ONNX model of `model` with its contract; `partner_air` is the
/// AIR model that drew the training images of a re-rasterized model.
pub fn export(
    cfg: &Air2Config,
    model: &Air2Net,
    anchors: &AnchorSet,
    raster: &air2_core::raster::RasterConfig,
    raster_mode: RasterMode,
    partner_air: Option<&AirIdentity>,
    path: &Path,
) -> anyhow::Result<()> {
    let mut meta = ModelMetadata::new(ModelKind::Air2, &cfg.name, &cfg.version, raster.clone(), anchors.clone());
    meta.raster_mode = Some(raster_mode);
    if let Some(air) = partner_air {
        meta.set_partner_air(air.clone())?;
    }
    meta.training =
        serde_json::json!({ "config": cfg, "weights": {"w_cls": cfg.w_cls, "w_reg": cfg.w_reg, "w_m": cfg.w_m} });
    meta.check()?;
    let bytes = model.to_onnx(
        &Constants::new(anchors),
        raster.height as usize,
        raster.width as usize,
        &[(METADATA_KEY, meta.to_json())],
    );
    std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use air2_core::anchors::TypeAnchors;
    use burn::tensor::Distribution;
    use ort::value::Tensor as OrtTensor;

    #[test]
    fn a_rerasterized_run_records_the_one_air_model_of_its_shards() {
        let shard = |air: Option<(&str, &str)>, sha: Option<&str>| ShardMeta {
            kind: ShardKind::InteractionRerasterized,
            rows: 0,
            raster: air2_core::raster::RasterConfig::default(),
            features: air2_core::features::FeatureLayout::current(),
            rows_per_type: [0; 3],
            dropped_corrupt: 0,
            sources: vec![],
            air_model: air.map(|(n, v)| (n.into(), v.into())),
            air_sha256: sha.map(Into::into),
        };
        let sha = air2_core::contract::sha256_hex(b"air");
        let paths: Vec<PathBuf> = ["a", "b"].map(PathBuf::from).into();
        let a = shard(Some(("air", "1")), Some(&sha));
        let id = shards_air([&a, &a.clone()], &paths).unwrap();
        assert_eq!(id, AirIdentity { name: "air".into(), version: "1".into(), sha256: sha.clone() });
        let other = shard(Some(("air", "2")), Some(&sha));
        let e = shards_air([&a, &other], &paths).unwrap_err().to_string();
        assert!(e.contains("different AIR models") && e.contains("version 1 ") && e.contains("version 2 "), "{e}");
        // A shard made before the digest was recorded cannot say which file.
        let old = shard(Some(("air", "1")), None);
        assert!(shards_air([&a, &old], &paths).unwrap_err().to_string().contains("b: the shard does not record"));
        // The trainer's metadata carries it; the server checks it.
        let mut meta = ModelMetadata::new(ModelKind::Air2, "j", "1", a.raster.clone(), anchor_set());
        meta.raster_mode = Some(RasterMode::Rerasterized);
        meta.set_partner_air(id.clone()).unwrap();
        let mut air = ModelMetadata::new(ModelKind::Air, "air", "1", a.raster.clone(), anchor_set());
        meta.check_partner_air(&air, &sha).unwrap();
        air.version = "2".into();
        assert!(meta.check_partner_air(&air, &sha).is_err());
    }

    fn anchor_set() -> AnchorSet {
        let head = |n: usize| {
            TypeAnchors::new(
                (0..n).map(|k| std::array::from_fn(|t| [(t + 1) as f32 * 0.05 * (k + 1) as f32, 0.0])).collect(),
            )
            .unwrap()
        };
        AnchorSet { vehicle: head(32), pedestrian: head(8), cyclist: head(30), base: Default::default() }
    }

    fn tensor<const D: usize>(v: Vec<f32>, shape: [usize; D], d: &Device) -> Tensor<D> {
        Tensor::from_data(TensorData::new(v, shape), d)
    }

    /// The AIR² loss against a hand computation where only a 2x2 corner of
    /// the grid is unmasked.
    #[test]
    fn air2_loss_matches_a_hand_computation_on_a_2x2_grid() {
        let d = Device::flex();
        let masked = io::MASKED;
        let mut g0 = vec![masked; K * K];
        let mut g1 = vec![masked; K * K];
        let (a, b) = ([[0.5f32, -1.0], [2.0, 0.3]], [[1.0f32, 0.2], [-0.4, 0.8]]);
        for i in 0..2 {
            for j in 0..2 {
                g0[i * K + j] = a[i][j];
                g1[i * K + j] = b[i][j];
            }
        }
        let joint = tensor([g0, g1].concat(), [2, K, K], &d);
        // Trajectories: mode m of row r is constant (r + m) metres in x.
        let traj: Vec<f32> = (0..2)
            .flat_map(|r| (0..K).flat_map(move |m| (0..FUTURE_STEPS).flat_map(move |_| [(r + m) as f32, 0.0])))
            .collect();
        let air = AirOutput {
            logits: Tensor::zeros([2, K], &d),
            trajectories: tensor(traj, [2, K, FUTURE_STEPS, 2], &d),
            shared: Tensor::zeros([2, SHARED], &d),
            pooled: Tensor::zeros([2, 1], &d),
        };
        let out = Air2Output { air, interaction: joint.clone() * 0.5, joint };
        // Pair: agent 0's anchor i* = 1, agent 1's j* = 0; futures all zero,
        // agent 0 valid at 10 steps, agent 1 at 4.
        let valid: Vec<f32> = (0..FUTURE_STEPS)
            .map(|t| f32::from(u8::from(t < 10)))
            .chain((0..FUTURE_STEPS).map(|t| f32::from(u8::from(t < 4))))
            .collect();
        let batch = PairBatch {
            image: Tensor::zeros([2, 3, 1, 1], &d),
            features: Tensor::zeros([2, FEATURE_LEN], &d),
            agent_type: Tensor::zeros([2, 3], &d),
            partner_type: Tensor::zeros([2, 3], &d),
            pair_kind: Tensor::zeros([2, PAIR_KINDS], &d),
            anchor: Tensor::from_data(TensorData::new(vec![1i64, 0], [2]), &d),
            future: Tensor::zeros([2, FUTURE_STEPS, 2], &d),
            valid: tensor(valid, [2, FUTURE_STEPS], &d),
        };
        let w = Weights { w_cls: 60.0, w_reg: 1.0, w_m: 1.0, w_int: 0.0 };
        let [total, cls, marginal, reg] = air2_loss(&out, &batch, &w).map(|t| t.into_scalar::<f32>());
        // The interaction penalty adds w_int x its mean square and changes
        // nothing else.
        let shrunk = Weights { w_int: 3.0, ..w };
        let [total_int, cls_int, ..] = air2_loss(&out, &batch, &shrunk).map(|t| t.into_scalar::<f32>());
        let mean_sq = crate::model::tensor_vec(out.interaction.clone().square().mean());
        assert!(mean_sq[0] > 0.0);
        assert!((total_int - total - 3.0 * mean_sq[0]).abs() < 1e-3, "{total_int} vs {total} + 3 x {}", mean_sq[0]);
        assert_eq!(cls_int, cls);

        // By hand: G = (A + B^T) / 2, softmax over the 4 cells.
        let g = |i: usize, j: usize| (a[i][j] + b[j][i]) / 2.0;
        let z: f32 = (0..2).flat_map(|i| (0..2).map(move |j| g(i, j).exp())).sum();
        let p = |i: usize, j: usize| g(i, j).exp() / z;
        let want_cls = -p(1, 0).ln();
        let want_m = -(p(1, 0) + p(1, 1)).ln() - (p(0, 0) + p(1, 0)).ln();
        // Agent 0 mode 1 of row 0 is x = 1 at 10 steps; agent 1 mode 0 of
        // row 1 is x = 1 at 4 steps: 0.5 * (10 + 4).
        let want_reg = 0.5 * (10.0 + 4.0);
        assert!((cls - want_cls).abs() < 1e-5, "cls {cls} vs {want_cls}");
        assert!((marginal - want_m).abs() < 1e-5, "marginal {marginal} vs {want_m}");
        assert!((reg - want_reg).abs() < 1e-5, "reg {reg} vs {want_reg}");
        assert!((total - (want_reg + 60.0 * (want_cls + want_m))).abs() < 1e-3);
    }

    #[test]
    fn burn_and_onnx_runtime_agree_on_air2() {
        let (h, w) = (224, 448);
        let anchors = anchor_set();
        let consts = Constants::new(&anchors);
        let ad = Device::flex().autodiff();
        let air = crate::train::init_model(&ad, 5, crate::model::BackboneKind::Small);
        let mut model = Air2Net::new(air, &ad);
        model.visit(&mut TouchParams);
        let mut optim = AdamWConfig::new().init();
        for _ in 0..2 {
            let o = model.forward(
                Tensor::<4>::random([2, 3, h, w], Distribution::Uniform(0.0, 1.0), &ad),
                Tensor::<2>::random([2, FEATURE_LEN], Distribution::Normal(0.0, 1.0), &ad),
                tensor(vec![1.0, 0.0, 0.0, 0.0, 0.0, 1.0], [2, 3], &ad),
                tensor(vec![0.0, 1.0, 0.0, 1.0, 0.0, 0.0], [2, 3], &ad),
                tensor(vec![0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0], [2, 4], &ad),
                &consts,
            );
            let loss = o.joint.slice([0..2, 0..8, 0..8]).exp().mean() + o.air.trajectories.square().mean();
            let grads = burn::optim::GradientsParams::from_grads(loss.backward(), &model);
            // Large enough steps that the zero-initialised heads matter.
            model = optim.step(1e-2, model, grads);
        }
        let model = model.valid();
        let onnx = model.to_onnx(&consts, h, w, &[]);
        let mut session = air2::runtime::session_from_memory(&onnx, &air2::runtime::SessionOptions::default()).unwrap();
        let d = Device::flex();
        let image: Vec<f32> = (0..2 * 3 * h * w).map(|i| ((i * 7919) % 1000) as f32 / 1000.0).collect();
        let features: Vec<f32> = (0..2 * FEATURE_LEN).map(|i| (i as f32 * 0.37).sin() * 3.0).collect();
        let (at, pt, pk) = (
            vec![0.0f32, 1.0, 0.0, 1.0, 0.0, 0.0],
            vec![1.0f32, 0.0, 0.0, 0.0, 1.0, 0.0],
            vec![0.0f32, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0],
        );
        let o = model.forward(
            tensor(image.clone(), [2, 3, h, w], &d),
            tensor(features.clone(), [2, FEATURE_LEN], &d),
            tensor(at.clone(), [2, 3], &d),
            tensor(pt.clone(), [2, 3], &d),
            tensor(pk.clone(), [2, 4], &d),
            &consts,
        );
        let burn_logits = crate::model::tensor_vec(o.air.logits);
        let burn_joint = crate::model::tensor_vec(o.joint);
        let outputs = session
            .run(ort::inputs![
                io::IMAGE => OrtTensor::from_array(([2usize, 3, h, w], image)).unwrap(),
                io::FEATURES => OrtTensor::from_array(([2usize, FEATURE_LEN], features)).unwrap(),
                io::AGENT_TYPE => OrtTensor::from_array(([2usize, 3], at)).unwrap(),
                io::PARTNER_TYPE => OrtTensor::from_array(([2usize, 3], pt)).unwrap(),
                io::PAIR_KIND => OrtTensor::from_array(([2usize, 4], pk)).unwrap(),
            ])
            .unwrap();
        let (shape, ort_joint) = outputs[io::JOINT_LOGITS].try_extract_tensor::<f32>().unwrap();
        assert_eq!(&shape[..], &[2, K as i64, K as i64]);
        // Row 0: pedestrian (8 real rows) with a vehicle partner (32 columns).
        let (mut worst, mut head_size) = (0f32, 0f32);
        for (row, (nr, nc)) in [(0usize, (8usize, 32usize)), (1, (32, 8))] {
            for i in 0..K {
                for j in 0..K {
                    let k = row * K * K + i * K + j;
                    if i < nr && j < nc {
                        worst = worst.max((burn_joint[k] - ort_joint[k]).abs());
                        // What the heads add to the marginal-product residual.
                        head_size = head_size.max((burn_joint[k] - 2.0 * burn_logits[row * K + i]).abs());
                    } else {
                        assert!(burn_joint[k] < -1e8 && ort_joint[k] < -1e8, "padded cell ({row},{i},{j}) masked");
                    }
                }
            }
        }
        assert!(worst < 1e-4, "joint logits differ by {worst}");
        assert!(head_size > 1e-2, "the heads are exercised ({head_size})");
    }
}

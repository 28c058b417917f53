//! `air2-train train-air`: the AIR training loop, and `export`.
//!
//! Examples stream from marginal shards or scenario files (`crate::data`);
//! each step samples the three agent types with equal probability (WOMD is
//! mostly vehicles), assigns each example its nearest anchor (docs/method.md
//! §4, the library's `nearest_anchor`),
//! and minimises the AIR loss: -w_cls log p[a*] + 1/2 sum_t of the masked
//! squared error of mode a*. AdamW with linear warm-up and cosine decay.
//! The step runs on the devices of `device` (`crate::device`; several
//! train data parallel, `crate::parallel`). A run folder holds the config,
//! a JSONL log, a PNG of the loss curves, the checkpoint (resumable, on any
//! device) and the exported ONNX model.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, bail};
use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::{AdamWConfig, ModuleOptimizer};
use burn::tensor::activation::log_softmax;
use burn::tensor::{Device, Int, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use air2_core::anchors::{AnchorSet, K};
use air2_core::contract::{METADATA_KEY, ModelKind, ModelMetadata};
use air2_core::features::FEATURE_LEN;
use air2_core::scene::{AgentType, FUTURE_STEPS};

use crate::data::{Columns, Source, Unit, UnitKind};
use crate::examples::ShardKind;
use crate::model::{AirNet, AirOutput, BackboneKind, Constants};
use crate::parallel::Devices;

/// One run's configuration (TOML), saved into the run folder.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// Marginal shard folders (from `air2-train examples`), read as a stream.
    #[serde(default)]
    pub shards: Vec<PathBuf>,
    /// Or WOMD TFRecord files, rasterized while training.
    #[serde(default)]
    pub scenarios: Vec<PathBuf>,
    /// `flex` (CPU), `vulkan:N`, ...; several, comma-separated, train data
    /// parallel (`crate::device`).
    #[serde(default = "default_device")]
    pub device: String,
    /// Batches read ahead of the step.
    #[serde(default = "default_prefetch")]
    pub prefetch: usize,
    /// Examples held for shuffling when reading `scenarios`.
    #[serde(default = "default_shuffle_buffer")]
    pub shuffle_buffer: usize,
    /// Anchors JSON from `air2-train anchors`.
    pub anchors: PathBuf,
    /// Run folder.
    pub out: PathBuf,
    #[serde(default = "default_name")]
    pub name: String,
    #[serde(default = "default_version")]
    pub version: String,
    /// `small` (CPU) or `efficient` (EfficientNet-style, GPU-scale).
    #[serde(default = "default_backbone")]
    pub backbone: String,
    #[serde(default = "default_steps")]
    pub steps: usize,
    #[serde(default = "default_batch")]
    pub batch_size: usize,
    #[serde(default = "default_lr")]
    pub learning_rate: f64,
    #[serde(default = "default_warmup")]
    pub warmup_steps: usize,
    #[serde(default = "default_wd")]
    pub weight_decay: f32,
    /// Weight of the classification term (the paper's w_cls).
    #[serde(default = "default_w_cls")]
    pub w_cls: f32,
    #[serde(default)]
    pub seed: u64,
    #[serde(default = "default_checkpoint")]
    pub checkpoint_every: usize,
}

impl TrainConfig {
    pub fn backbone_kind(&self) -> anyhow::Result<BackboneKind> {
        BackboneKind::parse(&self.backbone)
            .with_context(|| format!("backbone `{}`: expected `small` or `efficient`", self.backbone))
    }
}

fn default_name() -> String {
    "air2-air".into()
}
pub(crate) fn default_device() -> String {
    crate::device::DEFAULT.into()
}
pub(crate) fn default_prefetch() -> usize {
    2
}
pub(crate) fn default_shuffle_buffer() -> usize {
    256
}
pub(crate) fn default_version() -> String {
    "0".into()
}
fn default_backbone() -> String {
    "small".into()
}
pub(crate) fn default_steps() -> usize {
    200
}
fn default_batch() -> usize {
    16
}
fn default_lr() -> f64 {
    1e-3
}
pub(crate) fn default_warmup() -> usize {
    20
}
pub(crate) fn default_wd() -> f32 {
    1e-4
}
pub(crate) fn default_w_cls() -> f32 {
    60.0
}
pub(crate) fn default_checkpoint() -> usize {
    50
}

/// Learning rate at `step`: linear warm-up, then cosine decay to 5%.
pub fn learning_rate(base: f64, warmup_steps: usize, steps: usize, step: usize) -> f64 {
    if step < warmup_steps {
        return base * (step + 1) as f64 / warmup_steps as f64;
    }
    let span = (steps.saturating_sub(warmup_steps)).max(1) as f64;
    let t = ((step - warmup_steps) as f64 / span).min(1.0);
    base * (0.05 + 0.95 * 0.5 * (1.0 + (std::f64::consts::PI * t).cos()))
}

/// Parameters are created lazily in burn 0.22: touch them all right after
/// seeding so that initialisation is deterministic.
pub struct TouchParams;
impl ModuleVisitor for TouchParams {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let _ = param.val();
    }
}

/// A seeded, fully initialised network.
pub fn init_model(device: &Device, seed: u64, backbone: BackboneKind) -> AirNet {
    device.seed(seed);
    let m = AirNet::new(backbone, device);
    m.visit(&mut TouchParams);
    m
}

/// A batch as tensors.
pub struct Batch {
    pub image: Tensor<4>,
    pub features: Tensor<2>,
    pub agent_type: Tensor<2>,
    pub anchor: Tensor<1, Int>,
    pub future: Tensor<3>,
    pub valid: Tensor<2>,
}

/// The tensors of `units` (one row each) on `device`.
pub fn batch(units: &[&Unit], raster: &air2_core::raster::RasterConfig, device: &Device) -> Batch {
    let n = units.len();
    let (h, w) = (raster.height as usize, raster.width as usize);
    let c = Columns::of(units.iter().map(|u| &u.rows[0]), 0);
    let anchor: Vec<i64> = units.iter().map(|u| u.anchors[0] as i64).collect();
    Batch {
        image: Tensor::from_data(TensorData::new(c.image, [n, 3, h, w]), device),
        features: Tensor::from_data(TensorData::new(c.features, [n, FEATURE_LEN]), device),
        agent_type: Tensor::from_data(TensorData::new(c.agent_type, [n, 3]), device),
        anchor: Tensor::from_data(TensorData::new(anchor, [n]), device),
        future: Tensor::from_data(TensorData::new(c.future, [n, FUTURE_STEPS, 2]), device),
        valid: Tensor::from_data(TensorData::new(c.valid, [n, FUTURE_STEPS]), device),
    }
}

/// The trajectory of each row's mode `index` [N] from [N, K, 80, 2].
pub fn pick_mode(trajectories: Tensor<4>, index: Tensor<1, Int>) -> Tensor<3> {
    let [n, _, t, d] = trajectories.dims();
    let idx = index.reshape([n, 1, 1, 1]).repeat(&[1, 1, t, d]);
    trajectories.gather(1, idx).reshape([n, t, d])
}

/// Masked squared error of `pred` [N, 80, 2] against `gt`, summed over steps,
/// halved, per row [N].
pub fn masked_sq_error(pred: Tensor<3>, gt: Tensor<3>, valid: Tensor<2>) -> Tensor<1> {
    let [n, t, _] = pred.dims();
    let per_step: Tensor<2> = (pred - gt).square().sum_dim(2).reshape([n, t]);
    (per_step * valid).sum_dim(1).reshape([n]) * 0.5
}

/// The AIR loss (docs/method.md §7.2): (total, classification, regression), batch means.
pub fn air_loss(out: &AirOutput, b: &Batch, w_cls: f32) -> (Tensor<1>, Tensor<1>, Tensor<1>) {
    let n = b.anchor.dims()[0];
    let cls = -log_softmax(out.logits.clone(), 1).gather(1, b.anchor.clone().reshape([n, 1])).mean();
    let reg = masked_sq_error(pick_mode(out.trajectories.clone(), b.anchor.clone()), b.future.clone(), b.valid.clone())
        .mean();
    (cls.clone() * w_cls + reg.clone(), cls, reg)
}

#[derive(Serialize, Deserialize)]
pub struct RunState {
    pub step: usize,
}

/// Trains (or resumes) a run; returns the exported model's path.
pub fn train_air(cfg: &TrainConfig, resume: bool) -> anyhow::Result<PathBuf> {
    let backbone = cfg.backbone_kind()?;
    let devices = Devices::new(crate::device::open_list(&cfg.device)?);
    let source = crate::data::open(&cfg.shards, &cfg.scenarios, UnitKind::Agent, cfg.shuffle_buffer)?;
    let out = &cfg.out;
    std::fs::create_dir_all(out.join("checkpoint"))?;
    std::fs::write(out.join("config.toml"), toml::to_string_pretty(cfg)?)?;
    let anchors: AnchorSet = serde_json::from_str(
        &std::fs::read_to_string(&cfg.anchors).with_context(|| format!("{}", cfg.anchors.display()))?,
    )?;
    let consts = Constants::new(&anchors);
    if let Source::Shards(set) = &source
        && set.kind() != ShardKind::Marginal
    {
        bail!("train-air needs marginal shards (`examples --kind marginal`), not {:?}", set.kind());
    }
    let raster = source.raster().clone();
    let source = Arc::new(source);
    let anchors_arc = Arc::new(anchors.clone());

    let model = init_model(devices.main(), cfg.seed, backbone);
    let optim = AdamWConfig::new().with_weight_decay(cfg.weight_decay).init();
    let (mut model, mut optim, start) = resume_from(out, model, optim, resume)?;
    let batches =
        source.clone().prefetch(start..cfg.steps, cfg.batch_size, cfg.seed ^ 0x5eed, cfg.prefetch, anchors_arc);
    let mut log = std::fs::OpenOptions::new().create(true).append(true).open(out.join("log.jsonl"))?;
    let bar = progress(cfg.steps as u64, "steps");
    bar.set_position(start as u64);
    let started = Instant::now();
    tracing::info!(device = %cfg.device, replicas = devices.len(), start, "training AIR");
    for step in start..cfg.steps {
        let t0 = Instant::now();
        let host = batches.next()?;
        let waited = t0.elapsed().as_secs_f64();
        debug_assert_eq!(host.step, step);
        let (grads, v) = crate::parallel::gradients(&model, &devices, &host.units, |m: &AirNet, units, device| {
            let b = batch(units, &raster, device);
            let out_t = m.forward(b.image.clone(), b.features.clone(), b.agent_type.clone(), &consts);
            let (loss, cls, reg) = air_loss(&out_t, &b, cfg.w_cls);
            vec![loss, cls, reg]
        });
        let lr = learning_rate(cfg.learning_rate, cfg.warmup_steps, cfg.steps, step);
        model = optim.step(lr, model, grads);
        let (l, c, r) = (v[0], v[1], v[2]);
        if !l.is_finite() {
            bail!("loss is {l} at step {step}");
        }
        writeln!(
            log,
            "{}",
            serde_json::json!({"step": step, "loss": l, "cls": c, "reg": r, "lr": lr, "seconds": t0.elapsed().as_secs_f64(), "data_wait_seconds": waited, "peak_rss_bytes": peak_rss_bytes()})
        )?;
        bar.inc(1);
        bar.set_message(format!("loss {l:.2} (cls {c:.3}, reg {r:.2})"));
        if (step + 1) % cfg.checkpoint_every == 0 || step + 1 == cfg.steps {
            checkpoint(&model, &optim, out, step + 1)?;
        }
    }
    drop(batches);
    bar.finish_and_clear();
    tracing::info!(steps = cfg.steps - start, seconds = started.elapsed().as_secs_f64(), "trained");
    crate::plot::loss_curves(&out.join("log.jsonl"), &out.join("loss.png"))?;
    let valid = model.valid();
    let path = out.join("air.onnx");
    export(cfg, &valid, &anchors, &raster, &path)?;
    // Every export is checked: ONNX Runtime must compute what burn does, on
    // the device it trained on.
    let units = crate::data::first_units(&source, 4, &anchors)?;
    let diff = verify_export(&valid, &anchors, &std::fs::read(&path)?, &units, &raster, &devices.inner[0])?;
    tracing::info!(max_abs_diff = diff, "burn vs ONNX Runtime on the first examples");
    if diff > 1e-4 {
        bail!("exported model differs from burn by {diff} (> 1e-4)");
    }
    Ok(path)
}

/// The most memory this process has held resident so far (Linux's VmHWM),
/// logged every step so a run's memory can be watched and compared.
pub fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let kb = status.lines().find_map(|l| l.strip_prefix("VmHWM:"))?.trim().trim_end_matches("kB").trim();
    kb.parse::<u64>().ok().map(|k| k * 1024)
}

/// A progress bar with rate and ETA, counting `unit`.
pub fn progress(len: u64, unit: &str) -> indicatif::ProgressBar {
    indicatif::ProgressBar::new(len).with_style(
        indicatif::ProgressStyle::with_template(&format!(
            "{{bar:40}} {{pos}}/{{len}} {unit}  {{per_sec}}  ETA {{eta}}  {{msg}}"
        ))
        .expect("a valid template"),
    )
}

/// With `resume` and a checkpoint in the run folder `out`, loads the model,
/// the optimizer state and the step to continue from; otherwise starts at 0.
pub fn resume_from<M: Module>(
    out: &Path,
    model: M,
    optim: ModuleOptimizer,
    resume: bool,
) -> anyhow::Result<(M, ModuleOptimizer, usize)> {
    let state_path = out.join("checkpoint/state.json");
    if !(resume && state_path.is_file()) {
        return Ok((model, optim, 0));
    }
    let state: RunState = serde_json::from_str(&std::fs::read_to_string(&state_path)?)?;
    let model = model
        .try_load_file(checkpoint_file(out, "model")?)
        .map_err(|e| anyhow::anyhow!("loading the checkpoint: {e:?}"))?;
    let optim = optim.load(checkpoint_file(out, "optim")?).map_err(|e| anyhow::anyhow!("optimizer state: {e:?}"))?;
    tracing::info!(step = state.step, "resumed");
    Ok((model, optim, state.step))
}

/// Saves a checkpoint so that a crash at any moment (a preempted pod) leaves
/// the last complete one: the files carry the step in their names, and
/// `state.json`, renamed into place last, says which step is complete. Older
/// steps' files are removed after.
pub fn checkpoint<M: Module>(model: &M, optim: &ModuleOptimizer, out: &Path, step: usize) -> anyhow::Result<()> {
    let dir = out.join("checkpoint");
    let previous =
        std::fs::read_to_string(dir.join("state.json")).ok().and_then(|s| serde_json::from_str::<RunState>(&s).ok());
    model
        .clone()
        .save_file(dir.join(format!("model-{step}.bpk")))
        .map_err(|e| anyhow::anyhow!("saving model: {e:?}"))?;
    optim.save(dir.join(format!("optim-{step}.bpk"))).map_err(|e| anyhow::anyhow!("saving optimizer: {e:?}"))?;
    let tmp = dir.join("state.json.tmp");
    std::fs::write(&tmp, serde_json::to_string(&RunState { step })?)?;
    std::fs::File::open(&tmp)?.sync_all()?;
    std::fs::rename(&tmp, dir.join("state.json"))?;
    for what in ["model", "optim"] {
        let old = match &previous {
            Some(p) if p.step != step => dir.join(format!("{what}-{}.bpk", p.step)),
            // Checkpoints from before step-numbered files.
            _ => dir.join(format!("{what}.bpk")),
        };
        let _ = std::fs::remove_file(old);
    }
    Ok(())
}

/// The `what` ("model" or "optim") file of the run folder's last complete
/// checkpoint (see `checkpoint`); runs saved before step-numbered files
/// have `model.bpk`.
pub fn checkpoint_file(run: &Path, what: &str) -> anyhow::Result<PathBuf> {
    let dir = run.join("checkpoint");
    let state: RunState = serde_json::from_str(
        &std::fs::read_to_string(dir.join("state.json")).with_context(|| format!("{}/state.json", dir.display()))?,
    )?;
    let numbered = dir.join(format!("{what}-{}.bpk", state.step));
    Ok(if numbered.is_file() { numbered } else { dir.join(format!("{what}.bpk")) })
}

/// Writes the inference model as ONNX with its contract metadata.
pub fn export(
    cfg: &TrainConfig,
    model: &AirNet,
    anchors: &AnchorSet,
    raster: &air2_core::raster::RasterConfig,
    path: &Path,
) -> anyhow::Result<()> {
    let mut meta = ModelMetadata::new(ModelKind::Air, &cfg.name, &cfg.version, raster.clone(), anchors.clone());
    meta.training = serde_json::json!({
        "config": cfg,
        "shards": cfg.shards.iter().map(|s| s.display().to_string()).collect::<Vec<_>>(),
        "scenarios": cfg.scenarios.iter().map(|s| s.display().to_string()).collect::<Vec<_>>(),
        "anchors_per_type": AgentType::PREDICTED.map(|t| anchors.get(t).map_or(0, |h| h.count())),
        "num_anchors": K,
    });
    meta.check()?;
    let bytes = model.to_onnx(
        &Constants::new(anchors),
        raster.height as usize,
        raster.width as usize,
        &[(METADATA_KEY, meta.to_json())],
    );
    std::fs::write(path, &bytes).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// The largest difference between burn's outputs on `device` and ONNX
/// Runtime's (real anchors' logits and all trajectories) on `units`.
pub fn verify_export(
    model: &AirNet,
    anchors: &AnchorSet,
    onnx: &[u8],
    units: &[Unit],
    raster: &air2_core::raster::RasterConfig,
    device: &Device,
) -> anyhow::Result<f32> {
    use ort::value::Tensor as OrtTensor;
    if units.is_empty() {
        return Ok(0.0);
    }
    let refs: Vec<&Unit> = units.iter().collect();
    let b = batch(&refs, raster, device);
    let consts = Constants::new(anchors);
    let out = model.forward(b.image.clone(), b.features.clone(), b.agent_type.clone(), &consts);
    let (burn_logits, burn_traj) = (crate::model::tensor_vec(out.logits), crate::model::tensor_vec(out.trajectories));
    let mut session = air2::runtime::session_from_memory(onnx, &air2::runtime::SessionOptions::default())?;
    let n = units.len();
    let (h, w) = (raster.height as usize, raster.width as usize);
    let err = |e: ort::Error| anyhow::anyhow!("ONNX Runtime: {e}");
    let outputs = session
        .run(ort::inputs![
            air2_core::contract::io::IMAGE => OrtTensor::from_array(([n, 3, h, w], crate::model::tensor_vec(b.image))).map_err(err)?,
            air2_core::contract::io::FEATURES => OrtTensor::from_array(([n, FEATURE_LEN], crate::model::tensor_vec(b.features))).map_err(err)?,
            air2_core::contract::io::AGENT_TYPE => OrtTensor::from_array(([n, 3], crate::model::tensor_vec(b.agent_type))).map_err(err)?,
        ])
        .map_err(err)?;
    let (_, ort_logits) = outputs[air2_core::contract::io::LOGITS].try_extract_tensor::<f32>().map_err(err)?;
    let (_, ort_traj) = outputs[air2_core::contract::io::TRAJECTORIES].try_extract_tensor::<f32>().map_err(err)?;
    let mut worst = 0f32;
    for (i, u) in units.iter().enumerate() {
        let count = anchors.get(AgentType::PREDICTED[u.rows[0].agent_type as usize]).map_or(0, |h| h.count());
        for k in 0..count {
            worst = worst.max((burn_logits[i * K + k] - ort_logits[i * K + k]).abs());
        }
    }
    for (a, b) in burn_traj.iter().zip(ort_traj) {
        worst = worst.max((a - b).abs());
    }
    Ok(worst)
}

/// Re-exports a run folder's checkpoint.
pub fn export_run(run: &Path, path: &Path) -> anyhow::Result<()> {
    let cfg: TrainConfig = toml::from_str(&std::fs::read_to_string(run.join("config.toml"))?)?;
    let anchors: AnchorSet = serde_json::from_str(&std::fs::read_to_string(&cfg.anchors)?)?;
    // Only the raster config is needed: no shard is opened for streaming.
    let raster = crate::data::raster_of(&cfg.shards)?;
    let device = Device::flex();
    let model = init_model(&device, cfg.seed, cfg.backbone_kind()?)
        .try_load_file(checkpoint_file(run, "model")?)
        .map_err(|e| anyhow::anyhow!("loading the checkpoint of {}: {e:?}", run.display()))?;
    export(&cfg, &model, &anchors, &raster, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t<const D: usize>(v: Vec<f32>, shape: [usize; D], d: &Device) -> Tensor<D> {
        Tensor::from_data(TensorData::new(v, shape), d)
    }

    /// The AIR loss by hand: invalid steps do not count, and a masked
    /// (padded) anchor takes no probability.
    #[test]
    fn air_loss_ignores_invalid_steps_and_masked_anchors() {
        let d = Device::flex();
        // One example; anchors 0 and 1 real, the rest masked.
        let mut logits = vec![air2_core::contract::io::MASKED; K];
        logits[0] = 1.0;
        logits[1] = 3.0;
        // Mode 1 is 2 m off in x at every step; the ground truth is valid
        // at steps 0..5 only.
        let traj: Vec<f32> =
            (0..K).flat_map(|m| (0..FUTURE_STEPS).flat_map(move |_| [if m == 1 { 2.0 } else { 0.0 }, 0.0])).collect();
        let out = AirOutput {
            logits: t(logits, [1, K], &d),
            trajectories: t(traj, [1, K, FUTURE_STEPS, 2], &d),
            shared: Tensor::zeros([1, 1], &d),
            pooled: Tensor::zeros([1, 1], &d),
        };
        let valid: Vec<f32> = (0..FUTURE_STEPS).map(|s| if s < 5 { 1.0 } else { 0.0 }).collect();
        let b = Batch {
            image: Tensor::zeros([1, 3, 1, 1], &d),
            features: Tensor::zeros([1, FEATURE_LEN], &d),
            agent_type: Tensor::zeros([1, 3], &d),
            anchor: Tensor::from_data(TensorData::new(vec![1i64], [1]), &d),
            future: Tensor::zeros([1, FUTURE_STEPS, 2], &d),
            valid: t(valid, [1, FUTURE_STEPS], &d),
        };
        let (total, cls, reg) = air_loss(&out, &b, 60.0);
        let want_cls = -(3.0f32.exp() / (1.0f32.exp() + 3.0f32.exp())).ln();
        let want_reg = 0.5 * 5.0 * 4.0;
        assert!((cls.into_scalar::<f32>() - want_cls).abs() < 1e-5);
        assert!((reg.into_scalar::<f32>() - want_reg).abs() < 1e-4);
        assert!((total.into_scalar::<f32>() - (60.0 * want_cls + want_reg)).abs() < 1e-3);
    }

    #[test]
    fn learning_rate_warms_up_then_decays() {
        assert!((learning_rate(1.0, 10, 110, 0) - 0.1).abs() < 1e-12);
        assert!((learning_rate(1.0, 10, 110, 9) - 1.0).abs() < 1e-12);
        assert!((learning_rate(1.0, 10, 110, 10) - 1.0).abs() < 1e-12);
        assert!((learning_rate(1.0, 10, 110, 60) - 0.525).abs() < 1e-9);
        assert!((learning_rate(1.0, 10, 110, 110) - 0.05).abs() < 1e-12);
    }
}

//! `air2-train eval`: every method of the quality issue on one TFRecord of
//! scenarios, through the code the server runs, scored with the official
//! joint metrics.
//!
//! The learnt methods go through `air2::service::pipeline::Pipeline`, the
//! server's own core (rasterization, batching, ONNX Runtime, decoding), in
//! process: a request per scenario with its WOMD bytes, as a client would
//! send it. Only the proto response is turned into the predictions JSON of
//! ../shared/womd/metrics, so anything that scores that format can check
//! these numbers. Methods:
//! - `const_velocity`: 6 joint modes from speed and yaw-rate variations;
//! - `marginal_product`: AIR's modes per agent (PredictMotion), the 6 pairs
//!   with the highest product of marginal confidences;
//! - `air2`: AIR² as the service runs it (the first AIR² model by file name);
//!   `air2_green` / `air2_rerasterized` when models of both modes are given;
//! - `ensemble`: every AIR² model of `air2`'s raster mode averaged, when
//!   there are several.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, bail};

use air2::contract::{ModelKind, RasterMode};
use air2::motion_metrics::{JointMode, MetricsConfig, MetricsReport, Predictions, ScenarioPrediction, score};
use air2::proto::air2::v1 as api;
use air2::runtime::SessionOptions;
use air2::scene::{FUTURE_STEPS, Limits, STEP_SECONDS, Scene, State};
use air2::service::Config;
use air2::service::codec::Encoded;
use air2::service::pipeline::Pipeline;
use air2::service::server::{ModelSource, ModelSources, load_pipeline};

/// Joint modes per scenario (what the challenge scores).
const MODES: usize = 6;

/// (speed factor, yaw rate rad/s, confidence) of the constant-velocity modes.
const CV_VARIANTS: [(f64, f64, f64); MODES] =
    [(1.0, 0.0, 0.4), (0.6, 0.0, 0.15), (1.25, 0.0, 0.15), (1.0, 0.2, 0.1), (1.0, -0.2, 0.1), (0.2, 0.0, 0.1)];

pub(crate) struct Case {
    pub id: String,
    record: Vec<u8>,
    pub scene: Scene,
    pub pair: [usize; 2],
}

/// Constant speed and yaw rate from the current state.
fn rollout(s: &State, speed_factor: f64, yaw_rate: f64) -> Vec<[f64; 2]> {
    let v = f64::from(s.speed()) * speed_factor;
    let mut h =
        if s.speed() > 0.5 { f64::from(s.velocity_y).atan2(f64::from(s.velocity_x)) } else { f64::from(s.heading) };
    let (mut x, mut y) = (s.x, s.y);
    (0..FUTURE_STEPS)
        .map(|_| {
            h += yaw_rate * STEP_SECONDS;
            x += v * h.cos() * STEP_SECONDS;
            y += v * h.sin() * STEP_SECONDS;
            [x, y]
        })
        .collect()
}

fn const_velocity(c: &Case) -> ScenarioPrediction {
    let now = c.pair.map(|a| c.scene.current_state(a));
    ScenarioPrediction {
        scenario_id: c.id.clone(),
        object_ids: c.pair.map(|a| c.scene.agents[a].id).to_vec(),
        modes: CV_VARIANTS
            .iter()
            .map(|&(f, w, p)| JointMode { confidence: p, trajectories: now.iter().map(|s| rollout(s, f, w)).collect() })
            .collect(),
    }
}

fn points(t: Option<&api::Trajectory>) -> Vec<[f64; 2]> {
    t.map(|t| t.points.iter().map(|p| [p.x, p.y]).collect()).unwrap_or_default()
}

fn scene_input(c: &Case) -> Option<api::SceneInput> {
    Some(api::SceneInput { scene: Some(api::scene_input::Scene::WomdScenario(c.record.clone())) })
}

async fn joint(p: &Pipeline, c: &Case) -> anyhow::Result<ScenarioPrediction> {
    let ids = c.pair.map(|a| c.scene.agents[a].id).to_vec();
    let req = api::PredictInteractionRequest {
        scene: scene_input(c),
        agent_ids: ids.clone(),
        options: Some(api::InteractionOptions { num_modes: MODES as u32, include_marginals: false }),
    };
    // The pipeline takes requests still encoded, as the gRPC front hands them over.
    let r = p.interaction(Encoded::from_message(&req), None).await.with_context(|| format!("scenario {}", c.id))?;
    Ok(ScenarioPrediction {
        scenario_id: c.id.clone(),
        object_ids: r.agent_ids,
        modes: r
            .modes
            .iter()
            .map(|m| JointMode {
                confidence: f64::from(m.confidence),
                trajectories: m.trajectories.iter().map(|t| points(Some(t))).collect(),
            })
            .collect(),
    })
}

async fn marginal_product(p: &Pipeline, c: &Case) -> anyhow::Result<ScenarioPrediction> {
    let ids = c.pair.map(|a| c.scene.agents[a].id).to_vec();
    let req = api::PredictMotionRequest { scene: scene_input(c), agent_ids: ids.clone(), max_modes: 0 };
    let r = p.motion(Encoded::from_message(&req), None).await.with_context(|| format!("scenario {}", c.id))?;
    let (a, b) = (&r.agents[0].modes, &r.agents[1].modes);
    let mut cells: Vec<(f32, usize, usize)> = a
        .iter()
        .enumerate()
        .flat_map(|(i, x)| b.iter().enumerate().map(move |(j, y)| (x.confidence * y.confidence, i, j)))
        .collect();
    cells.sort_by(|x, y| y.0.total_cmp(&x.0).then((x.1, x.2).cmp(&(y.1, y.2))));
    Ok(ScenarioPrediction {
        scenario_id: c.id.clone(),
        object_ids: ids,
        modes: cells
            .iter()
            .take(MODES)
            .map(|&(p, i, j)| JointMode {
                confidence: f64::from(p),
                trajectories: vec![points(a[i].trajectory.as_ref()), points(b[j].trajectory.as_ref())],
            })
            .collect(),
    })
}

#[derive(Clone, Copy)]
pub(crate) enum Kind {
    Joint,
    MarginalProduct,
}

/// Runs one method over every case, `concurrency` requests at a time.
pub(crate) async fn run_method(
    name: &str,
    pipeline: Arc<Pipeline>,
    cases: Arc<Vec<Case>>,
    kind: Kind,
    concurrency: usize,
) -> anyhow::Result<Predictions> {
    let bar = crate::train::progress(cases.len() as u64, "scenarios");
    bar.set_message(name.to_string());
    let sem = Arc::new(tokio::sync::Semaphore::new(concurrency));
    let mut tasks = Vec::with_capacity(cases.len());
    for i in 0..cases.len() {
        let (p, cs, sem, bar) = (pipeline.clone(), cases.clone(), sem.clone(), bar.clone());
        tasks.push(tokio::spawn(async move {
            let _permit = sem.acquire().await.expect("open");
            let r = match kind {
                Kind::Joint => joint(&p, &cs[i]).await,
                Kind::MarginalProduct => marginal_product(&p, &cs[i]).await,
            };
            bar.inc(1);
            r
        }));
    }
    let mut scenarios = Vec::with_capacity(tasks.len());
    for t in tasks {
        scenarios.push(t.await.context("an evaluation task failed")??);
    }
    bar.finish_and_clear();
    Ok(Predictions { scenarios })
}

/// The AIR model and the AIR² models of `dir`, by file name.
pub(crate) fn models(dir: &Path) -> anyhow::Result<(ModelSource, Vec<(ModelSource, RasterMode)>)> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "onnx"))
        .collect();
    files.sort();
    let (mut air, mut joint) = (Vec::new(), Vec::new());
    for f in files {
        let source = ModelSource::file(&f)?;
        let meta = air2::inference::read_metadata(&source.bytes, &SessionOptions::default())
            .with_context(|| format!("{}", f.display()))?;
        match meta.kind {
            ModelKind::Air => air.push(source),
            ModelKind::Air2 => joint.push((source, meta.raster_mode.unwrap_or(RasterMode::Green))),
        }
    }
    if air.len() != 1 {
        bail!("{}: expected exactly one AIR model (*.onnx), found {}", dir.display(), air.len());
    }
    if joint.is_empty() {
        bail!("{}: no AIR² model (*.onnx)", dir.display());
    }
    Ok((air.remove(0), joint))
}

fn table(reports: &BTreeMap<String, MetricsReport>, order: &[String]) -> String {
    let mut md = String::from(
        "| method | mAP | soft mAP | minADE (m) | minFDE (m) | miss rate | overlap rate |\n| --- | ---: | ---: | ---: | ---: | ---: | ---: |\n",
    );
    for name in order {
        let r = &reports[name];
        let a = &r.average_over_present_breakdowns;
        md += &format!(
            "| `{name}` | {:.4} | {:.4} | {:.3} | {:.3} | {:.4} | {:.4} |\n",
            r.map_averaged, a.soft_map, a.min_ade, a.min_fde, a.miss_rate, a.overlap_rate
        );
    }
    md
}

pub struct EvalArgs {
    pub models: PathBuf,
    pub scenarios: PathBuf,
    pub out: PathBuf,
    pub concurrency: usize,
}

/// Every scenario of `path` with a predictable `objects_of_interest` pair,
/// and how many had none.
pub(crate) fn load_cases(path: &Path) -> anyhow::Result<(Vec<Case>, usize)> {
    let mut cases = Vec::new();
    let mut skipped = 0usize;
    for (i, rec) in air2::tfrecord::RecordReader::open(path)?.enumerate() {
        let record = rec?;
        let scene = Scene::from_womd_bytes(&record, &Limits::default(), "scenario")
            .with_context(|| format!("{} record {i}", path.display()))?;
        match scene.resolve_pair(&scene.objects_of_interest, "objects_of_interest") {
            Ok(pair) => cases.push(Case { id: scene.scenario_id.clone(), record, scene, pair }),
            Err(e) => {
                skipped += 1;
                tracing::warn!(record = i, error = %e, "skipped: no predictable pair");
            }
        }
    }
    if cases.is_empty() {
        bail!("{}: no scenario with a predictable objects_of_interest pair", path.display());
    }
    Ok((cases, skipped))
}

/// A server config that queues every scene at once and sheds none.
pub(crate) fn eval_config(concurrency: usize, scenes: usize) -> Config {
    let mut cfg = Config::default();
    cfg.server.max_concurrent_requests = concurrency;
    cfg.server.max_queued_requests = scenes;
    cfg.server.max_queue_wait_ms = 0;
    cfg.server.queue_target_ms = 0;
    cfg
}

pub fn run(args: &EvalArgs) -> anyhow::Result<()> {
    let (air, joint_models) = models(&args.models)?;
    let (cases, skipped) = load_cases(&args.scenarios)?;
    tracing::info!(scenarios = cases.len(), skipped, "evaluating");
    let scenes: Vec<Scene> = cases.iter().map(|c| c.scene.clone()).collect();
    let cases = Arc::new(cases);
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;

    // The methods and the AIR² models each runs.
    let first_mode = joint_models[0].1;
    let mut methods: Vec<(String, Vec<ModelSource>)> = vec![("air2".into(), vec![joint_models[0].0.clone()])];
    for (mode, name) in [(RasterMode::Green, "air2_green"), (RasterMode::Rerasterized, "air2_rerasterized")] {
        let all_modes = joint_models.iter().any(|m| m.1 != first_mode);
        if let Some(m) = joint_models.iter().find(|m| m.1 == mode).filter(|_| all_modes) {
            methods.push((name.into(), vec![m.0.clone()]));
        }
    }
    let members: Vec<ModelSource> = joint_models.iter().filter(|m| m.1 == first_mode).map(|m| m.0.clone()).collect();
    if members.len() > 1 {
        methods.push(("ensemble".into(), members));
    }

    let cfg = eval_config(args.concurrency, cases.len());
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    let mut all: Vec<(String, Predictions)> =
        vec![("const_velocity".into(), Predictions { scenarios: cases.iter().map(const_velocity).collect() })];
    runtime.block_on(async {
        for (i, (name, air2_models)) in methods.iter().enumerate() {
            let sources = ModelSources { air: air.clone(), air2: air2_models.clone() };
            let pipeline = Arc::new(load_pipeline(&cfg, &sources)?);
            if i == 0 {
                let p = run_method(
                    "marginal_product",
                    pipeline.clone(),
                    cases.clone(),
                    Kind::MarginalProduct,
                    args.concurrency,
                )
                .await?;
                all.push(("marginal_product".into(), p));
            }
            let p = run_method(name, pipeline, cases.clone(), Kind::Joint, args.concurrency).await?;
            all.push((name.clone(), p));
        }
        anyhow::Ok(())
    })?;

    let config = MetricsConfig::default();
    let mut reports = BTreeMap::new();
    let mut order = Vec::new();
    for (name, predictions) in &all {
        let path = args.out.join(format!("{name}.predictions.json"));
        std::fs::write(&path, serde_json::to_string(predictions)?)
            .with_context(|| format!("writing {}", path.display()))?;
        let report = score(&scenes, predictions, &config).with_context(|| format!("scoring {name}"))?;
        tracing::info!(method = %name, map = report.map_averaged, "scored");
        reports.insert(name.clone(), report);
        order.push(name.clone());
    }
    let metrics: BTreeMap<&String, serde_json::Value> =
        reports.iter().map(|(k, v)| (k, serde_json::from_str(&v.to_json()).expect("valid JSON"))).collect();
    std::fs::write(args.out.join("metrics.json"), serde_json::to_string_pretty(&metrics)?)?;
    let md = format!(
        "Scenarios: {} of `{}` ({} skipped without a predictable pair). Models: `{}`.\n\n{}",
        cases.len(),
        args.scenarios.display(),
        skipped,
        args.models.display(),
        table(&reports, &order)
    );
    std::fs::write(args.out.join("metrics.md"), &md)?;
    print!("{md}");
    Ok(())
}

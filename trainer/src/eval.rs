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
//!
//! With `--png DIR`, the scenes where `air2` does worst against
//! `const_velocity` are also drawn (see [`worst_pictures`]).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, bail};

use air2::runtime::SessionOptions;
use air2::service::Config;
use air2::service::codec::Encoded;
use air2::service::pipeline::Pipeline;
use air2::service::server::{ModelSource, ModelSources, load_pipeline};
use air2_core::contract::{ModelKind, RasterMode};
use air2_core::proto::air2::v1 as api;
use air2_core::scene::{FUTURE_STEPS, Limits, STEP_SECONDS, Scene, State};
use air2_metrics::{
    JointMode, MetricValues, MetricsConfig, MetricsReport, Predictions, ScenarioPrediction, scene_displacements,
    score_by_scene,
};

/// Joint modes per scenario (what the challenge scores).
const MODES: usize = 6;

/// (speed factor, yaw rate rad/s, confidence) of the constant-velocity modes.
const CV_VARIANTS: [(f64, f64, f64); MODES] =
    [(1.0, 0.0, 0.4), (0.6, 0.0, 0.15), (1.25, 0.0, 0.15), (1.0, 0.2, 0.1), (1.0, -0.2, 0.1), (0.2, 0.0, 0.1)];

pub(crate) struct Case {
    pub id: String,
    /// Where it was read: file and record index.
    pub file: PathBuf,
    pub index: usize,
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
    Some(api::SceneInput { scene: Some(api::scene_input::Scene::WomdScenario(c.record.clone().into())) })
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
    Ok(ScenarioPrediction::from_interaction(&c.id, &r))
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

/// Runs one method over every case, `concurrency` requests at a time: one
/// result per case, in case order (a case the pipeline refuses is an error
/// of that case only; see [`settle`]).
pub(crate) async fn run_method(
    name: &str,
    pipeline: Arc<Pipeline>,
    cases: Arc<Vec<Case>>,
    kind: Kind,
    concurrency: usize,
) -> anyhow::Result<Vec<anyhow::Result<ScenarioPrediction>>> {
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
    let mut results = Vec::with_capacity(tasks.len());
    for t in tasks {
        results.push(t.await.context("an evaluation task failed")?);
    }
    bar.finish_and_clear();
    Ok(results)
}

/// A method's (or grid point's) name and its predictions.
pub(crate) type NamedPredictions = (String, Predictions);

/// Keeps the cases every run predicted: a case that any run failed on is
/// skipped (counted in `tally`, with the first error) and dropped from all
/// runs, so that every method is scored on the same scenes. Returns which
/// cases were kept and each run's predictions of them.
pub(crate) fn settle(
    cases: &[Case],
    runs: Vec<(String, Vec<anyhow::Result<ScenarioPrediction>>)>,
    tally: &mut SceneTally,
) -> anyhow::Result<(Vec<bool>, Vec<NamedPredictions>)> {
    let mut keep = vec![true; cases.len()];
    for (name, results) in &runs {
        for (i, r) in results.iter().enumerate() {
            if let (Err(e), true) = (r, keep[i]) {
                keep[i] = false;
                tally.unuse(&cases[i].scene);
                tally.skip(&cases[i].file, cases[i].index, &cases[i].id, format!("{name}: {e:#}"));
            }
        }
    }
    if !keep.iter().any(|&k| k) {
        bail!("no scenario could be predicted by every method ({})", tally.line());
    }
    let runs = runs
        .into_iter()
        .map(|(name, results)| {
            let scenarios =
                results.into_iter().zip(&keep).filter(|(_, k)| **k).map(|(r, _)| r.expect("kept")).collect();
            (name, Predictions { scenarios })
        })
        .collect();
    Ok((keep, runs))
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
        md += &format!("| `{name}` | {} |\n", cells(r.map_averaged, &r.average_over_present_breakdowns));
    }
    md
}

/// The six metric columns of both tables: mAP (given, since the headline one
/// is `mAP_averaged`), soft mAP, minADE, minFDE, miss and overlap rates.
fn cells(map: f64, a: &MetricValues) -> String {
    format!(
        "{map:.4} | {:.4} | {:.3} | {:.3} | {:.4} | {:.4}",
        a.soft_map, a.min_ade, a.min_fde, a.miss_rate, a.overlap_rate
    )
}

/// The same columns per object type (the mean over that type's horizons),
/// with how many pairs of the type were scored: one row per method and type
/// present.
fn type_table(reports: &BTreeMap<String, MetricsReport>, order: &[String], pairs: &BTreeMap<String, usize>) -> String {
    let mut md = String::from(
        "| type (pairs) | method | mAP | soft mAP | minADE (m) | minFDE (m) | miss rate | overlap rate |\n| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |\n",
    );
    for (t, n) in pairs {
        for name in order {
            let Some(a) = reports[name].per_type_average_over_horizons.get(t) else { continue };
            md += &format!(
                "| {} ({n}) | `{name}` | {} |\n",
                t.trim_start_matches("TYPE_").to_lowercase(),
                cells(a.map, a)
            );
        }
    }
    md
}

pub struct EvalArgs {
    pub models: PathBuf,
    pub scenarios: PathBuf,
    pub out: PathBuf,
    pub concurrency: usize,
    /// Where to draw the scenes AIR² does worst on against constant
    /// velocity ([`worst_pictures`]), and how many.
    pub png: Option<PathBuf>,
    pub worst: usize,
    /// Resamples of the bootstrap intervals ([`crate::bootstrap`]); 0: none.
    pub bootstrap: usize,
}

/// A scene a command could not use, and why.
#[derive(Clone, Debug, serde::Serialize)]
pub(crate) struct SkippedScene {
    pub file: String,
    /// Index of the record in the file.
    pub record: usize,
    /// Empty where the record does not decode far enough to say.
    pub scenario_id: String,
    pub reason: String,
}

/// What a command did with the scenes of its input: how many it used, which
/// it skipped and why (each one also logged as a warning: never a silent
/// drop), and how many physically impossible states of agents it does not
/// predict the used scenes held, which it read as invalid
/// (`Scene::implausible`; a predicted agent with one in its history is not
/// predicted, so its scene or example is skipped instead).
#[derive(Clone, Debug, Default, serde::Serialize)]
pub(crate) struct SceneTally {
    pub used: usize,
    pub skipped: usize,
    pub implausible_states_ignored: usize,
    pub skipped_scenes: Vec<SkippedScene>,
}

impl SceneTally {
    pub fn use_scene(&mut self, scene: &Scene) {
        self.used += 1;
        self.implausible_states_ignored += scene.implausible_count();
    }

    /// Takes back a `use_scene` (the scene is skipped after all).
    pub fn unuse(&mut self, scene: &Scene) {
        self.used -= 1;
        self.implausible_states_ignored -= scene.implausible_count();
    }

    pub fn skip(&mut self, file: &Path, record: usize, scenario_id: &str, reason: impl std::fmt::Display) {
        let reason = reason.to_string();
        tracing::warn!(file = %file.display(), record, scenario = %scenario_id, %reason, "scene skipped");
        self.skipped += 1;
        self.skipped_scenes.push(SkippedScene {
            file: file.display().to_string(),
            record,
            scenario_id: scenario_id.to_string(),
            reason,
        });
    }

    pub fn merge(&mut self, other: SceneTally) {
        self.used += other.used;
        self.skipped += other.skipped;
        self.implausible_states_ignored += other.implausible_states_ignored;
        self.skipped_scenes.extend(other.skipped_scenes);
    }

    /// The one line every command prints.
    pub fn line(&self) -> String {
        format!(
            "scenes: {} used, {} skipped, {} implausible states ignored",
            self.used, self.skipped, self.implausible_states_ignored
        )
    }

    /// The line, then one bullet per skipped scene (for markdown outputs).
    pub fn markdown(&self) -> String {
        let mut md = format!(
            "{}.
",
            self.line()
        );
        if !self.skipped_scenes.is_empty() {
            md.push('\n');
        }
        for s in &self.skipped_scenes {
            let id = if s.scenario_id.is_empty() { "?" } else { &s.scenario_id };
            md += &format!("- skipped `{id}` (record {} of `{}`): {}\n", s.record, s.file, s.reason.replace('\n', " "));
        }
        md
    }
}

/// Every record of `path` converted into a scene (`Scene::from_womd_bytes`,
/// as the server converts a request) and handed to `f` with its index and
/// bytes. A record that is not a valid scene is skipped into `tally`; a file
/// that cannot be read as TFRecord (framing, checksums) is an error.
pub(crate) fn read_scenes(
    path: &Path,
    tally: &mut SceneTally,
    mut f: impl FnMut(&mut SceneTally, usize, Vec<u8>, Scene) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    for (i, rec) in air2_core::tfrecord::RecordReader::open(path)?.enumerate() {
        let record = rec.with_context(|| format!("reading {}", path.display()))?;
        match Scene::from_womd_bytes(&record, &Limits::default(), "scenario") {
            Ok(scene) => f(tally, i, record, scene)?,
            Err(e) => {
                use prost::Message;
                let id = air2_core::proto::waymo::Scenario::decode(&record[..])
                    .ok()
                    .and_then(|s| s.scenario_id)
                    .unwrap_or_default();
                tally.skip(path, i, &id, format!("not a valid scene: {e}"));
            }
        }
    }
    Ok(())
}

/// Why the official metrics could not score a prediction of this pair, if
/// they could not (the checks `motion_metrics::score` makes of the scene).
fn unscoreable(scene: &Scene, pair: [usize; 2], config: &MetricsConfig) -> Option<String> {
    if scene.current_index != config.track_history_samples {
        return Some(format!(
            "the current step is {}, the metrics expect {}",
            scene.current_index, config.track_history_samples
        ));
    }
    pair.iter()
        .map(|&a| &scene.agents[a])
        .find(|a| a.states.len() != config.track_len())
        .map(|a| format!("agent {} has {} states, the metrics expect {}", a.id, a.states.len(), config.track_len()))
}

/// Every scenario of `path` whose pair (`Scene::interacting_pair`) can be
/// predicted and scored; the others are skipped into the tally. Fails only
/// on an unreadable file or when no scenario is left.
pub(crate) fn load_cases(path: &Path) -> anyhow::Result<(Vec<Case>, SceneTally)> {
    let mut cases: Vec<Case> = Vec::new();
    let mut tally = SceneTally::default();
    let config = MetricsConfig::default();
    let mut ids = std::collections::HashMap::new();
    read_scenes(path, &mut tally, |tally, i, record, scene| {
        let pair = match scene.interacting_pair() {
            Ok(pair) => pair,
            Err(e) => {
                tally.skip(path, i, &scene.scenario_id, format!("no predictable pair: {e}"));
                return Ok(());
            }
        };
        if let Some(why) = unscoreable(&scene, pair, &config) {
            tally.skip(path, i, &scene.scenario_id, format!("not scoreable: {why}"));
            return Ok(());
        }
        if let Some(first) = ids.insert(scene.scenario_id.clone(), i) {
            ids.insert(scene.scenario_id.clone(), first);
            tally.skip(path, i, &scene.scenario_id, format!("the scenario id of record {first} again"));
            return Ok(());
        }
        tally.use_scene(&scene);
        cases.push(Case { id: scene.scenario_id.clone(), file: path.to_path_buf(), index: i, record, scene, pair });
        Ok(())
    })?;
    if cases.is_empty() {
        bail!("{}: no scenario with a predictable, scoreable pair ({})", path.display(), tally.line());
    }
    Ok((cases, tally))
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

/// `eval --png DIR --worst N`: the N scenes where AIR² does worst against
/// constant velocity, ranked by the scene's joint minFDE of `air2` minus
/// that of `const_velocity`, each the number the metric averages for that
/// scene (`motion_metrics::scene_displacements`: per mode the mean of the
/// pair's final displacements, the best of the first 6 modes), at 8 s, or
/// for a scene whose logged future ends earlier (real tracks do; the metric
/// does not measure it at 8 s) at the longest horizon it reaches, named in
/// the table. Each is drawn with AIR²'s modes by `air2_metrics::picture`, as `air2
/// predict` draws them, into DIR/<rank>-<scenario_id>.png, and listed in
/// DIR/worst.md. A scene measurable at no horizon is not ranked.
fn worst_pictures(
    dir: &Path,
    worst: usize,
    kept: &[&Case],
    air2: &Predictions,
    cv: &Predictions,
    config: &MetricsConfig,
) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    // Per horizon (3, 5, 8 s) the scene's minFDE; which horizons are
    // measurable depends on the logged future only, so both methods have
    // the same ones.
    let min_fde = |c: &Case, p: &ScenarioPrediction| -> anyhow::Result<Vec<(f64, Option<f64>)>> {
        let d = scene_displacements(&c.scene, p, config).with_context(|| format!("scenario {}", c.id))?;
        Ok(d.iter().map(|h| (h.horizon_s, h.min_fde())).collect())
    };
    let mut rows = Vec::new();
    let (mut short, mut unmeasured) = (0, 0);
    for ((c, a), v) in kept.iter().zip(&air2.scenarios).zip(&cv.scenarios) {
        let both = min_fde(c, a)?.into_iter().zip(min_fde(c, v)?).rev();
        let longest = both.enumerate().find_map(|(i, ((h, fa), (_, fv)))| Some((i, h, fa?, fv?)));
        match longest {
            Some((i, h, fa, fv)) => {
                short += usize::from(i > 0);
                rows.push((fa - fv, h, fa, fv, *c, a));
            }
            None => unmeasured += 1,
        }
    }
    let ranked = rows.len();
    // Worst first; ties in scenario order (the sort is stable).
    rows.sort_by(|x, y| x.0.total_cmp(&y.0).reverse());
    rows.truncate(worst);
    let mut md = format!(
        "The {} scenes of `{}` where AIR² (`air2`) does worst against constant velocity, by the scene's joint \
         minFDE (best of the first {} modes, each mode's final displacement averaged over the pair, as the \
         metric) minus constant velocity's, at 8 s or, where the logged future ends earlier, at the longest \
         horizon it reaches. {ranked} scenes ranked ({short} at a shorter horizon), {unmeasured} with no \
         measurable horizon not ranked. Pictures: AIR²'s modes over the scene (see docs/predict.md).\n\n\
         | rank | scenario | record | horizon (s) | AIR² minFDE (m) | CV minFDE (m) | AIR² − CV (m) | picture |\n\
         | ---: | --- | ---: | ---: | ---: | ---: | ---: | --- |\n",
        rows.len(),
        kept.first().map_or_else(String::new, |c| c.file.display().to_string()),
        config.max_predictions,
    );
    let digits = rows.len().to_string().len();
    for (rank, (diff, horizon, fa, fv, c, p)) in rows.iter().enumerate() {
        let id: String = c.id.chars().map(|ch| if ch.is_ascii_alphanumeric() { ch } else { '_' }).collect();
        let name = format!("{:0digits$}-{id}.png", rank + 1);
        let picture = air2_metrics::picture::draw(&c.scene, p, &air2_metrics::picture::PictureConfig::default())
            .with_context(|| format!("drawing scenario {}", c.id))?;
        let path = dir.join(&name);
        std::fs::write(&path, picture.to_png()).with_context(|| format!("writing {}", path.display()))?;
        md += &format!(
            "| {} | `{}` | {} | {horizon} | {fa:.3} | {fv:.3} | {diff:+.3} | [{name}]({name}) |\n",
            rank + 1,
            c.id,
            c.index
        );
    }
    std::fs::write(dir.join("worst.md"), &md).with_context(|| format!("writing {}", dir.display()))?;
    println!("\nWorst against constant velocity: {} pictures and worst.md in {}", rows.len(), dir.display());
    Ok(())
}

pub fn run(args: &EvalArgs) -> anyhow::Result<()> {
    if args.png.is_some() && args.worst == 0 {
        bail!("--worst 0: draw at least one scene");
    }
    let (air, joint_models) = models(&args.models)?;
    let (cases, mut tally) = load_cases(&args.scenarios)?;
    tracing::info!(scenarios = cases.len(), skipped = tally.skipped, "evaluating");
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
    let mut runs: Vec<(String, Vec<anyhow::Result<ScenarioPrediction>>)> =
        vec![("const_velocity".into(), cases.iter().map(|c| Ok(const_velocity(c))).collect())];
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
                runs.push(("marginal_product".into(), p));
            }
            let p = run_method(name, pipeline, cases.clone(), Kind::Joint, args.concurrency).await?;
            runs.push((name.clone(), p));
        }
        anyhow::Ok(())
    })?;
    let (keep, all) = settle(&cases, runs, &mut tally)?;
    // The scored scenes, in the order of every method's predictions.
    let kept: Vec<&Case> = cases.iter().zip(&keep).filter(|(_, k)| **k).map(|(c, _)| c).collect();
    let scenes: Vec<Scene> = kept.iter().map(|c| c.scene.clone()).collect();

    let config = MetricsConfig::default();
    let mut reports = BTreeMap::new();
    let mut order = Vec::new();
    let mut parts = Vec::new();
    for (name, predictions) in &all {
        let path = args.out.join(format!("{name}.predictions.json"));
        std::fs::write(&path, serde_json::to_string(predictions)?)
            .with_context(|| format!("writing {}", path.display()))?;
        let (report, by_scene) =
            score_by_scene(&scenes, predictions, &config).with_context(|| format!("scoring {name}"))?;
        tracing::info!(method = %name, map = report.map_averaged, "scored");
        reports.insert(name.clone(), report);
        order.push(name.clone());
        parts.push((name.clone(), by_scene));
    }
    let intervals = crate::bootstrap::bootstrap(&parts, "air2", args.bootstrap, crate::bootstrap::SEED);
    let mut metrics: BTreeMap<String, serde_json::Value> =
        reports.iter().map(|(k, v)| (k.clone(), serde_json::from_str(&v.to_json()).expect("valid JSON"))).collect();
    // Beside the methods (a key no method has): what was used and skipped.
    metrics.insert("scenes".into(), serde_json::to_value(&tally)?);
    if let Some(b) = &intervals {
        metrics.insert("bootstrap".into(), serde_json::to_value(b)?);
    }
    std::fs::write(args.out.join("metrics.json"), serde_json::to_string_pretty(&metrics)?)?;
    // A pair counts for its rarest type, as the metric's breakdowns do.
    let mut pairs: BTreeMap<String, usize> = BTreeMap::new();
    for c in &kept {
        let t =
            air2_metrics::pair_object_type(c.pair.map(|a| c.scene.agents[a].agent_type)).expect("a pair has agents");
        *pairs.entry(format!("TYPE_{}", t.name().to_uppercase())).or_default() += 1;
    }
    let mut md = format!(
        "Scenarios: `{}`; {}\nModels: `{}`.\n\n{}\nPer object type (mean over the 3, 5 and 8 s breakdowns):\n\n{}",
        args.scenarios.display(),
        tally.markdown(),
        args.models.display(),
        table(&reports, &order),
        type_table(&reports, &order, &pairs)
    );
    if let Some(b) = &intervals {
        md += &format!("\n{}", crate::bootstrap::markdown(b));
    }
    std::fs::write(args.out.join("metrics.md"), &md)?;
    print!("{md}");
    if let Some(dir) = &args.png {
        let method = |name: &str| &all.iter().find(|(n, _)| n == name).expect("every run is scored").1;
        worst_pictures(dir, args.worst, &kept, method("air2"), method("const_velocity"), &config)?;
    }
    Ok(())
}

//! `air2-train`: the offline side of air2. It reads WOMD-format data with the
//! root library's reader and scene model, so training sees exactly what the
//! server sees. Training and export land with the trainer issue; today it
//! can inspect scenario files.

mod anchors_cmd;
mod bootstrap;
mod calibrate;
mod data;
mod device;
mod eval;
mod examples;
mod joint;
mod model;
mod parallel;
mod plot;
mod record_air;
mod score;
mod sensitivity;
mod simulate;
mod stats;
#[cfg(test)]
mod testkit;
mod train;
#[cfg(all(test, feature = "vulkan"))]
mod vulkan_tests;

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::{Parser, Subcommand};

use air2_core::scene::{Limits, Scene};

#[derive(Parser)]
#[command(name = "air2-train", version, about = "Offline tools for the air2 models")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

/// The models and scenes of `eval`, `calibrate` and `sensitivity`.
#[derive(clap::Args)]
struct ModelsOnScenes {
    /// Folder with one AIR model and one or more AIR² models (*.onnx).
    #[arg(long)]
    models: PathBuf,
    /// TFRecord of WOMD `Scenario`s (each one's objects_of_interest pair).
    #[arg(long)]
    scenarios: PathBuf,
}

#[derive(Subcommand)]
enum Command {
    /// Print one JSON line per scenario of a TFRecord file: its id, counts,
    /// pair and tracks to predict, or why it is not a valid scene; then a
    /// line with the scenes used and skipped.
    Inspect {
        #[arg(long)]
        scenarios: PathBuf,
    },
    /// Generate interactive scenarios in the WOMD TFRecord format.
    Simulate(SimulateArgs),
    /// Rasterize training examples from WOMD-format files into a shard.
    Examples {
        /// TFRecord files of WOMD `Scenario`s.
        #[arg(long, num_args = 1.., required = true)]
        scenarios: Vec<PathBuf>,
        /// Output shard folder.
        #[arg(long)]
        out: PathBuf,
        /// marginal (tracks_to_predict, base raster), interaction-green
        /// (objects_of_interest, partner drawn green) or
        /// interaction-rerasterized (partner's top-1 AIR prediction drawn).
        #[arg(long, value_enum, default_value = "marginal")]
        kind: ExampleKind,
        /// The AIR model (ONNX) that predicts the partners of
        /// interaction-rerasterized examples.
        #[arg(long)]
        air: Option<PathBuf>,
    },
    /// Train the AIR (marginal) network; writes RUN/air.onnx at the end.
    TrainAir {
        /// TOML config (see docs/training.md); saved into the run folder.
        #[arg(long)]
        config: PathBuf,
        /// Continue from the run folder's checkpoint.
        #[arg(long)]
        resume: bool,
        /// Overrides the config's `device`: `flex`, `vulkan:0`, `vulkan:cpu`,
        /// or several comma-separated (data parallel).
        #[arg(long)]
        device: Option<String>,
    },
    /// Train AIR² (joint head) from an AIR run; writes RUN/air2.onnx.
    TrainAir2 {
        #[arg(long)]
        config: PathBuf,
        #[arg(long)]
        resume: bool,
        /// Overrides the config's `device` (as for train-air).
        #[arg(long)]
        device: Option<String>,
    },
    /// Export a run folder's checkpoint as ONNX.
    Export {
        #[arg(long)]
        run: PathBuf,
        #[arg(long)]
        out: PathBuf,
    },
    /// Fit the anchors (masked K-Means per type) on marginal shards.
    Anchors {
        /// Marginal shard folders (from `examples`).
        #[arg(long, num_args = 1.., required = true)]
        shards: Vec<PathBuf>,
        /// Output JSON (an `AnchorSet`, as in model metadata).
        #[arg(long)]
        out: PathBuf,
        /// Also write vehicle.png, pedestrian.png and cyclist.png here.
        #[arg(long)]
        png: Option<PathBuf>,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// What the anchors are offsets from: `last-velocity` (the agent's
        /// constant-velocity extrapolation) or `origin` (the paper's).
        #[arg(long, value_enum, default_value_t = BaseArg::LastVelocity)]
        base: BaseArg,
    },
    /// Evaluate the baselines and the models of a folder on a TFRecord of
    /// scenarios (each one's objects_of_interest pair) through the serving
    /// pipeline; writes OUT/<method>.predictions.json, metrics.json and
    /// metrics.md.
    Eval {
        #[command(flatten)]
        input: ModelsOnScenes,
        #[arg(long)]
        out: PathBuf,
        /// Requests in flight at once (default: 2 per core).
        #[arg(long)]
        concurrency: Option<usize>,
        /// Also draw the scenes where AIR² does worst against constant
        /// velocity (by the scene's minFDE at 8 s, AIR²'s minus CV's) as
        /// DIR/<rank>-<scenario_id>.png, with a table in DIR/worst.md.
        #[arg(long, value_name = "DIR")]
        png: Option<PathBuf>,
        /// How many scenes --png draws.
        #[arg(long, default_value_t = 8, requires = "png")]
        worst: usize,
        /// Resamples of the scored scenes (with replacement) for the
        /// bootstrap intervals of each method's mAP and overlap rate and of
        /// AIR²'s difference from each other method; 0 leaves them out.
        #[arg(long, default_value_t = 1000)]
        bootstrap: usize,
    },
    /// Fit an AIR² model's joint decoding (softmax temperature, collision
    /// penalty) on validation scenes by mAP, through the server's pipeline;
    /// writes a copy of the model carrying the best, and prints the grid.
    /// The first AIR² model of --models by file name is calibrated; the
    /// scenarios are validation scenes, never the test scenes.
    Calibrate {
        #[command(flatten)]
        input: ModelsOnScenes,
        /// The calibrated AIR² model to write (.onnx).
        #[arg(long)]
        out: PathBuf,
        #[arg(long, value_delimiter = ',', default_value = "0.5,0.75,1,1.5,2,3,5")]
        temperatures: Vec<f32>,
        #[arg(long, value_delimiter = ',', default_value = "1,0.5,0.2,0.05,0")]
        penalties: Vec<f32>,
        /// Version of the written model (default: the input's).
        #[arg(long)]
        version: Option<String>,
        /// Requests in flight at once (default: 2 per core).
        #[arg(long)]
        concurrency: Option<usize>,
    },
    /// The metric-loss sensitivity analysis (docs/method.md §7.5): blend an AIR²
    /// model's confidences, then its trajectories, towards the ground truth
    /// on validation scenes and print the loss weights w_cls / w_reg that
    /// the mAP gains suggest.
    Sensitivity {
        #[command(flatten)]
        input: ModelsOnScenes,
        /// How far each blend moves towards the ground truth.
        #[arg(long, default_value_t = 0.1)]
        alpha: f64,
        /// Also write the numbers as JSON here.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Record in a re-rasterized AIR² model which AIR model drew its
    /// training images (its name, version and the sha256 of its file), for a
    /// model exported before train-air2 recorded it; writes a copy with the
    /// record and --version, graph and weights unchanged. The server serves
    /// a re-rasterized AIR² only with the AIR model it records.
    RecordAir {
        /// The re-rasterized AIR² model (.onnx).
        #[arg(long)]
        air2: PathBuf,
        /// The AIR model (.onnx) whose predictions drew its training images
        /// (the `--air` of `examples --kind interaction-rerasterized`).
        #[arg(long)]
        air: PathBuf,
        /// Version of the written model (bump it: the file changes).
        #[arg(long)]
        version: String,
        /// The model to write (.onnx; may be --air2 itself).
        #[arg(long)]
        out: PathBuf,
    },
    /// Describe the predicted pairs of scenario files side by side (speed,
    /// acceleration, yaw rate, manoeuvres, 8 s displacement, agents and map
    /// points per scene and in the view, agents off the drawn map, the
    /// dependence of the pair's outcomes): a markdown table on stdout.
    Stats {
        /// TFRecord files of WOMD `Scenario`s (repeat the flag, one column each).
        #[arg(long, num_args = 1.., required = true)]
        scenarios: Vec<PathBuf>,
        /// Also write the numbers as JSON here.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Score joint predictions with the official WOMD interaction metrics
    /// (minADE, minFDE, miss rate, overlap rate, mAP per type and horizon);
    /// prints the metrics JSON.
    Score {
        /// TFRecord of the WOMD `Scenario`s that were predicted.
        #[arg(long)]
        scenarios: PathBuf,
        /// Predictions JSON (one pair per scenario, joint modes, world frame).
        #[arg(long)]
        predictions: PathBuf,
        /// Write the metrics JSON here instead of stdout.
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum ExampleKind {
    Marginal,
    InteractionGreen,
    InteractionRerasterized,
}

#[derive(Clone, Copy, clap::ValueEnum)]
enum BaseArg {
    Origin,
    LastVelocity,
}

#[derive(clap::Args)]
struct SimulateArgs {
    /// How many scenarios.
    #[arg(long)]
    scenarios: u64,
    /// Scenario i of a run depends only on (seed, i).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output TFRecord file.
    #[arg(long)]
    out: PathBuf,
    /// Also write one JSON line per scenario (template, pair, outcome) here.
    #[arg(long)]
    summary: Option<PathBuf>,
    /// Print outcome frequencies per template and the joint-vs-product gap.
    #[arg(long)]
    stats: bool,
    /// Write a top-down PNG of the first scenario of each template here.
    #[arg(long)]
    png: Option<PathBuf>,
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info,ort=warn".into()),
        )
        .init();
    match Cli::parse().command {
        Command::Inspect { scenarios } => stats::inspect(&scenarios),
        Command::Simulate(args) => simulate(&args),
        Command::TrainAir { config, resume, device } => {
            let mut cfg: train::TrainConfig = toml::from_str(
                &std::fs::read_to_string(&config).with_context(|| format!("reading {}", config.display()))?,
            )
            .with_context(|| format!("{}", config.display()))?;
            cfg.device = device.unwrap_or(cfg.device);
            let model = train::train_air(&cfg, resume)?;
            println!("{}", model.display());
            Ok(())
        }
        Command::TrainAir2 { config, resume, device } => {
            let mut cfg: joint::Air2Config = toml::from_str(
                &std::fs::read_to_string(&config).with_context(|| format!("reading {}", config.display()))?,
            )
            .with_context(|| format!("{}", config.display()))?;
            cfg.device = device.unwrap_or(cfg.device);
            let model = joint::train_air2(&cfg, resume)?;
            println!("{}", model.display());
            Ok(())
        }
        Command::Export { run, out } => train::export_run(&run, &out),
        Command::Eval { input: ModelsOnScenes { models, scenarios }, out, concurrency, png, worst, bootstrap } => {
            eval::run(&eval::EvalArgs {
                models,
                scenarios,
                out,
                concurrency: concurrency.unwrap_or(2 * air2::service::Config::cores()),
                png,
                worst,
                bootstrap,
            })
        }
        Command::Calibrate {
            input: ModelsOnScenes { models, scenarios },
            out,
            temperatures,
            penalties,
            version,
            concurrency,
        } => calibrate::run(&calibrate::CalibrateArgs {
            models,
            scenarios,
            out,
            temperatures,
            penalties,
            version,
            concurrency: concurrency.unwrap_or(2 * air2::service::Config::cores()),
        }),
        Command::Sensitivity { input: ModelsOnScenes { models, scenarios }, alpha, out } => {
            sensitivity::run(&sensitivity::SensitivityArgs { models, scenarios, alpha, out })
        }
        Command::RecordAir { air2, air, version, out } => {
            record_air::run(&record_air::RecordAirArgs { air2, air, version, out })
        }
        Command::Stats { scenarios, json } => stats::run(&scenarios, json.as_deref()),
        Command::Score { scenarios, predictions, out } => score::run(&scenarios, &predictions, out.as_deref()),
        Command::Anchors { shards, out, png, seed, base } => {
            let base = match base {
                BaseArg::Origin => air2_core::anchors::AnchorBase::Origin,
                BaseArg::LastVelocity => air2_core::anchors::AnchorBase::LastVelocity,
            };
            let (set, sizes) = anchors_cmd::fit(&shards, seed, base)?;
            std::fs::write(&out, serde_json::to_string(&set)?).with_context(|| format!("writing {}", out.display()))?;
            for (t, s) in &sizes {
                println!("{}: {} anchors, cluster sizes {:?}", t.name(), s.len(), s);
            }
            if let Some(dir) = png {
                std::fs::create_dir_all(&dir)?;
                for t in air2_core::scene::AgentType::PREDICTED {
                    anchors_cmd::picture(set.get(t).unwrap(), &dir.join(format!("{}.png", t.name())))?;
                }
            }
            Ok(())
        }
        Command::Examples { scenarios, out, kind, air } => {
            let kind = match kind {
                ExampleKind::Marginal => examples::ShardKind::Marginal,
                ExampleKind::InteractionGreen => examples::ShardKind::InteractionGreen,
                ExampleKind::InteractionRerasterized => examples::ShardKind::InteractionRerasterized,
            };
            let air = match air {
                Some(p) => Some(std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?),
                None => None,
            };
            let started = Instant::now();
            let (meta, tally) = examples::write_shard(
                &scenarios,
                &out,
                kind,
                air2_core::raster::RasterConfig::default(),
                air.as_deref(),
            )?;
            println!("{}", tally.line());
            tracing::info!(
                rows = meta.rows,
                vehicle = meta.rows_per_type[0],
                pedestrian = meta.rows_per_type[1],
                cyclist = meta.rows_per_type[2],
                dropped_corrupt = meta.dropped_corrupt,
                seconds = started.elapsed().as_secs_f64(),
                out = %out.display(),
                "examples written"
            );
            Ok(())
        }
    }
}

fn simulate(args: &SimulateArgs) -> anyhow::Result<()> {
    let mut writer = air2_core::tfrecord::RecordWriter::create(&args.out)
        .with_context(|| format!("creating {}", args.out.display()))?;
    let mut summary_file = match &args.summary {
        Some(p) => Some(std::io::BufWriter::new(
            std::fs::File::create(p).with_context(|| format!("creating {}", p.display()))?,
        )),
        None => None,
    };
    let bar = train::progress(args.scenarios, "scenarios");
    let started = Instant::now();
    let mut summaries = Vec::with_capacity(args.scenarios as usize);
    let mut tally = eval::SceneTally::default();
    for i in 0..args.scenarios {
        let (scenario, summary) = simulate::generate(args.seed, i);
        stats::check_generated(&args.out, i as usize, &scenario, &mut tally);
        writer.write_scenario(&scenario)?;
        if let Some(dir) = &args.png
            && !summaries.iter().any(|s: &simulate::Summary| s.template == summary.template)
        {
            std::fs::create_dir_all(dir)?;
            let scene = Scene::from_womd(&scenario, &Limits::default(), "scenario")?;
            let pair = [scene.agent_index(i64::from(summary.a_id)), scene.agent_index(i64::from(summary.b_id))];
            if let [Some(a), Some(b)] = pair {
                let name = serde_json::to_value(summary.template)?.as_str().unwrap_or("template").to_string();
                simulate::picture::draw(&scene, [a, b]).save_png(dir.join(format!("{name}.png")))?;
            }
        }
        if let Some(f) = summary_file.as_mut() {
            use std::io::Write;
            writeln!(f, "{}", serde_json::to_string(&summary)?)?;
        }
        summaries.push(summary);
        bar.inc(1);
    }
    writer.into_inner()?;
    bar.finish_and_clear();
    let secs = started.elapsed().as_secs_f64();
    tracing::info!(
        scenarios = args.scenarios,
        seconds = secs,
        per_second = args.scenarios as f64 / secs,
        out = %args.out.display(),
        "simulated"
    );
    // What a reader (eval, stats) will use of what was written.
    if args.stats {
        let mut out = stats(&summaries);
        out["scenes"] = serde_json::to_value(&tally)?;
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        println!("{} (of {} written)", tally.line(), args.scenarios);
    }
    Ok(())
}

/// Outcome frequencies per template: how often each agent waited, and the
/// joint outcomes next to what independent marginals would give.
fn stats(summaries: &[simulate::Summary]) -> serde_json::Value {
    let mut by: BTreeMap<String, Vec<&simulate::Summary>> = BTreeMap::new();
    for s in summaries {
        by.entry(serde_json::to_value(s.template).unwrap().as_str().unwrap().to_string()).or_default().push(s);
        by.entry("all".into()).or_default().push(s);
        // The templates where the pair resolves a conflict (not following,
        // not independent).
        if !matches!(s.template, simulate::Template::Following | simulate::Template::Independent) {
            by.entry("all_conflicts".into()).or_default().push(s);
        }
    }
    let mut out = serde_json::Map::new();
    for (name, v) in by {
        let n = v.len() as f64;
        let frac = |f: &dyn Fn(&simulate::Summary) -> bool| v.iter().filter(|s| f(s)).count() as f64 / n;
        let (a_go, b_go) = (frac(&|s| !s.a_waited), frac(&|s| !s.b_waited));
        let both_go = frac(&|s| !s.a_waited && !s.b_waited);
        let both_wait = frac(&|s| s.a_waited && s.b_waited);
        out.insert(
            name,
            serde_json::json!({
                "scenarios": v.len(),
                "p_a_goes": a_go,
                "p_b_goes": b_go,
                "p_both_go": both_go,
                "p_both_go_if_independent": a_go * b_go,
                "p_both_wait": both_wait,
                "p_both_wait_if_independent": (1.0 - a_go) * (1.0 - b_go),
                "p_a_first": frac(&|s| s.first == Some("A")),
                "p_b_first": frac(&|s| s.first == Some("B")),
                "p_hesitated": frac(&|s| s.hesitated),
                "p_sdc_in_pair": frac(&|s| s.sdc_in_pair),
                "pair_classes": {
                    "VV": frac(&|s| s.pair_class == "VV"),
                    "PED": frac(&|s| s.pair_class == "PED"),
                    "CYC": frac(&|s| s.pair_class == "CYC"),
                },
                "mean_attempts": v.iter().map(|s| s.attempts as f64).sum::<f64>() / n,
            }),
        );
    }
    serde_json::Value::Object(out)
}

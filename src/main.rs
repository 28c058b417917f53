//! The `air2` binary: `serve` runs the gRPC service (the default command of
//! the container), `health` checks a running one (the container's
//! HEALTHCHECK), `loadtest` replays recorded scenarios against a running
//! server (see `air2_loadtest`), `render` draws the network's input images
//! of a recorded scenario, for people to check the rasterizer's conventions,
//! and `predict` asks a running server for one scene's joint modes and draws
//! them (see `air2_metrics::picture`) with a table of the numbers.

use std::path::PathBuf;

use anyhow::{Context, bail};
use clap::{Parser, Subcommand, ValueEnum};

use air2::service::config::LoggingConfig;
use air2::service::telemetry::init_logging;
use air2::service::{Config, ModelSources, check_health};
use air2_core::raster::{RasterConfig, Rasterizer};
use air2_core::scene::{Limits, Scene};
use air2_core::tfrecord::RecordReader;

#[derive(Parser)]
#[command(name = "air2", version, about = "AIR² joint motion prediction")]
struct Cli {
    /// Default: `serve` with the configuration's defaults.
    #[command(subcommand)]
    command: Option<Command>,
}

#[derive(Subcommand)]
enum Command {
    /// Run the gRPC service (air2.v1.PredictionService, health, reflection)
    /// and its Prometheus metrics endpoint.
    Serve(ServeArgs),
    /// Check a running server's grpc.health.v1: exits 0 only if SERVING.
    Health(HealthArgs),
    /// Write the network input images of agents of a WOMD scenario as PNG.
    Render(RenderArgs),
    /// Replay the objects_of_interest pairs of WOMD scenarios against a
    /// running server; report throughput, latency percentiles and errors.
    Loadtest(LoadtestArgs),
    /// Ask a running server for the joint modes of one recorded scene; write
    /// them as a PNG over the scene and print them as a table, with minADE
    /// and minFDE against the logged future.
    Predict(PredictArgs),
}

#[derive(clap::Args)]
struct ServeArgs {
    /// Configuration file (TOML); see docs/service.md#configuration for every key. Environment
    /// variables `AIR2__SECTION__KEY` override it.
    #[arg(long)]
    config: Option<PathBuf>,
    /// gRPC listen address (overrides server.addr).
    #[arg(long)]
    addr: Option<std::net::SocketAddr>,
    /// Metrics listen address (overrides server.metrics_addr).
    #[arg(long)]
    metrics_addr: Option<std::net::SocketAddr>,
}

#[derive(clap::Args)]
struct HealthArgs {
    /// Server address, HOST:PORT.
    #[arg(long, default_value = "127.0.0.1:50051")]
    addr: String,
    /// Service to check; empty = the whole server.
    #[arg(long, default_value = "")]
    service: String,
    /// Give up after this many seconds.
    #[arg(long, default_value_t = 3.0)]
    timeout: f64,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Mode {
    /// AIR's input: the agent green, everyone else yellow.
    Base,
    /// AIR²'s "green" input: the agent and its partner green.
    Green,
    /// AIR²'s re-rasterized input: the base image plus the partner's future.
    Rerasterized,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum OverlayFrom {
    /// The partner's constant-velocity extrapolation (a stand-in until a
    /// marginal model is given).
    ConstantVelocity,
    /// The partner's recorded future (must be valid at every step).
    GroundTruth,
}

#[derive(clap::Args)]
struct RenderArgs {
    /// TFRecord file of WOMD `Scenario`s (plain or GZIP).
    #[arg(long)]
    scenario: PathBuf,
    /// Record index in the file.
    #[arg(long, default_value_t = 0)]
    index: usize,
    /// Agent ids, comma-separated; default: the scenario's objects_of_interest.
    #[arg(long, value_delimiter = ',')]
    agents: Vec<i64>,
    #[arg(long, value_enum, default_value = "base")]
    mode: Mode,
    /// Where the partner's future comes from in rerasterized mode (ignored
    /// when --air is given).
    #[arg(long, value_enum, default_value = "constant-velocity")]
    overlay_from: OverlayFrom,
    /// An exported AIR model: in rerasterized mode the partner's future is
    /// its top-1 prediction, as AIR² sees it.
    #[arg(long)]
    air: Option<PathBuf>,
    /// Output directory (created if missing).
    #[arg(long, default_value = "out")]
    out: PathBuf,
}

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum)]
enum LoadMethod {
    /// PredictInteraction for the pair.
    Interaction,
    /// PredictMotion for the same two agents.
    Motion,
}

#[derive(clap::Args)]
struct LoadtestArgs {
    /// The server, HOST:PORT.
    #[arg(long)]
    addr: String,
    /// TFRecord file of WOMD `Scenario`s (plain or GZIP), replayed round-robin.
    #[arg(long)]
    scenarios: PathBuf,
    /// Closed loop: this many workers, each with one request in flight
    /// [default: 1].
    #[arg(long, conflicts_with = "rate")]
    concurrency: Option<usize>,
    /// Open loop: start this many requests per second, answered or not;
    /// latency counts from each request's scheduled start.
    #[arg(long)]
    rate: Option<f64>,
    /// Seconds to keep starting requests [default: 10].
    #[arg(long, conflicts_with = "requests")]
    duration: Option<f64>,
    /// Send exactly this many requests instead of running for a duration.
    #[arg(long)]
    requests: Option<u64>,
    /// Send each scene as its serialized WOMD Scenario instead of the native
    /// snapshot.
    #[arg(long)]
    womd: bool,
    /// Print one JSON object (fields: see `air2_loadtest::Report`).
    #[arg(long)]
    json: bool,
    /// Modes asked for (num_modes / max_modes); 0 = the server's default.
    #[arg(long, default_value_t = 0)]
    num_modes: u32,
    /// The two track ids every request names [default: each scenario's
    /// objects_of_interest, else the first two of its tracks_to_predict].
    #[arg(long, value_delimiter = ',', num_args = 2)]
    agents: Vec<i64>,
    /// Per-request deadline in milliseconds; late requests are cancelled and
    /// counted as DEADLINE_EXCEEDED.
    #[arg(long)]
    timeout_ms: Option<u64>,
    /// Which RPC to load.
    #[arg(long, value_enum, default_value = "interaction")]
    method: LoadMethod,
    /// When the duration ends, send one request at a time until one succeeds
    /// and report how long recovery took.
    #[arg(long, conflicts_with = "requests")]
    recovery_probe: bool,
    /// Also report each second of the run (requests answered in it, errors
    /// by code, latency p50/p99/max): the JSON's `timeline`, or a table.
    #[arg(long)]
    timeline: bool,
}

#[derive(clap::Args)]
struct PredictArgs {
    /// The server, HOST:PORT or http://HOST:PORT.
    #[arg(long, default_value = "127.0.0.1:50051")]
    addr: String,
    /// TFRecord file of WOMD `Scenario`s (plain or GZIP).
    #[arg(long)]
    scenario: PathBuf,
    /// Record index in the file [default: 0].
    #[arg(long, conflicts_with = "scenario_id")]
    index: Option<usize>,
    /// Pick the record by its scenario id instead of its index.
    #[arg(long)]
    scenario_id: Option<String>,
    /// The pair's agent ids, comma-separated; default: the scenario's
    /// objects_of_interest, or where it names none the first two of its
    /// tracks_to_predict (as `air2-train eval` picks them).
    #[arg(long, value_delimiter = ',')]
    agents: Vec<i64>,
    /// Send the scene as its serialized WOMD Scenario instead of the native
    /// snapshot.
    #[arg(long)]
    womd: bool,
    /// Joint modes asked for, 1..64; 0 = the server's default (6). At most 9
    /// are drawn; the table lists all.
    #[arg(long, default_value_t = 0)]
    num_modes: u32,
    /// The picture to write (PNG).
    #[arg(long)]
    out: PathBuf,
    /// Seconds to wait for the answer.
    #[arg(long, default_value_t = 30.0)]
    timeout: f64,
}

fn main() -> anyhow::Result<()> {
    // Before any thread starts: a request's buffers are reused, not faulted
    // in again (air2_core::memory says why).
    air2_core::memory::retain_freed_memory();
    let command =
        Cli::parse().command.unwrap_or(Command::Serve(ServeArgs { config: None, addr: None, metrics_addr: None }));
    match command {
        Command::Serve(args) => serve(args),
        Command::Health(args) => health(args),
        Command::Loadtest(args) => {
            init_logging(&LoggingConfig::default());
            loadtest(args)
        }
        Command::Render(args) => {
            init_logging(&LoggingConfig::default());
            render(args)
        }
        Command::Predict(args) => predict(args),
    }
}

fn serve(args: ServeArgs) -> anyhow::Result<()> {
    let mut cfg = Config::load(args.config.as_deref())?;
    if let Some(a) = args.addr {
        cfg.server.addr = a;
    }
    if let Some(a) = args.metrics_addr {
        cfg.server.metrics_addr = a;
    }
    // The flags override validated values: check them again.
    cfg.validate()?;
    init_logging(&cfg.logging);
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    runtime.block_on(async {
        let sources = ModelSources::from_config(&cfg)?;
        let (grpc, metrics) = air2::service::server::bind(&cfg).await?;
        tracing::info!(grpc = %cfg.server.addr, metrics = %cfg.server.metrics_addr, "air2 starting");
        air2::service::serve(cfg, grpc, Some(metrics), sources, air2::service::shutdown_signal()).await
    })?;
    Ok(())
}

fn health(args: HealthArgs) -> anyhow::Result<()> {
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let addr = if args.addr.contains("://") { args.addr.clone() } else { format!("http://{}", args.addr) };
    let status = runtime
        .block_on(check_health(&addr, &args.service, std::time::Duration::from_secs_f64(args.timeout)))
        .map_err(anyhow::Error::msg)?;
    println!("{status:?}");
    if status != tonic_health::ServingStatus::Serving {
        std::process::exit(1);
    }
    Ok(())
}

fn loadtest(args: LoadtestArgs) -> anyhow::Result<()> {
    use air2_loadtest::{Load, Method, PairChoice, RequestOptions, RunConfig, SceneForm, Stop, Workload};
    let load = match (args.concurrency, args.rate) {
        (_, Some(r)) => Load::Rate(r),
        (c, None) => Load::Concurrency(c.unwrap_or(1)),
    };
    let stop = match (args.duration, args.requests) {
        (_, Some(n)) => Stop::Requests(n),
        (d, None) => Stop::Duration(
            std::time::Duration::try_from_secs_f64(d.unwrap_or(10.0))
                .with_context(|| format!("--duration {}: not a number of seconds", d.unwrap_or(10.0)))?,
        ),
    };
    let mut config = RunConfig::new(load, stop);
    config.timeout = args.timeout_ms.map(std::time::Duration::from_millis);
    config.recovery_probe = args.recovery_probe;
    config.timeline = args.timeline;
    let options = RequestOptions {
        method: match args.method {
            LoadMethod::Interaction => Method::Interaction,
            LoadMethod::Motion => Method::Motion,
        },
        form: if args.womd { SceneForm::Womd } else { SceneForm::Snapshot },
        num_modes: args.num_modes,
        pair: match args.agents[..] {
            [] => PairChoice::Recorded,
            [a, b] => PairChoice::Agents([a, b]),
            _ => bail!("--agents: name exactly two track ids, A,B"),
        },
    };
    let workload = Workload::from_tfrecord(&args.scenarios, options)?;
    for s in &workload.skipped {
        eprintln!("skipped record {} ({}): {}", s.index, s.scenario_id, s.reason);
    }
    if !workload.skipped.is_empty() {
        eprintln!(
            "skipped {} of {} scenarios without a predictable pair",
            workload.skipped.len(),
            workload.skipped.len() + workload.len()
        );
    }
    let report = tokio::runtime::Runtime::new().context("starting the Tokio runtime")?.block_on(async {
        let channel = air2_loadtest::connect(&args.addr).await?;
        air2_loadtest::run(channel, &workload, &config).await
    })?;
    if args.json {
        println!("{}", report.to_json());
    } else {
        print!("{report}");
    }
    Ok(())
}

fn render(args: RenderArgs) -> anyhow::Result<()> {
    let record = RecordReader::open(&args.scenario)?
        .nth(args.index)
        .with_context(|| format!("{} has no record {}", args.scenario.display(), args.index))??;
    let scene = Scene::from_womd_bytes(&record, &Limits::default(), "scenario")?;
    let ids = if args.agents.is_empty() { scene.objects_of_interest.clone() } else { args.agents.clone() };
    let agents = if args.mode == Mode::Base {
        scene.resolve_targets(&ids, "--agents")?
    } else {
        scene.resolve_pair(&ids, "--agents")?.to_vec()
    };
    if agents.is_empty() {
        bail!("no agents to render: pass --agents (the scenario has no objects_of_interest)");
    }
    let mut air = match &args.air {
        Some(p) => Some(air2::inference::AirModel::load(
            &std::fs::read(p).with_context(|| format!("reading {}", p.display()))?,
            &air2::runtime::SessionOptions::default(),
        )?),
        None => None,
    };
    // A model brings the raster config it was trained with.
    let rasterizer = match &air {
        Some(m) => m.rasterizer().clone(),
        None => Rasterizer::new(RasterConfig::default())?,
    };
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    for (k, &agent) in agents.iter().enumerate() {
        let partner = (agents.len() == 2).then(|| agents[1 - k]);
        let image = match args.mode {
            Mode::Base => rasterizer.render(&scene, agent, None)?,
            Mode::Green => rasterizer.render(&scene, agent, partner)?,
            Mode::Rerasterized => {
                let partner = partner.expect("a pair was resolved");
                let future = match (&mut air, args.overlay_from) {
                    (Some(model), _) => model.predict(&scene, &[partner])?.remove(0).trajectories.remove(0),
                    (None, OverlayFrom::ConstantVelocity) => scene.current_state(partner).constant_velocity_future(),
                    (None, OverlayFrom::GroundTruth) => {
                        let f = scene.future(partner);
                        if f.len() < air2_core::scene::FUTURE_STEPS || f.iter().any(|s| !s.valid) {
                            bail!(
                                "agent {} has no fully valid recorded future; use --overlay-from constant-velocity",
                                scene.agents[partner].id
                            );
                        }
                        f.iter().map(|s| [s.x, s.y]).collect()
                    }
                };
                let base = rasterizer.render(&scene, agent, None)?;
                rasterizer.overlay(&base, &scene, agent, &future)?
            }
        };
        let mode = match args.mode {
            Mode::Base => "base",
            Mode::Green => "green",
            Mode::Rerasterized => "rerasterized",
        };
        let name = format!(
            "{}.{}.{mode}.png",
            if scene.scenario_id.is_empty() { "scene" } else { &scene.scenario_id },
            scene.agents[agent].id
        );
        let path = args.out.join(name);
        std::fs::write(&path, image.to_png()).with_context(|| format!("writing {}", path.display()))?;
        println!("{}", path.display());
    }
    Ok(())
}

/// The record `air2 predict` asked for, by --scenario-id or by --index,
/// decoded.
fn find_record(args: &PredictArgs) -> anyhow::Result<(usize, air2::proto::waymo::Scenario)> {
    use prost::Message;
    let file = args.scenario.display();
    let records = RecordReader::open(&args.scenario).with_context(|| format!("--scenario {file}"))?;
    let mut count = 0;
    for (i, record) in records.enumerate() {
        let record = record.with_context(|| format!("--scenario {file}: reading record {i}"))?;
        count = i + 1;
        match &args.scenario_id {
            Some(id) => {
                // A record that does not decode cannot be the one asked for.
                if let Ok(s) = air2::proto::waymo::Scenario::decode(&record[..])
                    && s.scenario_id.as_ref() == Some(id)
                {
                    return Ok((i, s));
                }
            }
            None if i == args.index.unwrap_or(0) => {
                let s = air2::proto::waymo::Scenario::decode(&record[..])
                    .with_context(|| format!("--scenario {file}: record {i} is not a WOMD Scenario"))?;
                return Ok((i, s));
            }
            None => {}
        }
    }
    match &args.scenario_id {
        Some(id) => bail!("--scenario-id {id}: no scenario with that id among the {count} records of {file}"),
        None => bail!("--index {}: {file} has {count} records (0..{count})", args.index.unwrap_or(0)),
    }
}

fn predict(args: PredictArgs) -> anyhow::Result<()> {
    use air2_loadtest::{Method, RequestOptions, SceneForm};
    use air2_metrics::ScenarioPrediction;
    if args.num_modes > 64 {
        bail!("--num-modes {}: at most 64 joint modes", args.num_modes);
    }
    let timeout = std::time::Duration::try_from_secs_f64(args.timeout)
        .ok()
        .filter(|t| !t.is_zero())
        .with_context(|| format!("--timeout {}: not a positive number of seconds", args.timeout))?;
    // Before the request, not after: a typo in --out should not cost a call.
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty() && !d.is_dir()) {
        bail!("--out {}: {} is not a directory", args.out.display(), dir.display());
    }
    let (index, scenario) = find_record(&args)?;
    let file = args.scenario.display();
    let scene = Scene::from_womd(&scenario, &Limits::default(), "scenario")
        .with_context(|| format!("--scenario {file}: record {index} is not a valid scene"))?;
    let pair = if args.agents.is_empty() {
        scene.interacting_pair().context("the scenario names no predictable pair: name one with --agents A,B")?
    } else {
        scene.resolve_pair(&args.agents, "--agents")?
    };
    let ids = pair.map(|a| scene.agents[a].id);
    let options = RequestOptions {
        method: Method::Interaction,
        form: if args.womd { SceneForm::Womd } else { SceneForm::Snapshot },
        num_modes: args.num_modes,
        ..Default::default()
    };
    let body = air2_loadtest::encode_request(&scenario, &ids, options)
        .with_context(|| format!("--scenario {file}: record {index} cannot be sent"))?;

    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let response = runtime.block_on(async {
        let channel = air2_loadtest::connect(&args.addr)
            .await
            .map_err(|e| anyhow::anyhow!("--addr: {e} (is `air2 serve` running there?)"))?;
        match tokio::time::timeout(timeout, air2_loadtest::predict_interaction(channel, body)).await {
            Ok(Ok(r)) => Ok(r),
            Ok(Err(s)) => Err(anyhow::anyhow!(
                "the server at --addr {} refused the request: {}: {}",
                args.addr,
                air2_loadtest::code_name(s.code()),
                s.message()
            )),
            Err(_) => Err(anyhow::anyhow!("--addr {}: no answer within --timeout {} s", args.addr, args.timeout)),
        }
    })?;

    let prediction = ScenarioPrediction::from_interaction(&scene.scenario_id, &response);
    let picture = air2_metrics::picture::draw(&scene, &prediction, &air2_metrics::picture::PictureConfig::default())
        .context("the server's answer cannot be drawn")?;
    std::fs::write(&args.out, picture.to_png()).with_context(|| format!("--out {}: writing", args.out.display()))?;

    let model = response.model.as_ref().map_or_else(String::new, |m| format!("; model {} {}", m.name, m.version));
    let form = if args.womd { "WOMD scenario" } else { "snapshot" };
    println!("scenario {} (record {index} of {file}), sent as a {form}{model}", scene.scenario_id);
    let agent = |id: i64| scene.agent_index(id).map_or("?", |a| scene.agents[a].agent_type.name());
    println!(
        "agents {} ({}) and {} ({}); {} joint modes",
        ids[0],
        agent(ids[0]),
        ids[1],
        agent(ids[1]),
        prediction.modes.len()
    );
    print_modes(&scene, &prediction, picture.modes_drawn);
    println!(
        "picture: {} ({}x{} px, {:.3} m/px, north up, {} modes drawn)",
        args.out.display(),
        picture.image.width(),
        picture.image.height(),
        picture.frame.metres_per_pixel,
        picture.modes_drawn
    );
    Ok(())
}

/// `air2 predict`'s table: per mode its colour in the picture, confidence,
/// endpoints and joint ADE / FDE against the logged future, then the
/// scene's minADE / minFDE per horizon, all by the metric's own per-scene
/// function (`scene_displacements`).
fn print_modes(scene: &Scene, prediction: &air2_metrics::ScenarioPrediction, drawn: usize) {
    use air2_metrics::{JointMode, MetricsConfig, scene_displacements};
    // The metric's numbers: per mode over every mode returned, the minimum
    // over the first `max_predictions` (6) as the WOMD joint metric takes it.
    let metric = MetricsConfig::default();
    let all = MetricsConfig { max_predictions: prediction.modes.len().max(1), ..MetricsConfig::default() };
    let per_mode = scene_displacements(scene, prediction, &all);
    let scored = scene_displacements(scene, prediction, &metric);

    let end = |m: &JointMode, n: usize| {
        m.trajectories[n].last().map_or_else(|| "-".to_string(), |p| format!("({:.2}, {:.2})", p[0], p[1]))
    };
    // Per mode at the longest horizon the logged future reaches (real
    // tracks often end before 8 s).
    let last = per_mode.as_ref().ok().and_then(|d| d.iter().rev().find(|h| h.min_fde().is_some()));
    let metres = |v: Option<f64>| v.map_or_else(|| "-".to_string(), |v| format!("{v:.3}"));
    let at = last.map_or_else(String::new, |h| format!(" {} s", h.horizon_s));
    println!(
        "{:>4} {:<7} {:>10}  {:<24} {:<24} {:>10} {:>10}",
        "mode",
        "colour",
        "confidence",
        format!("end of {} (m)", prediction.object_ids[0]),
        format!("end of {} (m)", prediction.object_ids[1]),
        format!("ADE{at}"),
        format!("FDE{at}")
    );
    for (k, m) in prediction.modes.iter().enumerate() {
        let colour = if k < drawn { air2_metrics::picture::mode_colour_name(k) } else { "-" };
        println!(
            "{k:>4} {colour:<7} {:>10.4}  {:<24} {:<24} {:>10} {:>10}",
            m.confidence,
            end(m, 0),
            end(m, 1),
            metres(last.and_then(|d| d.ade[k])),
            metres(last.and_then(|d| d.fde[k]))
        );
    }
    match &scored {
        Ok(horizons) => {
            for h in horizons {
                println!("{:>2} s: minADE {}, minFDE {}", h.horizon_s, metres(h.min_ade()), metres(h.min_fde()));
            }
            println!(
                "(metres; the best of the first {} modes, each mode's error the mean over the pair, as the WOMD \
                 joint metric; minFDE is - where the logged future is invalid at that horizon)",
                metric.max_predictions
            );
        }
        Err(e) => println!("no minADE / minFDE: {e}"),
    }
}

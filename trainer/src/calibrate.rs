//! `air2-train calibrate`: fits an AIR² model's joint decoding on validation
//! scenes and writes a copy of the model that carries it.
//!
//! A per-scene softmax is not calibrated across scenes (docs/method.md §10), yet mAP
//! ranks the modes of all scenes together; and AIR² trained on few scenes
//! still puts weight on pairs of futures that run into each other, which the
//! overlap rate counts. `contract::Decoding` has one knob for each (a
//! temperature on the joint logits, a penalty on colliding pairs). This
//! command tries a grid of both through the server's own pipeline
//! (`eval::run_method`), scores each with the official joint metrics, keeps
//! the best mAP and writes it into the model's metadata, where the server
//! reads it: the fit travels with the weights it was fitted to.

use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;

use air2::service::server::{ModelSource, ModelSources, load_pipeline};
use air2_core::contract::{Decoding, ModelMetadata};
use air2_core::scene::Scene;
use air2_metrics::{MetricsConfig, score};

use crate::eval::{Kind, eval_config, load_cases, models, run_method, settle};

pub struct CalibrateArgs {
    pub models: PathBuf,
    pub scenarios: PathBuf,
    pub out: PathBuf,
    pub temperatures: Vec<f32>,
    pub penalties: Vec<f32>,
    pub version: Option<String>,
    pub concurrency: usize,
}

/// One point of the grid and what it scored on the validation scenes.
#[derive(serde::Serialize)]
struct Trial {
    temperature: f32,
    collision_penalty: f32,
    map: f64,
    overlap_rate: f64,
    min_ade: f64,
}

/// How far a decoding is from the plain softmax (ties go to the plainer).
fn distance_from_plain(d: &Decoding) -> f32 {
    d.temperature.ln().abs() + (1.0 - d.collision_penalty)
}

pub fn run(args: &CalibrateArgs) -> anyhow::Result<()> {
    let (air, joint_models) = models(&args.models)?;
    let base_source = &joint_models[0].0;
    let base = ModelMetadata::from_onnx(&base_source.bytes).with_context(|| base_source.name.clone())?;
    let (cases, mut tally) = load_cases(&args.scenarios)?;
    tracing::info!(scenarios = cases.len(), skipped = tally.skipped, model = %base_source.name, "calibrating");
    let cases = Arc::new(cases);
    let cfg = eval_config(args.concurrency, cases.len());
    let config = MetricsConfig::default();
    let runtime = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;

    // Every grid point first; then scored on the scenes all of them predicted.
    let mut runs = Vec::new();
    let mut decodings = Vec::new();
    for &temperature in &args.temperatures {
        for &collision_penalty in &args.penalties {
            let mut meta = base.clone();
            meta.decoding = Decoding { temperature, collision_penalty };
            let bytes = meta
                .write_into_onnx(&base_source.bytes)
                .with_context(|| format!("temperature {temperature}, collision penalty {collision_penalty}"))?;
            let name = format!("T={temperature} c={collision_penalty}");
            let sources =
                ModelSources { air: air.clone(), air2: vec![ModelSource { name: name.clone(), bytes: bytes.into() }] };
            // The batchers are tasks of the runtime the pipeline is made in.
            let predictions = runtime.block_on(async {
                let pipeline = Arc::new(load_pipeline(&cfg, &sources)?);
                run_method(&name, pipeline, cases.clone(), Kind::Joint, args.concurrency).await
            })?;
            runs.push((name, predictions));
            decodings.push(meta.decoding);
        }
    }
    let (keep, runs) = settle(&cases, runs, &mut tally)?;
    let scenes: Vec<Scene> = cases.iter().zip(&keep).filter(|(_, k)| **k).map(|(c, _)| c.scene.clone()).collect();
    let mut trials = Vec::new();
    for ((name, predictions), decoding) in runs.iter().zip(decodings) {
        let report = score(&scenes, predictions, &config).with_context(|| format!("scoring {name}"))?;
        let a = &report.average_over_present_breakdowns;
        tracing::info!(%name, map = report.map_averaged, overlap = a.overlap_rate, "scored");
        trials.push((
            decoding,
            Trial {
                temperature: decoding.temperature,
                collision_penalty: decoding.collision_penalty,
                map: report.map_averaged,
                overlap_rate: a.overlap_rate,
                min_ade: a.min_ade,
            },
        ));
    }
    let (best, best_trial) = trials
        .iter()
        .max_by(|(da, a), (db, b)| {
            a.map.total_cmp(&b.map).then(distance_from_plain(db).total_cmp(&distance_from_plain(da)))
        })
        .context("an empty grid: give --temperatures and --penalties")?;

    let mut meta = base.clone();
    meta.decoding = *best;
    if let Some(v) = &args.version {
        meta.version = v.clone();
    }
    let grid: Vec<&Trial> = trials.iter().map(|t| &t.1).collect();
    let fit = serde_json::json!({
        "scenarios": args.scenarios.display().to_string(),
        "scenes": scenes.len(),
        "scenes_skipped": tally.skipped,
        "objective": "mAP_averaged (official 2021 joint config)",
        "from_version": base.version,
        "grid": grid,
    });
    let mut training = match base.training.clone() {
        serde_json::Value::Object(m) => m,
        serde_json::Value::Null => serde_json::Map::new(),
        other => serde_json::Map::from_iter([("before_calibration".to_string(), other)]),
    };
    training.insert("calibration".into(), fit);
    meta.training = serde_json::Value::Object(training);
    let bytes = meta.write_into_onnx(&base_source.bytes)?;
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    std::fs::write(&args.out, bytes).with_context(|| format!("writing {}", args.out.display()))?;

    let mut md = format!(
        "Validation: `{}`; {}\nModel: `{}` {} {}.\n\n| temperature | collision penalty | mAP | overlap rate | minADE (m) |\n| ---: | ---: | ---: | ---: | ---: |\n",
        args.scenarios.display(),
        tally.markdown(),
        base_source.name,
        base.name,
        base.version
    );
    for t in trials.iter().map(|(_, t)| t) {
        let chosen = if std::ptr::eq(t, best_trial) { " (chosen)" } else { "" };
        md += &format!(
            "| {} | {} | {:.4}{chosen} | {:.4} | {:.3} |\n",
            t.temperature, t.collision_penalty, t.map, t.overlap_rate, t.min_ade
        );
    }
    md += &format!(
        "\nWrote `{}` with decoding temperature {} and collision penalty {}.\n",
        args.out.display(),
        best.temperature,
        best.collision_penalty
    );
    print!("{md}");
    Ok(())
}

//! `air2-train`: the offline side of air2. It reads WOMD-format data with the
//! root library's reader and scene model, so training sees exactly what the
//! server sees. Training and export land with the trainer issue; today it
//! can inspect scenario files.

use std::path::PathBuf;

use anyhow::Context;
use clap::{Parser, Subcommand};

use air2::scene::{Limits, Scene};
use air2::tfrecord::RecordReader;

#[derive(Parser)]
#[command(name = "air2-train", version, about = "Offline tools for the air2 models")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Print one JSON line per scenario of a TFRecord file: its id, counts,
    /// pair and tracks to predict; fails on the first invalid scenario.
    Inspect {
        #[arg(long)]
        scenarios: PathBuf,
    },
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt().with_writer(std::io::stderr).init();
    match Cli::parse().command {
        Command::Inspect { scenarios } => inspect(&scenarios),
    }
}

fn inspect(path: &PathBuf) -> anyhow::Result<()> {
    let limits = Limits::default();
    for (i, record) in RecordReader::open(path)?.enumerate() {
        let record = record?;
        let scene = Scene::from_womd_bytes(&record, &limits, "scenario").with_context(|| format!("record {i}"))?;
        let points: usize = scene.map_features.iter().map(|f| f.points.len()).sum();
        let line = serde_json::json!({
            "index": i,
            "scenario_id": scene.scenario_id,
            "agents": scene.agents.len(),
            "valid_now": (0..scene.agents.len()).filter(|&a| scene.current_state(a).valid).count(),
            "map_features": scene.map_features.len(),
            "map_points": points,
            "signals_now": scene.signals.len(),
            "objects_of_interest": scene.objects_of_interest,
            "tracks_to_predict": scene.tracks_to_predict,
        });
        println!("{line}");
    }
    Ok(())
}

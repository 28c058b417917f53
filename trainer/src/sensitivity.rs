//! `air2-train sensitivity`: the metric-loss sensitivity analysis of
//! docs/method.md §7.5, which sets the AIR² loss weights w_cls / w_reg from what each loss is
//! worth in mAP.
//!
//! On validation scenes, the AIR² model's full joint grid (every anchor pair
//! with its probability and both trajectories, from the library's
//! `JointModel`, the server's decoding with the plain softmax) is blended
//! towards the ground truth by alpha, once per loss:
//! - classification: p' = (1 - alpha) p + alpha onehot(i*, j*), which lowers
//!   L_cls = -log p[i*, j*] + L_m (docs/method.md §7.3, w_m = 1);
//! - regression: the assigned modes' trajectories x' = (1 - alpha) x +
//!   alpha x_gt, which lowers L_reg (half the masked squared error of mode
//!   i* for agent 0 plus mode j* for agent 1).
//!
//! Each blend is scored with the official joint metrics; the mAP gained per
//! unit of loss removed, per loss, gives the suggested ratio w_cls / w_reg.

use std::path::PathBuf;

use anyhow::Context;

use air2::inference::{AirModel, JointModel};
use air2::runtime::SessionOptions;
use air2_core::contract::{Decoding, ModelMetadata, sha256_hex};
use air2_core::frame::{AgentFrame, future_in_agent_frame};
use air2_core::scene::{FUTURE_STEPS, Scene};
use air2_metrics::{JointMode, MetricsConfig, Predictions, ScenarioPrediction, score};

use crate::eval::{load_cases, models};

pub struct SensitivityArgs {
    pub models: PathBuf,
    pub scenarios: PathBuf,
    pub alpha: f64,
    pub out: Option<PathBuf>,
}

/// One scene's full joint grid and its ground truth.
#[derive(Clone)]
struct Grid {
    id: String,
    object_ids: Vec<i64>,
    /// (probability, i, j) for every real anchor pair.
    cells: Vec<(f64, usize, usize)>,
    /// World-frame trajectory of each anchor, per agent.
    trajectories: [Vec<Vec<[f64; 2]>>; 2],
    /// Ground truth (world) and validity per future step, per agent.
    truth: [Vec<[f64; 2]>; 2],
    valid: [Vec<bool>; 2],
    /// The ground-truth anchors (i*, j*).
    star: [usize; 2],
    /// Mean distance (m) of the ground truth from its nearest anchor, over
    /// the valid steps of both agents: how well the anchors cover it.
    anchor_ade: f64,
    /// Each agent's frame (its origin is where the agent is now).
    frames: [AgentFrame; 2],
}

/// A coarse manoeuvre at the last valid step, in the agent's frame: 0
/// stationary (under 3 m travelled), 1 straight (within 2.5 m sideways), 2
/// left, 3 right (the thresholds of the metric's trajectory buckets).
fn manoeuvre(frame: &AgentFrame, p: [f64; 2]) -> usize {
    let [x, y] = frame.to_agent(p[0], p[1]).map(f64::from);
    if x.hypot(y) < 3.0 {
        0
    } else if y.abs() < 2.5 {
        1
    } else if y > 0.0 {
        2
    } else {
        3
    }
}

const MANOEUVRES: [&str; 4] = ["stationary", "straight", "left", "right"];

impl Grid {
    fn p(&self, i: usize, j: usize) -> f64 {
        self.cells.iter().find(|c| (c.1, c.2) == (i, j)).map_or(0.0, |c| c.0)
    }

    /// L_cls = -log p[i*, j*] + L_m, with L_m = -log sum_j p[i*, j] -
    /// log sum_i p[i, j*] (docs/method.md §7.3).
    fn cls_loss(&self) -> f64 {
        let [a, b] = self.star;
        let row: f64 = self.cells.iter().filter(|c| c.1 == a).map(|c| c.0).sum();
        let col: f64 = self.cells.iter().filter(|c| c.2 == b).map(|c| c.0).sum();
        let floor = |x: f64| x.max(1e-12);
        -floor(self.p(a, b)).ln() - floor(row).ln() - floor(col).ln()
    }

    /// L_reg: half the masked squared error of the assigned modes (metres²).
    fn reg_loss(&self) -> f64 {
        (0..2)
            .map(|k| {
                let x = &self.trajectories[k][self.star[k]];
                (0..FUTURE_STEPS)
                    .filter(|&t| self.valid[k][t])
                    .map(|t| (x[t][0] - self.truth[k][t][0]).powi(2) + (x[t][1] - self.truth[k][t][1]).powi(2))
                    .sum::<f64>()
                    / 2.0
            })
            .sum()
    }

    /// The classification blend: alpha of the mass moved onto (i*, j*).
    fn blend_cls(&self, alpha: f64) -> Grid {
        let mut g = self.clone();
        for c in &mut g.cells {
            c.0 = (1.0 - alpha) * c.0 + if (c.1, c.2) == (self.star[0], self.star[1]) { alpha } else { 0.0 };
        }
        g
    }

    /// The regression blend: the assigned modes moved alpha of the way to
    /// the ground truth (valid steps only).
    fn blend_reg(&self, alpha: f64) -> Grid {
        let mut g = self.clone();
        for k in 0..2 {
            let x = &mut g.trajectories[k][self.star[k]];
            for t in (0..FUTURE_STEPS).filter(|&t| self.valid[k][t]) {
                for (v, truth) in x[t].iter_mut().zip(self.truth[k][t]) {
                    *v = (1.0 - alpha) * *v + alpha * truth;
                }
            }
        }
        g
    }

    /// Per agent with a valid last step: where the top cell's future and
    /// the truth are at that step (world), and the agent's index.
    fn last_points(&self) -> Vec<(usize, [f64; 2], [f64; 2])> {
        let top = self.cells.iter().copied().fold((f64::NEG_INFINITY, 0, 0), |b, c| if c.0 > b.0 { c } else { b });
        let anchors = [top.1, top.2];
        (0..2)
            .filter_map(|k| {
                let last = (0..FUTURE_STEPS).rev().find(|&t| self.valid[k][t])?;
                Some((k, self.trajectories[k][anchors[k]][last], self.truth[k][last]))
            })
            .collect()
    }

    /// Per agent: (top cell's manoeuvre, the truth's), at the last valid step.
    fn manoeuvres(&self) -> Vec<(usize, usize)> {
        self.last_points()
            .into_iter()
            .map(|(k, p, t)| (manoeuvre(&self.frames[k], p), manoeuvre(&self.frames[k], t)))
            .collect()
    }

    /// Per agent: (distance the top cell's future has travelled from now,
    /// distance the truth has), at the last valid step.
    fn travel(&self) -> Vec<(f64, f64)> {
        let d = |k: usize, p: [f64; 2]| {
            let [x, y] = self.frames[k].to_agent(p[0], p[1]);
            f64::from(x.hypot(y))
        };
        self.last_points().into_iter().map(|(k, p, t)| (d(k, p), d(k, t))).collect()
    }

    /// Diagnostics of the grid: rank of the true cell (0 = top), its
    /// probability, the top probability, the entropy (nats), and the mean
    /// distance (m) of the assigned modes from the ground truth.
    fn diagnostics(&self) -> [f64; 5] {
        let p_true = self.p(self.star[0], self.star[1]);
        let rank = self.cells.iter().filter(|c| c.0 > p_true).count() as f64;
        let top = self.cells.iter().map(|c| c.0).fold(0.0, f64::max);
        let entropy = -self.cells.iter().filter(|c| c.0 > 0.0).map(|c| c.0 * c.0.ln()).sum::<f64>();
        let (mut sum, mut n) = (0.0, 0usize);
        for k in 0..2 {
            let x = &self.trajectories[k][self.star[k]];
            for t in (0..FUTURE_STEPS).filter(|&t| self.valid[k][t]) {
                sum += (x[t][0] - self.truth[k][t][0]).hypot(x[t][1] - self.truth[k][t][1]);
                n += 1;
            }
        }
        [rank, p_true, top, entropy, sum / n.max(1) as f64]
    }

    /// The top `modes` pairs, as a predictions-file scenario.
    fn prediction(&self, modes: usize) -> ScenarioPrediction {
        let mut cells = self.cells.clone();
        cells.sort_by(|a, b| b.0.total_cmp(&a.0).then((a.1, a.2).cmp(&(b.1, b.2))));
        ScenarioPrediction {
            scenario_id: self.id.clone(),
            object_ids: self.object_ids.clone(),
            modes: cells
                .iter()
                .take(modes)
                .map(|&(p, i, j)| JointMode {
                    confidence: p,
                    trajectories: vec![self.trajectories[0][i].clone(), self.trajectories[1][j].clone()],
                })
                .collect(),
        }
    }
}

/// mAP and the mean losses of a set of grids.
fn measure(grids: &[Grid], scenes: &[Scene]) -> anyhow::Result<(f64, f64, f64)> {
    let predictions = Predictions { scenarios: grids.iter().map(|g| g.prediction(6)).collect() };
    let report = score(scenes, &predictions, &MetricsConfig::default())?;
    let n = grids.len() as f64;
    Ok((
        report.map_averaged,
        grids.iter().map(Grid::cls_loss).sum::<f64>() / n,
        grids.iter().map(Grid::reg_loss).sum::<f64>() / n,
    ))
}

pub fn run(args: &SensitivityArgs) -> anyhow::Result<()> {
    anyhow::ensure!(args.alpha > 0.0 && args.alpha < 1.0, "--alpha {} is not in (0, 1)", args.alpha);
    let (air, joint_models) = models(&args.models)?;
    let opts = SessionOptions::default();
    // The losses are defined on the plain softmax: drop any fitted decoding.
    let mut meta = ModelMetadata::from_onnx(&joint_models[0].0.bytes)?;
    // JointModel::load checks the raster config only: the identity of the
    // AIR model is checked here, as the server does.
    let air_meta = ModelMetadata::from_onnx(&air.bytes).with_context(|| air.name.clone())?;
    meta.check_partner_air(&air_meta, &sha256_hex(&air.bytes)).with_context(|| joint_models[0].0.name.clone())?;
    meta.decoding = Decoding::default();
    let bytes = meta.write_into_onnx(&joint_models[0].0.bytes)?;
    let mut model = JointModel::load(&bytes, Some(AirModel::load(&air.bytes, &opts)?), &opts)?;
    let (cases, mut tally) = load_cases(&args.scenarios)?;
    tracing::info!(scenarios = cases.len(), skipped = tally.skipped, "sensitivity");
    let bar = crate::train::progress(cases.len() as u64, "scenarios");
    let mut grids = Vec::new();
    let mut scenes = Vec::new();
    for c in &cases {
        // A scene the model cannot predict is skipped and counted.
        let mut grid = || -> anyhow::Result<Grid> {
            let s = &c.scene;
            let counts = c.pair.map(|a| meta.anchors.get(s.agents[a].agent_type).map_or(0, |h| h.count()));
            let full = model.predict(s, c.pair, counts[0] * counts[1]).with_context(|| format!("scenario {}", c.id))?;
            let mut trajectories = [vec![Vec::new(); counts[0]], vec![Vec::new(); counts[1]]];
            for m in &full.modes {
                for k in 0..2 {
                    trajectories[k][m.anchors[k]] = m.trajectories[k].clone();
                }
            }
            let mut star = [0; 2];
            let mut truth = [Vec::new(), Vec::new()];
            let mut valid = [Vec::new(), Vec::new()];
            let (mut anchor_sum, mut anchor_n) = (0.0, 0usize);
            for k in 0..2 {
                let a = c.pair[k];
                let (points, mask) = future_in_agent_frame(s, a);
                // Anchors are offsets from their base (constant velocity for
                // newer models): compare them with the truth minus the base.
                let features = air2_core::features::agent_features(s, a)?;
                let logged = air2_core::anchors::MaskedTrajectory { points, valid: mask };
                let points = meta.anchors.base.deviation(&logged, features.as_slice()).points;
                star[k] = meta.anchors.nearest_anchor(s.agents[a].agent_type, &points, &mask)?;
                let head = meta.anchors.get(s.agents[a].agent_type).context("a predicted type has anchors")?;
                let anchor = &head.real()[star[k]];
                for t in (0..FUTURE_STEPS).filter(|&t| mask[t]) {
                    anchor_sum += f64::from((anchor[t][0] - points[t][0]).hypot(anchor[t][1] - points[t][1]));
                    anchor_n += 1;
                }
                let future = s.future(a);
                truth[k] = (0..FUTURE_STEPS).map(|t| future.get(t).map_or([0.0; 2], |st| [st.x, st.y])).collect();
                valid[k] = (0..FUTURE_STEPS).map(|t| future.get(t).is_some_and(|st| st.valid)).collect();
            }
            Ok(Grid {
                id: c.id.clone(),
                object_ids: c.pair.map(|a| s.agents[a].id).to_vec(),
                cells: full.modes.iter().map(|m| (f64::from(m.confidence), m.anchors[0], m.anchors[1])).collect(),
                trajectories,
                truth,
                valid,
                star,
                anchor_ade: anchor_sum / anchor_n.max(1) as f64,
                frames: c.pair.map(|a| AgentFrame::new(&s.current_state(a))),
            })
        };
        match grid() {
            Ok(g) => {
                grids.push(g);
                scenes.push(c.scene.clone());
            }
            Err(e) => {
                tally.unuse(&c.scene);
                tally.skip(&c.file, c.index, &c.id, format!("{e:#}"));
            }
        }
        bar.inc(1);
    }
    anyhow::ensure!(!grids.is_empty(), "no scene could be predicted ({})", tally.line());
    bar.finish_and_clear();

    let (map0, cls0, reg0) = measure(&grids, &scenes)?;
    let cls: Vec<Grid> = grids.iter().map(|g| g.blend_cls(args.alpha)).collect();
    let reg: Vec<Grid> = grids.iter().map(|g| g.blend_reg(args.alpha)).collect();
    let (map_c, cls_c, _) = measure(&cls, &scenes)?;
    let (map_r, _, reg_r) = measure(&reg, &scenes)?;
    let gain_cls = (map_c - map0) / (cls0 - cls_c);
    let gain_reg = (map_r - map0) / (reg0 - reg_r);
    let ratio = gain_cls / gain_reg;
    // What the grids look like: medians over scenes.
    let median = |mut v: Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
    };
    let diag: Vec<[f64; 5]> = grids.iter().map(Grid::diagnostics).collect();
    let col = |k: usize| median(diag.iter().map(|d| d[k]).collect());
    let anchor_ade = median(grids.iter().map(|g| g.anchor_ade).collect());
    let cells = median(grids.iter().map(|g| g.cells.len() as f64).collect());
    let travel: Vec<(f64, f64)> = grids.iter().flat_map(Grid::travel).collect();
    let predicted_travel = median(travel.iter().map(|t| t.0).collect());
    let true_travel = median(travel.iter().map(|t| t.1).collect());
    // Confusion of the top cell's manoeuvre against the truth's, per agent.
    let mut confusion = [[0usize; 4]; 4];
    for (p, t) in grids.iter().flat_map(Grid::manoeuvres) {
        confusion[t][p] += 1;
    }
    let agreed: usize = (0..4).map(|k| confusion[k][k]).sum();
    let total: usize = confusion.iter().flatten().sum();
    let truth_mix: Vec<String> =
        (0..4).map(|t| format!("{} {}", MANOEUVRES[t], confusion[t].iter().sum::<usize>())).collect();
    let diagnostics = serde_json::json!({
        "cells": cells, "true_cell_rank": col(0), "true_cell_probability": col(1),
        "top_probability": col(2), "entropy_nats": col(3), "assigned_mode_ade_m": col(4),
        "nearest_anchor_ade_m": anchor_ade,
        "top_cell_travel_m": predicted_travel, "true_travel_m": true_travel,
        "manoeuvres": MANOEUVRES, "manoeuvre_confusion_true_by_top_cell": confusion,
    });
    let md = format!(
        "Validation: `{}`; {}Alpha {}.\n\n\
         | run | mAP | L_cls | L_reg (m²) | mAP gain per unit of loss removed |\n\
         | --- | ---: | ---: | ---: | ---: |\n\
         | as predicted | {map0:.4} | {cls0:.4} | {reg0:.2} | |\n\
         | confidences blended | {map_c:.4} | {cls_c:.4} | {reg0:.2} | {gain_cls:.3e} per unit of L_cls |\n\
         | trajectories blended | {map_r:.4} | {cls0:.4} | {reg_r:.2} | {gain_reg:.3e} per unit of L_reg |\n\n\
         Suggested w_cls / w_reg = {ratio:.1} (the paper: 60 / 1).\n\n\
         The grids, medians over scenes: {cells} cells; the true cell ranks {rank} (0 = top) with \
         probability {p_true:.4}; top probability {top:.4}; entropy {entropy:.2} nats; the assigned \
         modes are {mode_ade:.2} m from the truth on average, its nearest anchors {anchor_ade:.2} m; \
         the top cell's futures travel {predicted_travel:.1} m, the true ones {true_travel:.1} m. \
         The top cell's manoeuvre is the truth's for {agreed} of {total} agents (truth: {mix}).\n",
        args.scenarios.display(),
        tally.markdown(),
        args.alpha,
        rank = col(0),
        p_true = col(1),
        top = col(2),
        entropy = col(3),
        mode_ade = col(4),
        mix = truth_mix.join(", "),
    );
    if let Some(out) = &args.out {
        let json = serde_json::json!({
            "scenes": grids.len(), "scenes_skipped": tally.skipped,
            "implausible_states_ignored": tally.implausible_states_ignored,
            "skipped_scenes": tally.skipped_scenes, "alpha": args.alpha,
            "as_predicted": {"map": map0, "cls_loss": cls0, "reg_loss": reg0},
            "confidences_blended": {"map": map_c, "cls_loss": cls_c},
            "trajectories_blended": {"map": map_r, "reg_loss": reg_r},
            "map_gain_per_cls_loss": gain_cls, "map_gain_per_reg_loss": gain_reg,
            "suggested_w_cls_over_w_reg": ratio,
            "grid_medians": diagnostics,
        });
        std::fs::write(out, serde_json::to_string_pretty(&json)?)
            .with_context(|| format!("writing {}", out.display()))?;
    }
    print!("{md}");
    Ok(())
}

//! `air2-train stats`: what the predicted pairs of scenario files do, file
//! beside file, to measure the gap between the simulator and real traffic;
//! and `air2-train inspect`, one JSON line per scenario.
//!
//! The agents described are each usable scene's pair, resolved as `eval`
//! resolves it (`Scene::interacting_pair`: `objects_of_interest`, else the
//! first two `tracks_to_predict`). A scene without a usable pair is skipped
//! and counted, as everywhere. Definitions (all documented in
//! docs/sim-vs-real.md):
//!
//! - speed: |velocity| of the current state (m/s); acceleration: the change
//!   of speed over the last [`DIFF_STEPS`] steps (0.5 s; m/s², signed); yaw
//!   rate: |heading change| over those steps (deg/s). Both need the earlier
//!   state valid.
//! - outcome (needs the state 8.0 s ahead valid): 8 s displacement (m,
//!   straight line); standing still below [`STAND_M`]; else turning left or
//!   right when the heading changes by more than [`TURN_DEG`]; else changing
//!   lanes when the 8 s position is 2.5–5 m to the side of the current
//!   heading line with the heading back within [`LANE_CHANGE_HEADING_DEG`];
//!   else straight (straight or a gentle curve). Constant velocity's error:
//!   the distance at 8 s from the current position plus velocity x 8 s;
//!   progress over constant velocity's: the 8 s position along the current
//!   heading over speed x 8 s, for agents moving at [`MOVING_MPS`] or more.
//! - progress class: stand (< [`STAND_M`]), slow (< [`GO_M`]), go.
//! - the view: the raster's rectangle (`RasterConfig::default()`: 44.8 m
//!   behind, 134.4 m ahead, 44.8 m to each side of the agent, in its frame).
//! - off the drawn map: no map feature (any polyline or polygon segment, or
//!   point) within [`OFF_MAP_M`] of the agent's current centre.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Context;
use serde::Serialize;

use air2_core::frame::AgentFrame;
use air2_core::proto::waymo::Scenario;
use air2_core::raster::RasterConfig;
use air2_core::scene::{AgentType, FUTURE_STEPS, Limits, STEP_SECONDS, Scene, State, wrap_angle};

use crate::eval::{SceneTally, read_scenes};

/// 8 s displacement (m) below which an agent stands still (class "stand").
pub const STAND_M: f64 = 1.0;
/// 8 s displacement (m) from which an agent's progress class is "go".
pub const GO_M: f64 = 15.0;
/// Heading change (degrees) over the 8 s beyond which an agent turns.
pub const TURN_DEG: f64 = 30.0;
/// Lateral offset (m) of a lane change, at 8 s, from the current heading line.
pub const LANE_CHANGE_LATERAL_M: [f64; 2] = [2.5, 5.0];
/// Largest heading change (degrees) of a lane change.
pub const LANE_CHANGE_HEADING_DEG: f64 = 10.0;
/// An agent with no map feature within this (m) starts off the drawn map.
pub const OFF_MAP_M: f64 = 5.0;
/// Steps (0.1 s each) over which acceleration and yaw rate are taken.
pub const DIFF_STEPS: usize = 5;
/// Speed (m/s) below which an agent is stopped now.
pub const STOPPED_NOW_MPS: f64 = 0.5;
/// Speed (m/s) from which progress is compared with constant velocity's.
pub const MOVING_MPS: f64 = 2.0;
/// Speed (m/s) from which a moving agent is fast (the progress rows by speed).
pub const FAST_MPS: f64 = 5.0;
/// Acceleration now (m/s²) at or below which an agent is braking.
pub const BRAKING_MPS2: f64 = -0.5;

/// Progress over the 8 s.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Progress {
    Stand,
    Slow,
    Go,
}

impl Progress {
    fn of(displacement: f64) -> Self {
        if displacement < STAND_M {
            Self::Stand
        } else if displacement < GO_M {
            Self::Slow
        } else {
            Self::Go
        }
    }
}

/// What the agent does over the 8 s.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Manoeuvre {
    Standing,
    Left,
    Right,
    LaneChange,
    Straight,
}

/// An agent's 8 s outcome.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Outcome {
    pub displacement: f64,
    pub progress: Progress,
    pub manoeuvre: Manoeuvre,
    /// Heading change (degrees, left positive).
    pub heading_change_deg: f64,
    /// Where the agent is at 8 s, sideways of its current heading (m, left positive).
    pub lateral: f64,
    /// Distance (m) at 8 s from where constant velocity puts the agent.
    pub constant_velocity_error: f64,
    /// Progress along the current heading at 8 s over constant velocity's
    /// (speed x 8 s); only for agents moving at [`MOVING_MPS`] or more.
    pub progress_over_constant_velocity: Option<f64>,
}

/// One predicted agent at the current time.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct AgentObs {
    pub agent_type: AgentType,
    pub speed: f64,
    pub acceleration: Option<f64>,
    /// |yaw rate|, deg/s.
    pub yaw_rate_deg: Option<f64>,
    pub outcome: Option<Outcome>,
    pub off_map: bool,
    /// Distance (m) from the agent's centre to the nearest map feature
    /// (infinite without a map).
    pub map_distance: f64,
    /// Other agents valid now whose centre is in the agent's view.
    pub view_agents: usize,
    /// Map points in the agent's view.
    pub view_map_points: usize,
}

/// One scene's pair and its counts.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SceneObs {
    /// Agents valid at the current time.
    pub agents_now: usize,
    pub map_points: usize,
    pub pair: [AgentObs; 2],
}

/// The view rectangle in the agent frame: [x_min, x_max, y_min, y_max] (m).
fn view_rect() -> [f64; 4] {
    let c = RasterConfig::default();
    let k = f64::from(c.pixels_per_metre);
    let (col, row) = (f64::from(c.agent_column), f64::from(c.agent_row));
    [-col / k, (f64::from(c.width) - col) / k, -row / k, (f64::from(c.height) - row) / k]
}

fn in_rect(r: &[f64; 4], p: [f32; 2]) -> bool {
    let (x, y) = (f64::from(p[0]), f64::from(p[1]));
    (r[0]..=r[1]).contains(&x) && (r[2]..=r[3]).contains(&y)
}

fn segment_distance(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let len2 = dx * dx + dy * dy;
    let t = if len2 > 0.0 { (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / len2).clamp(0.0, 1.0) } else { 0.0 };
    (p[0] - a[0] - t * dx).hypot(p[1] - a[1] - t * dy)
}

/// Distance from `p` to the nearest map feature: its points, the segments
/// between them, and a polygon's closing edge.
fn map_distance(scene: &Scene, p: [f64; 2]) -> f64 {
    let mut best = f64::INFINITY;
    for f in &scene.map_features {
        let b = &f.bounds;
        // The feature's bounds are no nearer than this: skip it.
        let (dx, dy) = ((b.min_x - p[0]).max(p[0] - b.max_x).max(0.0), (b.min_y - p[1]).max(p[1] - b.max_y).max(0.0));
        if dx.hypot(dy) >= best {
            continue;
        }
        let n = f.points.len();
        if n == 1 {
            best = best.min(segment_distance(p, f.points[0], f.points[0]));
        }
        let closing = (f.kind.is_polygon() && n > 2).then(|| (f.points[n - 1], f.points[0]));
        for (a, b) in f.points.windows(2).map(|w| (w[0], w[1])).chain(closing) {
            best = best.min(segment_distance(p, a, b));
        }
    }
    best
}

/// The outcome of `agent` from `now` to the state 8.0 s ahead, if that is valid.
fn outcome(now: &State, then: &State) -> Option<Outcome> {
    if !then.valid {
        return None;
    }
    let frame = AgentFrame::new(now);
    let [x, y] = frame.to_agent(then.x, then.y).map(f64::from);
    let displacement = x.hypot(y);
    let dh = f64::from(wrap_angle(then.heading - now.heading)).to_degrees();
    let manoeuvre = if displacement < STAND_M {
        Manoeuvre::Standing
    } else if dh > TURN_DEG {
        Manoeuvre::Left
    } else if dh < -TURN_DEG {
        Manoeuvre::Right
    } else if dh.abs() <= LANE_CHANGE_HEADING_DEG
        && (LANE_CHANGE_LATERAL_M[0]..=LANE_CHANGE_LATERAL_M[1]).contains(&y.abs())
    {
        Manoeuvre::LaneChange
    } else {
        Manoeuvre::Straight
    };
    let cv = now.constant_velocity_future()[FUTURE_STEPS - 1];
    let constant_velocity_error = (then.x - cv[0]).hypot(then.y - cv[1]);
    let speed = f64::from(now.speed());
    let horizon = FUTURE_STEPS as f64 * STEP_SECONDS;
    let progress_over_constant_velocity = (speed >= MOVING_MPS).then(|| x / (speed * horizon));
    Some(Outcome {
        displacement,
        progress: Progress::of(displacement),
        manoeuvre,
        heading_change_deg: dh,
        lateral: y,
        constant_velocity_error,
        progress_over_constant_velocity,
    })
}

/// What one predicted agent (valid now) does.
pub fn observe(scene: &Scene, agent: usize) -> AgentObs {
    let states = &scene.agents[agent].states;
    let now_i = scene.current_index;
    let now = scene.current_state(agent);
    let before = now_i.checked_sub(DIFF_STEPS).and_then(|i| states.get(i)).filter(|s| s.valid);
    let dt = DIFF_STEPS as f64 * STEP_SECONDS;
    let acceleration = before.map(|b| (f64::from(now.speed()) - f64::from(b.speed())) / dt);
    let yaw_rate_deg = before.map(|b| f64::from(wrap_angle(now.heading - b.heading)).to_degrees().abs() / dt);
    let outcome = states.get(now_i + FUTURE_STEPS).and_then(|then| outcome(&now, then));
    let frame = AgentFrame::new(&now);
    let rect = view_rect();
    let view_agents = (0..scene.agents.len())
        .filter(|&o| o != agent)
        .map(|o| scene.current_state(o))
        .filter(|s| s.valid && in_rect(&rect, frame.to_agent(s.x, s.y)))
        .count();
    let view_map_points = scene
        .map_features
        .iter()
        .flat_map(|f| &f.points)
        .filter(|p| in_rect(&rect, frame.to_agent(p[0], p[1])))
        .count();
    let map_distance = map_distance(scene, [now.x, now.y]);
    AgentObs {
        agent_type: scene.agents[agent].agent_type,
        speed: f64::from(now.speed()),
        acceleration,
        yaw_rate_deg,
        outcome,
        off_map: map_distance > OFF_MAP_M,
        map_distance,
        view_agents,
        view_map_points,
    }
}

pub fn observe_scene(scene: &Scene, pair: [usize; 2]) -> SceneObs {
    SceneObs {
        agents_now: (0..scene.agents.len()).filter(|&a| scene.current_state(a).valid).count(),
        map_points: scene.map_features.iter().map(|f| f.points.len()).sum(),
        pair: pair.map(|a| observe(scene, a)),
    }
}

/// Median, 10th and 90th percentiles (linear interpolation between the
/// sorted values, as numpy's default); None for no values.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Spread {
    pub n: usize,
    pub median: f64,
    pub p10: f64,
    pub p90: f64,
}

pub fn percentile(sorted: &[f64], q: f64) -> f64 {
    let at = q * (sorted.len() - 1) as f64;
    let (lo, hi) = (at.floor() as usize, at.ceil() as usize);
    sorted[lo] + (sorted[hi] - sorted[lo]) * (at - lo as f64)
}

pub fn spread(values: impl IntoIterator<Item = f64>) -> Option<Spread> {
    let mut v: Vec<f64> = values.into_iter().collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    Some(Spread { n: v.len(), median: percentile(&v, 0.5), p10: percentile(&v, 0.1), p90: percentile(&v, 0.9) })
}

/// The pair's dependence: its progress classes over the pairs where both
/// agents have an outcome.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Dependence {
    pub pairs: usize,
    /// Counts [class of a][class of b] in the order stand, slow, go.
    pub table: [[usize; 3]; 3],
    pub p_a_go: f64,
    pub p_b_go: f64,
    pub p_both_go: f64,
    pub p_both_go_if_independent: f64,
    /// Wait = not go (stand or slow): 8 s displacement under [`GO_M`].
    pub p_a_wait: f64,
    pub p_b_wait: f64,
    pub p_both_wait: f64,
    pub p_both_wait_if_independent: f64,
    pub p_a_stand: f64,
    pub p_b_stand: f64,
    pub p_both_stand: f64,
    pub p_both_stand_if_independent: f64,
    /// Mutual information of the two classes (bits), plug-in estimate.
    pub mutual_information_bits: f64,
    /// What the plug-in estimate averages for independent classes with
    /// these margins: (I - 1)(J - 1) / (2 N ln 2), I and J the classes seen.
    pub mutual_information_bias_bits: f64,
}

pub fn dependence(classes: &[[Progress; 2]]) -> Option<Dependence> {
    if classes.is_empty() {
        return None;
    }
    let idx = |p: Progress| p as usize;
    let mut table = [[0usize; 3]; 3];
    for c in classes {
        table[idx(c[0])][idx(c[1])] += 1;
    }
    let n = classes.len() as f64;
    let row: Vec<f64> = (0..3).map(|i| table[i].iter().sum::<usize>() as f64 / n).collect();
    let col: Vec<f64> = (0..3).map(|j| (0..3).map(|i| table[i][j]).sum::<usize>() as f64 / n).collect();
    let mut mi = 0.0;
    for i in 0..3 {
        for j in 0..3 {
            let p = table[i][j] as f64 / n;
            if p > 0.0 {
                mi += p * (p / (row[i] * col[j])).log2();
            }
        }
    }
    let seen = |m: &[f64]| m.iter().filter(|&&p| p > 0.0).count() as f64;
    let (go, stand) = (idx(Progress::Go), idx(Progress::Stand));
    Some(Dependence {
        pairs: classes.len(),
        table,
        p_a_go: row[go],
        p_b_go: col[go],
        p_both_go: table[go][go] as f64 / n,
        p_both_go_if_independent: row[go] * col[go],
        p_a_wait: 1.0 - row[go],
        p_b_wait: 1.0 - col[go],
        p_both_wait: (0..2).flat_map(|i| (0..2).map(move |j| (i, j))).map(|(i, j)| table[i][j]).sum::<usize>() as f64
            / n,
        p_both_wait_if_independent: (1.0 - row[go]) * (1.0 - col[go]),
        p_a_stand: row[stand],
        p_b_stand: col[stand],
        p_both_stand: table[stand][stand] as f64 / n,
        p_both_stand_if_independent: row[stand] * col[stand],
        mutual_information_bits: mi.max(0.0),
        mutual_information_bias_bits: (seen(&row) - 1.0) * (seen(&col) - 1.0) / (2.0 * n * std::f64::consts::LN_2),
    })
}

/// One file's statistics.
#[derive(Clone, Debug, Serialize)]
pub struct FileStats {
    pub file: String,
    pub scenes: SceneTally,
    pub pair_agents: usize,
    /// Fractions of the pair agents by type.
    pub types: BTreeMap<&'static str, f64>,
    pub speed_mps: Option<Spread>,
    pub stopped_now: f64,
    pub acceleration_mps2: Option<Spread>,
    pub yaw_rate_abs_deg_s: Option<Spread>,
    /// Pair agents valid 8.0 s ahead (the outcome statistics are over these).
    pub with_8s_future: usize,
    pub displacement_8s_m: Option<Spread>,
    pub constant_velocity_error_8s_m: Option<Spread>,
    /// Over the pair agents moving at [`MOVING_MPS`] or more now.
    pub progress_over_constant_velocity: Option<Spread>,
    /// 8 s displacement of the agents slower than [`MOVING_MPS`] now.
    pub displacement_8s_slow_now_m: Option<Spread>,
    /// Progress over constant velocity's of agents at [`MOVING_MPS`] up to
    /// [`FAST_MPS`] now, and of those at [`FAST_MPS`] or more.
    pub progress_over_constant_velocity_2_to_5: Option<Spread>,
    pub progress_over_constant_velocity_5_up: Option<Spread>,
    /// Progress over constant velocity's of moving agents braking now
    /// (acceleration at or below [`BRAKING_MPS2`]).
    pub progress_over_constant_velocity_braking: Option<Spread>,
    pub standing_still: f64,
    pub turning_left: f64,
    pub turning_right: f64,
    pub changing_lanes: f64,
    pub going_straight: f64,
    pub agents_per_scene: Option<Spread>,
    pub map_points_per_scene: Option<Spread>,
    pub agents_in_view: Option<Spread>,
    pub map_points_in_view: Option<Spread>,
    pub off_map: f64,
    pub map_distance_m: Option<Spread>,
    pub dependence: Option<Dependence>,
}

fn fraction(n: usize, of: usize) -> f64 {
    if of == 0 { f64::NAN } else { n as f64 / of as f64 }
}

pub fn summarize(file: String, scenes: SceneTally, obs: &[SceneObs]) -> FileStats {
    let agents: Vec<&AgentObs> = obs.iter().flat_map(|s| &s.pair).collect();
    let outcomes: Vec<&Outcome> = agents.iter().filter_map(|a| a.outcome.as_ref()).collect();
    let count = |f: &dyn Fn(&AgentObs) -> bool| agents.iter().filter(|a| f(a)).count();
    let manoeuvre = |m: Manoeuvre| fraction(outcomes.iter().filter(|o| o.manoeuvre == m).count(), outcomes.len());
    let types = AgentType::PREDICTED
        .iter()
        .map(|&t| (t.name(), fraction(count(&|a| a.agent_type == t), agents.len())))
        .collect();
    let progress_where = |f: &dyn Fn(&AgentObs) -> bool| {
        spread(agents.iter().filter(|a| f(a)).filter_map(|a| a.outcome?.progress_over_constant_velocity))
    };
    let classes: Vec<[Progress; 2]> =
        obs.iter().filter_map(|s| Some([s.pair[0].outcome?.progress, s.pair[1].outcome?.progress])).collect();
    FileStats {
        file,
        scenes,
        pair_agents: agents.len(),
        types,
        speed_mps: spread(agents.iter().map(|a| a.speed)),
        stopped_now: fraction(count(&|a| a.speed < STOPPED_NOW_MPS), agents.len()),
        acceleration_mps2: spread(agents.iter().filter_map(|a| a.acceleration)),
        yaw_rate_abs_deg_s: spread(agents.iter().filter_map(|a| a.yaw_rate_deg)),
        with_8s_future: outcomes.len(),
        displacement_8s_m: spread(outcomes.iter().map(|o| o.displacement)),
        constant_velocity_error_8s_m: spread(outcomes.iter().map(|o| o.constant_velocity_error)),
        progress_over_constant_velocity: spread(outcomes.iter().filter_map(|o| o.progress_over_constant_velocity)),
        displacement_8s_slow_now_m: spread(
            agents.iter().filter(|a| a.speed < MOVING_MPS).filter_map(|a| Some(a.outcome?.displacement)),
        ),
        progress_over_constant_velocity_2_to_5: progress_where(&|a| a.speed < FAST_MPS),
        progress_over_constant_velocity_5_up: progress_where(&|a| a.speed >= FAST_MPS),
        progress_over_constant_velocity_braking: progress_where(&|a| a.acceleration.is_some_and(|x| x <= BRAKING_MPS2)),
        standing_still: manoeuvre(Manoeuvre::Standing),
        turning_left: manoeuvre(Manoeuvre::Left),
        turning_right: manoeuvre(Manoeuvre::Right),
        changing_lanes: manoeuvre(Manoeuvre::LaneChange),
        going_straight: manoeuvre(Manoeuvre::Straight),
        agents_per_scene: spread(obs.iter().map(|s| s.agents_now as f64)),
        map_points_per_scene: spread(obs.iter().map(|s| s.map_points as f64)),
        agents_in_view: spread(agents.iter().map(|a| a.view_agents as f64)),
        map_points_in_view: spread(agents.iter().map(|a| a.view_map_points as f64)),
        off_map: fraction(count(&|a| a.off_map), agents.len()),
        map_distance_m: spread(agents.iter().map(|a| a.map_distance)),
        dependence: dependence(&classes),
    }
}

/// Reads one file: every scene whose pair resolves is observed.
pub fn file_stats(path: &Path) -> anyhow::Result<FileStats> {
    let mut tally = SceneTally::default();
    let mut obs = Vec::new();
    read_scenes(path, &mut tally, |tally, i, _, scene| {
        match scene.interacting_pair() {
            Ok(pair) => {
                tally.use_scene(&scene);
                obs.push(observe_scene(&scene, pair));
            }
            Err(e) => tally.skip(path, i, &scene.scenario_id, format!("no predictable pair: {e}")),
        }
        Ok(())
    })?;
    Ok(summarize(path.display().to_string(), tally, &obs))
}

fn fmt_spread(s: &Option<Spread>, decimals: usize) -> String {
    match s {
        Some(s) => format!("{:.d$} ({:.d$} – {:.d$})", s.median, s.p10, s.p90, d = decimals),
        None => "–".into(),
    }
}

fn fmt_frac(f: f64) -> String {
    if f.is_nan() { "–".into() } else { format!("{f:.2}") }
}

/// The markdown table: one row per statistic, one column per file.
pub fn table(stats: &[FileStats]) -> String {
    let name =
        |s: &FileStats| Path::new(&s.file).file_name().map_or(s.file.clone(), |n| n.to_string_lossy().into_owned());
    let mut rows: Vec<(String, Vec<String>)> = Vec::new();
    let mut row = |label: &str, f: &dyn Fn(&FileStats) -> String| {
        rows.push((label.to_string(), stats.iter().map(f).collect()));
    };
    let dep = |s: &FileStats, f: &dyn Fn(&Dependence) -> String| s.dependence.as_ref().map_or("–".into(), f);
    row("scenes used / skipped", &|s| format!("{} / {}", s.scenes.used, s.scenes.skipped));
    row("implausible states ignored", &|s| s.scenes.implausible_states_ignored.to_string());
    row("pair agents (vehicle / pedestrian / cyclist)", &|s| {
        let t = |k: &str| fmt_frac(s.types[k]);
        format!("{} ({} / {} / {})", s.pair_agents, t("vehicle"), t("pedestrian"), t("cyclist"))
    });
    row("speed now, m/s: median (p10 – p90)", &|s| fmt_spread(&s.speed_mps, 1));
    row("stopped now (< 0.5 m/s)", &|s| fmt_frac(s.stopped_now));
    row("acceleration now (0.5 s), m/s²", &|s| fmt_spread(&s.acceleration_mps2, 2));
    row("\\|yaw rate\\| now (0.5 s), deg/s", &|s| fmt_spread(&s.yaw_rate_abs_deg_s, 1));
    row("pair agents valid at 8 s", &|s| s.with_8s_future.to_string());
    row("8 s displacement, m", &|s| fmt_spread(&s.displacement_8s_m, 1));
    row("constant velocity's error at 8 s, m", &|s| fmt_spread(&s.constant_velocity_error_8s_m, 1));
    row("progress at 8 s / constant velocity's (moving ≥ 2 m/s now)", &|s| {
        fmt_spread(&s.progress_over_constant_velocity, 2)
    });
    row("… of those at 2–5 m/s now", &|s| fmt_spread(&s.progress_over_constant_velocity_2_to_5, 2));
    row("… of those at 5 m/s or more now", &|s| fmt_spread(&s.progress_over_constant_velocity_5_up, 2));
    row("… of those braking now (≤ −0.5 m/s²)", &|s| fmt_spread(&s.progress_over_constant_velocity_braking, 2));
    row("8 s displacement of agents below 2 m/s now, m", &|s| fmt_spread(&s.displacement_8s_slow_now_m, 1));
    row("standing still (8 s displacement < 1 m)", &|s| fmt_frac(s.standing_still));
    row("turning left (heading +30° or more)", &|s| fmt_frac(s.turning_left));
    row("turning right (heading −30° or more)", &|s| fmt_frac(s.turning_right));
    row("changing lanes (2.5–5 m sideways, heading within 10°)", &|s| fmt_frac(s.changing_lanes));
    row("going straight (the rest)", &|s| fmt_frac(s.going_straight));
    row("agents valid now per scene", &|s| fmt_spread(&s.agents_per_scene, 0));
    row("map points per scene", &|s| fmt_spread(&s.map_points_per_scene, 0));
    row("other agents in the 224x448 view", &|s| fmt_spread(&s.agents_in_view, 0));
    row("map points in the 224x448 view", &|s| fmt_spread(&s.map_points_in_view, 0));
    row("starting off the drawn map (no map within 5 m)", &|s| fmt_frac(s.off_map));
    row("distance to the nearest map feature, m", &|s| fmt_spread(&s.map_distance_m, 1));
    row("pairs with both agents valid at 8 s", &|s| dep(s, &|d| d.pairs.to_string()));
    row("P(both go) / P(a go) P(b go) (go: 15 m or more)", &|s| {
        dep(s, &|d| format!("{:.2} / {:.2}", d.p_both_go, d.p_both_go_if_independent))
    });
    row("P(both wait) / P(a wait) P(b wait) (wait: < 15 m)", &|s| {
        dep(s, &|d| format!("{:.2} / {:.2}", d.p_both_wait, d.p_both_wait_if_independent))
    });
    row("P(both stand) / P(a stand) P(b stand)", &|s| {
        dep(s, &|d| format!("{:.2} / {:.2}", d.p_both_stand, d.p_both_stand_if_independent))
    });
    row("MI of progress classes, bits (bias if independent)", &|s| {
        dep(s, &|d| format!("{:.3} ({:.3})", d.mutual_information_bits, d.mutual_information_bias_bits))
    });
    let mut md = format!(
        "| statistic | {} |\n| --- |{}\n",
        stats.iter().map(|s| format!("`{}`", name(s))).collect::<Vec<_>>().join(" | "),
        " ---: |".repeat(stats.len())
    );
    for (label, cells) in rows {
        md += &format!("| {label} | {} |\n", cells.join(" | "));
    }
    md
}

pub fn run(files: &[std::path::PathBuf], json: Option<&Path>) -> anyhow::Result<()> {
    let mut all = Vec::new();
    for f in files {
        let s = file_stats(f)?;
        println!("{}: {}", f.display(), s.scenes.line());
        all.push(s);
    }
    println!();
    print!("{}", table(&all));
    if let Some(out) = json {
        let value = serde_json::json!({
            "thresholds": {
                "stand_m": STAND_M, "go_m": GO_M, "turn_deg": TURN_DEG,
                "lane_change_lateral_m": LANE_CHANGE_LATERAL_M, "lane_change_heading_deg": LANE_CHANGE_HEADING_DEG,
                "off_map_m": OFF_MAP_M, "diff_steps": DIFF_STEPS, "stopped_now_mps": STOPPED_NOW_MPS,
                "view_m": view_rect(),
            },
            "files": all,
        });
        std::fs::write(out, serde_json::to_string_pretty(&value)?)
            .with_context(|| format!("writing {}", out.display()))?;
    }
    Ok(())
}

/// `air2-train inspect`: one JSON line per record (its counts, pair and
/// physically impossible states, or why it is not a valid scene), then one
/// line with the scenes used and skipped. Fails only on an unreadable file.
pub fn inspect(path: &Path) -> anyhow::Result<()> {
    let mut tally = SceneTally::default();
    // By record index: a skipped record's line takes its place in the order.
    let mut lines = BTreeMap::new();
    read_scenes(path, &mut tally, |tally, i, _, scene| {
        let points: usize = scene.map_features.iter().map(|f| f.points.len()).sum();
        let pair = scene.interacting_pair().map(|p| p.map(|a| scene.agents[a].id));
        let implausible: Vec<serde_json::Value> =
            scene.implausible.iter().map(|r| serde_json::json!({"field": r.field, "reason": r.reason})).collect();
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
            "pair": pair.as_ref().ok(),
            "pair_error": pair.as_ref().err().map(|e| e.to_string()),
            "implausible_states": implausible,
        });
        lines.insert(i, line);
        tally.use_scene(&scene);
        Ok(())
    })?;
    for s in &tally.skipped_scenes {
        lines.insert(
            s.record,
            serde_json::json!({"index": s.record, "scenario_id": s.scenario_id, "skipped": s.reason}),
        );
    }
    for line in lines.values() {
        println!("{line}");
    }
    let summary = serde_json::json!({
        "scenes_used": tally.used,
        "scenes_skipped": tally.skipped,
        "implausible_states_ignored": tally.implausible_states_ignored,
    });
    println!("{summary}");
    Ok(())
}

/// What a reader will make of a scenario `simulate` generated (record
/// `index` of `out`): used when it converts and its pair resolves, skipped
/// (it is still written) otherwise.
pub fn check_generated(out: &Path, index: usize, scenario: &Scenario, tally: &mut SceneTally) {
    match Scene::from_womd(scenario, &Limits::default(), "scenario") {
        Ok(scene) => match scene.interacting_pair() {
            Ok(_) => tally.use_scene(&scene),
            Err(e) => tally.skip(out, index, &scene.scenario_id, format!("no predictable pair: {e}")),
        },
        Err(e) => tally.skip(out, index, scenario.scenario_id(), format!("not a valid scene: {e}")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use air2_core::scene::{Agent, FeatureKind, LaneType, MapFeature};
    use std::f64::consts::FRAC_PI_2;

    /// An agent valid at all 91 steps, its state at step t (t = 10 is now)
    /// given by `at(seconds from now) -> (x, y, heading, speed)`.
    fn agent(id: i64, agent_type: AgentType, at: impl Fn(f64) -> (f64, f64, f64, f64)) -> Agent {
        let states = (0..91)
            .map(|t| {
                let (x, y, h, v) = at((t as f64 - 10.0) * 0.1);
                State {
                    x,
                    y,
                    heading: h as f32,
                    velocity_x: (v * h.cos()) as f32,
                    velocity_y: (v * h.sin()) as f32,
                    length: 4.0,
                    width: 2.0,
                    valid: true,
                }
            })
            .collect();
        Agent { id, agent_type, is_sdc: false, states }
    }

    fn straight(id: i64, speed: f64) -> Agent {
        agent(id, AgentType::Vehicle, move |s| (speed * s, 0.0, 0.0, speed))
    }

    fn scene(agents: Vec<Agent>, map_features: Vec<MapFeature>) -> Scene {
        Scene {
            scenario_id: "s".into(),
            current_index: 10,
            objects_of_interest: agents.iter().take(2).map(|a| a.id).collect(),
            tracks_to_predict: vec![],
            implausible: vec![],
            agents,
            map_features,
            signals: vec![],
        }
    }

    fn lane(points: Vec<[f64; 2]>) -> MapFeature {
        MapFeature::new(1, FeatureKind::Lane(LaneType::SurfaceStreet), points)
    }

    #[test]
    fn percentiles_interpolate_like_numpy() {
        let v: Vec<f64> = (1..=10).map(f64::from).collect();
        let s = spread(v.iter().rev().copied()).unwrap();
        assert_eq!(s.n, 10);
        assert!((s.median - 5.5).abs() < 1e-12 && (s.p10 - 1.9).abs() < 1e-12 && (s.p90 - 9.1).abs() < 1e-12, "{s:?}");
        assert_eq!(spread([3.0]).unwrap().p90, 3.0);
        assert!(spread(std::iter::empty()).is_none());
    }

    #[test]
    fn kinematics_now_and_the_8s_outcome_of_hand_made_agents() {
        // 10 m/s straight on; 5 -> 6 m/s over the last 0.5 s; standing.
        let accelerating = agent(2, AgentType::Vehicle, |s| {
            let v = if s <= -0.5 { 5.0 } else { 6.0 + 2.0 * s.min(0.0) };
            (6.0 * s, 0.0, 0.0, v)
        });
        let standing = agent(3, AgentType::Pedestrian, |_| (0.0, 0.0, 0.0, 0.0));
        let s = scene(vec![straight(1, 10.0), accelerating, standing], vec![]);
        let a = observe(&s, 0);
        assert!((a.speed - 10.0).abs() < 1e-5 && a.acceleration.unwrap().abs() < 1e-4, "{a:?}");
        assert!(a.yaw_rate_deg.unwrap().abs() < 1e-6);
        let o = a.outcome.unwrap();
        assert!((o.displacement - 80.0).abs() < 1e-3, "{o:?}");
        assert_eq!((o.manoeuvre, o.progress), (Manoeuvre::Straight, Progress::Go));
        assert!(o.constant_velocity_error < 1e-3 && (o.progress_over_constant_velocity.unwrap() - 1.0).abs() < 1e-5);
        assert_eq!(observe(&s, 2).outcome.unwrap().progress_over_constant_velocity, None, "standing: no ratio");
        // Braking from 10 m/s at 2 m/s² now: stops after 25 m, where constant
        // velocity says 80 m.
        let braking = agent(4, AgentType::Vehicle, |s| {
            let t = s.clamp(0.0, 5.0);
            (10.0 * s.min(0.0) + 10.0 * t - t * t, 0.0, 0.0, 10.0 - 2.0 * t)
        });
        let o = observe(&scene(vec![braking], vec![]), 0).outcome.unwrap();
        assert!((o.constant_velocity_error - 55.0).abs() < 1e-3, "{o:?}");
        assert!((o.progress_over_constant_velocity.unwrap() - 25.0 / 80.0).abs() < 1e-5, "{o:?}");
        let b = observe(&s, 1);
        assert!((b.acceleration.unwrap() - 2.0).abs() < 1e-4, "{b:?}");
        let c = observe(&s, 2).outcome.unwrap();
        assert_eq!((c.manoeuvre, c.progress), (Manoeuvre::Standing, Progress::Stand));
        // 8 m in 8 s: slow.
        let s = scene(vec![straight(1, 1.0)], vec![]);
        assert_eq!(observe(&s, 0).outcome.unwrap().progress, Progress::Slow);
        // Not valid 8 s ahead: no outcome; not valid 0.5 s ago: no rates.
        let mut s = scene(vec![straight(1, 10.0)], vec![]);
        s.agents[0].states[90].valid = false;
        s.agents[0].states[5].valid = false;
        let a = observe(&s, 0);
        assert!(a.outcome.is_none() && a.acceleration.is_none() && a.yaw_rate_deg.is_none(), "{a:?}");
    }

    #[test]
    fn turns_and_lane_changes_are_told_apart() {
        // A quarter circle of radius 20 m over the 8 s, to the left or right;
        // before now, straight. Heading 90 degrees at the end.
        let turn = |sign: f64| {
            move |s: f64| {
                let w = FRAC_PI_2 / 8.0;
                if s <= 0.0 {
                    (20.0 * w * s, 0.0, 0.0, 20.0 * w)
                } else {
                    let a = w * s;
                    (20.0 * a.sin(), sign * 20.0 * (1.0 - a.cos()), sign * a, 20.0 * w)
                }
            }
        };
        // 3.5 m to the left, heading back to 0 at the end: a lane change.
        let change = |s: f64| {
            let y = if s <= 0.0 { 0.0 } else { 3.5 * (s / 8.0).min(1.0) };
            let h = if s > 0.0 && s < 8.0 { (3.5f64 / 8.0 / 10.0).atan() } else { 0.0 };
            (10.0 * s, y, h, 10.0)
        };
        // 7 m sideways is not a lane change (and not a turn).
        let drift = |s: f64| (10.0 * s, if s <= 0.0 { 0.0 } else { 7.0 * s / 8.0 }, 0.0, 10.0);
        let s = scene(
            vec![
                agent(1, AgentType::Vehicle, turn(1.0)),
                agent(2, AgentType::Vehicle, turn(-1.0)),
                agent(3, AgentType::Vehicle, change),
                agent(4, AgentType::Cyclist, drift),
            ],
            vec![],
        );
        let m = |a: usize| observe(&s, a).outcome.unwrap();
        assert_eq!(m(0).manoeuvre, Manoeuvre::Left, "{:?}", m(0));
        assert!((m(0).heading_change_deg - 90.0).abs() < 1e-3);
        assert_eq!(m(1).manoeuvre, Manoeuvre::Right, "{:?}", m(1));
        assert_eq!(m(2).manoeuvre, Manoeuvre::LaneChange, "{:?}", m(2));
        assert!((m(2).lateral - 3.5).abs() < 1e-3);
        assert_eq!(m(3).manoeuvre, Manoeuvre::Straight, "{:?}", m(3));
    }

    #[test]
    fn the_view_and_the_drawn_map_are_the_rasters() {
        assert_eq!(view_rect(), [-44.8, 134.4, -44.8, 44.8]);
        // Heading north at (100, 100): ahead is +y, left is -x.
        let north = |x: f64, y: f64| agent(9, AgentType::Vehicle, move |_| (x, y, FRAC_PI_2, 0.0));
        let points = [
            [100.0, 100.0 + 134.0], // ahead, inside
            [100.0, 100.0 + 135.0], // ahead, outside
            [100.0, 100.0 - 44.0],  // behind, inside
            [100.0, 100.0 - 45.5],  // behind, outside
            [100.0 - 44.5, 100.0],  // left, inside
            [100.0 + 45.0, 100.0],  // right, outside
        ];
        let features = points.iter().map(|&p| MapFeature::new(2, FeatureKind::StopSign, vec![p])).collect();
        let mut agents = vec![north(100.0, 100.0)];
        agents.extend(points.iter().enumerate().map(|(i, p)| {
            let [x, y] = *p;
            agent(10 + i as i64, AgentType::Pedestrian, move |_| (x, y, 0.0, 0.0))
        }));
        agents[3].states[10].valid = false; // inside, but not valid now
        let s = scene(agents, features);
        let a = observe(&s, 0);
        assert_eq!((a.view_map_points, a.view_agents), (3, 2), "{a:?}");
        // Its nearest map point is 44 m away: off the drawn map.
        assert!(a.off_map && (a.map_distance - 44.0).abs() < 1e-9, "{a:?}");

        // A lane's segment counts, not only its points (50 m apart here).
        let on = |y: f64| {
            let s = scene(vec![north(0.0, y)], vec![lane(vec![[-50.0, 0.0], [50.0, 0.0]])]);
            !observe(&s, 0).off_map
        };
        assert!(on(3.0) && on(-4.9) && !on(5.5) && !on(-8.0));
        let s = scene(vec![north(20.0, 3.0)], vec![lane(vec![[-50.0, 0.0], [50.0, 0.0]])]);
        assert!((observe(&s, 0).map_distance - 3.0).abs() < 1e-9);
        assert_eq!(observe(&scene(vec![north(0.0, 0.0)], vec![]), 0).map_distance, f64::INFINITY);
        // A polygon's closing edge counts too.
        let crosswalk =
            MapFeature::new(3, FeatureKind::Crosswalk, vec![[0.0, 0.0], [40.0, 0.0], [40.0, 40.0], [0.0, 40.0]]);
        let s = scene(vec![north(-3.0, 20.0)], vec![crosswalk]);
        assert!(!observe(&s, 0).off_map);
    }

    #[test]
    fn dependence_of_the_pair_against_independence() {
        use Progress::*;
        // One goes exactly when the other stands: 1 bit, never both go.
        let d = dependence(&[[Go, Stand], [Stand, Go], [Go, Stand], [Stand, Go]]).unwrap();
        assert!((d.mutual_information_bits - 1.0).abs() < 1e-12, "{d:?}");
        assert_eq!((d.p_both_go, d.p_both_go_if_independent), (0.0, 0.25));
        assert_eq!((d.p_both_stand, d.p_both_stand_if_independent), (0.0, 0.25));
        assert_eq!((d.p_both_wait, d.p_both_wait_if_independent, d.p_a_wait), (0.0, 0.25, 0.5));
        assert_eq!(d.table[Go as usize][Stand as usize], 2);
        // Every combination once: independent, no information.
        let d = dependence(&[[Go, Go], [Go, Slow], [Slow, Go], [Slow, Slow]]).unwrap();
        assert!(d.mutual_information_bits.abs() < 1e-12, "{d:?}");
        assert_eq!((d.p_both_go, d.p_both_go_if_independent, d.p_a_go, d.p_b_go), (0.25, 0.25, 0.5, 0.5));
        assert_eq!((d.p_both_wait, d.p_both_wait_if_independent), (0.25, 0.25));
        assert!((d.mutual_information_bias_bits - 1.0 / (8.0 * std::f64::consts::LN_2)).abs() < 1e-12);
        // Both go together: P(both go) above the product.
        let d = dependence(&[[Go, Go], [Stand, Stand], [Go, Go], [Stand, Stand]]).unwrap();
        assert_eq!((d.p_both_go, d.p_both_go_if_independent), (0.5, 0.25));
        assert_eq!((d.p_both_stand, d.p_both_stand_if_independent), (0.5, 0.25));
        assert_eq!((d.p_both_wait, d.p_both_wait_if_independent), (0.5, 0.25));
        assert!(dependence(&[]).is_none());
    }

    #[test]
    fn a_file_summary_counts_fractions_over_the_right_agents() {
        let map = vec![lane(vec![[-100.0, 0.0], [200.0, 0.0]])];
        // Scene 1: one goes (80 m), one stands, off the map at y = 20.
        let stand = agent(2, AgentType::Pedestrian, |_| (0.0, 20.0, 0.0, 0.0));
        let s1 = scene(vec![straight(1, 10.0), stand], map.clone());
        // Scene 2: both go, one of them has no 8 s future.
        let mut s2 = scene(vec![straight(1, 10.0), straight(2, 12.0)], map);
        s2.agents[1].states[90].valid = false;
        let obs = [observe_scene(&s1, [0, 1]), observe_scene(&s2, [0, 1])];
        let tally = SceneTally { used: 2, ..Default::default() };
        let f = summarize("x.tfrecord".into(), tally, &obs);
        assert_eq!((f.pair_agents, f.with_8s_future), (4, 3));
        assert_eq!(f.types["vehicle"], 0.75);
        assert_eq!(f.off_map, 0.25);
        assert!((f.standing_still - 1.0 / 3.0).abs() < 1e-12 && (f.going_straight - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(f.stopped_now, 0.25);
        assert_eq!(f.agents_per_scene.unwrap().median, 2.0);
        let d = f.dependence.as_ref().unwrap();
        assert_eq!(d.pairs, 1, "only scene 1 has both outcomes");
        assert_eq!((d.p_a_go, d.p_b_stand), (1.0, 1.0));
        let md = table(&[f.clone(), f]);
        assert!(md.starts_with("| statistic | `x.tfrecord` | `x.tfrecord` |\n| --- | ---: | ---: |\n"), "{md}");
        assert!(md.contains("| scenes used / skipped | 2 / 0 | 2 / 0 |"), "{md}");
        assert!(md.contains("| starting off the drawn map (no map within 5 m) | 0.25 | 0.25 |"), "{md}");
    }

    #[test]
    fn progress_by_speed_now_and_braking_fall_in_their_own_rows() {
        // 3 m/s now, then 6 m/s from 1 s on: 45 m where constant velocity
        // says 24. 10 m/s straight on. Braking at 2 m/s² from 10 m/s half
        // a second ago. 1 m/s straight on: 8 m, below 2 m/s now.
        let speeding_up = agent(1, AgentType::Vehicle, |s| {
            let x = if s <= 1.0 { 3.0 * s } else { 3.0 + 6.0 * (s - 1.0) };
            (x, 0.0, 0.0, if s <= 1.0 { 3.0 } else { 6.0 })
        });
        let braking = agent(4, AgentType::Vehicle, |s| {
            let t = (s + 0.5).clamp(0.0, 5.0);
            (10.0 * (s + 0.5).min(0.0) + 10.0 * t - t * t - 4.75, 0.0, 0.0, 10.0 - 2.0 * t)
        });
        let b = observe(&scene(vec![braking.clone()], vec![]), 0);
        assert!((b.acceleration.unwrap() + 2.0).abs() < 1e-4 && (b.speed - 9.0).abs() < 1e-4, "{b:?}");
        let b = b.outcome.unwrap().progress_over_constant_velocity.unwrap();
        assert!((b - 20.25 / 72.0).abs() < 1e-4, "{b}");
        let s1 = scene(vec![speeding_up, straight(2, 10.0)], vec![]);
        let s2 = scene(vec![braking, straight(3, 1.0)], vec![]);
        let obs = [observe_scene(&s1, [0, 1]), observe_scene(&s2, [0, 1])];
        let f = summarize("x".into(), SceneTally { used: 2, ..Default::default() }, &obs);
        let slow = f.progress_over_constant_velocity_2_to_5.unwrap();
        assert_eq!(slow.n, 1);
        assert!((slow.median - 45.0 / 24.0).abs() < 1e-3, "{slow:?}");
        let fast = f.progress_over_constant_velocity_5_up.unwrap();
        assert_eq!(fast.n, 2, "10 m/s on, and the braking one at 9 m/s now");
        assert!((fast.median - (1.0 + b) / 2.0).abs() < 1e-4, "{fast:?}");
        let braking = f.progress_over_constant_velocity_braking.unwrap();
        assert!(braking.n == 1 && (braking.median - b).abs() < 1e-9, "{braking:?}");
        let below = f.displacement_8s_slow_now_m.unwrap();
        assert!(below.n == 1 && (below.median - 8.0).abs() < 1e-3, "{below:?}");
        let md = table(&[f]);
        assert!(md.contains("| … of those at 2–5 m/s now | 1.88 (1.88 – 1.88) |"), "{md}");
    }
}

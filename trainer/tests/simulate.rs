//! `air2-train simulate`: what it writes reads back through the project's
//! WOMD reader as valid scenes, is reproducible for a seed (and the same
//! bytes for a seed as when the test was written), has no two boxes
//! overlapping at any step, keeps accelerations physical, and produces pairs
//! whose outcomes are jointly correlated.

use std::path::Path;
use std::process::Command;

use air2_core::proto::waymo::Scenario;
use air2_core::scene::{AgentType, Limits, Scene};
use air2_core::tfrecord::read_scenarios;

fn simulate(dir: &Path, name: &str, n: u32, seed: u32, extra: &[&str]) -> (Vec<u8>, String) {
    let out = dir.join(name);
    let o = Command::new(env!("CARGO_BIN_EXE_air2-train"))
        .args(["simulate", "--scenarios", &n.to_string(), "--seed", &seed.to_string(), "--out"])
        .arg(&out)
        .args(extra)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    (std::fs::read(&out).unwrap(), String::from_utf8(o.stdout).unwrap())
}

/// Separating-axis overlap of two boxes (centre, heading, length, width),
/// written independently of the simulator's own check.
fn overlap(a: ([f64; 2], f64, f64, f64), b: ([f64; 2], f64, f64, f64)) -> bool {
    let corners = |(c, h, l, w): ([f64; 2], f64, f64, f64)| {
        let (ch, sh) = (h.cos(), h.sin());
        [(0.5, 0.5), (0.5, -0.5), (-0.5, -0.5), (-0.5, 0.5)]
            .map(|(u, v)| [c[0] + u * l * ch - v * w * sh, c[1] + u * l * sh + v * w * ch])
    };
    let (ca, cb) = (corners(a), corners(b));
    [a.1, a.1 + std::f64::consts::FRAC_PI_2, b.1, b.1 + std::f64::consts::FRAC_PI_2].iter().all(|&h| {
        let (ax, ay) = (h.cos(), h.sin());
        let span = |cs: &[[f64; 2]; 4]| {
            cs.iter()
                .map(|p| p[0] * ax + p[1] * ay)
                .fold((f64::INFINITY, f64::NEG_INFINITY), |m, v| (m.0.min(v), m.1.max(v)))
        };
        let ((a0, a1), (b0, b1)) = (span(&ca), span(&cb));
        a1 >= b0 && b1 >= a0
    })
}

fn check_scenario(s: &Scenario) {
    let scene = Scene::from_womd(s, &Limits::default(), "scenario").expect("reads back as a valid scene");
    assert_eq!(s.timestamps_seconds.len(), 91);
    assert_eq!(s.dynamic_map_states.len(), 91);
    assert_eq!(scene.current_index, 10);
    let pair = scene.resolve_pair(&scene.objects_of_interest, "objects_of_interest").expect("a predictable pair");
    assert_eq!(s.tracks_to_predict.len(), 2);
    let mut ttp: Vec<i64> = scene.tracks_to_predict.clone();
    ttp.sort();
    let mut ooi = scene.objects_of_interest.clone();
    ooi.sort();
    assert_eq!(ttp, ooi, "tracks_to_predict are the pair");
    let sdc = scene.agents.iter().position(|a| a.is_sdc).expect("an SDC");
    assert_eq!(scene.agents[sdc].agent_type, AgentType::Vehicle);
    assert!(scene.agents[sdc].states.iter().all(|st| st.valid), "the SDC is valid throughout");
    assert!(pair.iter().any(|&p| scene.agents[p].agent_type == AgentType::Vehicle));
    // No two boxes overlap at any step (shrunk by the 2-4 cm position noise).
    for t in 0..91 {
        let boxes: Vec<_> = scene
            .agents
            .iter()
            .filter_map(|a| {
                let st = a.states[t];
                st.valid.then(|| {
                    ([st.x, st.y], f64::from(st.heading), f64::from(st.length) - 0.2, f64::from(st.width) - 0.2)
                })
            })
            .collect();
        for i in 0..boxes.len() {
            for j in i + 1..boxes.len() {
                assert!(!overlap(boxes[i], boxes[j]), "{}: boxes overlap at step {t}", scene.scenario_id);
            }
        }
    }
    // Physical accelerations: speed (from the velocity fields) over 0.5 s.
    for a in &scene.agents {
        for t in 0..86 {
            let (s0, s1) = (a.states[t], a.states[t + 5]);
            if s0.valid && s1.valid && (t + 1..t + 5).all(|k| a.states[k].valid) {
                let acc = (s1.speed() - s0.speed()) / 0.5;
                assert!(acc.abs() < 7.0, "{}: agent {} accelerates {acc} m/s² at step {t}", scene.scenario_id, a.id);
            }
        }
    }
}

/// The simulator's templates, as `--stats` and `--summary` name them.
const TEMPLATES: [&str; 12] = [
    "unprotected_left",
    "stop_sign",
    "all_way_stop",
    "merge",
    "lane_change",
    "following",
    "independent",
    "right_turn_pedestrian",
    "pedestrian_crossing",
    "right_turn_cyclist",
    "cyclist_stop_sign",
    "cyclist_left_turn",
];

#[test]
fn scenarios_read_back_are_valid_and_physical() {
    let dir = tempfile::tempdir().unwrap();
    let (_, _) = simulate(dir.path(), "a.tfrecord", 60, 11, &[]);
    let scenarios = read_scenarios(dir.path().join("a.tfrecord")).unwrap();
    assert_eq!(scenarios.len(), 60);
    for s in &scenarios {
        check_scenario(s);
    }
}

#[test]
fn output_is_deterministic_for_a_seed() {
    let dir = tempfile::tempdir().unwrap();
    let (a, _) = simulate(dir.path(), "a.tfrecord", 12, 5, &[]);
    let (b, _) = simulate(dir.path(), "b.tfrecord", 12, 5, &[]);
    let (c, _) = simulate(dir.path(), "c.tfrecord", 12, 6, &[]);
    assert!(a == b, "same seed, same bytes");
    assert!(a != c, "another seed, other scenarios");
    // Scenario i depends only on (seed, i): a shorter run is a prefix.
    let (d, _) = simulate(dir.path(), "d.tfrecord", 5, 5, &[]);
    assert!(a.starts_with(&d));
}

/// A seed stands for the same scenes from one version to the next: the
/// models were trained, and README's and docs/sim-vs-real.md's numbers
/// measured, on files named by their seed. So tidying `trainer/src/simulate`
/// must draw every random number in the same order, and this test holds the
/// bytes of one run (100 scenes of seed 5, which have every template, every
/// map each template uses and independent pairs of every class).
///
/// Update the constants only on a deliberate change of what the simulator
/// generates (and say so where its numbers are quoted); they are the
/// `sha256sum` of `air2-train simulate --scenarios 100 --seed 5 --out
/// sim.tfrecord --summary sim.jsonl`. They were measured on x86-64 Linux:
/// `sin`, `cos` and the like come from the platform's maths library, and
/// one that rounds differently may write other bytes.
#[test]
fn simulated_bytes_are_unchanged() {
    const TFRECORD_SHA256: &str = "9f2aef8ca8a2a3a2162803a1f207c9b2f49667d795ad0b9c83d11f37cff21bae";
    const SUMMARY_SHA256: &str = "38e8d97757d2998cd63def1879c08a0def1dd66ebf0a20b48eb9082fdc135914";
    let dir = tempfile::tempdir().unwrap();
    let summary = dir.path().join("sim.jsonl");
    let (bytes, _) = simulate(dir.path(), "sim.tfrecord", 100, 5, &["--summary", summary.to_str().unwrap()]);
    let summaries = std::fs::read_to_string(&summary).unwrap();
    let templates: std::collections::BTreeSet<String> = summaries
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["template"].as_str().unwrap().to_string())
        .collect();
    for t in TEMPLATES {
        assert!(templates.contains(t), "template {t} is in the run the digests hold");
    }
    assert_eq!(air2_core::contract::sha256_hex(&bytes), TFRECORD_SHA256, "the simulated scenes changed");
    assert_eq!(air2_core::contract::sha256_hex(summaries.as_bytes()), SUMMARY_SHA256, "the scenes' summaries changed");
}

#[test]
fn stats_show_correlated_outcomes_and_the_pair_type_mix() {
    let dir = tempfile::tempdir().unwrap();
    let (_, stdout) = simulate(dir.path(), "s.tfrecord", 250, 21, &["--stats"]);
    let stats: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let all = &stats["all"];
    let f = |k: &str| all[k].as_f64().unwrap();
    assert_eq!(all["scenarios"], 250);
    // Each agent's own future is multimodal ...
    assert!((0.25..0.75).contains(&f("p_a_goes")), "{all}");
    assert!((0.25..0.85).contains(&f("p_b_goes")), "{all}");
    // ... while, where the pair resolves a conflict, the joint is far from
    // the product of the marginals: both-go and both-wait are rarer than if
    // independent (both-go less so since merging yielders keep going).
    let conflicts = &stats["all_conflicts"];
    let g = |k: &str| conflicts[k].as_f64().unwrap();
    assert!(g("p_both_go") < 0.8 * g("p_both_go_if_independent"), "{conflicts}");
    assert!(g("p_both_wait") < 0.5 * g("p_both_wait_if_independent"), "{conflicts}");
    // Following is correlated the other way: the follower waits with the leader.
    let follow = &stats["following"];
    let h = |k: &str| follow[k].as_f64().unwrap();
    assert!(h("p_both_wait") > h("p_both_wait_if_independent"), "{follow}");
    let classes = &all["pair_classes"];
    let c = |k: &str| classes[k].as_f64().unwrap();
    assert!(
        (0.5..0.7).contains(&c("VV")) && (0.12..0.28).contains(&c("PED")) && (0.12..0.28).contains(&c("CYC")),
        "{classes}"
    );
    for t in TEMPLATES {
        assert!(stats[t]["scenarios"].as_u64().unwrap() >= 5, "template {t} is generated: {}", stats[t]);
    }
}

/// Aggregates over the pair agents (`objects_of_interest`) and the scenes of
/// a simulated file, as `air2-train stats` measures real WOMD.
#[derive(Debug, Default)]
struct Realism {
    pair_agents: usize,
    /// Slower than 1 m/s at the current step (queued, waiting, stopped).
    slow_now: f64,
    /// Faster by more than 2 m/s 8 s later, and slower by more than 2 m/s.
    speeding_up: f64,
    slowing_down: f64,
    /// Heading changed by more than 30 degrees over 8 s (moving > 3 m).
    turning: f64,
    /// Median over pair agents moving at 2 m/s or more of the 8 s progress
    /// along the current heading over constant velocity's (speed x 8 s).
    progress_over_constant_velocity: f64,
    /// Share of those that get more than 1.2 times as far (speeding up hard).
    progress_beyond_constant_velocity: f64,
    /// Pair agent more than 5 m from any lane point at the current step.
    pair_off_map: f64,
    /// Share of all agents at the current step more than 5 m from a lane.
    agents_off_lanes: f64,
    median_agents: f64,
    median_map_points: f64,
    /// Median step-to-step movement of standing pair agents (noise, m).
    standing_jitter: f64,
    /// States with an implausible speed (> 100 m/s): on background tracks, on the pair.
    glitches_background: usize,
    glitches_pair: usize,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn realism(scenarios: &[Scenario]) -> Realism {
    use air2_core::proto::waymo::map_feature::FeatureData;
    let mut r = Realism::default();
    let (mut agents, mut map_points, mut jitter, mut progress) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut slow, mut up, mut down, mut turn, mut off, mut all, mut all_off) = (0, 0, 0, 0, 0, 0, 0);
    for s in scenarios {
        let mut lane_pts = Vec::new();
        let mut points = 0;
        for f in &s.map_features {
            match &f.feature_data {
                Some(FeatureData::Lane(l)) => {
                    points += l.polyline.len();
                    lane_pts.extend(l.polyline.iter().map(|p| [p.x(), p.y()]));
                }
                Some(FeatureData::RoadLine(l)) => points += l.polyline.len(),
                Some(FeatureData::RoadEdge(l)) => points += l.polyline.len(),
                Some(FeatureData::Crosswalk(c)) => points += c.polygon.len(),
                Some(FeatureData::SpeedBump(c)) => points += c.polygon.len(),
                Some(FeatureData::Driveway(c)) => points += c.polygon.len(),
                Some(FeatureData::StopSign(_)) => points += 1,
                None => {}
            }
        }
        map_points.push(points as f64);
        let off_lanes = |x: f64, y: f64| !lane_pts.iter().any(|p: &[f64; 2]| (p[0] - x).hypot(p[1] - y) < 5.0);
        let mut here = 0;
        for t in &s.tracks {
            let pair = s.objects_of_interest.contains(&t.id());
            for st in t.states.iter().filter(|st| st.valid()) {
                if f64::from(st.velocity_x()).hypot(f64::from(st.velocity_y())) > 100.0 {
                    if pair { r.glitches_pair += 1 } else { r.glitches_background += 1 }
                }
            }
            let st = &t.states[10];
            if st.valid() {
                here += 1;
                all += 1;
                all_off += usize::from(off_lanes(st.center_x(), st.center_y()));
            }
        }
        agents.push(here as f64);
        for &id in &s.objects_of_interest {
            let t = s.tracks.iter().find(|t| t.id() == id).unwrap();
            let (a, b) = (&t.states[10], &t.states[90]);
            assert!(a.valid() && b.valid());
            r.pair_agents += 1;
            let speed = |st: &air2_core::proto::waymo::ObjectState| {
                f64::from(st.velocity_x()).hypot(f64::from(st.velocity_y()))
            };
            let (v0, v8) = (speed(a), speed(b));
            slow += usize::from(v0 < 1.0);
            up += usize::from(v8 - v0 > 2.0);
            down += usize::from(v8 - v0 < -2.0);
            let d = (b.center_x() - a.center_x()).hypot(b.center_y() - a.center_y());
            let dh = (f64::from(b.heading()) - f64::from(a.heading()) + std::f64::consts::PI)
                .rem_euclid(std::f64::consts::TAU)
                - std::f64::consts::PI;
            turn += usize::from(d > 3.0 && dh.abs() > 30f64.to_radians());
            if v0 >= 2.0 {
                let h = f64::from(a.heading());
                let along = (b.center_x() - a.center_x()) * h.cos() + (b.center_y() - a.center_y()) * h.sin();
                progress.push(along / (v0 * 8.0));
            }
            off += usize::from(off_lanes(a.center_x(), a.center_y()));
            for k in 1..91 {
                let (p, c) = (&t.states[k - 1], &t.states[k]);
                if p.valid() && c.valid() && speed(p) < 0.3 && speed(c) < 0.3 {
                    jitter.push((c.center_x() - p.center_x()).hypot(c.center_y() - p.center_y()));
                }
            }
        }
    }
    let n = r.pair_agents as f64;
    r.slow_now = slow as f64 / n;
    r.speeding_up = up as f64 / n;
    r.slowing_down = down as f64 / n;
    r.turning = turn as f64 / n;
    r.progress_beyond_constant_velocity = progress.iter().filter(|&&p| p > 1.2).count() as f64 / progress.len() as f64;
    r.progress_over_constant_velocity = median(progress);
    r.pair_off_map = off as f64 / n;
    r.agents_off_lanes = all_off as f64 / all as f64;
    r.median_agents = median(agents);
    r.median_map_points = median(map_points);
    r.standing_jitter = median(jitter);
    r
}

/// The simulator's scenes look like real traffic in the ways that matter
/// for transfer (ranges around what real WOMD scenes measure): many pair
/// agents stand or creep at the current step and pull away later, turns are
/// common, speeds change (but moving agents end near constant velocity's
/// guess, as real ones do), scenes are crowded with parked cars and
/// pedestrians off the lanes, maps are dense, some maps are cut off before a
/// pair agent, noise is small and smooth, and background tracks have the odd
/// perception glitch (never the pair's).
#[test]
fn scenes_have_real_traffic_statistics() {
    let dir = tempfile::tempdir().unwrap();
    simulate(dir.path(), "r.tfrecord", 200, 31, &[]);
    let scenarios = read_scenarios(dir.path().join("r.tfrecord")).unwrap();
    let r = realism(&scenarios);
    assert_eq!(r.pair_agents, 400);
    assert!((0.08..0.35).contains(&r.slow_now), "{r:?}");
    assert!((0.15..0.55).contains(&r.speeding_up), "{r:?}");
    assert!((0.1..0.45).contains(&r.slowing_down), "{r:?}");
    assert!((0.14..0.4).contains(&r.turning), "{r:?}");
    // Real pair agents end about where constant velocity puts them
    // (real-dev-62: median 0.99), a quarter of them well beyond (0.26);
    // the simulator's once fell short (median 0.74 here) and seldom pulled
    // away (0.05): yielders stopped dead in every merge and lane change,
    // and nobody started slow and sped up.
    assert!((0.85..1.15).contains(&r.progress_over_constant_velocity), "{r:?}");
    assert!((0.12..0.4).contains(&r.progress_beyond_constant_velocity), "{r:?}");
    // A few in a hundred maps are cut off before a pair agent (real-dev-62: none by this measure, random-64: some).
    assert!(r.pair_off_map > 0.0 && r.pair_off_map < 0.1, "{r:?}");
    assert!((0.25..0.7).contains(&r.agents_off_lanes), "{r:?}");
    assert!((14.0..45.0).contains(&r.median_agents), "{r:?}");
    assert!((10_000.0..30_000.0).contains(&r.median_map_points), "{r:?}");
    assert!(r.standing_jitter > 0.001 && r.standing_jitter < 0.03, "{r:?}");
    assert!(r.glitches_background > 0 && r.glitches_pair == 0, "{r:?}");
}

/// In a lane change or a merge the agent that yields slots in behind the
/// other and keeps going, as drivers do; it does not stop dead until the
/// other has cleared the whole side-by-side stretch (which the simulator once
/// did in most of these scenes, and which no real motorway shows).
#[test]
fn yielding_in_a_merge_or_lane_change_slows_but_does_not_stop() {
    let dir = tempfile::tempdir().unwrap();
    let summary = dir.path().join("summary.jsonl");
    simulate(dir.path(), "m.tfrecord", 300, 47, &["--summary", summary.to_str().unwrap()]);
    let scenarios = read_scenarios(dir.path().join("m.tfrecord")).unwrap();
    let templates: Vec<String> = std::fs::read_to_string(&summary)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["template"].as_str().unwrap().to_string())
        .collect();
    let speed = |st: &air2::proto::waymo::ObjectState| f64::from(st.velocity_x()).hypot(f64::from(st.velocity_y()));
    let (mut scenes, mut stopped) = (0, 0);
    for (s, t) in scenarios.iter().zip(&templates) {
        if t != "lane_change" && t != "merge" {
            continue;
        }
        scenes += 1;
        let stops = s.objects_of_interest.iter().any(|&id| {
            let track = s.tracks.iter().find(|t| t.id() == id).unwrap();
            let now = speed(&track.states[10]);
            let slowest = track.states[10..].iter().filter(|st| st.valid()).map(speed).fold(f64::INFINITY, f64::min);
            now >= 3.0 && slowest < 1.0
        });
        stopped += usize::from(stops);
    }
    assert!(scenes >= 20, "only {scenes} lane-change or merge scenes");
    // The simulator before the fix stopped a pair agent in 11 or more of these 37.
    assert!(
        (stopped as f64) < 0.2 * scenes as f64,
        "{stopped} of {scenes} merge or lane-change scenes stop a pair agent"
    );
}

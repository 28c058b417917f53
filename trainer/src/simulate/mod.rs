//! `air2-train simulate`: interactive traffic scenarios written as WOMD
//! `Scenario` records, so everything downstream runs unchanged on them.
//!
//! One scenario = one situation ([`Template`], each set up by its own type
//! in [`situations`]) on one of its map templates (see [`templates`]) with
//! randomised geometry, an interacting pair resolving a conflict by noisy gap
//! acceptance (see [`traffic`]), background traffic, signals, noise and the
//! occasional invalid step, in a random world frame. Scenario `i` of a run
//! with seed `S` depends only on (S, i), so files are reproducible and can be
//! generated in parallel. A scenario whose ground truth has two boxes
//! overlapping at any step is thrown away and drawn again.
//!
//! (S, i) means the same scene only while every random number is drawn in
//! the same order: moving a draw, even to tidy code, changes every file.
//! `simulated_bytes_are_unchanged` in `trainer/tests/simulate.rs` holds the
//! bytes of one run.

pub mod geometry;
pub mod map;
pub mod picture;
mod situations;
pub mod templates;
pub mod traffic;

use std::f64::consts::PI;

use air2_core::proto::waymo::{
    self, DynamicMapState, MapPoint, ObjectState, RequiredPrediction, Scenario, Track, TrafficSignalLaneState,
};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use geometry::{P2, boxes_overlap};
use situations::Pair;
use templates::{Layout, MapKind, Route};
use traffic::{Agent, Conflict, GapAcceptance, Kind, STEPS, StopLine, World, conflict_zone, reach};

const CURRENT: usize = 10;

/// The situation the pair is in.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Template {
    UnprotectedLeft,
    StopSign,
    AllWayStop,
    Merge,
    LaneChange,
    Following,
    RightTurnPedestrian,
    PedestrianCrossing,
    RightTurnCyclist,
    CyclistStopSign,
    CyclistLeftTurn,
    /// A pair whose paths do not meet (as WOMD has too).
    Independent,
}

/// What was generated, for `--stats` and for people.
#[derive(Clone, Debug, serde::Serialize)]
pub struct Summary {
    pub index: u64,
    pub scenario_id: String,
    pub template: Template,
    pub map: MapKind,
    /// VV, PED or CYC.
    pub pair_class: &'static str,
    /// Agent A (the one that has to find a gap, or the follower) and B.
    pub a_id: i32,
    pub b_id: i32,
    pub a_waited: bool,
    pub b_waited: bool,
    /// Which of A/B went first through the conflict, if it was decided.
    pub first: Option<&'static str>,
    pub gap_s: f64,
    pub hesitated: bool,
    pub sdc_in_pair: bool,
    pub tracks: usize,
    pub attempts: usize,
}

fn mix(seed: u64, index: u64, attempt: u64) -> u64 {
    let mut z = seed ^ index.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ attempt.wrapping_mul(0xc2b2_ae3d_27d4_eb4f);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Scenario `index` of the run with `seed`.
pub fn generate(seed: u64, index: u64) -> (Scenario, Summary) {
    // The template is drawn once per index, so retries keep the mix of
    // templates (and pair types) what `pick_template` says.
    let (template, class) = pick_template(&mut ChaCha8Rng::seed_from_u64(mix(seed, index, u64::MAX)));
    for attempt in 0..200 {
        let mut rng = ChaCha8Rng::seed_from_u64(mix(seed, index, attempt));
        if let Some((scenario, mut summary)) = attempt_one(&mut rng, template, class, index) {
            summary.attempts = attempt as usize + 1;
            return (scenario, summary);
        }
    }
    panic!("no valid scenario in 200 attempts for seed {seed} index {index}");
}

/// Pair class (VV 60%, with a pedestrian 20%, with a cyclist 20%), then a
/// template of that class.
fn pick_template(rng: &mut ChaCha8Rng) -> (Template, Kind) {
    use Template::*;
    let r: f64 = rng.random();
    let (opts, class): (&[Template], Kind) = if r < 0.6 {
        (
            // Following (queues included) three times over: real pairs chosen
            // by how close their paths come are often one behind the other,
            // and wait or go together (docs/sim-vs-real.md).
            &[
                UnprotectedLeft,
                UnprotectedLeft,
                StopSign,
                AllWayStop,
                Merge,
                LaneChange,
                Following,
                Following,
                Following,
                Independent,
            ],
            Kind::Vehicle,
        )
    } else if r < 0.8 {
        (
            &[RightTurnPedestrian, RightTurnPedestrian, PedestrianCrossing, PedestrianCrossing, Independent],
            Kind::Pedestrian,
        )
    } else {
        (&[RightTurnCyclist, CyclistStopSign, CyclistLeftTurn, Independent], Kind::Cyclist)
    };
    (opts[rng.random_range(0..opts.len())], class)
}

/// A vehicle's (length, width): 8% are trucks.
fn vehicle_size(rng: &mut ChaCha8Rng) -> (f64, f64) {
    if rng.random_bool(0.08) {
        (rng.random_range(7.0..11.0), rng.random_range(2.4..2.6))
    } else {
        (rng.random_range(4.2..5.3), rng.random_range(1.8..2.1))
    }
}

/// A pedestrian of random size walking `path` at `v`.
fn pedestrian(rng: &mut ChaCha8Rng, path: &geometry::Path, v: f64) -> Agent {
    let (length, width) = (rng.random_range(0.5..0.9), rng.random_range(0.5..0.9));
    Agent::new(Kind::Pedestrian, length, width, path.clone(), 0.0, v, v)
}

/// A cyclist of random size riding `route` at `v`.
fn cyclist(route: &Route, rng: &mut ChaCha8Rng, v: f64) -> Agent {
    let size = (rng.random_range(1.6..1.9), rng.random_range(0.6..0.8));
    agent_on(route, Kind::Cyclist, size, 0.0, v, v)
}

/// An agent on route `r`, held by the route's stop sign or signal if it has one.
fn agent_on(r: &Route, kind: Kind, size: (f64, f64), s: f64, v: f64, v_des: f64) -> Agent {
    let mut a = Agent::new(kind, size.0, size.1, r.path.clone(), s, v, v_des);
    a.pieces = r.pieces.clone();
    if let Some(stop) = r.stop_at {
        if r.stop_sign {
            a.stop_line = Some(StopLine::StopSign { s: stop, held: 0, released: false });
        } else if let Some(lane) = r.signal_lane {
            a.stop_line = Some(StopLine::Signal { s: stop, lane });
        }
    }
    a
}

/// Places an agent so its front reaches route distance `target` about `eta`
/// seconds after the current step.
fn place(a: &mut Agent, target: f64, eta: f64) {
    let t = CURRENT as f64 * traffic::DT + eta;
    a.s = (target - a.length / 2.0 - a.v * t).max(a.length);
}

/// The zones where two agents' whole paths meet.
fn full_zone(a: &Agent, b: &Agent) -> Option<[(f64, f64); 2]> {
    conflict_zone(a, b, (0.0, a.path.length()), (0.0, b.path.length()))
}

/// One try at a scenario of `template`: its pair (see [`situations`]) on a
/// fresh map, the rest of the scene around them, 9.1 s of traffic. None
/// when something does not hold (the map has no place for the pair, the
/// pair leaves the map or misses its conflict, two boxes overlap): the
/// scenario is drawn again.
fn attempt_one(rng: &mut ChaCha8Rng, template: Template, class: Kind, index: u64) -> Option<(Scenario, Summary)> {
    let situation = template.situation(class);
    let map_kind = situation.map(rng);
    let layout = templates::build(rng, map_kind);
    let mut gap = GapAcceptance {
        yielder: 0,
        critical_gap: 2.5,
        aggressiveness: n(rng, 0.8),
        noise: 0.6,
        hesitation_probability: 0.06,
        all_way: false,
    };
    let Pair { a, b, green_at, yellow_at, queue_behind } = situation.pair(rng, &layout, &mut gap)?;
    let mut agents = vec![a, b];
    // Pulling away: a real pair agent moving at 2-6 m/s now speeds up hard
    // more often than not (out of a turn, off a stop, into a gap). Here
    // some pair vehicles start well below their speed and accelerate
    // through the current step; the template's timing then moves with them.
    for a in agents.iter_mut() {
        if a.kind == Kind::Vehicle && a.v > 1.0 && rng.random_bool(0.45) {
            a.v *= rng.random_range(0.15..0.5);
        }
    }
    // The current step is not always just before the pair's moment: in a
    // third of the scenes the world runs up to 3 s first and that lead is
    // cut off, so the interaction is under way or over now (a yielder
    // pulling away, a queue moving off). Real pair agents accelerate hard
    // about three times as often as the simulator's did without it
    // (docs/sim-vs-real.md).
    let lead = if rng.random_bool(0.35) { rng.random_range(1..=traffic::MAX_LEAD_STEPS) } else { 0 };
    // The pair must be on the map for all 91 steps after the lead.
    let horizon = 9.5 + lead as f64 * traffic::DT;
    if agents.iter().any(|a| a.s < 0.0 || a.s + a.v.max(a.v_desired) * horizon + a.length > a.path.length()) {
        return None;
    }
    // Gentle changes of desired speed (most real futures are not at one
    // speed), more often up than down: real pair agents end 8 s ahead about
    // where constant velocity puts them, or further (docs/sim-vs-real.md).
    for a in agents.iter_mut() {
        if a.retarget.is_none() && a.kind != Kind::Pedestrian && rng.random_bool(0.6) {
            a.retarget = Some((rng.random_range(12..70), a.v_desired * rng.random_range(0.85..1.7)));
        }
    }
    if let Some(route) = &queue_behind {
        queue(rng, &layout, route, &mut agents);
    }
    background(rng, &layout, &mut agents)?;
    roadside(rng, &layout, &mut agents);
    // Everyone but the pair pulls away at a pace of their own.
    for a in agents.iter_mut().skip(2) {
        a.a_max *= rng.random_range(0.75..1.3);
    }
    // Drivers differ in how hard they accelerate, the pair's too.
    for a in agents.iter_mut().take(2) {
        a.a_max *= rng.random_range(0.8..1.6);
    }
    let pair_gap = situation.gap_acceptance().then_some(gap);
    let conflicts = conflicts(&agents, pair_gap.as_ref());
    if pair_gap.is_some() && !conflicts.iter().any(|c| c.pair.is_some()) {
        return None;
    }
    let signal_go = signals(&layout, &agents[0], green_at, yellow_at);
    let mut world =
        World { agents, conflicts, signal_go, pair: [0, 1], decision: Default::default(), current: CURRENT + lead };
    world.run(rng, STEPS + lead);
    for a in world.agents.iter_mut() {
        a.states.drain(..lead);
    }
    // Physics: no two boxes may overlap at any step; and the pair is there throughout.
    let agents = &world.agents;
    if boxes_ever_overlap(agents) || agents[..2].iter().any(|a| a.states.iter().any(|s| s.is_none())) {
        return None;
    }
    Some(write_scenario(rng, &layout, &world, template, index))
}

/// A queue of 0–3 standing vehicles behind pair agent A at its red light, on
/// A's `route`.
fn queue(rng: &mut ChaCha8Rng, layout: &Layout, route: &Route, agents: &mut Vec<Agent>) {
    let speed = layout.speed_limit(route);
    for _ in 0..rng.random_range(0..=3) {
        let last = agents.last().unwrap();
        let (front_s, front_len) =
            if agents.len() == 2 { (agents[0].s, agents[0].length) } else { (last.s, last.length) };
        let size = vehicle_size(rng);
        let mut q = agent_on(route, Kind::Vehicle, size, 0.0, 0.0, speed * rng.random_range(0.8..1.05));
        q.s = front_s - (front_len + size.0) / 2.0 - rng.random_range(1.5..3.5);
        if q.s < size.0 {
            break;
        }
        agents.push(q);
    }
}

/// Background traffic: 3–16 tries at a moving vehicle, a pedestrian on a
/// walk, a cyclist or a parked car, each kept if it stays out of the pair's
/// way and clear of everyone. None when the map has no route for a vehicle.
fn background(rng: &mut ChaCha8Rng, layout: &Layout, agents: &mut Vec<Agent>) -> Option<()> {
    let n_background = rng.random_range(3..=16);
    for _ in 0..n_background {
        let r: f64 = rng.random();
        let mut b = if r < 0.62 {
            let route = layout.pick_route(rng, |r| !r.bike)?;
            let speed = layout.speed_limit(&route);
            let mut b = agent_on(
                &route,
                Kind::Vehicle,
                vehicle_size(rng),
                0.0,
                speed * rng.random_range(0.5..1.0),
                speed * rng.random_range(0.85..1.1),
            );
            b.s = rng.random_range(5.0..route.path.length() * 0.7);
            b
        } else if r < 0.77 && !layout.walks.is_empty() {
            let w = &layout.walks[rng.random_range(0..layout.walks.len())];
            let vp = rng.random_range(0.9..1.6);
            let mut b = pedestrian(rng, &w.path, vp);
            b.s = rng.random_range(0.5..w.crossing.0);
            b.parked = rng.random_bool(0.3);
            b
        } else if r < 0.87 {
            let route = layout.pick_route(rng, |r| r.bike).or_else(|| layout.pick_route(rng, |r| !r.bike))?;
            let vc = rng.random_range(3.0..6.0);
            let mut b = cyclist(&route, rng, vc);
            b.s = rng.random_range(5.0..route.path.length() * 0.6);
            b
        } else if !layout.parking.is_empty() {
            let (p, h) = layout.parking[rng.random_range(0..layout.parking.len())];
            let size = vehicle_size(rng);
            let path = geometry::Path::new(vec![p, [p[0] + h.cos(), p[1] + h.sin()]]);
            let mut b = Agent::new(Kind::Vehicle, size.0.min(5.3), size.1.min(2.1), path, 0.0, 0.0, 1.0);
            b.parked = true;
            b
        } else {
            continue;
        };
        if b.kind != Kind::Pedestrian && !b.parked && rng.random_bool(0.15) {
            b.appear = rng.random_range(1..40);
        }
        // Nobody queues in front of the pair on its own lanes: the pair's
        // interaction should be with each other, not with a jam.
        let ahead_of_pair = agents.iter().take(2).any(|p| {
            b.pieces.iter().any(|bp| {
                p.pieces.iter().any(|pp| {
                    pp.0 == bp.0 && {
                        let b_lane_s = bp.3 + (b.s - bp.1);
                        let p_lane_s = pp.3 + (p.s - pp.1);
                        b.s >= bp.1 && b.s <= bp.2 && (b_lane_s > p_lane_s || p.s < pp.1)
                    }
                })
            })
        });
        if ahead_of_pair {
            continue;
        }
        // Keep a clear distance to everyone at the start.
        let (pb, hb) = b.position();
        let clear = agents.iter().all(|o| {
            let (po, ho) = o.position();
            !boxes_overlap((pb, hb, b.length + 6.0, b.width + 1.0), (po, ho, o.length + 6.0, o.width + 1.0))
        });
        if clear {
            agents.push(b);
        }
    }
    Some(())
}

/// Conflicts between every two moving agents whose paths meet; the pair's
/// (agents 0 and 1) is decided by `pair_gap` where the template has the
/// pair resolve it by gap acceptance, first come, first served otherwise.
fn conflicts(agents: &[Agent], pair_gap: Option<&GapAcceptance>) -> Vec<Conflict> {
    let mut conflicts = Vec::new();
    for i in 0..agents.len() {
        for j in i + 1..agents.len() {
            let (a, b) = (&agents[i], &agents[j]);
            if a.parked || b.parked {
                continue;
            }
            if let Some(zones) = conflict_zone(a, b, reach(a), reach(b)) {
                conflicts.push(Conflict {
                    agents: [i, j],
                    merging: traffic::merging(a, b, zones),
                    zones,
                    first: None,
                    pair: pair_gap.filter(|_| (i, j) == (0, 1)).cloned(),
                    hesitate_until: 0,
                    decided_at: None,
                });
            }
        }
    }
    conflicts
}

/// Signal state per step and lane, (may go, caution). For the signalised
/// templates the group of pair agent A's approach (`a`) is green from the
/// start, unless it turns yellow `yellow_at` s into the scene or is red
/// until `green_at` s after the current step.
fn signals(
    layout: &Layout,
    a: &Agent,
    green_at: Option<f64>,
    yellow_at: Option<f64>,
) -> Box<dyn Fn(usize, i64) -> (bool, bool)> {
    let cycle = layout.signal_cycle;
    let groups: std::collections::HashMap<i64, usize> = layout.map.signals.iter().map(|s| (s.lane, s.group)).collect();
    let pair_group = a.pieces.iter().find_map(|p| groups.get(&p.0).copied()).unwrap_or(0);
    Box::new(move |t: usize, lane: i64| -> (bool, bool) {
        let Some((green, _)) = cycle else { return (true, false) };
        let group = groups.get(&lane).copied().unwrap_or(0);
        let shift = match green_at {
            Some(g) => -(CURRENT as f64 * traffic::DT + g),
            None => yellow_at.map_or(0.0, |y| green - y),
        };
        phase(green, t, group, pair_group, shift)
    })
}

/// Whether two agents' (ground-truth) boxes overlap at some step.
fn boxes_ever_overlap(agents: &[Agent]) -> bool {
    (0..STEPS).any(|t| {
        (0..agents.len()).any(|i| {
            let Some((pi, hi, _)) = agents[i].states[t] else { return false };
            (i + 1..agents.len()).any(|j| {
                let Some((pj, hj, _)) = agents[j].states[t] else { return false };
                geometry::dist(pi, pj) < 15.0
                    && boxes_overlap(
                        (pi, hi, agents[i].length, agents[i].width),
                        (pj, hj, agents[j].length, agents[j].width),
                    )
            })
        })
    })
}

/// Off the lanes, beside the road edges: parked cars (kerbside, in lots and
/// driveways), pedestrians standing on the sidewalk and walking along it, as
/// real scenes have many of, none of them on any moving agent's way.
fn roadside(rng: &mut ChaCha8Rng, layout: &Layout, agents: &mut Vec<Agent>) {
    let edges: Vec<&geometry::Path> = layout.map.edges.iter().map(|e| &e.2).filter(|p| p.length() > 15.0).collect();
    if edges.is_empty() {
        return;
    }
    let lane_pts: Vec<P2> = layout.map.lanes.iter().flat_map(|l| l.path.points.iter().step_by(4).copied()).collect();
    let near = |pts: &[P2], q: P2, r: f64| {
        pts.iter().any(|p| (p[0] - q[0]).abs() < r && (p[1] - q[1]).abs() < r && geometry::dist(*p, q) < r)
    };
    // Where moving agents go (their whole paths, every 2 m).
    let mut busy: Vec<P2> = Vec::new();
    let mark = |busy: &mut Vec<P2>, a: &Agent| {
        if a.parked {
            busy.push(a.position().0);
        } else {
            let (s0, s1) = reach(a);
            let mut s = s0;
            while s <= s1 {
                busy.push(a.path.at(s));
                s += 2.0;
            }
        }
    };
    for a in agents.iter() {
        mark(&mut busy, a);
    }
    // A point `off` metres off a random road edge, on its side away from the lanes.
    // Most of them near the pair, where the model's view is.
    let focus = agents[0].position().0;
    let spot = |rng: &mut ChaCha8Rng, off: f64| -> Option<(P2, f64, &geometry::Path, f64, f64)> {
        let close = rng.random_bool(0.75);
        let (e, s, p, h) = (0..6).find_map(|_| {
            let e = edges[rng.random_range(0..edges.len())];
            let s = rng.random_range(3.0..e.length() - 3.0);
            let p = e.at(s);
            (!close || geometry::dist(p, focus) < 60.0).then(|| (e, s, p, e.heading(s)))
        })?;
        for side in [1.0, -1.0] {
            let q = [p[0] - side * off * h.sin(), p[1] + side * off * h.cos()];
            let probe = [p[0] - side * 1.5 * h.sin(), p[1] + side * 1.5 * h.cos()];
            if !near(&lane_pts, probe, 2.5) {
                return Some((q, h, e, s, side));
            }
        }
        None
    };
    let clear = |agents: &[Agent], b: &Agent, margin: f64| {
        let (pb, hb) = b.position();
        agents.iter().all(|o| {
            let (po, ho) = o.position();
            geometry::dist(pb, po) > 20.0
                || !boxes_overlap(
                    (pb, hb, b.length + margin, b.width + margin),
                    (po, ho, o.length + margin, o.width + margin),
                )
        })
    };
    // Pedestrians walking along the sidewalk.
    for _ in 0..rng.random_range(0..=4) {
        let Some((_, _, e, s, side)) = spot(rng, 2.5) else { continue };
        let off = side * rng.random_range(2.0..3.0);
        let len = rng.random_range(15.0f64..40.0).min(e.length() - s);
        if len < 8.0 {
            continue;
        }
        let walk_pts: Vec<P2> = (0..=(len as usize))
            .map(|k| {
                let t = s + k as f64;
                let (p, h) = (e.at(t), e.heading(t));
                [p[0] - off * h.sin(), p[1] + off * h.cos()]
            })
            .collect();
        if walk_pts.iter().any(|&q| near(&lane_pts, q, 3.0) || near(&busy, q, 2.0)) {
            continue;
        }
        let mut path = geometry::Path::new(walk_pts);
        if rng.random_bool(0.5) {
            path = path.reversed();
        }
        let vp = rng.random_range(0.8..1.6);
        let p = pedestrian(rng, &path, vp);
        if clear(agents, &p, 1.0) {
            mark(&mut busy, &p);
            agents.push(p);
        }
    }
    // Standing pedestrians and parked cars.
    let n_peds = rng.random_range(0..=10);
    let n_cars = rng.random_range(6..=30);
    for k in 0..n_peds + n_cars {
        let car = k >= n_peds;
        let off = if car { rng.random_range(3.8..7.0) } else { rng.random_range(1.5..4.0) };
        let Some((q, h, ..)) = spot(rng, off) else {
            continue;
        };
        let mut h = if rng.random_bool(0.5) { h } else { h + PI };
        if car && rng.random_bool(0.25) {
            h += std::f64::consts::FRAC_PI_2; // nose-in, in a lot or a driveway
        }
        let (length, width) = if car {
            let (l, w) = vehicle_size(rng);
            (l.min(5.3), w.min(2.1))
        } else {
            (rng.random_range(0.5..0.9), rng.random_range(0.5..0.9))
        };
        let reach_r = length / 2.0 + 1.5;
        if near(&lane_pts, q, if car { reach_r + 1.0 } else { 2.0 }) || near(&busy, q, reach_r) {
            continue;
        }
        let path = geometry::Path::new(vec![q, [q[0] + h.cos(), q[1] + h.sin()]]);
        let kind = if car { Kind::Vehicle } else { Kind::Pedestrian };
        let mut b = Agent::new(kind, length, width, path, 0.0, 0.0, 1.0);
        b.parked = true;
        if clear(agents, &b, 0.6) {
            mark(&mut busy, &b);
            agents.push(b);
        }
    }
}

/// Signal phase: (may go, caution). Two groups alternate green, 3 s yellow,
/// 1 s all red; the pair's group is green from the start (for 14+ s, or
/// until `shift` brings its yellow forward).
fn phase(green: f64, t: usize, group: usize, pair_group: usize, shift: f64) -> (bool, bool) {
    let cycle = 2.0 * (green + 4.0);
    let time = t as f64 * traffic::DT + shift;
    let local = (time + if group == pair_group { 0.0 } else { green + 4.0 }).rem_euclid(cycle);
    if local < green {
        (true, false)
    } else if local < green + 3.0 {
        (false, true)
    } else {
        (false, false)
    }
}

fn write_scenario(
    rng: &mut ChaCha8Rng,
    layout: &Layout,
    world: &World,
    template: Template,
    index: u64,
) -> (Scenario, Summary) {
    let rot = rng.random_range(-PI..PI);
    let (c, s) = (rot.cos(), rot.sin());
    let (tx, ty) = (rng.random_range(-9000.0..9000.0), rng.random_range(-9000.0..9000.0));
    let (gx, gy, gz) = (rng.random_range(-0.02..0.02), rng.random_range(-0.02..0.02), rng.random_range(-50.0..50.0));
    let to_world = move |p: P2| -> P2 { [tx + c * p[0] - s * p[1], ty + s * p[0] + c * p[1]] };
    let z_at = move |p: P2| gz + gx * p[0] + gy * p[1];
    let map_point = |p: P2| {
        let w = to_world(p);
        MapPoint { x: Some(w[0]), y: Some(w[1]), z: Some(z_at(p)) }
    };
    let agents = &world.agents;
    let mut order: Vec<usize> = (0..agents.len()).collect();
    order.shuffle(rng);
    let mut ids: Vec<i32> = Vec::new();
    while ids.len() < agents.len() {
        let id = rng.random_range(1..6000);
        if !ids.contains(&id) {
            ids.push(id);
        }
    }
    // SDC: sometimes one of the pair, else a vehicle there throughout.
    let full = |k: usize| agents[k].states.iter().all(|s| s.is_some());
    let vehicles_full: Vec<usize> =
        (2..agents.len()).filter(|&k| agents[k].kind == Kind::Vehicle && full(k) && !agents[k].parked).collect();
    let pair_vehicles: Vec<usize> = (0..2).filter(|&k| agents[k].kind == Kind::Vehicle).collect();
    let sdc = if !pair_vehicles.is_empty() && (rng.random_bool(0.3) || vehicles_full.is_empty()) {
        pair_vehicles[rng.random_range(0..pair_vehicles.len())]
    } else if !vehicles_full.is_empty() {
        vehicles_full[rng.random_range(0..vehicles_full.len())]
    } else {
        (0..agents.len()).find(|&k| agents[k].kind == Kind::Vehicle && full(k)).unwrap_or(0)
    };
    // About 10% of scenarios lose 1-6 future steps of one pair agent (never the SDC).
    let dropout = (rng.random_bool(0.1)).then(|| {
        let k = if sdc == 0 {
            1
        } else if sdc == 1 {
            0
        } else {
            rng.random_range(0..2)
        };
        let start = rng.random_range(20..80);
        (k, start, start + rng.random_range(1..=6))
    });
    // Perception noise like real tracks': a slowly wandering offset (AR(1),
    // about 1 s correlation) on position and heading, a little white noise
    // on top; velocities either the tracker's finite differences of the noisy
    // positions or the true velocity with small noise; box sizes fixed per
    // track or jittering per step.
    let pos_sd = rng.random_range(0.005..0.03);
    let head_sd = rng.random_range(0.001..0.01);
    let finite_diff = rng.random_bool(0.5);
    let size_jitter = rng.random_bool(0.5);
    // A perception glitch: one state of a background track with an
    // implausible speed (readers treat it as invalid).
    let glitch = rng
        .random_bool(0.08)
        .then(|| {
            let k = rng.random_range(0..agents.len());
            (k, rng.random_range(0..STEPS), rng.random_range(100.0..180.0))
        })
        .filter(|&(k, _, _)| k >= 2 && k != sdc);
    const RHO: f64 = 0.9;
    let tracks: Vec<Track> = order
        .iter()
        .map(|&k| {
            let a = &agents[k];
            let object_type = match a.kind {
                Kind::Vehicle => waymo::track::ObjectType::TypeVehicle,
                Kind::Pedestrian => waymo::track::ObjectType::TypePedestrian,
                Kind::Cyclist => waymo::track::ObjectType::TypeCyclist,
            };
            let height = match a.kind {
                Kind::Vehicle => 1.6,
                Kind::Pedestrian => 1.75,
                Kind::Cyclist => 1.7,
            };
            let innov = (1.0 - RHO * RHO).sqrt();
            let (mut ex, mut ey, mut eh) = (n(rng, pos_sd), n(rng, pos_sd), n(rng, head_sd));
            let noisy: Vec<Option<(P2, f64, f64)>> = (0..STEPS)
                .map(|t| {
                    ex = RHO * ex + innov * n(rng, pos_sd);
                    ey = RHO * ey + innov * n(rng, pos_sd);
                    eh = RHO * eh + innov * n(rng, head_sd);
                    let dropped = dropout.is_some_and(|(dk, s0, s1)| dk == k && (s0..s1).contains(&t));
                    a.states[t].filter(|_| !dropped).map(|(p, h, v)| {
                        let q = [p[0] + ex + n(rng, 0.002), p[1] + ey + n(rng, 0.002)];
                        (q, h + eh + n(rng, 0.0003), v)
                    })
                })
                .collect();
            let states = (0..STEPS)
                .map(|t| match noisy[t] {
                    Some((q, h, v)) => {
                        let w = to_world(q);
                        let true_h = a.states[t].map_or(h, |s| s.1);
                        let (mut vx, mut vy) = (v * true_h.cos() + n(rng, 0.01), v * true_h.sin() + n(rng, 0.01));
                        if finite_diff {
                            let prev = t.checked_sub(1).and_then(|u| noisy[u]);
                            let next = noisy.get(t + 1).copied().flatten();
                            let d = match (prev, next) {
                                (Some(p0), Some(p1)) => Some(([p1.0[0] - p0.0[0], p1.0[1] - p0.0[1]], 0.2)),
                                (Some(p0), None) => Some(([q[0] - p0.0[0], q[1] - p0.0[1]], 0.1)),
                                (None, Some(p1)) => Some(([p1.0[0] - q[0], p1.0[1] - q[1]], 0.1)),
                                _ => None,
                            };
                            if let Some((d, dt)) = d {
                                (vx, vy) = (d[0] / dt, d[1] / dt);
                            }
                        }
                        // Into the world frame.
                        let (vx, vy) = (vx * rot.cos() - vy * rot.sin(), vx * rot.sin() + vy * rot.cos());
                        let (vx, vy) = match glitch {
                            Some((gk, gt, speed)) if gk == k && gt == t => {
                                (speed * (h + rot).cos(), speed * (h + rot).sin())
                            }
                            _ => (vx, vy),
                        };
                        let (dl, dw) = if size_jitter { (n(rng, 0.02), n(rng, 0.015)) } else { (0.0, 0.0) };
                        ObjectState {
                            center_x: Some(w[0]),
                            center_y: Some(w[1]),
                            center_z: Some(z_at(q) + height / 2.0),
                            length: Some((a.length + dl.clamp(-0.06, 0.06)) as f32),
                            width: Some((a.width + dw.clamp(-0.05, 0.05)) as f32),
                            height: Some(height as f32),
                            heading: Some(geometry::wrap(h + rot) as f32),
                            velocity_x: Some(vx as f32),
                            velocity_y: Some(vy as f32),
                            valid: Some(true),
                        }
                    }
                    None => ObjectState {
                        center_z: Some(-rng.random_range(1e-4..1e-2)),
                        valid: Some(false),
                        ..Default::default()
                    },
                })
                .collect();
            Track { id: Some(ids[k]), object_type: Some(object_type as i32), states }
        })
        .collect();
    let track_index = |k: usize| order.iter().position(|&o| o == k).unwrap() as i32;
    let dynamic_map_states = (0..STEPS)
        .map(|t| DynamicMapState {
            lane_states: layout
                .map
                .signals
                .iter()
                .map(|sl| {
                    let (go, caution) = (world.signal_go)(t, sl.lane);
                    let state = if go {
                        waymo::traffic_signal_lane_state::State::LaneStateGo
                    } else if caution {
                        waymo::traffic_signal_lane_state::State::LaneStateCaution
                    } else {
                        waymo::traffic_signal_lane_state::State::LaneStateStop
                    };
                    TrafficSignalLaneState {
                        lane: Some(sl.lane),
                        state: Some(state as i32),
                        stop_point: Some(map_point(sl.stop_point)),
                    }
                })
                .collect(),
        })
        .collect();
    let mut ttp = [track_index(0), track_index(1)];
    ttp.sort();
    let mut ooi = vec![ids[0], ids[1]];
    if rng.random_bool(0.5) {
        ooi.reverse();
    }
    let scenario_id = format!("{:016x}", rng.random::<u64>());
    let mut timestamps = vec![0.0];
    for t in 1..STEPS {
        timestamps.push(((t as f64 * 0.1 + n(rng, 0.0005)) * 1e5).round() / 1e5);
    }
    let scenario = Scenario {
        scenario_id: Some(scenario_id.clone()),
        timestamps_seconds: timestamps,
        current_time_index: Some(CURRENT as i32),
        tracks,
        dynamic_map_states,
        map_features: crop(rng, layout.map.features(&map_point), agents[0].states[CURRENT].map(|s| to_world(s.0))),
        sdc_track_index: Some(track_index(sdc)),
        objects_of_interest: ooi,
        tracks_to_predict: ttp
            .iter()
            .map(|&ti| RequiredPrediction {
                track_index: Some(ti),
                difficulty: Some(if rng.random_bool(0.7) { 1 } else { 2 }),
            })
            .collect(),
    };
    let pair_class = match (agents[0].kind, agents[1].kind) {
        (Kind::Pedestrian, _) | (_, Kind::Pedestrian) => "PED",
        (Kind::Cyclist, _) | (_, Kind::Cyclist) => "CYC",
        _ => "VV",
    };
    let summary = Summary {
        index,
        scenario_id,
        template,
        map: layout.kind,
        pair_class,
        a_id: ids[0],
        b_id: ids[1],
        a_waited: waited(&agents[0]),
        b_waited: waited(&agents[1]),
        first: world.decision.first.map(|k| if k == 0 { "A" } else { "B" }),
        gap_s: world.decision.gap_s,
        hesitated: world.decision.hesitated,
        sdc_in_pair: sdc < 2,
        tracks: agents.len(),
        attempts: 0,
    };
    (scenario, summary)
}

/// About one scene in 25 has its map cut off (as when a map was rebuilt
/// from sampled points): only what lies within a disc that stops short of
/// pair agent A's position (at `a`) is drawn, so A starts off the map.
fn crop(rng: &mut ChaCha8Rng, features: Vec<waymo::MapFeature>, a: Option<P2>) -> Vec<waymo::MapFeature> {
    use waymo::map_feature::FeatureData;
    let Some(a) = a.filter(|_| rng.random_bool(0.04)) else { return features };
    let (angle, d) = (rng.random_range(-PI..PI), rng.random_range(40.0..90.0));
    let c = [a[0] + d * angle.cos(), a[1] + d * angle.sin()];
    let r = d - rng.random_range(2.0..10.0);
    let inside = |p: &MapPoint| (p.x() - c[0]).hypot(p.y() - c[1]) < r;
    let keep_line = |v: &mut Vec<MapPoint>| {
        v.retain(|p| inside(p));
        v.len() >= 2
    };
    features
        .into_iter()
        .filter_map(|mut f| {
            let keep = match f.feature_data.as_mut()? {
                FeatureData::Lane(l) => {
                    let n = l.polyline.len();
                    let keep = keep_line(&mut l.polyline);
                    if l.polyline.len() < n {
                        // Indices into the old polyline no longer hold.
                        l.left_boundaries.clear();
                        l.right_boundaries.clear();
                        l.left_neighbors.clear();
                        l.right_neighbors.clear();
                    }
                    keep
                }
                FeatureData::RoadLine(l) => keep_line(&mut l.polyline),
                FeatureData::RoadEdge(l) => keep_line(&mut l.polyline),
                FeatureData::Crosswalk(x) => x.polygon.iter().all(inside),
                FeatureData::SpeedBump(x) => x.polygon.iter().all(inside),
                FeatureData::Driveway(x) => x.polygon.iter().all(inside),
                FeatureData::StopSign(x) => x.position.as_ref().is_some_and(inside),
            };
            keep.then_some(f)
        })
        .collect()
}

/// An agent "waited" when its partner held it back (for half a second or
/// more) and it slowed well below its speed at the current step.
fn waited(a: &Agent) -> bool {
    let speed = |t: usize| a.states[t].map_or(0.0, |s| s.2);
    let min_future = (CURRENT..STEPS).map(speed).fold(f64::INFINITY, f64::min);
    a.pair_binding_steps >= 5 && min_future < 0.6 * speed(CURRENT) + 0.5
}

fn n(rng: &mut ChaCha8Rng, sd: f64) -> f64 {
    Normal::new(0.0, sd).unwrap().sample(rng)
}

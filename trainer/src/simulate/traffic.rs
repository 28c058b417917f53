//! The traffic engine: every moving agent drives (or walks) along a fixed
//! path with one longitudinal state, accelerating by the Intelligent Driver
//! Model towards its desired speed (capped by the path's curvature) and
//! behind whatever constrains it: the agent ahead on the same lanes, a red
//! light, a stop sign, or a conflict zone it has to yield at. Conflict zones
//! are where two paths come within the agents' half-widths of each other;
//! who passes first is decided once per conflict: first come, first served
//! for background traffic, gap acceptance for the interacting pair.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::geometry::{P2, Path};

pub const STEPS: usize = 91;
/// Steps the world may run before a scenario's first step (see
/// `simulate::attempt_one`): the interaction is then under way or over at
/// the current step.
pub const MAX_LEAD_STEPS: usize = 30;
pub const DT: f64 = 0.1;
/// Accelerations are clamped to this (m/s²), the physical limit.
pub const MAX_BRAKE: f64 = 6.0;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    Vehicle,
    Pedestrian,
    Cyclist,
}

#[derive(Clone, Copy, Debug)]
pub enum StopLine {
    /// Controlled by the signal of this lane.
    Signal { s: f64, lane: i64 },
    /// Stop, then go; `held` counts steps stopped at the line.
    StopSign { s: f64, held: usize, released: bool },
}

#[derive(Clone, Debug)]
pub struct Agent {
    pub kind: Kind,
    pub length: f64,
    pub width: f64,
    pub path: Path,
    /// (lane id, route s start, route s end, lane s at start).
    pub pieces: Vec<(i64, f64, f64, f64)>,
    pub s: f64,
    pub v: f64,
    pub v_desired: f64,
    pub a_max: f64,
    pub b_comf: f64,
    pub headway: f64,
    pub min_gap: f64,
    /// First step the agent exists.
    pub appear: usize,
    pub parked: bool,
    pub stop_line: Option<StopLine>,
    /// A stop the agent makes for reasons not modelled (following template):
    /// (route s, release step).
    pub hidden_stop: Option<(f64, usize)>,
    /// A change of mind about the desired speed: (step, new desired speed),
    /// for the gentle accelerations and decelerations of real traffic.
    pub retarget: Option<(usize, f64)>,
    /// Highest speed the path's curvature allows (lateral 2.5 m/s²), every
    /// 2 m along it; filled in when the world runs.
    curve_cap: Vec<f64>,
    /// Noise-free state per step (centre, heading, speed); None = not there.
    pub states: Vec<Option<(P2, f64, f64)>>,
    pub gone: bool,
    /// Steps (at or after the current one) where a constraint caused by the
    /// partner slowed this agent.
    pub pair_binding_steps: usize,
}

impl Agent {
    pub fn new(kind: Kind, length: f64, width: f64, path: Path, s: f64, v: f64, v_desired: f64) -> Self {
        let (a_max, b_comf, headway, min_gap) = match kind {
            Kind::Vehicle => (2.0, 2.5, 1.4, 2.0),
            Kind::Cyclist => (1.0, 2.0, 1.2, 1.2),
            Kind::Pedestrian => (1.0, 1.5, 0.8, 0.4),
        };
        Self {
            kind,
            length,
            width,
            path,
            pieces: vec![],
            s,
            v,
            v_desired,
            a_max,
            b_comf,
            headway,
            min_gap,
            appear: 0,
            parked: false,
            stop_line: None,
            hidden_stop: None,
            retarget: None,
            curve_cap: Vec::new(),
            states: Vec::with_capacity(STEPS),
            gone: false,
            pair_binding_steps: 0,
        }
    }

    pub fn position(&self) -> (P2, f64) {
        (self.path.at(self.s), self.path.heading(self.s))
    }

    /// The lane under route distance `s`, if any.
    pub fn lane_at(&self, s: f64) -> Option<i64> {
        self.pieces.iter().find(|p| s >= p.1 && s <= p.2).map(|p| p.0)
    }

    fn lane_position(&self) -> Option<(i64, f64)> {
        self.pieces.iter().find(|p| self.s >= p.1 && self.s <= p.2).map(|p| (p.0, p.3 + self.s - p.1))
    }

    fn on_path_of(&self, lane: i64, lane_s: f64) -> Option<f64> {
        self.pieces.iter().find_map(|p| {
            let s = p.1 + lane_s - p.3;
            (p.0 == lane && s >= p.1 - 0.01 && s <= p.2 + 0.01).then_some(s)
        })
    }

    fn active(&self, t: usize) -> bool {
        t >= self.appear && !self.gone
    }

    fn idm(&self, v0: f64, gap: f64, dv: f64) -> f64 {
        let s_star =
            self.min_gap + (self.v * self.headway + self.v * dv / (2.0 * (self.a_max * self.b_comf).sqrt())).max(0.0);
        self.a_max * (1.0 - (self.v / v0).powi(4) - (s_star / gap.max(0.1)).powi(2))
    }
}

/// Who decides a pair conflict, and how.
#[derive(Clone, Debug)]
pub struct GapAcceptance {
    /// The agent that must find a gap (left-turner, minor road, pedestrian…).
    pub yielder: usize,
    /// Seconds of time-to-conflict advantage the yielder needs.
    pub critical_gap: f64,
    /// Per-agent aggressiveness (s), added to the yielder's side.
    pub aggressiveness: f64,
    pub noise: f64,
    pub hesitation_probability: f64,
    /// All-way stop: whoever is released from their stop sign first goes
    /// first, except for an occasional courtesy.
    pub all_way: bool,
}

#[derive(Clone, Debug)]
pub struct Conflict {
    pub agents: [usize; 2],
    /// Route s interval of the zone on each agent's path.
    pub zones: [(f64, f64); 2],
    /// Index into `agents` of the one that goes first, once decided.
    pub first: Option<usize>,
    pub pair: Option<GapAcceptance>,
    pub hesitate_until: usize,
    pub decided_at: Option<usize>,
    /// The paths meet going the same way (a merge or a lane change): the one
    /// that yields slots in behind the other instead of stopping until it has
    /// cleared the whole (long, side-by-side) zone.
    pub merging: bool,
}

/// Whether two agents' paths go the same way (within 45 degrees) through
/// their conflict zones.
pub fn merging(a: &Agent, b: &Agent, zones: [(f64, f64); 2]) -> bool {
    let mid = |z: (f64, f64)| (z.0 + z.1) / 2.0;
    let d = super::geometry::wrap(a.path.heading(mid(zones[0])) - b.path.heading(mid(zones[1])));
    d.abs() < std::f64::consts::FRAC_PI_4
}

/// What happened to the pair's conflict.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct PairDecision {
    pub first: Option<usize>,
    pub gap_s: f64,
    pub hesitated: bool,
    pub step: Option<usize>,
}

/// The stretch of its path an agent can cover in the scenario.
pub fn reach(x: &Agent) -> (f64, f64) {
    let horizon = 9.5 + MAX_LEAD_STEPS as f64 * DT;
    ((x.s - x.length).max(0.0), (x.s + x.v_desired.max(x.v) * horizon + 15.0).min(x.path.length()))
}

/// Finds where two agents' paths, within the given stretches, come close
/// enough for their boxes to meet. Stretches where both are on the same lane
/// do not count: there the one behind follows the one ahead (IDM).
pub fn conflict_zone(a: &Agent, b: &Agent, ra: (f64, f64), rb: (f64, f64)) -> Option<[(f64, f64); 2]> {
    let step = 1.0;
    let sample = |x: &Agent, r: (f64, f64)| {
        let n = ((r.1 - r.0) / step).ceil().max(1.0) as usize;
        (0..=n)
            .map(|i| r.0 + (r.1 - r.0) * i as f64 / n as f64)
            .map(|s| (s, x.path.at(s), x.lane_at(s)))
            .collect::<Vec<_>>()
    };
    let (pa, pb) = (sample(a, ra), sample(b, rb));
    let bbox = |p: &[(f64, P2, Option<i64>)]| {
        p.iter().fold([f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY], |m, (_, q, _)| {
            [m[0].min(q[0]), m[1].min(q[1]), m[2].max(q[0]), m[3].max(q[1])]
        })
    };
    let r = (a.width + b.width) / 2.0 + 0.6;
    let (ba, bb) = (bbox(&pa), bbox(&pb));
    if ba[0] > bb[2] + r || bb[0] > ba[2] + r || ba[1] > bb[3] + r || bb[1] > ba[3] + r {
        return None;
    }
    let (mut za, mut zb) = ((f64::INFINITY, f64::NEG_INFINITY), (f64::INFINITY, f64::NEG_INFINITY));
    for &(sa, qa, la) in &pa {
        for &(sb, qb, lb) in &pb {
            if (la.is_none() || la != lb)
                && (qa[0] - qb[0]).abs() < r
                && (qa[1] - qb[1]).abs() < r
                && super::geometry::dist(qa, qb) < r
            {
                za = (za.0.min(sa), za.1.max(sa));
                zb = (zb.0.min(sb), zb.1.max(sb));
            }
        }
    }
    if za.0 > za.1 {
        return None;
    }
    let grow = |z: (f64, f64), x: &Agent| (z.0 - x.length / 2.0 - 0.5, z.1 + x.length / 2.0 + 0.5);
    Some([grow(za, a), grow(zb, b)])
}

pub struct World {
    pub agents: Vec<Agent>,
    pub conflicts: Vec<Conflict>,
    /// Signal state per step and lane (true = may go), for signal stop lines.
    pub signal_go: Box<dyn Fn(usize, i64) -> (bool, bool)>,
    pub pair: [usize; 2],
    pub decision: PairDecision,
    /// The run's step that becomes the scenario's current step.
    pub current: usize,
}

impl World {
    /// Runs `steps` steps from the placement (the scenario's 91 plus a lead
    /// the caller cuts off again); states are recorded before each move.
    pub fn run(&mut self, rng: &mut ChaCha8Rng, steps: usize) {
        for a in self.agents.iter_mut().filter(|a| a.kind != Kind::Pedestrian && !a.parked) {
            let n = (a.path.length() / 2.0) as usize + 2;
            a.curve_cap = (0..n).map(|k| (2.5 / a.path.curvature(k as f64 * 2.0).max(1e-4)).sqrt()).collect();
        }
        for t in 0..steps {
            for a in self.agents.iter_mut() {
                let state = a.active(t).then(|| {
                    let (p, h) = a.position();
                    (p, h, a.v)
                });
                a.states.push(state);
            }
            for a in self.agents.iter_mut() {
                if let Some((step, v)) = a.retarget
                    && step == t
                {
                    a.v_desired = v;
                }
            }
            self.decide(t, rng);
            let acc: Vec<f64> = (0..self.agents.len()).map(|i| self.acceleration(i, t)).collect();
            for (a, acc) in self.agents.iter_mut().zip(acc) {
                if !a.active(t) || a.parked {
                    continue;
                }
                a.v = (a.v + acc * DT).max(0.0);
                a.s += a.v * DT;
                if a.s > a.path.length() - a.length / 2.0 {
                    a.gone = true;
                }
            }
        }
    }

    fn eta(&self, i: usize, zone: (f64, f64)) -> (f64, f64) {
        let a = &self.agents[i];
        let d = zone.0 - (a.s + a.length / 2.0);
        let v = a.v.max(0.3 * a.v_desired).max(0.5);
        (d, d / v)
    }

    fn cleared(&self, i: usize, zone: (f64, f64)) -> bool {
        let a = &self.agents[i];
        a.gone || a.s - a.length / 2.0 > zone.1
    }

    fn decide(&mut self, t: usize, rng: &mut ChaCha8Rng) {
        for c in 0..self.conflicts.len() {
            if self.conflicts[c].first.is_some() {
                continue;
            }
            let conf = &self.conflicts[c];
            let [i, j] = conf.agents;
            if !self.agents[i].active(t) || !self.agents[j].active(t) {
                continue;
            }
            let ((di, ti), (dj, tj)) = (self.eta(i, conf.zones[0]), self.eta(j, conf.zones[1]));
            let released =
                |k: usize| !matches!(self.agents[k].stop_line, Some(StopLine::StopSign { released: false, .. }));
            let first = if let Some(g) = conf.pair.clone().filter(|g| g.all_way) {
                let (ri, rj) = (released(i), released(j));
                if !ri && !rj {
                    continue;
                }
                let mut first = if ri && !rj {
                    0
                } else if rj && !ri {
                    1
                } else if ti <= tj {
                    0
                } else {
                    1
                };
                let courtesy = rng.random_bool(0.15);
                if courtesy {
                    first = 1 - first;
                }
                self.decision = PairDecision {
                    first: Some(conf.agents[first]),
                    gap_s: tj - ti,
                    hesitated: courtesy,
                    step: Some(t),
                };
                let _ = g;
                first
            } else if let Some(g) = conf.pair.clone() {
                let (y, o) = if g.yielder == i { (0, 1) } else { (1, 0) };
                let (dy, ty, dov, tov) = if y == 0 { (di, ti, dj, tj) } else { (dj, tj, di, ti) };
                let ya = &self.agents[conf.agents[y]];
                let held_by_red = match ya.stop_line {
                    Some(StopLine::Signal { s, lane }) if ya.s + ya.length / 2.0 < s + 0.5 => {
                        !(self.signal_go)(t, lane).0
                    }
                    _ => false,
                };
                let released =
                    !held_by_red && !matches!(ya.stop_line, Some(StopLine::StopSign { released: false, .. }));
                let decision_d =
                    (ya.v * ya.v / (2.0 * 2.5) + 6.0).max(if ya.kind == Kind::Pedestrian { 3.0 } else { 20.0 });
                if !(released && (dy < decision_d || ty < 4.0)) && dy > 0.0 {
                    continue;
                }
                let gap = tov - ty;
                let noise = Normal::new(0.0, g.noise).unwrap().sample(rng);
                let other = &self.agents[conf.agents[o]];
                let other_can_stop = dov > other.v * other.v / (2.0 * 4.5) + 1.0;
                let mut go = gap + g.aggressiveness + noise > g.critical_gap;
                if go && !other_can_stop && dov > 0.0 {
                    go = false;
                }
                if dy <= 0.0 {
                    go = true;
                }
                let first = if go { y } else { o };
                self.decision =
                    PairDecision { first: Some(conf.agents[first]), gap_s: gap, hesitated: false, step: Some(t) };
                if go && rng.random_bool(g.hesitation_probability) {
                    self.conflicts[c].hesitate_until = t + rng.random_range(15..30);
                    self.decision.hesitated = true;
                }
                first
            } else {
                let near = |d: f64, tt: f64| d < 30.0 || tt < 5.0;
                if !near(di, ti) && !near(dj, tj) {
                    continue;
                }
                if di <= 0.0 && dj > 0.0 {
                    0
                } else if dj <= 0.0 && di > 0.0 {
                    1
                } else if ti <= tj {
                    0
                } else {
                    1
                }
            };
            self.conflicts[c].first = Some(first);
            self.conflicts[c].decided_at = Some(t);
        }
    }

    fn acceleration(&mut self, i: usize, t: usize) -> f64 {
        let a = &self.agents[i];
        if !a.active(t) || a.parked {
            return 0.0;
        }
        let front = a.s + a.length / 2.0;
        // Desired speed, capped by the curvature ahead (lateral 2.5 m/s²).
        let mut v0 = a.v_desired;
        if !a.curve_cap.is_empty() {
            let last = a.curve_cap.len() - 1;
            let (k0, k1) = ((a.s / 2.0).floor() as usize, ((a.s + a.v * 3.0 + 10.0) / 2.0).ceil() as usize);
            for &cap in &a.curve_cap[k0.min(last)..=k1.min(last)] {
                v0 = v0.min(cap);
            }
        }
        let v0 = v0.max(1.0);
        let free = a.a_max * (1.0 - (a.v / v0).powi(4));
        let mut acc = free;
        let mut pair_acc = free;
        let partner = if i == self.pair[0] {
            Some(self.pair[1])
        } else if i == self.pair[1] {
            Some(self.pair[0])
        } else {
            None
        };
        let mut constrain = |gap: f64, dv: f64, caused_by_partner: bool| {
            let v = a.idm(v0, gap, dv);
            acc = acc.min(v);
            if caused_by_partner {
                pair_acc = pair_acc.min(v);
            }
        };
        // The agent ahead on the same lanes.
        if a.kind != Kind::Pedestrian {
            for (j, b) in self.agents.iter().enumerate() {
                if j == i || !b.active(t) || b.kind == Kind::Pedestrian {
                    continue;
                }
                if let Some((lane, ls)) = b.lane_position()
                    && let Some(sb) = a.on_path_of(lane, ls)
                    && sb > a.s
                    && sb - a.s < 120.0
                {
                    constrain(sb - a.s - (a.length + b.length) / 2.0, a.v - b.v, Some(j) == partner);
                }
            }
        }
        match a.stop_line {
            Some(StopLine::Signal { s, lane }) if front < s + 0.5 => {
                let (go, caution) = (self.signal_go)(t, lane);
                let can_stop = s - front > a.v * a.v / (2.0 * 3.0);
                if !go && (!caution || can_stop) {
                    constrain(s - front, a.v, false);
                }
            }
            Some(StopLine::StopSign { s, released: false, .. }) => constrain(s - front + 0.3, a.v, false),
            _ => {}
        }
        if let Some((s, release)) = a.hidden_stop
            && t < release
            && front < s
        {
            constrain(s - front, a.v, true);
        }
        for c in &self.conflicts {
            let Some(first) = c.first else { continue };
            let k = if c.agents[0] == i {
                0
            } else if c.agents[1] == i {
                1
            } else {
                continue;
            };
            let other = c.agents[1 - k];
            let zone = c.zones[k];
            let blocked = (first != k && !self.cleared(other, c.zones[1 - k])) || (first == k && t < c.hesitate_until);
            if blocked && c.merging && first != k {
                // Follow the other as if it were ahead on this path, once it
                // is past the zone's start; until then wait at the start.
                let o = &self.agents[other];
                let along = zone.0 + (o.s - c.zones[1 - k].0) - (a.length + o.length) / 2.0 - a.s;
                let at_start = zone.0 - front - 0.5;
                let (gap, dv) = if along > at_start { (along, a.v - o.v) } else { (at_start, a.v) };
                constrain(gap, dv, Some(other) == partner);
            } else if blocked && front < zone.0 + 0.5 {
                constrain(zone.0 - front - 0.5, a.v, Some(other) == partner);
            }
        }
        let acc = acc.clamp(-MAX_BRAKE, a.a_max);
        if t >= self.current && partner.is_some() && pair_acc < free - 0.5 && pair_acc <= acc + 1e-9 {
            self.agents[i].pair_binding_steps += 1;
        }
        // Stop sign: released after a full stop of 1 s at the line.
        if let Some(StopLine::StopSign { s, held, released: false }) = self.agents[i].stop_line {
            let a = &self.agents[i];
            let at_line = s - (a.s + a.length / 2.0) < 3.0 && a.v < 0.3;
            let held = if at_line { held + 1 } else { held };
            self.agents[i].stop_line = Some(StopLine::StopSign { s, held, released: held >= 10 });
        }
        acc
    }
}

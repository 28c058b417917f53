//! The situations of the simulator's templates, one type each: the maps a
//! [`Template`] happens on and how it puts its interacting pair on one.
//!
//! The pair is A and B (agents 0 and 1 of the scene). A is the one that has
//! to find a gap (the left- or right-turner, the minor road, the merging
//! car, the pedestrian about to cross) or the follower; B is whom it yields
//! to, or the leader. Scenario `i` of seed `S` is whatever these draws give,
//! so each template draws its random numbers in one fixed order: reordering
//! draws here changes every file `simulate` writes (the test
//! `simulated_bytes_are_unchanged` in `trainer/tests/simulate.rs` notices).

use std::f64::consts::PI;

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::templates::{Layout, Maneuver, MapKind, Route};
use super::traffic::{Agent, GapAcceptance, Kind, StopLine, conflict_zone};
use super::{Template, agent_on, cyclist, full_zone, geometry, n, pedestrian, place, vehicle_size};

/// The pair a template set up, placed at step 0, and what the rest of the
/// scene does for it.
pub(super) struct Pair {
    pub a: Agent,
    pub b: Agent,
    /// The pair's light is red until this many seconds after the current step.
    pub green_at: Option<f64>,
    /// The pair's light turns yellow this many seconds after the first step.
    pub yellow_at: Option<f64>,
    /// A queue of standing vehicles behind A on this route (at a red light).
    pub queue_behind: Option<Route>,
}

impl Pair {
    fn new(a: Agent, b: Agent) -> Self {
        Self { a, b, green_at: None, yellow_at: None, queue_behind: None }
    }
}

/// What makes one template: where it happens and how its pair is set up.
pub(super) trait Situation {
    /// The maps it happens on, one drawn uniformly (a map listed twice is
    /// twice as likely).
    fn maps(&self) -> &'static [MapKind];

    /// Whether the pair resolves a conflict by gap acceptance (`gap`), so an
    /// attempt whose pair's paths turn out not to meet is drawn again.
    fn gap_acceptance(&self) -> bool {
        true
    }

    /// Puts the pair on `layout`, setting what of `gap` the situation
    /// decides; None when the layout has no place for it (the attempt is
    /// drawn again).
    fn pair(&self, rng: &mut ChaCha8Rng, layout: &Layout, gap: &mut GapAcceptance) -> Option<Pair>;

    /// One of [`Self::maps`]; only a choice draws a number.
    fn map(&self, rng: &mut ChaCha8Rng) -> MapKind {
        match self.maps() {
            [only] => *only,
            maps => maps[rng.random_range(0..maps.len())],
        }
    }
}

impl Template {
    /// The situation behind the template, for a pair of `class` (which only
    /// an independent pair needs to be told).
    pub(super) fn situation(self, class: Kind) -> Box<dyn Situation> {
        match self {
            Self::UnprotectedLeft => Box::new(UnprotectedLeft),
            Self::StopSign => Box::new(StopSign),
            Self::AllWayStop => Box::new(AllWayStop),
            Self::Merge => Box::new(Merge),
            Self::LaneChange => Box::new(LaneChange),
            Self::Following => Box::new(Following),
            Self::RightTurnPedestrian => Box::new(RightTurnPedestrian),
            Self::PedestrianCrossing => Box::new(PedestrianCrossing),
            Self::RightTurnCyclist => Box::new(RightTurnCyclist),
            Self::CyclistStopSign => Box::new(CyclistStopSign),
            Self::CyclistLeftTurn => Box::new(CyclistLeftTurn),
            Self::Independent => Box::new(Independent { class }),
        }
    }
}

/// A car turns left across an oncoming car going straight.
struct UnprotectedLeft;

impl Situation for UnprotectedLeft {
    fn maps(&self) -> &'static [MapKind] {
        &[MapKind::Signal4, MapKind::Signal4, MapKind::StopT]
    }

    fn pair(&self, rng: &mut ChaCha8Rng, layout: &Layout, gap: &mut GapAcceptance) -> Option<Pair> {
        turn_across(rng, layout, gap, Maneuver::Left, |rng, ra| {
            // Oncoming: the straight route arriving from the opposite leg.
            let h_a = heading_at_stop(ra);
            let rb = layout
                .pick_route(rng, |r| r.maneuver == Maneuver::Straight && !r.bike && !r.stop_sign && oncoming(r, h_a))?;
            let sb = layout.speed_limit(&rb);
            Some(agent_on(
                &rb,
                Kind::Vehicle,
                vehicle_size(rng),
                0.0,
                sb * rng.random_range(0.8..1.0),
                sb * rng.random_range(0.9..1.1),
            ))
        })
    }
}

/// A car turns left across an oncoming cyclist in the bike lane.
struct CyclistLeftTurn;

impl Situation for CyclistLeftTurn {
    fn maps(&self) -> &'static [MapKind] {
        &[MapKind::Signal4]
    }

    fn pair(&self, rng: &mut ChaCha8Rng, layout: &Layout, gap: &mut GapAcceptance) -> Option<Pair> {
        turn_across(rng, layout, gap, Maneuver::Left, |rng, ra| {
            let h_a = heading_at_stop(ra);
            let rb = layout.pick_route(rng, |r| r.bike && oncoming(r, h_a))?;
            Some(cyclist_through(rng, &rb))
        })
    }
}

/// A car turns right across a pedestrian on the crosswalk of the leg it
/// turns into.
struct RightTurnPedestrian;

impl Situation for RightTurnPedestrian {
    fn maps(&self) -> &'static [MapKind] {
        &[MapKind::Signal4, MapKind::StopT]
    }

    fn pair(&self, rng: &mut ChaCha8Rng, layout: &Layout, gap: &mut GapAcceptance) -> Option<Pair> {
        turn_across(rng, layout, gap, Maneuver::Right, |rng, ra| {
            let exit_leg = ra.exit_leg?;
            let walks: Vec<_> = layout.walks.iter().filter(|w| w.leg == exit_leg).collect();
            let w = walks[rng.random_range(0..walks.len())];
            let v = rng.random_range(1.0..1.6);
            Some(pedestrian(rng, &w.path, v))
        })
    }
}

/// A car turns right across the bike lane of its own approach, with a
/// cyclist in it.
struct RightTurnCyclist;

impl Situation for RightTurnCyclist {
    fn maps(&self) -> &'static [MapKind] {
        &[MapKind::Signal4]
    }

    fn pair(&self, rng: &mut ChaCha8Rng, layout: &Layout, gap: &mut GapAcceptance) -> Option<Pair> {
        turn_across(rng, layout, gap, Maneuver::Right, |rng, ra| {
            let rb = layout.pick_route(rng, |r| r.bike && r.approach == ra.approach)?;
            Some(cyclist_through(rng, &rb))
        })
    }
}

/// A, a car turning (`maneuver`) at a junction, and B from `partner` (given
/// A's route), whose way A crosses. Then either A waits at a red light that
/// turns green soon, with a queue behind it, and B arrives about A's
/// critical gap after A can pull away (or, held by the same red, pulls away
/// from its own line); or both are moving and B arrives about A's critical
/// gap after A reaches the conflict.
fn turn_across(
    rng: &mut ChaCha8Rng,
    layout: &Layout,
    gap: &mut GapAcceptance,
    maneuver: Maneuver,
    partner: impl FnOnce(&mut ChaCha8Rng, &Route) -> Option<Agent>,
) -> Option<Pair> {
    let ra = layout.pick_route(rng, |r| r.maneuver == maneuver && !r.bike && !r.stop_sign)?;
    let speed = layout.speed_limit(&ra);
    let size = vehicle_size(rng);
    let v = rng.random_range(0.5..0.9) * speed;
    let mut a = agent_on(&ra, Kind::Vehicle, size, 0.0, v, speed * rng.random_range(0.85..1.05));
    let stop = ra.stop_at.unwrap();
    let eta_a = rng.random_range(1.5..4.5);
    let mut b = partner(rng, &ra)?;
    let z = full_zone(&a, &b)?;
    gap.critical_gap = rng.random_range(1.0..2.0);
    // Only oncoming traffic has a signal line of its own (pedestrians and
    // cyclists in these templates have none).
    let b_stop = match b.stop_line {
        Some(StopLine::Signal { s, .. }) => Some(s),
        _ => None,
    };
    let mut green_at = None;
    let mut queue_behind = None;
    if layout.signal_cycle.is_some() && rng.random_bool(0.55) {
        // Waiting at a red light (with a queue behind), which turns
        // green `g` s after the current step.
        let g = rng.random_range(0.3..4.0);
        green_at = Some(g);
        a.v = 0.0;
        a.s = (stop - a.length / 2.0 - rng.random_range(0.3..1.5)).max(a.length);
        let d = (z[0].0 - (a.s + a.length / 2.0)).max(0.0);
        let eta = g + (2.0 * d / a.a_max).sqrt();
        match b_stop {
            // Oncoming traffic was held by the same red: B pulls
            // away from its own line at the same moment.
            Some(stop_b) if rng.random_bool(0.5) => {
                b.v = 0.0;
                b.s = (stop_b - b.length / 2.0 - rng.random_range(0.3..1.5)).max(b.length);
            }
            _ => place(&mut b, z[1].0, eta + gap.critical_gap + n(rng, 1.2)),
        }
        queue_behind = Some(ra);
    } else {
        place(&mut a, z[0].0, eta_a);
        place(&mut b, z[1].0, eta_a + gap.critical_gap + n(rng, 1.2));
    }
    Some(Pair { green_at, queue_behind, ..Pair::new(a, b) })
}

/// The heading of route `r` at its stop line.
fn heading_at_stop(r: &Route) -> f64 {
    r.path.heading(r.stop_at.unwrap())
}

/// Route `r` arrives from the opposite leg of one heading `h` at its stop line.
fn oncoming(r: &Route, h: f64) -> bool {
    let s = r.stop_at.unwrap_or(0.0);
    geometry::wrap(r.path.heading(s) - h - PI).abs() < 0.5
}

/// A cyclist riding `route` through the junction at 3.5–6.5 m/s, held by no
/// stop line.
fn cyclist_through(rng: &mut ChaCha8Rng, route: &Route) -> Agent {
    let v = rng.random_range(3.5..6.5);
    let mut b = cyclist(route, rng, v);
    b.stop_line = None;
    b
}

/// A car at the stop sign of a T-junction's minor road must find a gap in
/// the major road's traffic.
struct StopSign;

impl Situation for StopSign {
    fn maps(&self) -> &'static [MapKind] {
        &[MapKind::StopT]
    }

    fn pair(&self, rng: &mut ChaCha8Rng, layout: &Layout, gap: &mut GapAcceptance) -> Option<Pair> {
        stop_sign_against_major_road(rng, layout, gap, Kind::Vehicle)
    }
}

/// A cyclist at the stop sign of a T-junction's minor road must find a gap
/// in the major road's traffic.
struct CyclistStopSign;

impl Situation for CyclistStopSign {
    fn maps(&self) -> &'static [MapKind] {
        &[MapKind::StopT]
    }

    fn pair(&self, rng: &mut ChaCha8Rng, layout: &Layout, gap: &mut GapAcceptance) -> Option<Pair> {
        stop_sign_against_major_road(rng, layout, gap, Kind::Cyclist)
    }
}

/// A (a vehicle or a cyclist, `kind`) approaching or already at a stop
/// sign, B on a major-road route that meets A's, timed to arrive about A's
/// critical gap after A is released from its stop.
fn stop_sign_against_major_road(
    rng: &mut ChaCha8Rng,
    layout: &Layout,
    gap: &mut GapAcceptance,
    kind: Kind,
) -> Option<Pair> {
    let ra = layout.pick_route(rng, |r| r.stop_sign && !r.bike)?;
    let (size, vmax) = match kind {
        Kind::Cyclist => ((rng.random_range(1.6..1.9), rng.random_range(0.6..0.8)), rng.random_range(3.5..6.0)),
        _ => (vehicle_size(rng), layout.speed_limit(&ra)),
    };
    let stop = ra.stop_at.unwrap();
    let mut a = agent_on(&ra, kind, size, 0.0, rng.random_range(0.0..0.5) * vmax, vmax);
    a.s = (stop - size.0 / 2.0 - rng.random_range(1.0..15.0)).max(size.0);
    if rng.random_bool(0.55) {
        // Already stopped at the line, part of the way through its full stop.
        a.v = 0.0;
        a.s = (stop - size.0 / 2.0 - rng.random_range(0.3..2.0)).max(size.0);
        a.stop_line = Some(StopLine::StopSign { s: stop, held: rng.random_range(0..8), released: false });
    }
    // B: a major-road route whose path meets A's, the first of them or, by
    // coin flips, a later one.
    let mut found = None;
    for rb in layout.routes.iter().filter(|r| r.major && !r.bike) {
        let sb = layout.speed_limit(rb);
        let probe = agent_on(rb, Kind::Vehicle, (4.6, 1.9), 0.0, sb, sb);
        let ra_reach = (a.s, (a.s + 60.0).min(a.path.length()));
        if let Some(z) = conflict_zone(&a, &probe, ra_reach, (0.0, probe.path.length())) {
            found = Some((rb, z[1].0));
            if rng.random_bool(0.5) {
                break;
            }
        }
    }
    let (rb, zone_b) = found?;
    let sb = layout.speed_limit(rb);
    let mut b = agent_on(
        rb,
        Kind::Vehicle,
        vehicle_size(rng),
        0.0,
        sb * rng.random_range(0.8..1.0),
        sb * rng.random_range(0.9..1.1),
    );
    gap.critical_gap = rng.random_range(1.5..3.0);
    // A decides once it has stopped at the line for 1 s: time B so
    // that its arrival is near A's critical gap after that moment.
    let to_line = (stop - a.s - a.length / 2.0).max(0.0);
    let release = to_line / (a.v / 2.0).max(1.0) + 1.5;
    place(&mut b, zone_b, release + gap.critical_gap + n(rng, 1.2));
    Some(Pair::new(a, b))
}

/// Two cars at an all-way stop, from different approaches: whoever
/// completes its stop first goes first (see [`GapAcceptance::all_way`]).
struct AllWayStop;

impl Situation for AllWayStop {
    fn maps(&self) -> &'static [MapKind] {
        &[MapKind::AllWay4]
    }

    fn pair(&self, rng: &mut ChaCha8Rng, layout: &Layout, gap: &mut GapAcceptance) -> Option<Pair> {
        let ra = layout.pick_route(rng, |r| r.stop_sign && !r.bike)?;
        let rb = layout.pick_route(rng, |r| r.stop_sign && !r.bike && r.approach != ra.approach)?;
        let mut pair_agents = Vec::new();
        let lead = rng.random_range(0.0..2.5);
        for (k, r) in [&ra, &rb].into_iter().enumerate() {
            let speed = layout.speed_limit(r);
            let v = rng.random_range(0.3..0.7) * speed;
            let mut x = agent_on(r, Kind::Vehicle, vehicle_size(rng), 0.0, v, speed);
            let arrive = 1.0 + if k == 0 { lead } else { rng.random_range(0.0..2.5) };
            // Decelerating to the line: distance about v t / 2.
            x.s = (r.stop_at.unwrap() - x.length / 2.0 - v * arrive / 2.0).max(x.length);
            if k == 0 && rng.random_bool(0.5) {
                // Already stopped at its line.
                x.v = 0.0;
                x.s = (r.stop_at.unwrap() - x.length / 2.0 - rng.random_range(0.3..2.0)).max(x.length);
                let stop = r.stop_at.unwrap();
                x.stop_line = Some(StopLine::StopSign { s: stop, held: rng.random_range(0..8), released: false });
            }
            pair_agents.push(x);
        }
        let [a, b]: [Agent; 2] = pair_agents.try_into().ok()?;
        full_zone(&a, &b)?;
        gap.all_way = true;
        Some(Pair::new(a, b))
    }
}

/// A car joins the lane B drives in from an on-ramp.
struct Merge;

impl Situation for Merge {
    fn maps(&self) -> &'static [MapKind] {
        &[MapKind::Merge]
    }

    fn pair(&self, rng: &mut ChaCha8Rng, layout: &Layout, gap: &mut GapAcceptance) -> Option<Pair> {
        join_lane(rng, layout, gap)
    }
}

/// A car changes into the lane B drives in.
struct LaneChange;

impl Situation for LaneChange {
    fn maps(&self) -> &'static [MapKind] {
        &[MapKind::Multilane]
    }

    fn pair(&self, rng: &mut ChaCha8Rng, layout: &Layout, gap: &mut GapAcceptance) -> Option<Pair> {
        join_lane(rng, layout, gap)
    }
}

/// A on a route that joins another lane (the map decides whether from a
/// ramp or by a lane change), B on that lane, arriving about A's critical
/// gap after A.
fn join_lane(rng: &mut ChaCha8Rng, layout: &Layout, gap: &mut GapAcceptance) -> Option<Pair> {
    let ra = layout.pick_route(rng, |r| r.maneuver == Maneuver::Merge)?;
    let speed = layout.speed_limit(&ra);
    let mut a = agent_on(
        &ra,
        Kind::Vehicle,
        vehicle_size(rng),
        0.0,
        speed * rng.random_range(0.7..0.95),
        speed * rng.random_range(0.9..1.05),
    );
    // B: on the lane A joins.
    let target = ra.pieces.last().unwrap().0;
    let rb = layout.pick_route(rng, |r| {
        r.maneuver == Maneuver::Straight
            && r.pieces.iter().any(|p| p.0 == target || layout.map.get(p.0).exit.contains(&target))
    })?;
    let mut b = agent_on(
        &rb,
        Kind::Vehicle,
        vehicle_size(rng),
        0.0,
        speed * rng.random_range(0.75..1.0),
        speed * rng.random_range(0.9..1.1),
    );
    let za = full_zone(&a, &b)?;
    let eta = rng.random_range(1.5..5.0);
    gap.critical_gap = rng.random_range(0.8..1.8);
    place(&mut a, za[0].0, eta);
    place(&mut b, za[1].0, eta + gap.critical_gap + n(rng, 1.0));
    Some(Pair::new(a, b))
}

/// A follows B on the same lanes. At a junction both queue at a red light
/// that turns green, or B meets a light turning yellow (and stops or goes);
/// elsewhere B sometimes stops for something not modelled or changes its
/// speed. A's future depends on B's, but nobody yields.
struct Following;

impl Situation for Following {
    fn maps(&self) -> &'static [MapKind] {
        &[MapKind::Multilane, MapKind::Signal4, MapKind::Midblock]
    }

    fn gap_acceptance(&self) -> bool {
        false
    }

    fn pair(&self, rng: &mut ChaCha8Rng, layout: &Layout, _: &mut GapAcceptance) -> Option<Pair> {
        let junction = layout.kind == MapKind::Signal4;
        let turning = junction && rng.random_bool(0.6);
        let r = layout.pick_route(rng, |r| {
            (r.maneuver == Maneuver::Straight || (turning && r.maneuver != Maneuver::Merge))
                && !r.bike
                && !r.stop_sign
                && (junction || r.approach == 0)
        })?;
        let speed = layout.speed_limit(&r);
        let v = speed * rng.random_range(0.7..1.0);
        let v_lead = v * rng.random_range(1.0..1.1);
        // At a junction the leader meets a light turning yellow (stop or
        // go); elsewhere it sometimes stops for something not modelled.
        let lead_s = match r.stop_at {
            Some(stop) if junction => stop - v * rng.random_range(2.0..6.0),
            _ => rng.random_range(50.0..80.0),
        };
        let mut b = agent_on(&r, Kind::Vehicle, vehicle_size(rng), lead_s, v, v_lead);
        let mut a = agent_on(&r, Kind::Vehicle, vehicle_size(rng), 0.0, v, v_lead * rng.random_range(0.97..1.1));
        a.s = b.s - (a.length + b.length) / 2.0 - v * rng.random_range(1.6..3.0) - 2.0;
        let (mut green_at, mut yellow_at, mut queue_behind) = (None, None, None);
        if junction && rng.random_bool(0.65) {
            // Both queued at a red light that turns green: soon, or
            // (a third of the time) in the last second, so that the
            // queue is pulling away now.
            green_at = Some(rng.random_range(-0.9..4.0));
            let stop = r.stop_at.unwrap_or(lead_s + 10.0);
            b.v = 0.0;
            a.v = 0.0;
            b.s = (stop - b.length / 2.0 - rng.random_range(0.3..1.5)).max(b.length + a.length + 4.0);
            a.s = b.s - (a.length + b.length) / 2.0 - rng.random_range(1.5..3.5);
            queue_behind = Some(r);
        } else if junction {
            yellow_at = Some(rng.random_range(2.0..5.0));
        } else if rng.random_bool(0.5) {
            b.hidden_stop = Some((b.s + v * rng.random_range(2.0..5.0) + 10.0, rng.random_range(45..85)));
        } else if rng.random_bool(0.6) {
            // The leader changes its mind about its speed; the follower follows.
            b.retarget = Some((rng.random_range(12..60), b.v_desired * rng.random_range(0.5..1.3)));
        }
        Some(Pair { green_at, yellow_at, queue_behind, ..Pair::new(a, b) })
    }
}

/// A pedestrian on a mid-block crosswalk and a car approaching it.
struct PedestrianCrossing;

impl Situation for PedestrianCrossing {
    fn maps(&self) -> &'static [MapKind] {
        &[MapKind::Midblock]
    }

    fn pair(&self, rng: &mut ChaCha8Rng, layout: &Layout, gap: &mut GapAcceptance) -> Option<Pair> {
        let w = &layout.walks[rng.random_range(0..layout.walks.len())];
        let vp = rng.random_range(1.0..1.6);
        let mut a = pedestrian(rng, &w.path, vp);
        let eta = rng.random_range(0.5..3.0);
        let rb = layout.pick_route(rng, |r| r.maneuver == Maneuver::Straight)?;
        let sb = layout.speed_limit(&rb);
        let mut b = agent_on(
            &rb,
            Kind::Vehicle,
            vehicle_size(rng),
            0.0,
            sb * rng.random_range(0.8..1.0),
            sb * rng.random_range(0.9..1.1),
        );
        let za = full_zone(&a, &b)?;
        gap.critical_gap = rng.random_range(1.5..3.0);
        place(&mut a, za[0].0, eta);
        place(&mut b, za[1].0, eta + gap.critical_gap + n(rng, 1.2));
        Some(Pair::new(a, b))
    }
}

/// A pair whose paths do not meet and who share no lane (as WOMD has too):
/// A of the pair's `class`, B a car, each often turning and sometimes
/// pulling away from a standstill.
struct Independent {
    class: Kind,
}

impl Situation for Independent {
    fn maps(&self) -> &'static [MapKind] {
        &[MapKind::Signal4, MapKind::StopT, MapKind::Midblock, MapKind::Multilane]
    }

    fn gap_acceptance(&self) -> bool {
        false
    }

    fn pair(&self, rng: &mut ChaCha8Rng, layout: &Layout, _: &mut GapAcceptance) -> Option<Pair> {
        let mut a = match self.class {
            Kind::Pedestrian if !layout.walks.is_empty() => {
                let w = &layout.walks[rng.random_range(0..layout.walks.len())];
                let vp = rng.random_range(0.9..1.6);
                let mut a = pedestrian(rng, &w.path, vp);
                a.s = rng.random_range(0.5..5.0);
                a
            }
            Kind::Pedestrian => return None,
            Kind::Cyclist => {
                let r = layout
                    .pick_route(rng, |r| r.bike)
                    .or_else(|| layout.pick_route(rng, |r| !r.bike && !r.stop_sign))?;
                let vc = rng.random_range(3.0..6.0);
                let mut a = cyclist(&r, rng, vc);
                a.s = rng.random_range(5.0..r.path.length() * 0.3);
                a
            }
            Kind::Vehicle => independent_car(rng, layout)?,
        };
        let mut b = independent_car(rng, layout)?;
        // Often one of them is pulling away from a standstill.
        for x in [&mut a, &mut b] {
            if x.kind != Kind::Pedestrian && rng.random_bool(0.3) {
                x.v = x.v_desired * rng.random_range(0.0..0.3);
            }
        }
        let shared = a.pieces.iter().any(|p| b.pieces.iter().any(|q| q.0 == p.0));
        if shared || full_zone(&a, &b).is_some() {
            return None;
        }
        Some(Pair::new(a, b))
    }
}

/// A car of an independent pair: 70% on a turning route (if the map has
/// one), then up to 35 m before its stop line, else anywhere in the first
/// 30% of its route.
fn independent_car(rng: &mut ChaCha8Rng, layout: &Layout) -> Option<Agent> {
    let turn = rng.random_bool(0.7);
    let r = layout
        .pick_route(rng, |r| !r.bike && (!turn || matches!(r.maneuver, Maneuver::Left | Maneuver::Right)))
        .or_else(|| layout.pick_route(rng, |r| !r.bike))?;
    let speed = layout.speed_limit(&r);
    let mut x = agent_on(&r, Kind::Vehicle, vehicle_size(rng), 0.0, speed * rng.random_range(0.6..1.0), speed);
    x.s = match r.stop_at {
        Some(stop) if turn => (stop - x.length / 2.0 - rng.random_range(0.0..35.0)).max(x.length),
        _ => rng.random_range(5.0..r.path.length() * 0.3),
    };
    Some(x)
}

//! Map templates: a signalised four-way intersection, a stop-controlled
//! T-junction, an on-ramp merge, a straight road with a mid-block crosswalk
//! and a multi-lane road, each with randomised geometry, plus the routes
//! (lane sequences), pedestrian walks and parking spots agents use on them.

use std::f64::consts::{FRAC_PI_2, PI};

use rand::Rng;

use super::geometry::{P2, Path, connector, line, road, wrap};
use super::map::{LaneType, Map, RoadEdgeType, RoadLineType, SPACING, SignalLane, rect};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum MapKind {
    Signal4,
    /// Four-way junction with a stop sign on every approach.
    AllWay4,
    StopT,
    Merge,
    Midblock,
    Multilane,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Maneuver {
    Straight,
    Left,
    Right,
    /// Joins another lane from a ramp or by a lane change.
    Merge,
}

/// One way through the map: a sequence of lane pieces.
#[derive(Clone, Debug)]
pub struct Route {
    /// (lane id, distance along the route where the piece starts, where it
    /// ends, distance along the lane at the piece's start). Between pieces
    /// (a lane change) the route is on no lane.
    pub pieces: Vec<(i64, f64, f64, f64)>,
    pub path: Path,
    /// Leg or lane group the route starts from.
    pub approach: usize,
    pub maneuver: Maneuver,
    /// Distance along the route of its stop line (signal or stop sign), if any.
    pub stop_at: Option<f64>,
    /// The lane whose signal controls the stop line.
    pub signal_lane: Option<i64>,
    pub stop_sign: bool,
    pub bike: bool,
    /// The route has priority (major road) where that matters.
    pub major: bool,
    /// Junction leg the route leaves by.
    pub exit_leg: Option<usize>,
}

/// A pedestrian's way: along a sidewalk, over a crosswalk, on.
#[derive(Clone, Debug)]
pub struct Walk {
    pub path: Path,
    /// Where the crosswalk starts and ends along the walk.
    pub crossing: (f64, f64),
    pub leg: usize,
}

pub struct Layout {
    pub kind: MapKind,
    pub map: Map,
    pub routes: Vec<Route>,
    pub walks: Vec<Walk>,
    pub parking: Vec<(P2, f64)>,
    /// Signal cycle: seconds of green (then 3 s yellow, 1 s all-red) per group,
    /// and the offset into the cycle at step 0.
    pub signal_cycle: Option<(f64, f64)>,
    /// How fast traffic flows against the speed limit today (congestion,
    /// narrow streets, caution): desired speeds are the limit times this.
    pub flow: f64,
}

impl Layout {
    /// One of the routes `accept` takes, drawn uniformly; None (and no draw)
    /// when it takes none.
    pub fn pick_route<R: Rng>(&self, rng: &mut R, accept: impl Fn(&Route) -> bool) -> Option<Route> {
        let routes: Vec<&Route> = self.routes.iter().filter(|r| accept(r)).collect();
        (!routes.is_empty()).then(|| routes[rng.random_range(0..routes.len())].clone())
    }

    /// Today's desired speed (m/s) on route `r`: its first lane's limit times [`Layout::flow`].
    pub fn speed_limit(&self, r: &Route) -> f64 {
        self.map.get(r.pieces[0].0).speed_limit_mph * 0.44704 * self.flow
    }
}

fn route_from(map: &Map, lanes: &[i64], approach: usize, maneuver: Maneuver) -> Route {
    let layout_path = map.route(lanes);
    let mut pieces = Vec::new();
    let mut s = 0.0;
    for &l in lanes {
        let len = map.get(l).path.length();
        pieces.push((l, s, s + len, 0.0));
        s += len;
    }
    Route {
        pieces,
        path: layout_path,
        approach,
        maneuver,
        stop_at: None,
        signal_lane: None,
        stop_sign: false,
        bike: false,
        major: false,
        exit_leg: None,
    }
}

struct Leg {
    angle: f64,
    lanes_in: usize,
    lanes_out: usize,
    /// Id of incoming lanes, leftmost first; and outgoing, leftmost first.
    incoming: Vec<i64>,
    outgoing: Vec<i64>,
    bike_in: Option<i64>,
    bike_out: Option<i64>,
    pocket: bool,
}

const LEG_LENGTH: f64 = 170.0;

/// A junction of 3 or 4 legs around the origin.
fn junction<R: Rng>(rng: &mut R, legs: usize, signal: bool) -> Layout {
    let all_way = legs == 4 && !signal;
    // Which approaches have a stop sign: every one at an all-way stop, the
    // minor leg (1) of a T.
    let stop_leg = |i: usize| all_way || (legs == 3 && i == 1);
    let mut map = Map::new(rng.random_range(100..400));
    let w = rng.random_range(3.2..3.9);
    let speed = [25.0, 25.0, 30.0, 35.0, 40.0][rng.random_range(0..5)];
    let bike = rng.random_bool(0.5);
    let angles: Vec<f64> = (0..legs)
        .map(|i| {
            let base = if legs == 3 { [0.0, FRAC_PI_2, PI][i] } else { i as f64 * FRAC_PI_2 };
            base + rng.random_range(-0.2..0.2)
        })
        .collect();
    let mut legs_v: Vec<Leg> = Vec::new();
    let max_lanes = if signal { 3 } else { 2 };
    for (i, &angle) in angles.iter().enumerate() {
        // Major legs (0 and 2) may be wider; a T's minor leg has one lane.
        let minor = legs == 3 && i == 1;
        let n = if minor { 1 } else { rng.random_range(1..=max_lanes) };
        let pocket = signal && rng.random_bool(0.5);
        legs_v.push(Leg {
            angle,
            lanes_in: n,
            lanes_out: n,
            incoming: vec![],
            outgoing: vec![],
            bike_in: None,
            bike_out: None,
            pocket,
        });
    }
    let half_width =
        |l: &Leg| (l.lanes_in.max(l.lanes_out) + usize::from(l.pocket)) as f64 * w + if bike { 1.8 } else { 0.0 } + 1.0;
    let radius = legs_v.iter().map(half_width).fold(0.0, f64::max) + 4.0;

    for leg in legs_v.iter_mut() {
        let (u, n) = ((leg.angle.cos(), leg.angle.sin()), (-leg.angle.sin(), leg.angle.cos()));
        let at = |along: f64, off: f64| [along * u.0 + off * n.0, along * u.1 + off * n.1];
        let lane_in = |k: f64, from: f64| line(at(from, (k + 0.5) * w), at(radius, (k + 0.5) * w), SPACING);
        let lane_out = |k: f64| line(at(radius, -(k + 0.5) * w), at(LEG_LENGTH, -(k + 0.5) * w), SPACING);
        let total_in = leg.lanes_in + usize::from(leg.pocket);
        for k in 0..total_in {
            let from = if leg.pocket && k == 0 { radius + 45.0 } else { LEG_LENGTH };
            let id = map.lane(lane_in(k as f64, from), LaneType::TypeSurfaceStreet, speed, false);
            leg.incoming.push(id);
        }
        for k in 0..leg.lanes_out {
            leg.outgoing.push(map.lane(lane_out(k as f64), LaneType::TypeSurfaceStreet, speed, false));
        }
        for k in 1..total_in {
            map.neighbours(leg.incoming[k - 1], leg.incoming[k]);
        }
        for k in 1..leg.lanes_out {
            map.neighbours(leg.outgoing[k - 1], leg.outgoing[k]);
        }
        // Lines: double yellow centre, broken white between lanes.
        let centre = map.line(RoadLineType::TypeSolidDoubleYellow, line(at(radius, 0.0), at(LEG_LENGTH, 0.0), SPACING));
        map.boundary(leg.incoming[0], true, centre, RoadLineType::TypeSolidDoubleYellow);
        map.boundary(leg.outgoing[0], true, centre, RoadLineType::TypeSolidDoubleYellow);
        for k in 1..total_in {
            let from = if leg.pocket && k == 1 { radius + 45.0 } else { LEG_LENGTH };
            let t = if leg.pocket && k == 1 {
                RoadLineType::TypeSolidSingleWhite
            } else {
                RoadLineType::TypeBrokenSingleWhite
            };
            let id = map.line(t, line(at(from, k as f64 * w), at(radius, k as f64 * w), SPACING));
            map.boundary(leg.incoming[k], true, id, t);
        }
        for k in 1..leg.lanes_out {
            let id = map.line(
                RoadLineType::TypeBrokenSingleWhite,
                line(at(radius, -(k as f64) * w), at(LEG_LENGTH, -(k as f64) * w), SPACING),
            );
            map.boundary(leg.outgoing[k], true, id, RoadLineType::TypeBrokenSingleWhite);
        }
        let (mut edge_in, mut edge_out) = (total_in as f64 * w, leg.lanes_out as f64 * w);
        if bike {
            let bi = map.lane(
                line(at(LEG_LENGTH, edge_in + 0.9), at(radius, edge_in + 0.9), SPACING),
                LaneType::TypeBikeLane,
                15.0,
                false,
            );
            let bo = map.lane(
                line(at(radius, -edge_out - 0.9), at(LEG_LENGTH, -edge_out - 0.9), SPACING),
                LaneType::TypeBikeLane,
                15.0,
                false,
            );
            map.line(RoadLineType::TypeSolidSingleWhite, line(at(LEG_LENGTH, edge_in), at(radius, edge_in), SPACING));
            map.line(
                RoadLineType::TypeSolidSingleWhite,
                line(at(radius, -edge_out), at(LEG_LENGTH, -edge_out), SPACING),
            );
            leg.bike_in = Some(bi);
            leg.bike_out = Some(bo);
            edge_in += 1.8;
            edge_out += 1.8;
        }
        map.edge(
            RoadEdgeType::TypeRoadEdgeBoundary,
            line(at(radius, edge_in + 0.3), at(LEG_LENGTH, edge_in + 0.3), SPACING),
        );
        map.edge(
            RoadEdgeType::TypeRoadEdgeBoundary,
            line(at(radius, -edge_out - 0.3), at(LEG_LENGTH, -edge_out - 0.3), SPACING),
        );
        // Crosswalk just inside the stop line.
        let across = edge_in + edge_out + 1.0;
        let centre_off = (edge_in - edge_out) / 2.0;
        map.crosswalk(rect(at(radius - 2.5, centre_off), leg.angle, 3.0, across));
    }
    // Curb corners between legs, as road edges.
    let mut order: Vec<usize> = (0..legs).collect();
    order.sort_by(|&a, &b| angles[a].partial_cmp(&angles[b]).unwrap());
    for k in 0..legs {
        let (a, b) = (order[k], order[(k + 1) % legs]);
        let gap = wrap(angles[b] - angles[a]).rem_euclid(2.0 * PI);
        if gap > 2.5 {
            continue; // the open side of a T: its edge is drawn below
        }
        let ea = edge_point(&legs_v[a], w, bike, radius, true);
        let eb = edge_point(&legs_v[b], w, bike, radius, false);
        map.edge(RoadEdgeType::TypeRoadEdgeBoundary, connector(ea, angles[a] + PI, eb, angles[b], SPACING));
    }
    if legs == 3 {
        // The far side of the major road opposite the minor leg.
        let (a, b) = (&legs_v[2], &legs_v[0]);
        let ea = edge_point(a, w, bike, radius, false);
        let eb = edge_point(b, w, bike, radius, true);
        map.edge(RoadEdgeType::TypeRoadEdgeBoundary, line(ea, eb, SPACING));
    }

    // Connectors and routes.
    let mut routes = Vec::new();
    let signal_groups: Vec<usize> = (0..legs).map(|i| i % 2).collect();
    for i in 0..legs {
        for j in 0..legs {
            if i == j {
                continue;
            }
            let h_in = angles[i] + PI;
            let turn = wrap(angles[j] - h_in);
            let maneuver = if turn.abs() < 0.6 {
                Maneuver::Straight
            } else if turn > 0.0 {
                Maneuver::Left
            } else {
                Maneuver::Right
            };
            let (li, lj) = (&legs_v[i], &legs_v[j]);
            let total_in = li.incoming.len();
            let pairs: Vec<(usize, usize)> = match maneuver {
                Maneuver::Left => vec![(0, 0)],
                Maneuver::Right => vec![(total_in - 1, lj.lanes_out - 1)],
                _ => {
                    let start = usize::from(li.pocket);
                    (start..total_in).map(|k| (k, (k - start).min(lj.lanes_out - 1))).collect()
                }
            };
            for (ki, kj) in pairs {
                let from = map.get(li.incoming[ki]).path.clone();
                let to = map.get(lj.outgoing[kj]).path.clone();
                let a = *from.points.last().unwrap();
                let b = to.points[0];
                let c = map.lane(connector(a, h_in, b, angles[j], SPACING), LaneType::TypeSurfaceStreet, speed, true);
                map.connect(li.incoming[ki], c);
                map.connect(c, lj.outgoing[kj]);
                if signal {
                    map.signals.push(SignalLane { lane: c, group: signal_groups[i], stop_point: a });
                }
                // Routes start on the far incoming lane (pockets: from the
                // lane they branch off, via a lane change).
                let mut r = route_from(&map, &[li.incoming[ki], c, lj.outgoing[kj]], i, maneuver);
                r.stop_at = Some(from.length());
                r.signal_lane = signal.then_some(c);
                r.stop_sign = stop_leg(i);
                r.major = !stop_leg(i);
                r.exit_leg = Some(j);
                routes.push(r);
            }
            if let (true, Some(bi), Some(bo)) = (maneuver == Maneuver::Straight, li.bike_in, lj.bike_out) {
                let a = *map.get(bi).path.points.last().unwrap();
                let b = map.get(bo).path.points[0];
                let c = map.lane(connector(a, h_in, b, angles[j], SPACING), LaneType::TypeBikeLane, 15.0, true);
                map.connect(bi, c);
                map.connect(c, bo);
                let mut r = route_from(&map, &[bi, c, bo], i, Maneuver::Straight);
                r.bike = true;
                r.stop_at = Some(map.get(bi).path.length());
                r.signal_lane = None;
                r.stop_sign = stop_leg(i);
                routes.push(r);
            }
        }
    }
    for (i, leg) in legs_v.iter().enumerate() {
        if stop_leg(i) {
            let at = edge_point(leg, w, bike, radius + 1.0, true);
            map.stop_sign(at, leg.incoming.clone());
        }
    }
    // A speed bump on one outgoing leg.
    if rng.random_bool(0.5) {
        let l = &legs_v[rng.random_range(0..legs)];
        let (u, n) = ((l.angle.cos(), l.angle.sin()), (-l.angle.sin(), l.angle.cos()));
        let d = 70.0;
        let off = -(l.lanes_out as f64) * w / 2.0;
        map.speed_bump(rect([d * u.0 + off * n.0, d * u.1 + off * n.1], l.angle, 0.8, l.lanes_out as f64 * w));
    }

    // Walks: along the sidewalk of leg i (right side), over its crosswalk, back out.
    let mut walks = Vec::new();
    for (i, l) in legs_v.iter().enumerate() {
        let (u, n) = ((l.angle.cos(), l.angle.sin()), (-l.angle.sin(), l.angle.cos()));
        let edge_in = (l.incoming.len()) as f64 * w + if bike { 1.8 } else { 0.0 } + 2.0;
        let edge_out = l.lanes_out as f64 * w + if bike { 1.8 } else { 0.0 } + 2.0;
        let at = |along: f64, off: f64| [along * u.0 + off * n.0, along * u.1 + off * n.1];
        let cw = radius - 2.5;
        for flip in [false, true] {
            let (o1, o2) = if flip { (-edge_out, edge_in) } else { (edge_in, -edge_out) };
            let p = Path::new(vec![at(cw + 40.0, o1), at(cw, o1), at(cw, o2), at(cw + 40.0, o2)]);
            let p = Path::new(p.resampled(0.5));
            walks.push(Walk { crossing: (40.0 - 0.5, 40.0 + (o1 - o2).abs() + 0.5), path: p, leg: i });
        }
    }
    let mut parking = Vec::new();
    for l in &legs_v {
        let (u, n) = ((l.angle.cos(), l.angle.sin()), (-l.angle.sin(), l.angle.cos()));
        let off = -(l.lanes_out as f64 * w + if bike { 1.8 } else { 0.0 }) + 1.4;
        for d in [radius + 30.0, radius + 38.0, radius + 60.0] {
            // Parked in the outgoing curb lane's shoulder would block it, so
            // only where there is a bike lane (parking beyond it) or a far spot.
            let p = [d * u.0 + (off - 1.6) * n.0, d * u.1 + (off - 1.6) * n.1];
            parking.push((p, l.angle));
        }
    }
    let signal_cycle = signal.then(|| (rng.random_range(14.0..24.0), rng.random_range(0.0..40.0)));
    let kind = if signal {
        MapKind::Signal4
    } else if all_way {
        MapKind::AllWay4
    } else {
        MapKind::StopT
    };
    Layout { kind, map, routes, walks, parking, signal_cycle, flow: 1.0 }
}

/// A point on the road edge of leg `l` at `radius` from the centre: on its
/// incoming side (`incoming`) or outgoing side.
fn edge_point(l: &Leg, w: f64, bike: bool, radius: f64, incoming: bool) -> P2 {
    let (u, n) = ((l.angle.cos(), l.angle.sin()), (-l.angle.sin(), l.angle.cos()));
    let extra = if bike { 1.8 } else { 0.0 } + 0.3;
    let off = if incoming { l.incoming.len() as f64 * w + extra } else { -(l.lanes_out as f64 * w + extra) };
    [radius * u.0 + off * n.0, radius * u.1 + off * n.1]
}

/// A road of `n_fwd` lanes one way and `n_back` the other, along `centre`.
struct Corridor {
    fwd: Vec<i64>,
    back: Vec<i64>,
}

fn corridor<R: Rng>(rng: &mut R, map: &mut Map, centre: &Path, n_fwd: usize, n_back: usize, w: f64) -> Corridor {
    let speed = [25.0, 30.0, 35.0, 45.0, 55.0][rng.random_range(0..5)];
    let lane_type = if speed >= 55.0 && n_back == 0 { LaneType::TypeFreeway } else { LaneType::TypeSurfaceStreet };
    let mut fwd = Vec::new();
    for k in 0..n_fwd {
        fwd.push(map.lane(Path::new(centre.offset(-(k as f64 + 0.5) * w).resampled(SPACING)), lane_type, speed, false));
    }
    let mut back = Vec::new();
    for k in 0..n_back {
        let p = centre.offset((k as f64 + 0.5) * w).reversed();
        back.push(map.lane(Path::new(p.resampled(SPACING)), lane_type, speed, false));
    }
    for k in 1..n_fwd {
        map.neighbours(fwd[k - 1], fwd[k]);
        let t = RoadLineType::TypeBrokenSingleWhite;
        let id = map.line(t, Path::new(centre.offset(-(k as f64) * w).resampled(SPACING)));
        map.boundary(fwd[k], true, id, t);
    }
    for k in 1..n_back {
        map.neighbours(back[k - 1], back[k]);
        map.line(RoadLineType::TypeBrokenSingleWhite, Path::new(centre.offset(k as f64 * w).resampled(SPACING)));
    }
    if n_back > 0 {
        let t = if rng.random_bool(0.5) {
            RoadLineType::TypeSolidDoubleYellow
        } else {
            RoadLineType::TypeBrokenSingleYellow
        };
        map.line(t, Path::new(centre.resampled(SPACING)));
    }
    map.edge(
        RoadEdgeType::TypeRoadEdgeBoundary,
        Path::new(centre.offset(-(n_fwd as f64) * w - 0.4).resampled(SPACING)),
    );
    let far = if n_back > 0 { n_back as f64 * w + 0.4 } else { 0.6 };
    let t = if n_back > 0 { RoadEdgeType::TypeRoadEdgeBoundary } else { RoadEdgeType::TypeRoadEdgeMedian };
    map.edge(t, Path::new(centre.offset(far).resampled(SPACING)));
    Corridor { fwd, back }
}

fn midblock<R: Rng>(rng: &mut R) -> Layout {
    let mut map = Map::new(rng.random_range(100..400));
    let w = rng.random_range(3.2..3.8);
    let n = rng.random_range(1..=2);
    let length = 300.0;
    let centre = road([-length / 2.0, 0.0], 0.0, length, rng.random_range(-0.3..0.3), SPACING);
    let c = corridor(rng, &mut map, &centre, n, n, w);
    let mut routes = Vec::new();
    for (k, &l) in c.fwd.iter().enumerate() {
        routes.push(route_from(&map, &[l], 0, Maneuver::Straight));
        let _ = k;
    }
    for &l in &c.back {
        routes.push(route_from(&map, &[l], 1, Maneuver::Straight));
    }
    // The crosswalk at the middle, across the road.
    let s_mid = centre.length() / 2.0 + rng.random_range(-20.0..20.0);
    let p = centre.at(s_mid);
    let h = centre.heading(s_mid);
    let half = n as f64 * w + 0.5;
    map.crosswalk(rect(p, h, 3.5, 2.0 * half + 1.0));
    if rng.random_bool(0.6) {
        let sb = centre.at(s_mid - 35.0);
        map.speed_bump(rect(sb, h, 0.8, 2.0 * half));
    }
    let (nx, ny) = (-h.sin(), h.cos());
    let along = |d: f64, off: f64| {
        let q = centre.at(s_mid + d);
        let hh = centre.heading(s_mid + d);
        [q[0] - off * hh.sin(), q[1] + off * hh.cos()]
    };
    let side = half + 2.0;
    let mut walks = Vec::new();
    for flip in [1.0, -1.0] {
        for dir in [1.0, -1.0] {
            let a = along(dir * 40.0, flip * side);
            let b = [p[0] + flip * side * nx, p[1] + flip * side * ny];
            let c2 = [p[0] - flip * side * nx, p[1] - flip * side * ny];
            let d = along(-dir * 40.0, -flip * side);
            let path = Path::new(Path::new(vec![a, b, c2, d]).resampled(0.5));
            let s0 = super::geometry::dist(a, b);
            walks.push(Walk { crossing: (s0 - 0.5, s0 + 2.0 * side + 0.5), path, leg: 0 });
        }
    }
    let parking = (0..4).map(|k| (along(-60.0 + 40.0 * k as f64, -(half + 1.2)), h)).collect();
    Layout { kind: MapKind::Midblock, map, routes, walks, parking, signal_cycle: None, flow: 1.0 }
}

fn merge<R: Rng>(rng: &mut R) -> Layout {
    let mut map = Map::new(rng.random_range(100..400));
    let w = rng.random_range(3.4..3.8);
    let n = rng.random_range(1..=2);
    let bend = rng.random_range(-0.2..0.2);
    let before = road([-150.0, 0.0], 0.0, 150.0, bend / 2.0, SPACING);
    let after = road(*before.points.last().unwrap(), before.heading(before.length()), 160.0, bend / 2.0, SPACING);
    let main = before.join(&after);
    let n_back = if rng.random_bool(0.5) { 0 } else { 1 };
    let c = corridor(rng, &mut map, &main, n, n_back, w);
    // Split the rightmost forward lane at the merge point: the ramp joins it.
    let right = c.fwd[n - 1];
    let right_path = map.get(right).path.clone();
    let merge_s = before.length();
    let (head, tail) = split(&right_path, merge_s);
    let head_id = map.lane(head, LaneType::TypeSurfaceStreet, map.get(right).speed_limit_mph, false);
    let tail_id = map.lane(tail, LaneType::TypeSurfaceStreet, map.get(right).speed_limit_mph, false);
    map.lanes.retain(|l| l.id != right);
    for l in map.lanes.iter_mut() {
        l.left.retain(|&x| x != right);
        l.right.retain(|&x| x != right);
    }
    map.connect(head_id, tail_id);
    let merge_point = map.get(tail_id).path.points[0];
    let h_merge = map.get(tail_id).path.heading(0.0);
    // The ramp: 140 m coming in at an angle from the right.
    let angle = rng.random_range(0.2..0.45);
    let ramp_h = h_merge + angle;
    let ramp_end = [
        merge_point[0] - 45.0 * h_merge.cos() + 4.0 * w * h_merge.sin(),
        merge_point[1] - 45.0 * h_merge.sin() - 4.0 * w * h_merge.cos(),
    ];
    let ramp_start = [ramp_end[0] - 110.0 * ramp_h.cos(), ramp_end[1] - 110.0 * ramp_h.sin()];
    let ramp = map.lane(line(ramp_start, ramp_end, SPACING), LaneType::TypeSurfaceStreet, 35.0, false);
    let taper =
        map.lane(connector(ramp_end, ramp_h, merge_point, h_merge, SPACING), LaneType::TypeSurfaceStreet, 35.0, true);
    map.connect(ramp, taper);
    map.connect(taper, tail_id);
    let ramp_path = map.route(&[ramp, taper]);
    map.edge(RoadEdgeType::TypeRoadEdgeBoundary, Path::new(ramp_path.offset(-2.2).resampled(SPACING)));
    map.edge(RoadEdgeType::TypeRoadEdgeBoundary, Path::new(ramp_path.offset(2.2).resampled(SPACING)));
    let mut routes = vec![route_from(&map, &[ramp, taper, tail_id], 1, Maneuver::Merge)];
    let mut main_route = route_from(&map, &[head_id, tail_id], 0, Maneuver::Straight);
    main_route.major = true;
    routes.push(main_route);
    for &l in &c.fwd[..n - 1] {
        let mut r = route_from(&map, &[l], 0, Maneuver::Straight);
        r.major = true;
        routes.push(r);
    }
    for &l in &c.back {
        routes.push(route_from(&map, &[l], 2, Maneuver::Straight));
    }
    Layout { kind: MapKind::Merge, map, routes, walks: vec![], parking: vec![], signal_cycle: None, flow: 1.0 }
}

fn split(p: &Path, s: f64) -> (Path, Path) {
    let k = p.s.iter().position(|&v| v >= s).unwrap_or(p.points.len() - 1);
    (Path::new(p.points[..=k].to_vec()), Path::new(p.points[k..].to_vec()))
}

fn multilane<R: Rng>(rng: &mut R) -> Layout {
    let mut map = Map::new(rng.random_range(100..400));
    let w = rng.random_range(3.3..3.8);
    let n = rng.random_range(2..=3);
    let centre = road([-160.0, 0.0], 0.0, 320.0, rng.random_range(-0.4..0.4), SPACING);
    let n_back = rng.random_range(0..=2);
    let c = corridor(rng, &mut map, &centre, n, n_back, w);
    let mut routes = Vec::new();
    for &l in &c.fwd {
        routes.push(route_from(&map, &[l], 0, Maneuver::Straight));
    }
    for &l in &c.back {
        routes.push(route_from(&map, &[l], 1, Maneuver::Straight));
    }
    // Lane changes between neighbouring forward lanes.
    for k in 0..n {
        for j in [k.wrapping_sub(1), k + 1] {
            if j >= n {
                continue;
            }
            let (a, b) = (map.get(c.fwd[k]).path.clone(), map.get(c.fwd[j]).path.clone());
            let s0 = rng.random_range(90.0..140.0);
            let len = rng.random_range(30.0..50.0);
            let pa = a.at(s0);
            let pb = b.at(s0 + len);
            let mut pts: Vec<P2> = a.points.iter().zip(&a.s).filter(|(_, s)| **s <= s0).map(|(p, _)| *p).collect();
            let blend = connector(pa, a.heading(s0), pb, b.heading(s0 + len), SPACING);
            pts.extend_from_slice(&blend.points[1..]);
            let tail: Vec<P2> =
                b.points.iter().zip(&b.s).filter(|(_, s)| **s > s0 + len + 0.25).map(|(p, _)| *p).collect();
            pts.extend(tail);
            let path = Path::new(pts);
            let lc_end = s0 + blend.length();
            let pieces = vec![(c.fwd[k], 0.0, s0, 0.0), (c.fwd[j], lc_end, path.length(), s0 + len)];
            routes.push(Route {
                pieces,
                path,
                approach: 0,
                maneuver: Maneuver::Merge,
                stop_at: None,
                signal_lane: None,
                stop_sign: false,
                bike: false,
                major: false,
                exit_leg: None,
            });
        }
    }
    Layout { kind: MapKind::Multilane, map, routes, walks: vec![], parking: vec![], signal_cycle: None, flow: 1.0 }
}

pub fn build<R: Rng>(rng: &mut R, kind: MapKind) -> Layout {
    let mut layout = match kind {
        MapKind::Signal4 => junction(rng, 4, true),
        MapKind::AllWay4 => junction(rng, 4, false),
        MapKind::StopT => junction(rng, 3, false),
        MapKind::Merge => merge(rng),
        MapKind::Midblock => midblock(rng),
        MapKind::Multilane => multilane(rng),
    };
    dress(rng, &mut layout.map);
    layout.flow = if rng.random_bool(0.45) { rng.random_range(0.45..0.85) } else { rng.random_range(0.85..1.15) };
    layout
}

/// Makes a template's map look more like a real road network around it:
/// the back of the sidewalk beyond every road edge, driveways, and side
/// streets (no agent drives on them) leaving the roads at random angles.
fn dress<R: Rng>(rng: &mut R, map: &mut Map) {
    let lane_pts: Vec<P2> = map.lanes.iter().flat_map(|l| l.path.points.iter().step_by(4).copied()).collect();
    let near_lane = |q: P2, r: f64| {
        lane_pts.iter().any(|p| (p[0] - q[0]).abs() < r && (p[1] - q[1]).abs() < r && super::geometry::dist(*p, q) < r)
    };
    // Which side of an edge is away from the lanes (+1 left, -1 right).
    let outward = |p: &Path, s: f64| -> Option<f64> {
        let (q, h) = (p.at(s), p.heading(s));
        [1.0, -1.0].into_iter().find(|side| !near_lane([q[0] - side * 1.5 * h.sin(), q[1] + side * 1.5 * h.cos()], 2.5))
    };
    let edges: Vec<Path> = map.edges.iter().map(|e| e.2.clone()).filter(|p| p.length() > 30.0).collect();
    for e in &edges {
        if let Some(side) = outward(e, e.length() / 2.0) {
            let back = rng.random_range(3.0..5.5);
            map.edge(RoadEdgeType::TypeRoadEdgeBoundary, Path::new(e.offset(side * back).resampled(SPACING)));
        }
    }
    let long: Vec<&Path> = edges.iter().filter(|p| p.length() > 70.0).collect();
    if long.is_empty() {
        return;
    }
    for _ in 0..rng.random_range(2..=5) {
        let e = long[rng.random_range(0..long.len())];
        let s = rng.random_range(20.0..e.length() - 20.0);
        let Some(side) = outward(e, s) else { continue };
        let (p, h) = (e.at(s), e.heading(s));
        let heading = h + side * FRAC_PI_2 + rng.random_range(-0.35..0.35);
        let start = [p[0] + 0.5 * heading.cos(), p[1] + 0.5 * heading.sin()];
        let w = rng.random_range(3.0..3.6);
        let centre = road(start, heading, rng.random_range(80.0..180.0), rng.random_range(-0.5..0.5), SPACING);
        let speed = 25.0;
        let out =
            map.lane(Path::new(centre.offset(-w / 2.0).resampled(SPACING)), LaneType::TypeSurfaceStreet, speed, false);
        let inn = map.lane(
            Path::new(centre.offset(w / 2.0).reversed().resampled(SPACING)),
            LaneType::TypeSurfaceStreet,
            speed,
            false,
        );
        let _ = (out, inn);
        if rng.random_bool(0.6) {
            map.line(RoadLineType::TypeSolidDoubleYellow, Path::new(centre.resampled(SPACING)));
        }
        for off in [w + 0.3, -(w + 0.3)] {
            map.edge(RoadEdgeType::TypeRoadEdgeBoundary, Path::new(centre.offset(off).resampled(SPACING)));
        }
        if rng.random_bool(0.6) {
            let back = w + rng.random_range(3.0..5.0);
            for off in [back, -back] {
                map.edge(RoadEdgeType::TypeRoadEdgeBoundary, Path::new(centre.offset(off).resampled(SPACING)));
            }
        }
    }
    for _ in 0..rng.random_range(0..=5) {
        let e = long[rng.random_range(0..long.len())];
        let s = rng.random_range(5.0..e.length() - 5.0);
        let Some(side) = outward(e, s) else { continue };
        let (p, h) = (e.at(s), e.heading(s));
        let depth = rng.random_range(4.0..7.0);
        let c = [p[0] - side * depth / 2.0 * h.sin(), p[1] + side * depth / 2.0 * h.cos()];
        map.driveway(rect(c, h, rng.random_range(3.5..7.0), depth));
    }
}

//! Deterministic synthetic WOMD scenarios for tests, benchmarks and demos.
//!
//! A grid of signalised four-way intersections (lanes with connectors, road
//! lines, road edges, crosswalks, a stop sign, a speed bump, a driveway, a
//! bike lane) with vehicles, pedestrians and cyclists on straight paths, in a
//! rotated and translated world frame, written as a real `Scenario` proto. It
//! is not the traffic simulator (agents do not interact); it exists so the
//! project's own tests and benchmarks have WOMD-shaped data of a chosen size
//! without depending on files outside the repository.

use std::f64::consts::{FRAC_PI_2, PI};

use crate::proto::waymo::{
    self, Crosswalk, Driveway, DynamicMapState, LaneCenter, MapFeature, MapPoint, ObjectState, RequiredPrediction,
    RoadEdge, RoadLine, Scenario, SpeedBump, StopSign, Track, TrafficSignalLaneState, map_feature::FeatureData,
};

/// What to generate.
#[derive(Clone, Copy, Debug)]
pub struct FixtureSpec {
    pub seed: u64,
    /// The grid is `grid x grid` intersections, 120 m apart.
    pub grid: usize,
    /// Agents besides the interacting pair.
    pub background_agents: usize,
}

impl FixtureSpec {
    /// One intersection and a few agents: the shipped demo fixture.
    pub fn small(seed: u64) -> Self {
        Self { seed, grid: 1, background_agents: 8 }
    }

    /// About 300 map features, 20k map points and 80 agents, like a real
    /// WOMD scene (used by the raster benchmark).
    pub fn womd_sized(seed: u64) -> Self {
        Self { seed, grid: 3, background_agents: 78 }
    }
}

/// splitmix64: a few lines, bit-stable forever, so the committed fixture
/// file stays byte-identical whatever version of a RNG crate is around.
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }

    /// Uniform in [lo, hi).
    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * ((self.next_u64() >> 11) as f64 / (1u64 << 53) as f64)
    }

    fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
}

const SPACING: f64 = 120.0;
const LANE_W: f64 = 3.6;
/// Distance from an intersection's centre to where its legs' lanes end.
const BOX: f64 = 10.0;
const STEPS: usize = 91;
const CURRENT: usize = 10;

struct Builder {
    features: Vec<MapFeature>,
    next_id: i64,
    /// (cos, sin, tx, ty) of the local -> world transform.
    world: (f64, f64, f64, f64),
}

impl Builder {
    fn point(&self, x: f64, y: f64) -> MapPoint {
        let (c, s, tx, ty) = self.world;
        MapPoint { x: Some(tx + c * x - s * y), y: Some(ty + s * x + c * y), z: Some(0.01 * x) }
    }

    fn id(&mut self) -> i64 {
        self.next_id += 1;
        self.next_id
    }

    fn add(&mut self, data: FeatureData) -> i64 {
        let id = self.id();
        self.features.push(MapFeature { id: Some(id), feature_data: Some(data) });
        id
    }

    /// Points every 0.5 m from a to b.
    fn line(&self, a: (f64, f64), b: (f64, f64)) -> Vec<MapPoint> {
        let n = (((b.0 - a.0).hypot(b.1 - a.1) / 0.5).ceil() as usize).max(1);
        (0..=n).map(|i| i as f64 / n as f64).map(|t| self.point(a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1))).collect()
    }

    /// A quadratic Bézier from a to b through control c, every ~0.5 m.
    fn curve(&self, a: (f64, f64), c: (f64, f64), b: (f64, f64)) -> Vec<MapPoint> {
        let len = (c.0 - a.0).hypot(c.1 - a.1) + (b.0 - c.0).hypot(b.1 - c.1);
        let n = ((len / 0.5).ceil() as usize).max(2);
        (0..=n)
            .map(|i| i as f64 / n as f64)
            .map(|t| {
                let u = 1.0 - t;
                self.point(u * u * a.0 + 2.0 * u * t * c.0 + t * t * b.0, u * u * a.1 + 2.0 * u * t * c.1 + t * t * b.1)
            })
            .collect()
    }

    fn polygon(&self, corners: &[(f64, f64)]) -> Vec<MapPoint> {
        corners.iter().map(|&(x, y)| self.point(x, y)).collect()
    }

    fn lane(&mut self, polyline: Vec<MapPoint>, lane_type: waymo::lane_center::LaneType, interpolating: bool) -> i64 {
        self.add(FeatureData::Lane(LaneCenter {
            speed_limit_mph: Some(if lane_type == waymo::lane_center::LaneType::TypeBikeLane { 15.0 } else { 30.0 }),
            r#type: Some(lane_type as i32),
            interpolating: Some(interpolating),
            polyline,
            ..Default::default()
        }))
    }

    fn road_line(&mut self, polyline: Vec<MapPoint>, t: waymo::road_line::RoadLineType) -> i64 {
        self.add(FeatureData::RoadLine(RoadLine { r#type: Some(t as i32), polyline }))
    }

    fn road_edge(&mut self, polyline: Vec<MapPoint>) -> i64 {
        self.add(FeatureData::RoadEdge(RoadEdge {
            r#type: Some(waymo::road_edge::RoadEdgeType::TypeRoadEdgeBoundary as i32),
            polyline,
        }))
    }
}

/// A straight path in the local frame: start, unit direction, speed.
#[derive(Clone, Copy)]
struct Path {
    start: (f64, f64),
    dir: f64,
    speed: f64,
}

/// Generates one scenario.
pub fn scenario(spec: &FixtureSpec) -> Scenario {
    let mut rng = Rng(spec.seed);
    let rot = rng.range(-PI, PI);
    let world = (rot.cos(), rot.sin(), rng.range(-8000.0, 8000.0), rng.range(-8000.0, 8000.0));
    let mut b = Builder { features: Vec::new(), next_id: 100, world };
    let n = spec.grid.max(1);
    let extent = (n - 1) as f64 * SPACING;
    use waymo::lane_center::LaneType as LT;
    use waymo::road_line::RoadLineType as RL;

    // Roads along x (horizontal) and y (vertical), each from -60 m before the
    // first intersection to 60 m after the last, split at intersections.
    let mut signal_lanes = Vec::new();
    for axis in 0..2 {
        for k in 0..n {
            let across = k as f64 * SPACING;
            let mut stops: Vec<f64> = (0..n).map(|i| i as f64 * SPACING).collect();
            stops.insert(0, -SPACING / 2.0 - BOX);
            stops.push(extent + SPACING / 2.0 + BOX);
            for w in stops.windows(2) {
                let (from, to) = (w[0] + BOX, w[1] - BOX);
                // Local road frame: along = x (axis 0) or y (axis 1).
                let at = |along: f64, off: f64| {
                    if axis == 0 { (along, across + off) } else { (across - off, along) }
                };
                let fwd = b.line(at(from, -LANE_W / 2.0), at(to, -LANE_W / 2.0));
                let back = b.line(at(to, LANE_W / 2.0), at(from, LANE_W / 2.0));
                b.lane(fwd, LT::TypeSurfaceStreet, false);
                b.lane(back, LT::TypeSurfaceStreet, false);
                b.road_line(b.line(at(from, 0.0), at(to, 0.0)), RL::TypeSolidDoubleYellow);
                let edge = LANE_W + if axis == 0 && k == 0 { 1.8 } else { 0.6 };
                if axis == 0 && k == 0 {
                    b.lane(b.line(at(from, -LANE_W - 0.9), at(to, -LANE_W - 0.9)), LT::TypeBikeLane, false);
                    b.road_line(b.line(at(from, -LANE_W), at(to, -LANE_W)), RL::TypeSolidSingleWhite);
                }
                b.road_edge(b.line(at(from, -edge), at(to, -edge)));
                b.road_edge(b.line(at(from, edge), at(to, edge)));
            }
        }
    }
    // Per intersection: crosswalks on the four legs and connector lanes.
    for gx in 0..n {
        for gy in 0..n {
            let (cx, cy) = (gx as f64 * SPACING, gy as f64 * SPACING);
            for leg in 0..4 {
                let a = leg as f64 * FRAC_PI_2;
                let (c, s) = (a.cos(), a.sin());
                let rect = [
                    (BOX - 3.5, -LANE_W - 1.0),
                    (BOX - 0.5, -LANE_W - 1.0),
                    (BOX - 0.5, LANE_W + 1.0),
                    (BOX - 3.5, LANE_W + 1.0),
                ];
                let corners: Vec<_> = rect.iter().map(|&(u, v)| (cx + c * u - s * v, cy + s * u + c * v)).collect();
                b.add(FeatureData::Crosswalk(Crosswalk { polygon: b.polygon(&corners) }));
                // Arriving on this leg: the lane at -LANE_W/2 heading inwards.
                let entry = (cx + c * BOX + s * LANE_W / 2.0, cy + s * BOX - c * LANE_W / 2.0);
                for turn in 0..3 {
                    // 0 straight, 1 left, 2 right (exit legs relative to entry).
                    let exit_leg = match turn {
                        0 => a + PI,
                        1 => a - FRAC_PI_2,
                        _ => a + FRAC_PI_2,
                    };
                    let (ec, es) = (exit_leg.cos(), exit_leg.sin());
                    let exit = (cx + ec * BOX - es * LANE_W / 2.0, cy + es * BOX + ec * LANE_W / 2.0);
                    let poly = if turn == 0 {
                        b.line(entry, exit)
                    } else {
                        b.curve(
                            entry,
                            (
                                cx + (entry.0 - cx + exit.0 - cx) * 0.5 * (1.0 - 0.2 * turn as f64),
                                cy + (entry.1 - cy + exit.1 - cy) * 0.5 * (1.0 - 0.2 * turn as f64),
                            ),
                            exit,
                        )
                    };
                    let id = b.lane(poly, LT::TypeSurfaceStreet, true);
                    if gx == 0 && gy == 0 {
                        signal_lanes.push((id, leg % 2, turn, entry));
                    }
                }
            }
        }
    }
    // A stop sign, speed bump and driveway near the first intersection.
    let stop_at = b.point(BOX + 1.0, -LANE_W - 1.5);
    let stop_lane = signal_lanes.first().map(|l| l.0).unwrap_or(0);
    b.add(FeatureData::StopSign(StopSign { lane: vec![stop_lane], position: Some(stop_at) }));
    b.add(FeatureData::SpeedBump(SpeedBump {
        polygon: b.polygon(&[(-40.0, -LANE_W), (-39.0, -LANE_W), (-39.0, LANE_W), (-40.0, LANE_W)]),
    }));
    b.add(FeatureData::Driveway(Driveway {
        polygon: b.polygon(&[(30.0, LANE_W + 0.6), (36.0, LANE_W + 0.6), (36.0, LANE_W + 12.0), (30.0, LANE_W + 12.0)]),
    }));

    // Signals at the first intersection: legs 0/2 go then caution then stop,
    // legs 1/3 stop; left turns unknown.
    let dynamic_map_states = (0..STEPS)
        .map(|t| DynamicMapState {
            lane_states: signal_lanes
                .iter()
                .map(|&(lane, parity, turn, entry)| {
                    let state = match (parity, turn, t) {
                        (_, 1, _) => waymo::traffic_signal_lane_state::State::LaneStateUnknown,
                        (0, _, t) if t < 50 => waymo::traffic_signal_lane_state::State::LaneStateGo,
                        (0, _, t) if t < 80 => waymo::traffic_signal_lane_state::State::LaneStateCaution,
                        _ => waymo::traffic_signal_lane_state::State::LaneStateStop,
                    };
                    TrafficSignalLaneState {
                        lane: Some(lane),
                        state: Some(state as i32),
                        stop_point: Some(b.point(entry.0, entry.1)),
                    }
                })
                .collect(),
        })
        .collect();

    // The pair: an eastbound and a northbound vehicle approaching (0, 0).
    let mut paths = vec![
        (
            waymo::track::ObjectType::TypeVehicle,
            Path { start: (-45.0, -LANE_W / 2.0), dir: 0.0, speed: 9.0 },
            (4.6, 1.9),
        ),
        (
            waymo::track::ObjectType::TypeVehicle,
            Path { start: (LANE_W / 2.0, -40.0), dir: FRAC_PI_2, speed: 8.0 },
            (4.8, 2.0),
        ),
    ];
    for i in 0..spec.background_agents {
        let kind = match i % 10 {
            0..=5 => waymo::track::ObjectType::TypeVehicle,
            6..=8 => waymo::track::ObjectType::TypePedestrian,
            _ => waymo::track::ObjectType::TypeCyclist,
        };
        let road = rng.below(n);
        let axis = rng.below(2);
        let along = rng.range(-SPACING / 2.0, extent + SPACING / 2.0);
        let forward = rng.below(2) == 0;
        let (off, speed, size) = match kind {
            waymo::track::ObjectType::TypeVehicle if i % 7 == 3 => (LANE_W + 0.3, 0.0, (4.5, 1.9)), // parked
            waymo::track::ObjectType::TypeVehicle => {
                (LANE_W / 2.0, rng.range(4.0, 14.0), (rng.range(4.0, 5.5), rng.range(1.8, 2.1)))
            }
            waymo::track::ObjectType::TypePedestrian => (LANE_W + 2.5, rng.range(0.0, 1.6), (0.8, 0.8)),
            _ => (LANE_W + 0.9, rng.range(3.0, 6.0), (1.8, 0.7)),
        };
        let side = if forward { -off } else { off };
        let across = road as f64 * SPACING;
        let (start, dir) = if axis == 0 {
            ((along, across + side), if forward { 0.0 } else { PI })
        } else {
            ((across - side, along), if forward { FRAC_PI_2 } else { -FRAC_PI_2 })
        };
        paths.push((kind, Path { start, dir, speed }, size));
    }

    let mut tracks = Vec::with_capacity(paths.len());
    let mut used_ids = std::collections::HashSet::new();
    for (i, (kind, p, size)) in paths.iter().enumerate() {
        let mut id = 1 + rng.below(5000) as i32;
        while !used_ids.insert(id) {
            id += 1;
        }
        // Some background agents appear late or leave early.
        let (first, last) = match (i >= 2, i % 5) {
            (true, 1) => (rng.below(8), STEPS - 1),
            (true, 2) => (0, CURRENT + 20 + rng.below(50)),
            _ => (0, STEPS - 1),
        };
        let states = (0..STEPS)
            .map(|t| {
                if t < first || t > last {
                    return ObjectState { center_z: Some(-1e-3), valid: Some(false), ..Default::default() };
                }
                let dt = (t as f64 - CURRENT as f64) * 0.1;
                let (c, s) = (p.dir.cos(), p.dir.sin());
                let wp = b.point(p.start.0 + c * p.speed * dt, p.start.1 + s * p.speed * dt);
                let (wc, ws) = (world.0, world.1);
                let heading = p.dir + rot;
                let heading = (heading + PI).rem_euclid(2.0 * PI) - PI;
                ObjectState {
                    center_x: wp.x,
                    center_y: wp.y,
                    center_z: wp.z,
                    length: Some(size.0 as f32),
                    width: Some(size.1 as f32),
                    height: Some(1.6),
                    heading: Some(heading as f32),
                    velocity_x: Some(((wc * c - ws * s) * p.speed) as f32),
                    velocity_y: Some(((ws * c + wc * s) * p.speed) as f32),
                    valid: Some(true),
                }
            })
            .collect();
        tracks.push(Track { id: Some(id), object_type: Some(*kind as i32), states });
    }

    Scenario {
        scenario_id: Some(format!("{:016x}", spec.seed.wrapping_mul(0x2545_f491_4f6c_dd1d))),
        timestamps_seconds: (0..STEPS).map(|t| t as f64 / 10.0).collect(),
        current_time_index: Some(CURRENT as i32),
        objects_of_interest: vec![tracks[0].id.unwrap(), tracks[1].id.unwrap()],
        tracks_to_predict: vec![
            RequiredPrediction {
                track_index: Some(0),
                difficulty: Some(waymo::required_prediction::DifficultyLevel::Level1 as i32),
            },
            RequiredPrediction {
                track_index: Some(1),
                difficulty: Some(waymo::required_prediction::DifficultyLevel::Level1 as i32),
            },
        ],
        sdc_track_index: Some(1),
        tracks,
        dynamic_map_states,
        map_features: b.features,
    }
}

/// The shipped models' files (the server embeds the same ones), for tests
/// and fuzz checks that need a real model's contract.
pub const SHIPPED_AIR: &[u8] = include_bytes!(concat!(env!("CARGO_MANIFEST_DIR"), "/../../models/air.onnx"));
pub const SHIPPED_AIR2: &[u8] = include_bytes!(concat!(env!("CARGO_MANIFEST_DIR"), "/../../models/air2.onnx"));

/// A file or folder of the project machines' read-only data (`../shared`
/// beside the clone), or `None` after saying why when this clone has none.
/// Under `CI` (set, and not `0` or `false`) a missing path fails the test
/// instead: CI runs beside ../shared, and the tests that compare us with the
/// official Waymo tooling live behind it, so they must never pass by
/// skipping there. Every test that reads ../shared goes through here.
pub fn shared_data(relative: &str) -> Option<std::path::PathBuf> {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared").join(relative);
    if path.exists() {
        return Some(path);
    }
    assert!(!under_ci(), "CI is set but {} is missing: CI must run beside ../shared", path.display());
    eprintln!("skipping: {} not found (it exists only on the project's machines)", path.display());
    None
}

/// Whether this test runs under CI (`CI` set, and not empty, `0` or
/// `false`), where a missing tool or data file is a failure, not a skip.
pub fn under_ci() -> bool {
    std::env::var("CI").is_ok_and(|v| !v.is_empty() && v != "0" && !v.eq_ignore_ascii_case("false"))
}

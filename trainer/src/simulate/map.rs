//! The simulated map: lanes with their connectivity, painted lines, edges,
//! crosswalks, stop signs, speed bumps and signal-controlled lanes, built by
//! the templates in local coordinates and written as WOMD `MapFeature`s.

use air2_core::proto::waymo::{
    self, BoundarySegment, Crosswalk, Driveway, LaneCenter, LaneNeighbor, MapFeature, MapPoint, RoadEdge, RoadLine,
    SpeedBump, StopSign, map_feature::FeatureData,
};

use super::geometry::{P2, Path};

/// WOMD-like point spacing (metres).
pub const SPACING: f64 = 0.5;

pub use waymo::lane_center::LaneType;
pub use waymo::road_edge::RoadEdgeType;
pub use waymo::road_line::RoadLineType;

#[derive(Clone, Debug)]
pub struct Lane {
    pub id: i64,
    pub path: Path,
    pub lane_type: LaneType,
    pub speed_limit_mph: f64,
    pub interpolating: bool,
    pub entry: Vec<i64>,
    pub exit: Vec<i64>,
    pub left: Vec<i64>,
    pub right: Vec<i64>,
    /// Road line or edge ids bordering the lane on each side.
    pub left_boundary: Option<(i64, RoadLineType)>,
    pub right_boundary: Option<(i64, RoadLineType)>,
}

/// A lane whose traffic light is given in `dynamic_map_states`.
#[derive(Clone, Debug)]
pub struct SignalLane {
    pub lane: i64,
    /// Which phase group the lane belongs to (0 or 1).
    pub group: usize,
    pub stop_point: P2,
}

#[derive(Clone, Debug, Default)]
pub struct Map {
    next_id: i64,
    pub lanes: Vec<Lane>,
    pub lines: Vec<(i64, RoadLineType, Path)>,
    pub edges: Vec<(i64, RoadEdgeType, Path)>,
    pub crosswalks: Vec<(i64, [P2; 4])>,
    pub speed_bumps: Vec<(i64, [P2; 4])>,
    pub driveways: Vec<(i64, [P2; 4])>,
    pub stop_signs: Vec<(i64, P2, Vec<i64>)>,
    pub signals: Vec<SignalLane>,
}

impl Map {
    pub fn new(first_id: i64) -> Self {
        Self { next_id: first_id, ..Default::default() }
    }

    fn id(&mut self) -> i64 {
        self.next_id += 1;
        self.next_id
    }

    pub fn lane(&mut self, path: Path, lane_type: LaneType, speed_limit_mph: f64, interpolating: bool) -> i64 {
        let id = self.id();
        self.lanes.push(Lane {
            id,
            path,
            lane_type,
            speed_limit_mph,
            interpolating,
            entry: vec![],
            exit: vec![],
            left: vec![],
            right: vec![],
            left_boundary: None,
            right_boundary: None,
        });
        id
    }

    pub fn get(&self, id: i64) -> &Lane {
        self.lanes.iter().find(|l| l.id == id).expect("lane id from this map")
    }

    fn get_mut(&mut self, id: i64) -> &mut Lane {
        self.lanes.iter_mut().find(|l| l.id == id).expect("lane id from this map")
    }

    /// Records that `to` follows `from`.
    pub fn connect(&mut self, from: i64, to: i64) {
        self.get_mut(from).exit.push(to);
        self.get_mut(to).entry.push(from);
    }

    /// Records that `right` runs alongside `left`, on its right.
    pub fn neighbours(&mut self, left: i64, right: i64) {
        self.get_mut(left).right.push(right);
        self.get_mut(right).left.push(left);
    }

    pub fn line(&mut self, t: RoadLineType, path: Path) -> i64 {
        let id = self.id();
        self.lines.push((id, t, path));
        id
    }

    pub fn boundary(&mut self, lane: i64, left: bool, line: i64, t: RoadLineType) {
        let l = self.get_mut(lane);
        if left {
            l.left_boundary = Some((line, t));
        } else {
            l.right_boundary = Some((line, t));
        }
    }

    pub fn edge(&mut self, t: RoadEdgeType, path: Path) -> i64 {
        let id = self.id();
        self.edges.push((id, t, path));
        id
    }

    pub fn crosswalk(&mut self, corners: [P2; 4]) -> i64 {
        let id = self.id();
        self.crosswalks.push((id, corners));
        id
    }

    pub fn speed_bump(&mut self, corners: [P2; 4]) -> i64 {
        let id = self.id();
        self.speed_bumps.push((id, corners));
        id
    }

    pub fn driveway(&mut self, corners: [P2; 4]) -> i64 {
        let id = self.id();
        self.driveways.push((id, corners));
        id
    }

    pub fn stop_sign(&mut self, at: P2, lanes: Vec<i64>) -> i64 {
        let id = self.id();
        self.stop_signs.push((id, at, lanes));
        id
    }

    /// The path along a sequence of connected lanes.
    pub fn route(&self, lanes: &[i64]) -> Path {
        let mut p = self.get(lanes[0]).path.clone();
        for &l in &lanes[1..] {
            p = p.join(&self.get(l).path);
        }
        p
    }

    /// WOMD map features, ids increasing, through `to_world`.
    pub fn features(&self, to_world: &dyn Fn(P2) -> MapPoint) -> Vec<MapFeature> {
        let pts = |p: &Path| p.points.iter().map(|&q| to_world(q)).collect::<Vec<_>>();
        let mut out: Vec<MapFeature> = Vec::new();
        for l in &self.lanes {
            let n = l.path.points.len() as i32;
            let seg = |b: &Option<(i64, RoadLineType)>| {
                b.iter()
                    .map(|&(id, t)| BoundarySegment {
                        lane_start_index: Some(0),
                        lane_end_index: Some(n - 1),
                        boundary_feature_id: Some(id),
                        boundary_type: Some(t as i32),
                    })
                    .collect::<Vec<_>>()
            };
            let neighbour = |id: &i64| {
                let other = self.get(*id).path.points.len() as i32;
                LaneNeighbor {
                    feature_id: Some(*id),
                    self_start_index: Some(0),
                    self_end_index: Some(n - 1),
                    neighbor_start_index: Some(0),
                    neighbor_end_index: Some(other - 1),
                    boundaries: vec![],
                }
            };
            out.push(MapFeature {
                id: Some(l.id),
                feature_data: Some(FeatureData::Lane(LaneCenter {
                    speed_limit_mph: Some(l.speed_limit_mph),
                    r#type: Some(l.lane_type as i32),
                    interpolating: Some(l.interpolating),
                    polyline: pts(&l.path),
                    entry_lanes: l.entry.clone(),
                    exit_lanes: l.exit.clone(),
                    left_boundaries: seg(&l.left_boundary),
                    right_boundaries: seg(&l.right_boundary),
                    left_neighbors: l.left.iter().map(neighbour).collect(),
                    right_neighbors: l.right.iter().map(neighbour).collect(),
                })),
            });
        }
        for (id, t, p) in &self.lines {
            out.push(MapFeature {
                id: Some(*id),
                feature_data: Some(FeatureData::RoadLine(RoadLine { r#type: Some(*t as i32), polyline: pts(p) })),
            });
        }
        for (id, t, p) in &self.edges {
            out.push(MapFeature {
                id: Some(*id),
                feature_data: Some(FeatureData::RoadEdge(RoadEdge { r#type: Some(*t as i32), polyline: pts(p) })),
            });
        }
        for (id, at, lanes) in &self.stop_signs {
            out.push(MapFeature {
                id: Some(*id),
                feature_data: Some(FeatureData::StopSign(StopSign {
                    lane: lanes.clone(),
                    position: Some(to_world(*at)),
                })),
            });
        }
        for (id, c) in &self.crosswalks {
            out.push(MapFeature {
                id: Some(*id),
                feature_data: Some(FeatureData::Crosswalk(Crosswalk {
                    polygon: c.iter().map(|&p| to_world(p)).collect(),
                })),
            });
        }
        for (id, c) in &self.speed_bumps {
            out.push(MapFeature {
                id: Some(*id),
                feature_data: Some(FeatureData::SpeedBump(SpeedBump {
                    polygon: c.iter().map(|&p| to_world(p)).collect(),
                })),
            });
        }
        for (id, c) in &self.driveways {
            out.push(MapFeature {
                id: Some(*id),
                feature_data: Some(FeatureData::Driveway(Driveway {
                    polygon: c.iter().map(|&p| to_world(p)).collect(),
                })),
            });
        }
        out.sort_by_key(|f| f.id);
        out
    }
}

/// The corners of a rectangle centred at `c`, `along` long in direction `h`
/// and `across` wide.
pub fn rect(c: P2, h: f64, along: f64, across: f64) -> [P2; 4] {
    let (ch, sh) = (h.cos(), h.sin());
    [(1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0)].map(|(u, v): (f64, f64)| {
        [c[0] + u * along / 2.0 * ch - v * across / 2.0 * sh, c[1] + u * along / 2.0 * sh + v * across / 2.0 * ch]
    })
}

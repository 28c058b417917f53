//! The planner's native snapshot (`air2.v1.Scene`) -> [`Scene`].
//!
//! Stricter than the WOMD path, because it is our own contract: every agent
//! carries exactly 11 history states, types must be set, a map feature's type
//! must match its kind and a stop sign is exactly one point.
//!
//! A history state that is well-formed but physically impossible (speed or
//! box size beyond the limits) becomes an invalid state recorded in
//! `Scene::implausible` (see the [`super`] module documentation); the request
//! is refused for it only if the agent is one to be predicted.

use super::decode::Horizon;
use super::validate::{StateFieldNames, check_agents, check_coordinate, check_count, check_feature_ids, check_state};
use super::{
    Agent, AgentType, FeatureKind, HISTORY_STEPS, ImplausibleState, LaneType, Limits, MapFeature, RoadEdgeType,
    RoadLineType, Scene, SceneError, Signal, SignalState, State, wrap_angle,
};
use crate::proto::air2::v1::{self as api, map_feature::WomdType};

const NAMES: StateFieldNames = StateFieldNames {
    x: "x",
    y: "y",
    heading: "heading",
    velocity_x: "velocity_x",
    velocity_y: "velocity_y",
    length: "length",
    width: "width",
};

impl Scene {
    /// Converts a request's scene, either form. `field` names the
    /// `SceneInput` in the request (e.g. `scene`); errors name
    /// `scene.snapshot...` or `scene.womd_scenario...` below it.
    pub fn from_input(input: Option<&api::SceneInput>, limits: &Limits, field: &str) -> Result<Scene, SceneError> {
        match input.and_then(|i| i.scene.as_ref()) {
            Some(api::scene_input::Scene::Snapshot(s)) => Scene::from_snapshot(s, limits, &format!("{field}.snapshot")),
            Some(api::scene_input::Scene::WomdScenario(bytes)) => {
                // A request's future states are never read (rasters and
                // features use the history), so they are not decoded.
                Scene::from_womd_bytes_to(bytes, Horizon::History, limits, &format!("{field}.womd_scenario"))
            }
            None => Err(SceneError::invalid(field, "must be set: a snapshot or a serialized WOMD scenario")),
        }
    }

    /// Converts a snapshot; `field` prefixes error paths (e.g.
    /// `scene.snapshot`).
    pub fn from_snapshot(s: &api::Scene, limits: &Limits, field: &str) -> Result<Scene, SceneError> {
        check_count(|| format!("{field}.agents"), s.agents.len(), limits.max_agents)?;
        check_count(|| format!("{field}.map_features"), s.map_features.len(), limits.max_map_features)?;
        check_count(|| format!("{field}.traffic_signals"), s.traffic_signals.len(), limits.max_signals)?;

        let mut agents = Vec::with_capacity(s.agents.len());
        let mut implausible = Vec::new();
        for (ai, a) in s.agents.iter().enumerate() {
            let at = |what: &str| format!("{field}.agents[{ai}].{what}");
            let agent_type = AgentType::from_code(a.r#type).ok_or_else(|| {
                SceneError::invalid(at("type"), format!("must be set to a known agent type (got {})", a.r#type))
            })?;
            if a.history.len() != HISTORY_STEPS {
                return Err(SceneError::invalid(
                    at("history"),
                    format!(
                        "must hold exactly {HISTORY_STEPS} states at 10 Hz, oldest first (got {})",
                        a.history.len()
                    ),
                ));
            }
            let mut states = Vec::with_capacity(HISTORY_STEPS);
            for (si, h) in a.history.iter().enumerate() {
                let st = State {
                    x: h.x,
                    y: h.y,
                    heading: h.heading,
                    velocity_x: h.velocity_x,
                    velocity_y: h.velocity_y,
                    length: h.length,
                    width: h.width,
                    valid: h.valid,
                };
                let bad = check_state(&st, limits, &NAMES, &|| at(&format!("history[{si}]")))?;
                // Invalid states carry no values here, impossible ones
                // included: nothing downstream can read what it must not use.
                states.push(if st.valid && bad.is_none() {
                    State { heading: wrap_angle(st.heading), ..st }
                } else {
                    State::INVALID
                });
                if let Some(b) = bad {
                    implausible.push(ImplausibleState { agent: ai, step: si, field: b.field, reason: b.reason });
                }
            }
            agents.push(Agent { id: a.id, agent_type, is_sdc: a.is_sdc, states });
        }
        check_agents(&agents, &format!("{field}.agents"))?;

        let mut map_features = Vec::with_capacity(s.map_features.len());
        let mut total_points = 0usize;
        for (fi, f) in s.map_features.iter().enumerate() {
            let at = |what: &str| format!("{field}.map_features[{fi}].{what}");
            let kind = feature_kind(f).map_err(|(what, reason)| SceneError::invalid(at(what), reason))?;
            total_points += f.points.len();
            check_count(|| format!("{field}.map_features (points in all)"), total_points, limits.max_map_points)?;
            if f.points.is_empty() {
                return Err(SceneError::invalid(at("points"), "must hold at least one point"));
            }
            if kind == FeatureKind::StopSign && f.points.len() != 1 {
                return Err(SceneError::invalid(
                    at("points"),
                    format!("a stop sign is exactly one point (got {})", f.points.len()),
                ));
            }
            let mut pts = Vec::with_capacity(f.points.len());
            for (pi, p) in f.points.iter().enumerate() {
                check_coordinate(p.x, limits).map_err(|r| SceneError::invalid(at(&format!("points[{pi}].x")), r))?;
                check_coordinate(p.y, limits).map_err(|r| SceneError::invalid(at(&format!("points[{pi}].y")), r))?;
                pts.push([p.x, p.y]);
            }
            map_features.push(MapFeature::new(f.id, kind, pts));
        }
        check_feature_ids(&map_features, &format!("{field}.map_features"))?;

        let mut signals = Vec::with_capacity(s.traffic_signals.len());
        for (i, t) in s.traffic_signals.iter().enumerate() {
            let state = SignalState::from_code(t.state).ok_or_else(|| {
                SceneError::invalid(
                    format!("{field}.traffic_signals[{i}].state"),
                    format!("unknown signal state {}", t.state),
                )
            })?;
            signals.push(Signal { lane_id: t.lane_id, state });
        }

        Ok(Scene {
            scenario_id: String::new(),
            current_index: HISTORY_STEPS - 1,
            agents,
            map_features,
            signals,
            objects_of_interest: Vec::new(),
            tracks_to_predict: Vec::new(),
            implausible,
        })
    }
}

fn feature_kind(f: &api::MapFeature) -> Result<FeatureKind, (&'static str, String)> {
    use api::MapFeatureKind as K;
    let kind = K::try_from(f.kind).map_err(|_| ("kind", format!("unknown map feature kind {}", f.kind)))?;
    let mismatch = |t: &str| Err(("womd_type", format!("{t} given for a feature of kind {}", kind.as_str_name())));
    let bad = |t: &str, v: i32| ("womd_type", format!("unknown {t} {v}"));
    Ok(match (kind, f.womd_type) {
        (K::Unspecified, _) => return Err(("kind", "must be set".into())),
        (K::Lane, None) => FeatureKind::Lane(LaneType::Undefined),
        (K::Lane, Some(WomdType::LaneType(v))) => {
            FeatureKind::Lane(LaneType::from_code(v).ok_or_else(|| bad("lane_type", v))?)
        }
        (K::RoadLine, None) => FeatureKind::RoadLine(RoadLineType::Unknown),
        (K::RoadLine, Some(WomdType::RoadLineType(v))) => {
            FeatureKind::RoadLine(RoadLineType::from_code(v).ok_or_else(|| bad("road_line_type", v))?)
        }
        (K::RoadEdge, None) => FeatureKind::RoadEdge(RoadEdgeType::Unknown),
        (K::RoadEdge, Some(WomdType::RoadEdgeType(v))) => {
            FeatureKind::RoadEdge(RoadEdgeType::from_code(v).ok_or_else(|| bad("road_edge_type", v))?)
        }
        (_, Some(WomdType::LaneType(_))) => return mismatch("lane_type"),
        (_, Some(WomdType::RoadLineType(_))) => return mismatch("road_line_type"),
        (_, Some(WomdType::RoadEdgeType(_))) => return mismatch("road_edge_type"),
        (K::StopSign, None) => FeatureKind::StopSign,
        (K::Crosswalk, None) => FeatureKind::Crosswalk,
        (K::SpeedBump, None) => FeatureKind::SpeedBump,
        (K::Driveway, None) => FeatureKind::Driveway,
    })
}

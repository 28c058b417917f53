//! WOMD `Scenario` -> [`Scene`].
//!
//! Recorded data is taken as it is: tracks of unknown type become context
//! (`Other`), invalid states are kept but never drawn, signal lane ids need
//! not name a lane of the map. What would make the rasterizer or a network
//! misbehave (non-finite numbers, coordinates beyond the limit, box sizes of
//! zero or less, duplicate ids, counts beyond the limits, dangling indices)
//! is refused with the field named.
//!
//! A perception glitch (a finite state with an impossible speed or box size,
//! as real WOMD tracks have now and then) is not: the state is kept with
//! `valid = false`, like a step the agent was not seen at, and recorded in
//! `Scene::implausible` (see the [`super`] module documentation). Only
//! resolving that agent as one to predict, with the glitch in its history,
//! is refused; one in a future makes that step unscored and no training
//! target.

use super::decode::{Horizon, decode_scenario};
use super::validate::{StateFieldNames, check_agents, check_coordinate, check_count, check_feature_ids, check_state};
use super::{
    Agent, AgentType, FeatureKind, ImplausibleState, LaneType, Limits, MapFeature, RoadEdgeType, RoadLineType, Scene,
    SceneError, Signal, SignalState, State, wrap_angle,
};
use crate::proto::waymo::{self, map_feature::FeatureData};

const NAMES: StateFieldNames = StateFieldNames {
    x: "center_x",
    y: "center_y",
    heading: "heading",
    velocity_x: "velocity_x",
    velocity_y: "velocity_y",
    length: "length",
    width: "width",
};

impl Scene {
    /// Decodes and converts one serialized `Scenario` (a TFRecord payload),
    /// every state of every track.
    pub fn from_womd_bytes(bytes: &[u8], limits: &Limits, field: &str) -> Result<Scene, SceneError> {
        Scene::from_womd_bytes_to(bytes, Horizon::Full, limits, field)
    }

    /// [`Scene::from_womd_bytes`], decoding each track's states up to
    /// `horizon` only (`scene::decode`): the server reads the history.
    pub fn from_womd_bytes_to(
        bytes: &[u8],
        horizon: Horizon,
        limits: &Limits,
        field: &str,
    ) -> Result<Scene, SceneError> {
        // Counted in its wire form first: decoding allocates per element.
        super::wire::check_scenario(bytes, limits, field)?;
        let scenario = decode_scenario(bytes, horizon)
            .map_err(|e| SceneError::Decode { field: field.into(), reason: e.to_string() })?;
        Scene::from_womd(&scenario, limits, field)
    }

    /// Converts a decoded `Scenario`; `field` prefixes error paths.
    pub fn from_womd(s: &waymo::Scenario, limits: &Limits, field: &str) -> Result<Scene, SceneError> {
        check_count(|| format!("{field}.tracks"), s.tracks.len(), limits.max_agents)?;
        check_count(|| format!("{field}.map_features"), s.map_features.len(), limits.max_map_features)?;
        let (current_index, sdc) = womd_indices(s, field)?;

        let mut agents = Vec::with_capacity(s.tracks.len());
        let mut implausible = Vec::new();
        for (ti, t) in s.tracks.iter().enumerate() {
            check_count(|| format!("{field}.tracks[{ti}].states"), t.states.len(), limits.max_steps)?;
            let agent_type = t.object_type.and_then(AgentType::from_code).unwrap_or(AgentType::Other);
            let mut states = Vec::with_capacity(t.states.len());
            for (si, o) in t.states.iter().enumerate() {
                let st = State {
                    x: o.center_x.unwrap_or(0.0),
                    y: o.center_y.unwrap_or(0.0),
                    heading: o.heading.unwrap_or(0.0),
                    velocity_x: o.velocity_x.unwrap_or(0.0),
                    velocity_y: o.velocity_y.unwrap_or(0.0),
                    length: o.length.unwrap_or(0.0),
                    width: o.width.unwrap_or(0.0),
                    valid: o.valid.unwrap_or(false),
                };
                let bad = check_state(&st, limits, &NAMES, &|| format!("{field}.tracks[{ti}].states[{si}]"))?;
                // The values stay, as for any invalid state of a record.
                states.push(State { heading: wrap_angle(st.heading), valid: st.valid && bad.is_none(), ..st });
                if let Some(b) = bad {
                    implausible.push(ImplausibleState { agent: ti, step: si, field: b.field, reason: b.reason });
                }
            }
            agents.push(Agent { id: i64::from(t.id.unwrap_or(0)), agent_type, is_sdc: sdc == Some(ti), states });
        }
        check_agents(&agents, &format!("{field}.tracks"))?;

        let mut map_features = Vec::with_capacity(s.map_features.len());
        let mut total_points = 0usize;
        for (fi, f) in s.map_features.iter().enumerate() {
            let at = |what: &str| format!("{field}.map_features[{fi}].{what}");
            let (kind, points, what): (_, &[waymo::MapPoint], _) = match &f.feature_data {
                Some(FeatureData::Lane(l)) => (
                    FeatureKind::Lane(LaneType::from_code(l.r#type.unwrap_or(0)).unwrap_or(LaneType::Undefined)),
                    &l.polyline,
                    "lane.polyline",
                ),
                Some(FeatureData::RoadLine(l)) => (
                    FeatureKind::RoadLine(
                        RoadLineType::from_code(l.r#type.unwrap_or(0)).unwrap_or(RoadLineType::Unknown),
                    ),
                    &l.polyline,
                    "road_line.polyline",
                ),
                Some(FeatureData::RoadEdge(l)) => (
                    FeatureKind::RoadEdge(
                        RoadEdgeType::from_code(l.r#type.unwrap_or(0)).unwrap_or(RoadEdgeType::Unknown),
                    ),
                    &l.polyline,
                    "road_edge.polyline",
                ),
                Some(FeatureData::StopSign(p)) => (FeatureKind::StopSign, p.position.as_slice(), "stop_sign.position"),
                Some(FeatureData::Crosswalk(p)) => (FeatureKind::Crosswalk, &p.polygon, "crosswalk.polygon"),
                Some(FeatureData::SpeedBump(p)) => (FeatureKind::SpeedBump, &p.polygon, "speed_bump.polygon"),
                Some(FeatureData::Driveway(p)) => (FeatureKind::Driveway, &p.polygon, "driveway.polygon"),
                // A feature with no data draws nothing; skipping it is harmless.
                None => continue,
            };
            total_points += points.len();
            check_count(|| format!("{field}.map_features (points in all)"), total_points, limits.max_map_points)?;
            let pts: Vec<[f64; 2]> = points.iter().map(|p| [p.x.unwrap_or(0.0), p.y.unwrap_or(0.0)]).collect();
            // One comparison per coordinate (tens of thousands in a real
            // scene); the error, naming the first bad one, only on failure.
            let max = limits.max_abs_coordinate;
            if !pts.iter().flatten().all(|v| v.is_finite() && v.abs() <= max) {
                for (pi, &[x, y]) in pts.iter().enumerate() {
                    check_coordinate(x, limits).map_err(|r| SceneError::invalid(format!("{}[{pi}].x", at(what)), r))?;
                    check_coordinate(y, limits).map_err(|r| SceneError::invalid(format!("{}[{pi}].y", at(what)), r))?;
                }
            }
            if pts.is_empty() {
                continue;
            }
            map_features.push(MapFeature::new(f.id.unwrap_or(0), kind, pts));
        }
        check_feature_ids(&map_features, &format!("{field}.map_features"))?;

        let mut signals = Vec::new();
        if let Some(dms) = s.dynamic_map_states.get(current_index) {
            check_count(
                || format!("{field}.dynamic_map_states[{current_index}].lane_states"),
                dms.lane_states.len(),
                limits.max_signals,
            )?;
            for ls in &dms.lane_states {
                let state = ls.state.and_then(SignalState::from_code).unwrap_or(SignalState::Unknown);
                signals.push(Signal { lane_id: ls.lane.unwrap_or(0), state });
            }
        }

        let mut tracks_to_predict = Vec::with_capacity(s.tracks_to_predict.len());
        for (i, r) in s.tracks_to_predict.iter().enumerate() {
            let ti = r.track_index.unwrap_or(0);
            let agent = usize::try_from(ti).ok().and_then(|t| agents.get(t)).ok_or_else(|| {
                SceneError::invalid(
                    format!("{field}.tracks_to_predict[{i}].track_index"),
                    format!("{ti} is not an index of tracks (0..{})", agents.len()),
                )
            })?;
            tracks_to_predict.push(agent.id);
        }

        Ok(Scene {
            scenario_id: s.scenario_id.clone().unwrap_or_default(),
            current_index,
            agents,
            map_features,
            signals,
            objects_of_interest: s.objects_of_interest.iter().map(|&i| i64::from(i)).collect(),
            tracks_to_predict,
            implausible,
        })
    }
}

/// The scenario's current time step and SDC track, checked: the indices
/// every reader of a WOMD `Scenario` (`from_womd`, `womd_to_snapshot`) needs.
pub(crate) fn womd_indices(s: &waymo::Scenario, field: &str) -> Result<(usize, Option<usize>), SceneError> {
    let steps = s.tracks.iter().map(|t| t.states.len()).max().unwrap_or(0);
    let current = s.current_time_index.unwrap_or(0);
    let current_index = usize::try_from(current).ok().filter(|&c| c < steps.max(1)).ok_or_else(|| {
        SceneError::invalid(
            format!("{field}.current_time_index"),
            format!("{current} is not an index of the tracks' states (0..{steps})"),
        )
    })?;
    let sdc = match s.sdc_track_index {
        Some(i) if usize::try_from(i).ok().is_none_or(|i| i >= s.tracks.len()) => {
            return Err(SceneError::invalid(
                format!("{field}.sdc_track_index"),
                format!("{i} is not an index of tracks (0..{})", s.tracks.len()),
            ));
        }
        i => i.map(|i| i as usize),
    };
    Ok((current_index, sdc))
}

//! WOMD `Scenario` -> the API's native snapshot (`air2.v1.Scene`) at the
//! scenario's current time step.
//!
//! The inverse direction of [`super::snapshot`]: it lets recorded data be
//! replayed as a planner would send it (the load tester's default request
//! form, and tests of the snapshot path on real-shaped scenes). The rule it
//! keeps is that `Scene::from_snapshot(womd_to_snapshot(s))` is
//! `Scene::from_womd(s)` cut down to the 11 history states: the same agents
//! in the same order, the same history, map and signals.
//!
//! Nothing is validated beyond what is needed to build the message (the
//! indices that place "now" and the SDC); values that `from_snapshot` would
//! refuse (NaN, zero sizes) are copied as they are, so the server, not this
//! converter, reports them. So are physically impossible states (a glitch
//! at 108 m/s): the snapshot sends them valid, as the record has them, and
//! `from_snapshot` turns them invalid and records them as `from_womd` does,
//! so both paths accept the same scenes and refuse the same targets.

use super::{HISTORY_STEPS, LaneType, RoadEdgeType, RoadLineType, SceneError, SignalState};
use crate::proto::air2::v1 as api;
use crate::proto::waymo::{self, map_feature::FeatureData};

/// Converts a WOMD scenario to the snapshot a planner would send at its
/// `current_time_index`. `field` prefixes error paths (e.g. `scenario`).
///
/// Every track becomes an agent (unknown object types become
/// `AGENT_TYPE_OTHER`, as `from_womd` treats them), with the 11 states up to
/// and including the current one; steps before the recording starts, or
/// missing from a short track, are invalid states. Invalid states are sent
/// zeroed: the API ignores their fields. Map features with no data or no
/// points are left out (`from_womd` skips them too; the snapshot requires at
/// least one point). Type codes outside the WOMD enums are sent as 0, which
/// is what `from_womd` makes of them.
pub fn womd_to_snapshot(s: &waymo::Scenario, field: &str) -> Result<api::Scene, SceneError> {
    // Same checks as `from_womd`, so both paths accept the same scenarios.
    let (current_index, sdc) = super::womd::womd_indices(s, field)?;

    let agents = s
        .tracks
        .iter()
        .enumerate()
        .map(|(ti, t)| {
            let agent_type = match t.object_type.unwrap_or(0) {
                c @ 1..=4 => c,
                _ => api::AgentType::Other as i32,
            };
            let history = (0..HISTORY_STEPS)
                .map(|i| {
                    (current_index + i + 1)
                        .checked_sub(HISTORY_STEPS)
                        .and_then(|step| t.states.get(step))
                        .filter(|o| o.valid.unwrap_or(false))
                        .map_or_else(api::AgentState::default, agent_state)
                })
                .collect();
            api::Agent { id: i64::from(t.id.unwrap_or(0)), r#type: agent_type, is_sdc: sdc == Some(ti), history }
        })
        .collect();

    let map_features = s.map_features.iter().filter_map(map_feature).collect();

    let traffic_signals = s
        .dynamic_map_states
        .get(current_index)
        .map(|dms| {
            dms.lane_states
                .iter()
                .map(|ls| api::TrafficSignal {
                    lane_id: ls.lane.unwrap_or(0),
                    state: ls.state.filter(|&c| SignalState::from_code(c).is_some()).unwrap_or(0),
                    stop_point: ls.stop_point.as_ref().map(point),
                })
                .collect()
        })
        .unwrap_or_default();

    Ok(api::Scene { agents, map_features, traffic_signals })
}

fn agent_state(o: &waymo::ObjectState) -> api::AgentState {
    api::AgentState {
        x: o.center_x.unwrap_or(0.0),
        y: o.center_y.unwrap_or(0.0),
        heading: o.heading.unwrap_or(0.0),
        velocity_x: o.velocity_x.unwrap_or(0.0),
        velocity_y: o.velocity_y.unwrap_or(0.0),
        length: o.length.unwrap_or(0.0),
        width: o.width.unwrap_or(0.0),
        valid: true,
    }
}

fn point(p: &waymo::MapPoint) -> api::Point2 {
    api::Point2 { x: p.x.unwrap_or(0.0), y: p.y.unwrap_or(0.0) }
}

fn map_feature(f: &waymo::MapFeature) -> Option<api::MapFeature> {
    use api::MapFeatureKind as K;
    use api::map_feature::WomdType;
    let known = |code: Option<i32>, ok: fn(i32) -> bool| code.filter(|&c| ok(c)).unwrap_or(0);
    let (kind, womd_type, points): (_, _, Vec<&waymo::MapPoint>) = match f.feature_data.as_ref()? {
        FeatureData::Lane(l) => (
            K::Lane,
            Some(WomdType::LaneType(known(l.r#type, |c| LaneType::from_code(c).is_some()))),
            l.polyline.iter().collect(),
        ),
        FeatureData::RoadLine(l) => (
            K::RoadLine,
            Some(WomdType::RoadLineType(known(l.r#type, |c| RoadLineType::from_code(c).is_some()))),
            l.polyline.iter().collect(),
        ),
        FeatureData::RoadEdge(l) => (
            K::RoadEdge,
            Some(WomdType::RoadEdgeType(known(l.r#type, |c| RoadEdgeType::from_code(c).is_some()))),
            l.polyline.iter().collect(),
        ),
        FeatureData::StopSign(p) => (K::StopSign, None, p.position.iter().collect()),
        FeatureData::Crosswalk(p) => (K::Crosswalk, None, p.polygon.iter().collect()),
        FeatureData::SpeedBump(p) => (K::SpeedBump, None, p.polygon.iter().collect()),
        FeatureData::Driveway(p) => (K::Driveway, None, p.polygon.iter().collect()),
    };
    if points.is_empty() {
        return None;
    }
    Some(api::MapFeature {
        id: f.id.unwrap_or(0),
        kind: kind as i32,
        womd_type,
        points: points.into_iter().map(point).collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{Limits, Scene, State};

    /// `from_womd`'s scene cut down to the history, as `from_snapshot`
    /// represents it (invalid states carry no values; impossible states are
    /// named by their snapshot path).
    fn history_only(scene: &Scene) -> Scene {
        let now = scene.current_index;
        let implausible = scene
            .implausible
            .iter()
            .filter(|r| r.step <= now && r.step + HISTORY_STEPS > now)
            .map(|r| {
                let h = r.step + HISTORY_STEPS - 1 - now;
                let (womd, snap) = (
                    format!("scenario.tracks[{}].states[{}].", r.agent, r.step),
                    format!("snapshot.agents[{}].history[{h}].", r.agent),
                );
                assert!(r.field.starts_with(&womd), "{}", r.field);
                crate::scene::ImplausibleState { step: h, field: r.field.replacen(&womd, &snap, 1), ..r.clone() }
            })
            .collect();
        let agents = (0..scene.agents.len())
            .map(|i| {
                let states =
                    scene.history(i).iter().map(|s| if s.valid { *s } else { State::INVALID }).collect::<Vec<_>>();
                crate::scene::Agent { states, ..scene.agents[i].clone() }
            })
            .collect();
        Scene {
            scenario_id: String::new(),
            current_index: HISTORY_STEPS - 1,
            agents,
            map_features: scene.map_features.clone(),
            signals: scene.signals.clone(),
            objects_of_interest: Vec::new(),
            tracks_to_predict: Vec::new(),
            implausible,
        }
    }

    fn round_trip(s: &waymo::Scenario) {
        let limits = Limits::default();
        let expected = history_only(&Scene::from_womd(s, &limits, "scenario").unwrap());
        let snapshot = womd_to_snapshot(s, "scenario").unwrap();
        assert!(snapshot.agents.iter().all(|a| a.history.len() == HISTORY_STEPS));
        let got = Scene::from_snapshot(&snapshot, &limits, "snapshot").unwrap();
        assert_eq!(got, expected);
    }

    #[test]
    fn synthetic_scenarios_round_trip_through_the_snapshot() {
        round_trip(&crate::fixture::scenario(&crate::fixture::FixtureSpec::small(7)));
        round_trip(&crate::fixture::scenario(&crate::fixture::FixtureSpec::womd_sized(3)));
    }

    #[test]
    fn odd_records_convert_as_from_womd_reads_them() {
        let mut s = crate::fixture::scenario(&crate::fixture::FixtureSpec::small(11));
        // "Now" early in the recording: the first steps of the history are
        // before it started.
        s.current_time_index = Some(3);
        // An unknown object type, a garbage invalid state, a short track.
        s.tracks[0].object_type = Some(0);
        s.tracks[1].states[2] =
            waymo::ObjectState { center_x: Some(f64::NAN), valid: Some(false), ..Default::default() };
        s.tracks[2].states.truncate(2);
        // A feature with no data, one with no points, an unknown lane type,
        // a stop sign without a position.
        s.map_features.push(waymo::MapFeature { id: Some(900_001), feature_data: None });
        s.map_features.push(waymo::MapFeature {
            id: Some(900_002),
            feature_data: Some(FeatureData::Crosswalk(waymo::Crosswalk { polygon: vec![] })),
        });
        s.map_features.push(waymo::MapFeature {
            id: Some(900_003),
            feature_data: Some(FeatureData::Lane(waymo::LaneCenter {
                r#type: Some(42),
                polyline: vec![waymo::MapPoint { x: Some(1.0), y: Some(2.0), z: None }],
                ..Default::default()
            })),
        });
        s.map_features.push(waymo::MapFeature {
            id: Some(900_004),
            feature_data: Some(FeatureData::StopSign(waymo::StopSign { lane: vec![], position: None })),
        });
        round_trip(&s);

        let snap = womd_to_snapshot(&s, "scenario").unwrap();
        assert_eq!(snap.agents[0].r#type, api::AgentType::Other as i32);
        assert!(snap.agents.iter().all(|a| a.history[..7].iter().all(|h| !h.valid)), "steps -7..-1 precede the record");
        assert!(snap.map_features.iter().all(|f| !f.points.is_empty()));
    }

    #[test]
    fn impossible_states_convert_and_are_recorded_alike_on_both_paths() {
        let mut s = crate::fixture::scenario(&crate::fixture::FixtureSpec::small(4));
        // A 108 m/s glitch now, a 60 m box in the history, one in the
        // future (not in the snapshot), all on background tracks.
        s.tracks[3].states[10].velocity_x = Some(108.0);
        s.tracks[4].states[2].length = Some(60.0);
        s.tracks[5].states[40].width = Some(51.0);
        for (t, step) in [(3, 10), (4, 2), (5, 40)] {
            assert_eq!(s.tracks[t].states[step].valid, Some(true), "the fixture has track {t} valid at {step}");
        }
        round_trip(&s);
        let scene = Scene::from_womd(&s, &Limits::default(), "scenario").unwrap();
        assert_eq!(scene.implausible_count(), 3);
        let snap = Scene::from_snapshot(&womd_to_snapshot(&s, "scenario").unwrap(), &Limits::default(), "snapshot");
        assert_eq!(snap.unwrap().implausible_count(), 2, "the future is not in a snapshot");
    }

    #[test]
    fn bad_indices_are_refused_with_the_field_named() {
        let mut s = crate::fixture::scenario(&crate::fixture::FixtureSpec::small(1));
        s.current_time_index = Some(-1);
        assert_eq!(womd_to_snapshot(&s, "scenario").unwrap_err().field(), "scenario.current_time_index");
        s.current_time_index = Some(10);
        s.sdc_track_index = Some(10_000);
        assert_eq!(womd_to_snapshot(&s, "scenario").unwrap_err().field(), "scenario.sdc_track_index");
    }
}

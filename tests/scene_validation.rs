//! Bad input is refused with an error naming the field, never a panic and
//! never a silently wrong scene.

mod common;

use air2::proto::air2::v1 as api;
use air2::scene::{Limits, Scene, SceneError};
use common::*;
use prost::Message;

fn convert(s: &api::Scene) -> Result<Scene, SceneError> {
    Scene::from_snapshot(s, &Limits::default(), "scene.snapshot")
}

#[track_caller]
fn refused(s: &api::Scene, field: &str, reason_part: &str) {
    let err = convert(s).expect_err("scene must be refused");
    assert_eq!(err.field(), field, "{err}");
    assert!(err.to_string().contains(reason_part), "{err}");
}

#[test]
fn a_valid_snapshot_converts() {
    let scene = convert(&two_cars()).unwrap();
    assert_eq!(scene.agents.len(), 2);
    assert_eq!(scene.current_index, 10);
    assert_eq!(scene.current_state(1).x, 120.0);
    assert_eq!(scene.signals.len(), 1);
    assert_eq!(scene.resolve_pair(&[2, 1], "agent_ids").unwrap(), [1, 0]);
}

#[test]
fn non_finite_numbers_are_refused_with_their_field() {
    let mut s = two_cars();
    s.agents[1].history[10].x = f64::NAN;
    refused(&s, "scene.snapshot.agents[1].history[10].x", "not finite");
    let mut s = two_cars();
    s.agents[0].history[3].heading = f32::INFINITY;
    refused(&s, "scene.snapshot.agents[0].history[3].heading", "not finite");
    let mut s = two_cars();
    s.agents[0].history[0].velocity_y = f32::NAN;
    refused(&s, "scene.snapshot.agents[0].history[0].velocity_y", "not finite");
    let mut s = two_cars();
    s.map_features[0].points[1].y = f64::NEG_INFINITY;
    refused(&s, "scene.snapshot.map_features[0].points[1].y", "not finite");
}

#[test]
fn invalid_states_may_hold_anything() {
    let mut s = two_cars();
    s.agents[0].history[2] = api::AgentState { x: f64::NAN, length: -1.0, valid: false, ..Default::default() };
    let scene = convert(&s).unwrap();
    assert!(!scene.agents[0].states[2].valid);
}

#[test]
fn absurd_sizes_speeds_and_coordinates_are_refused() {
    let mut s = two_cars();
    s.agents[0].history[10].length = -4.0;
    refused(&s, "scene.snapshot.agents[0].history[10].length", "box size");
    let mut s = two_cars();
    s.agents[0].history[10].width = 0.0;
    refused(&s, "scene.snapshot.agents[0].history[10].width", "box size");
    let mut s = two_cars();
    s.agents[0].history[10].length = 500.0;
    refused(&s, "scene.snapshot.agents[0].history[10].length", "box size");
    let mut s = two_cars();
    s.agents[0].history[10].velocity_x = 400.0;
    refused(&s, "scene.snapshot.agents[0].history[10].velocity_x", "speed");
    let mut s = two_cars();
    s.agents[1].history[4].y = 1e9;
    refused(&s, "scene.snapshot.agents[1].history[4].y", "exceeds the limit");
}

#[test]
fn headings_outside_pi_are_wrapped_not_refused() {
    let mut s = two_cars();
    s.agents[0].history[10].heading = 0.3 + 4.0 * std::f32::consts::PI;
    let scene = convert(&s).unwrap();
    assert!((scene.current_state(0).heading - 0.3).abs() < 1e-5);
}

#[test]
fn structural_errors_name_the_field() {
    let mut s = two_cars();
    s.agents[1].id = 1;
    refused(&s, "scene.snapshot.agents[1].id", "duplicate id 1");
    let mut s = two_cars();
    s.agents[1].history.pop();
    refused(&s, "scene.snapshot.agents[1].history", "exactly 11");
    let mut s = two_cars();
    s.agents[0].r#type = 0;
    refused(&s, "scene.snapshot.agents[0].type", "must be set");
    let mut s = two_cars();
    s.agents[0].r#type = 99;
    refused(&s, "scene.snapshot.agents[0].type", "must be set");
    let mut s = two_cars();
    s.agents[0].is_sdc = true;
    s.agents[1].is_sdc = true;
    refused(&s, "scene.snapshot.agents[1].is_sdc", "only one");
    let mut s = two_cars();
    s.map_features[0].points.clear();
    refused(&s, "scene.snapshot.map_features[0].points", "at least one");
    let mut s = two_cars();
    s.map_features[0].kind = api::MapFeatureKind::Crosswalk as i32;
    refused(&s, "scene.snapshot.map_features[0].womd_type", "lane_type given for a feature of kind");
    let mut s = two_cars();
    s.map_features[0].kind = 0;
    refused(&s, "scene.snapshot.map_features[0].kind", "must be set");
    let mut s = two_cars();
    s.map_features.push(lane(10, &[(0.0, 0.0)]));
    refused(&s, "scene.snapshot.map_features[1].id", "duplicate id 10");
    let mut s = two_cars();
    s.map_features[0].kind = api::MapFeatureKind::StopSign as i32;
    s.map_features[0].womd_type = None;
    refused(&s, "scene.snapshot.map_features[0].points", "exactly one point");
    let mut s = two_cars();
    s.traffic_signals[0].state = 42;
    refused(&s, "scene.snapshot.traffic_signals[0].state", "unknown signal state 42");
}

#[test]
fn counts_beyond_the_limits_are_refused() {
    let limits = Limits { max_agents: 1, max_map_points: 1, ..Limits::default() };
    let err = Scene::from_snapshot(&two_cars(), &limits, "scene.snapshot").unwrap_err();
    assert!(matches!(err, SceneError::TooMany { count: 2, limit: 1, .. }), "{err}");
    assert_eq!(err.field(), "scene.snapshot.agents");
    let limits = Limits { max_map_points: 1, ..Limits::default() };
    let err = Scene::from_snapshot(&two_cars(), &limits, "scene.snapshot").unwrap_err();
    assert!(err.field().starts_with("scene.snapshot.map_features"), "{err}");
}

#[test]
fn pair_resolution_names_the_bad_id() {
    let mut s = two_cars();
    s.agents[1].history[10].valid = false;
    s.agents.push(parked(3, api::AgentType::Other, 0.0, 0.0, 0.0));
    let scene = convert(&s).unwrap();
    let err = scene.resolve_pair(&[1, 1], "agent_ids").unwrap_err();
    assert_eq!(err.field(), "agent_ids[1]");
    assert!(err.to_string().contains("already named"), "{err}");
    let err = scene.resolve_pair(&[1, 7], "agent_ids").unwrap_err();
    assert_eq!(err.field(), "agent_ids[1]");
    assert!(err.to_string().contains("no agent with id 7"), "{err}");
    let err = scene.resolve_pair(&[1, 2], "agent_ids").unwrap_err();
    assert!(err.to_string().contains("no valid state at the current time"), "{err}");
    let err = scene.resolve_pair(&[3, 1], "agent_ids").unwrap_err();
    assert_eq!(err.field(), "agent_ids[0]");
    assert!(err.to_string().contains("type other"), "{err}");
    let err = scene.resolve_pair(&[1], "agent_ids").unwrap_err();
    assert_eq!(err.field(), "agent_ids");
}

fn womd() -> air2::proto::waymo::Scenario {
    air2::fixture::scenario(&air2::fixture::FixtureSpec::small(5))
}

#[test]
fn womd_errors_name_the_scenario_field() {
    let limits = Limits::default();
    let mut s = womd();
    s.tracks[2].states[10].center_x = Some(f64::NAN);
    let err = Scene::from_womd(&s, &limits, "scene.womd_scenario").unwrap_err();
    assert_eq!(err.field(), "scene.womd_scenario.tracks[2].states[10].center_x", "{err}");
    let mut s = womd();
    s.sdc_track_index = Some(500);
    let err = Scene::from_womd(&s, &limits, "scene.womd_scenario").unwrap_err();
    assert_eq!(err.field(), "scene.womd_scenario.sdc_track_index", "{err}");
    let mut s = womd();
    s.tracks_to_predict[1].track_index = Some(-3);
    let err = Scene::from_womd(&s, &limits, "scene.womd_scenario").unwrap_err();
    assert_eq!(err.field(), "scene.womd_scenario.tracks_to_predict[1].track_index", "{err}");
    let mut s = womd();
    s.current_time_index = Some(91);
    let err = Scene::from_womd(&s, &limits, "scene.womd_scenario").unwrap_err();
    assert_eq!(err.field(), "scene.womd_scenario.current_time_index", "{err}");
    let mut s = womd();
    let id = s.tracks[0].id;
    s.tracks[3].id = id;
    let err = Scene::from_womd(&s, &limits, "scene.womd_scenario").unwrap_err();
    assert_eq!(err.field(), "scene.womd_scenario.tracks[3].id", "{err}");
}

#[test]
fn truncated_or_garbage_womd_bytes_are_a_decode_error_at_every_cut() {
    let bytes = womd().encode_to_vec();
    let limits = Limits::default();
    // Every prefix either decodes to something we then validate, or is a
    // decode error; none may panic. Most cuts land inside a field.
    let mut decode_errors = 0;
    for cut in (0..bytes.len()).step_by(97) {
        if let Err(SceneError::Decode { field, .. }) =
            Scene::from_womd_bytes(&bytes[..cut], &limits, "scene.womd_scenario")
        {
            assert_eq!(field, "scene.womd_scenario");
            decode_errors += 1;
        }
    }
    assert!(decode_errors > 0);
    let err = Scene::from_womd_bytes(&[0xff; 64], &limits, "scene.womd_scenario").unwrap_err();
    assert!(matches!(err, SceneError::Decode { .. }), "{err}");
}

#[test]
fn either_scene_form_converts_and_a_missing_scene_is_named() {
    use api::scene_input::Scene as Form;
    let limits = Limits::default();
    let snap = api::SceneInput { scene: Some(Form::Snapshot(two_cars())) };
    assert_eq!(Scene::from_input(Some(&snap), &limits, "scene").unwrap().agents.len(), 2);
    let womd = api::SceneInput { scene: Some(Form::WomdScenario(womd().encode_to_vec())) };
    let scene = Scene::from_input(Some(&womd), &limits, "scene").unwrap();
    assert_eq!(scene.objects_of_interest.len(), 2);
    let mut bad = two_cars();
    bad.agents[0].history[10].x = f64::NAN;
    let err =
        Scene::from_input(Some(&api::SceneInput { scene: Some(Form::Snapshot(bad)) }), &limits, "scene").unwrap_err();
    assert_eq!(err.field(), "scene.snapshot.agents[0].history[10].x");
    let err =
        Scene::from_input(Some(&api::SceneInput { scene: Some(Form::WomdScenario(vec![0xff; 9])) }), &limits, "scene")
            .unwrap_err();
    assert_eq!(err.field(), "scene.womd_scenario");
    for empty in [None, Some(&api::SceneInput { scene: None })] {
        let err = Scene::from_input(empty, &limits, "scene").unwrap_err();
        assert_eq!(err.field(), "scene");
    }
}

//! Bad input is refused with an error naming the field, never a panic and
//! never a silently wrong scene. A well-formed but physically impossible
//! state (a perception glitch) is not bad input: it becomes an invalid state,
//! recorded, and is refused only in the history of an agent to predict.

mod common;

use air2_core::proto::air2::v1 as api;
use air2_core::scene::{Limits, Scene, SceneError};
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
fn unset_or_negative_sizes_and_huge_coordinates_are_refused() {
    let mut s = two_cars();
    s.agents[0].history[10].length = -4.0;
    refused(&s, "scene.snapshot.agents[0].history[10].length", "box size");
    let mut s = two_cars();
    s.agents[0].history[10].width = 0.0;
    refused(&s, "scene.snapshot.agents[0].history[10].width", "box size");
    let mut s = two_cars();
    s.agents[1].history[4].y = 1e9;
    refused(&s, "scene.snapshot.agents[1].history[4].y", "exceeds the limit");
}

/// `two_cars` plus a background vehicle (id 3, agents[2]).
fn two_cars_and_traffic() -> api::Scene {
    let mut s = two_cars();
    s.agents.push(parked(3, api::AgentType::Vehicle, 140.0, 215.0, 0.1));
    s
}

/// The pair resolution is refused naming `field`, with `reason_part`.
#[track_caller]
fn pair_refused(scene: &Scene, ids: &[i64], field: &str, reason_part: &str) {
    let err = scene.resolve_pair(ids, "agent_ids").expect_err("the pair must be refused");
    assert_eq!(err.field(), field, "{err}");
    assert!(err.to_string().contains(reason_part), "{err}");
    let err = scene.resolve_targets(ids, "agent_ids").expect_err("the targets must be refused");
    assert_eq!(err.field(), field, "{err}");
}

#[test]
fn a_background_glitch_is_an_invalid_recorded_state_and_the_pair_is_served() {
    // The real-dev-62 glitch: one state of a background track at 108 m/s.
    let mut s = two_cars_and_traffic();
    s.agents[2].history[10].velocity_x = 108.0;
    let scene = convert(&s).unwrap();
    assert!(!scene.agents[2].states[10].valid, "the impossible state is invalid");
    assert!(scene.agents[2].states[..10].iter().all(|st| st.valid), "the track's other states are kept");
    assert_eq!(scene.implausible_count(), 1);
    let r = &scene.implausible[0];
    assert_eq!((r.agent, r.step), (2, 10));
    assert_eq!(r.field, "scene.snapshot.agents[2].history[10].velocity_x");
    assert!(r.reason.contains("speed 108 m/s exceeds the limit of 100 m/s"), "{}", r.reason);
    assert_eq!(scene.resolve_pair(&[1, 2], "agent_ids").unwrap(), [0, 1]);
    assert_eq!(scene.resolve_targets(&[2, 1], "agent_ids").unwrap(), [1, 0]);
    // The glitched agent itself is not predictable.
    pair_refused(&scene, &[1, 3], "scene.snapshot.agents[2].history[10].velocity_x", "agent 3");

    // A 60 m box, and both at once (one record: the state, not the field).
    let mut s = two_cars_and_traffic();
    s.agents[2].history[3].length = 60.0;
    s.agents[2].history[7].velocity_y = -400.0;
    s.agents[2].history[7].width = 51.0;
    let scene = convert(&s).unwrap();
    assert_eq!(scene.implausible_count(), 2);
    assert_eq!(scene.implausible[0].field, "scene.snapshot.agents[2].history[3].length");
    assert!(scene.implausible[0].reason.contains("box size 60 m exceeds the limit of 50 m"));
    assert_eq!(scene.implausible[1].field, "scene.snapshot.agents[2].history[7].velocity_x");
    assert!(scene.implausible[1].reason.contains("; width: box size 51 m"), "{}", scene.implausible[1].reason);
    assert!(!scene.agents[2].states[3].valid && !scene.agents[2].states[7].valid);
    assert_eq!(scene.resolve_pair(&[2, 1], "agent_ids").unwrap(), [1, 0]);
}

#[test]
fn a_glitch_in_the_history_of_an_agent_to_predict_is_refused_naming_it() {
    // Now, and at the oldest step the models read: both are input.
    for step in [10, 0] {
        let mut s = two_cars_and_traffic();
        s.agents[1].history[step].velocity_x = 108.0;
        let scene = convert(&s).expect("an impossible state alone converts");
        let field = format!("scene.snapshot.agents[1].history[{step}].velocity_x");
        pair_refused(&scene, &[1, 2], &field, "speed 108 m/s");
        pair_refused(&scene, &[1, 2], &field, "agent 2, named by agent_ids[1], is to be predicted");
        // The other agents are still fine to predict.
        assert_eq!(scene.resolve_pair(&[3, 1], "agent_ids").unwrap(), [2, 0]);
    }
    let mut s = two_cars_and_traffic();
    s.agents[0].history[4].width = 500.0;
    let scene = convert(&s).unwrap();
    pair_refused(&scene, &[1, 2], "scene.snapshot.agents[0].history[4].width", "box size 500 m");
}

#[test]
fn malformed_numbers_are_refused_even_on_background_agents_and_beside_a_glitch() {
    let mut s = two_cars_and_traffic();
    s.agents[2].history[5].velocity_y = f32::NAN;
    refused(&s, "scene.snapshot.agents[2].history[5].velocity_y", "not finite");
    let mut s = two_cars_and_traffic();
    s.agents[2].history[5].length = f32::INFINITY;
    refused(&s, "scene.snapshot.agents[2].history[5].length", "box size");
    // Malformed wins over impossible in the same state.
    let mut s = two_cars_and_traffic();
    s.agents[2].history[5].velocity_x = 400.0;
    s.agents[2].history[5].heading = f32::NAN;
    refused(&s, "scene.snapshot.agents[2].history[5].heading", "not finite");
    let mut s = two_cars_and_traffic();
    s.agents[2].history[5].length = 80.0;
    s.agents[2].history[5].width = 0.0;
    refused(&s, "scene.snapshot.agents[2].history[5].width", "box size");
}

#[test]
fn the_limits_decide_what_is_impossible() {
    let mut s = two_cars_and_traffic();
    s.agents[2].history[10].velocity_x = 108.0;
    let limits = Limits { max_speed: 120.0, ..Limits::default() };
    let scene = Scene::from_snapshot(&s, &limits, "scene.snapshot").unwrap();
    assert_eq!(scene.implausible_count(), 0);
    assert!(scene.agents[2].states[10].valid);
    // Exactly at the limit is possible.
    s.agents[2].history[10].velocity_x = 100.0;
    s.agents[2].history[9].length = 50.0;
    assert_eq!(convert(&s).unwrap().implausible_count(), 0);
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

fn womd() -> air2_core::proto::waymo::Scenario {
    air2_core::fixture::scenario(&air2_core::fixture::FixtureSpec::small(5))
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
fn womd_glitches_are_invalid_recorded_states_and_refused_only_in_a_target_history() {
    let limits = Limits::default();
    let convert = |s: &air2_core::proto::waymo::Scenario| Scene::from_womd(s, &limits, "scene.womd_scenario").unwrap();
    let base = womd();
    // Tracks 0 and 1 are the pair and the tracks to predict; 3 is traffic.
    assert_eq!(base.objects_of_interest, [base.tracks[0].id.unwrap(), base.tracks[1].id.unwrap()]);
    let pair = convert(&base).objects_of_interest;
    let ttp = convert(&base).tracks_to_predict;
    for (t, step) in [(3, 10), (3, 5), (0, 30), (1, 90)] {
        assert_eq!(base.tracks[t].states[step].valid, Some(true), "the fixture has track {t} valid at step {step}");
    }

    // A background glitch now; a 60 m box in the future of one of the pair.
    let mut s = base.clone();
    s.tracks[3].states[10].velocity_x = Some(108.0);
    s.tracks[0].states[30].length = Some(60.0);
    let scene = convert(&s);
    assert_eq!(scene.implausible_count(), 2);
    let fields: Vec<&str> = scene.implausible.iter().map(|r| r.field.as_str()).collect();
    assert_eq!(
        fields,
        ["scene.womd_scenario.tracks[0].states[30].length", "scene.womd_scenario.tracks[3].states[10].velocity_x"]
    );
    assert!(!scene.agents[3].states[10].valid && !scene.agents[0].states[30].valid);
    assert_eq!(scene.agents[3].states[10].velocity_x, 108.0, "a record's invalid states keep their values");
    // The future glitch is no input: the pair and the targets resolve.
    assert_eq!(scene.resolve_pair(&pair, "objects_of_interest").unwrap(), [0, 1]);
    assert_eq!(scene.resolve_targets(&ttp, "tracks_to_predict").unwrap(), [0, 1]);
    assert!(scene.future(0).iter().filter(|st| !st.valid).count() == 1, "one future step is unobserved");

    // In the history of one of the pair: refused naming the state.
    for (t, step) in [(1, 10), (0, 0)] {
        let mut s = base.clone();
        s.tracks[t].states[step].velocity_x = Some(0.0);
        s.tracks[t].states[step].velocity_y = Some(-150.0);
        let scene = convert(&s);
        let field = format!("scene.womd_scenario.tracks[{t}].states[{step}].velocity_x");
        let err = scene.resolve_pair(&pair, "objects_of_interest").unwrap_err();
        assert_eq!(err.field(), field, "{err}");
        assert!(err.to_string().contains("speed 150 m/s"), "{err}");
        let err = scene.resolve_targets(&ttp, "tracks_to_predict").unwrap_err();
        assert_eq!(err.field(), field, "{err}");
    }

    // Through the bytes and the request's SceneInput, as the server reads it.
    let mut s = base.clone();
    s.tracks[3].states[5].width = Some(99.0);
    let input = api::SceneInput { scene: Some(api::scene_input::Scene::WomdScenario(s.encode_to_vec().into())) };
    let scene = Scene::from_input(Some(&input), &limits, "scene").unwrap();
    assert_eq!(scene.implausible_count(), 1);
    assert_eq!(scene.implausible[0].field, "scene.womd_scenario.tracks[3].states[5].width");
    assert!(scene.resolve_pair(&pair, "objects_of_interest").is_ok());

    // Malformed numbers of a background track are still refused.
    let mut s = base.clone();
    s.tracks[3].states[5].velocity_x = Some(f32::NAN);
    let err = Scene::from_womd(&s, &limits, "scene.womd_scenario").unwrap_err();
    assert_eq!(err.field(), "scene.womd_scenario.tracks[3].states[5].velocity_x", "{err}");
    let mut s = base;
    s.tracks[3].states[5].length = Some(0.0);
    let err = Scene::from_womd(&s, &limits, "scene.womd_scenario").unwrap_err();
    assert_eq!(err.field(), "scene.womd_scenario.tracks[3].states[5].length", "{err}");
}

/// Every real scene of `../shared/womd/real-dev-62.tfrecord.gz` converts and
/// its rule-chosen pair resolves, as recorded and with docs/service.md's kind of
/// glitch (108 m/s) put into a background track's current state; the same
/// glitch on one of the pair is refused naming it. The file is only read
/// here: nothing derived from it may be committed.
#[test]
fn every_real_dev_62_scene_converts_and_its_pair_resolves() {
    let Some(path) = air2_core::fixture::shared_data("womd/real-dev-62.tfrecord.gz") else { return };
    let limits = Limits::default();
    let (mut scenes, mut implausible) = (0, 0);
    for (i, rec) in air2_core::tfrecord::RecordReader::open(&path).unwrap().enumerate() {
        let rec = rec.unwrap();
        let scene = Scene::from_womd_bytes(&rec, &limits, "scenario").unwrap_or_else(|e| panic!("record {i}: {e}"));
        for r in &scene.implausible {
            eprintln!("record {i} ({}): {}: {}", scene.scenario_id, r.field, r.reason);
        }
        let pair = scene.resolve_pair(&scene.objects_of_interest, "objects_of_interest");
        let pair = pair.unwrap_or_else(|e| panic!("record {i}: {e}"));
        scenes += 1;
        implausible += scene.implausible_count();

        let now = scene.current_index;
        let glitch = |t: usize| {
            let mut s = air2_core::proto::waymo::Scenario::decode(&rec[..]).unwrap();
            s.tracks[t].states[now].velocity_x = Some(108.0);
            s.tracks[t].states[now].velocity_y = Some(0.0);
            Scene::from_womd(&s, &limits, "scenario").unwrap_or_else(|e| panic!("record {i}, glitch on {t}: {e}"))
        };
        let field = |t: usize| format!("scenario.tracks[{t}].states[{now}].velocity_x");
        let background = (0..scene.agents.len()).find(|&t| !pair.contains(&t) && scene.current_state(t).valid);
        if let Some(t) = background {
            let g = glitch(t);
            assert_eq!(g.implausible_count(), scene.implausible_count() + 1, "record {i}");
            assert!(g.implausible.iter().any(|r| r.field == field(t)), "record {i}");
            assert!(!g.current_state(t).valid, "record {i}");
            assert_eq!(g.resolve_pair(&g.objects_of_interest, "objects_of_interest").unwrap(), pair, "record {i}");
        }
        let g = glitch(pair[1]);
        let err = g.resolve_pair(&g.objects_of_interest, "objects_of_interest").unwrap_err();
        assert_eq!(err.field(), field(pair[1]), "record {i}: {err}");
    }
    assert_eq!(scenes, 62);
    eprintln!("{scenes} scenes, {implausible} physically impossible states as recorded");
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
    let womd = api::SceneInput { scene: Some(Form::WomdScenario(womd().encode_to_vec().into())) };
    let scene = Scene::from_input(Some(&womd), &limits, "scene").unwrap();
    assert_eq!(scene.objects_of_interest.len(), 2);
    let mut bad = two_cars();
    bad.agents[0].history[10].x = f64::NAN;
    let err =
        Scene::from_input(Some(&api::SceneInput { scene: Some(Form::Snapshot(bad)) }), &limits, "scene").unwrap_err();
    assert_eq!(err.field(), "scene.snapshot.agents[0].history[10].x");
    let err = Scene::from_input(
        Some(&api::SceneInput { scene: Some(Form::WomdScenario(vec![0xff; 9].into())) }),
        &limits,
        "scene",
    )
    .unwrap_err();
    assert_eq!(err.field(), "scene.womd_scenario");
    for empty in [None, Some(&api::SceneInput { scene: None })] {
        let err = Scene::from_input(empty, &limits, "scene").unwrap_err();
        assert_eq!(err.field(), "scene");
    }
}

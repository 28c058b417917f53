//! `score` end to end on hand-made scenes (no ../shared needed).

use super::*;
use air2_core::scene::{Agent, State};

/// An agent driving along +x at `speed` m/s through (0, y) at the current
/// step, valid at all 91 steps.
fn agent(id: i64, agent_type: AgentType, y: f64, speed: f32) -> Agent {
    let states = (0..91)
        .map(|t| State {
            x: f64::from(speed) * (t as f64 - 10.0) * 0.1 + 5000.0,
            y,
            heading: 0.0,
            velocity_x: speed,
            velocity_y: 0.0,
            length: 4.0,
            width: 2.0,
            valid: true,
        })
        .collect();
    Agent { id, agent_type, is_sdc: false, states }
}

fn scene(id: &str, agents: Vec<Agent>) -> Scene {
    Scene {
        scenario_id: id.into(),
        current_index: 10,
        objects_of_interest: agents.iter().take(2).map(|a| a.id).collect(),
        tracks_to_predict: vec![],
        implausible: vec![],
        agents,
        map_features: vec![],
        signals: vec![],
    }
}

/// The future of an agent shifted sideways by `dy`, at 10 Hz.
fn future(a: &Agent, dy: f64) -> Vec<[f64; 2]> {
    a.states[11..].iter().map(|s| [s.x, s.y + dy]).collect()
}

fn entry(s: &Scene, modes: &[(f64, f64)]) -> ScenarioPrediction {
    ScenarioPrediction {
        scenario_id: s.scenario_id.clone(),
        object_ids: vec![s.agents[0].id, s.agents[1].id],
        modes: modes
            .iter()
            .map(|&(dy, confidence)| JointMode {
                confidence,
                trajectories: vec![future(&s.agents[0], dy), future(&s.agents[1], 0.0)],
            })
            .collect(),
    }
}

fn scenes() -> Vec<Scene> {
    vec![
        scene("a", vec![agent(1, AgentType::Vehicle, 0.0, 12.0), agent(2, AgentType::Vehicle, 10.0, 12.0)]),
        scene("b", vec![agent(7, AgentType::Vehicle, 0.0, 12.0), agent(3, AgentType::Pedestrian, 10.0, 1.0)]),
    ]
}

fn breakdown<'a>(r: &'a MetricsReport, name: &str) -> &'a Breakdown {
    r.breakdowns.iter().find(|b| b.name == name).unwrap()
}

#[test]
fn exact_predictions_score_perfectly_and_absent_types_are_minus_one() {
    let scenes = scenes();
    let p =
        Predictions { scenarios: vec![entry(&scenes[0], &[(5.0, 0.3), (0.0, 0.7)]), entry(&scenes[1], &[(0.0, 1.0)])] };
    let r = score(&scenes, &p, &MetricsConfig::default()).unwrap();
    assert_eq!(r.breakdowns.len(), 9);
    assert_eq!(r.breakdowns[0].name, "TYPE_VEHICLE_5");
    assert_eq!(r.breakdowns[8].name, "TYPE_CYCLIST_15");
    for name in ["TYPE_VEHICLE_5", "TYPE_VEHICLE_15", "TYPE_PEDESTRIAN_9"] {
        let b = breakdown(&r, name);
        assert!(b.present, "{name}");
        assert_eq!((b.metrics.min_ade, b.metrics.min_fde, b.metrics.miss_rate), (0.0, 0.0, 0.0), "{name}");
        assert_eq!((b.metrics.map, b.metrics.soft_map, b.metrics.overlap_rate), (1.0, 1.0, 0.0), "{name}");
        assert_eq!(b.ap_by_trajectory_type, BTreeMap::from([("STRAIGHT".to_string(), 1.0)]), "{name}");
    }
    // No pair has a cyclist: the op's -1 for all metrics.
    let c = breakdown(&r, "TYPE_CYCLIST_9");
    assert!(!c.present);
    assert_eq!(c.metrics, MetricValues::ABSENT);
    assert_eq!(r.map_averaged, 1.0);
    assert_eq!(r.per_type_average_over_horizons["TYPE_CYCLIST"], MetricValues::ABSENT);
    assert_eq!(r.per_horizon_average_over_types["8s"].map, 1.0);
    assert_eq!(r.inputs.prediction_trajectory_shape, [2, 1, 2, 2, 16, 2]);
    assert_eq!(r.inputs.ground_truth_trajectory_shape, [2, 2, 91, 7]);
    // The layout round-trips.
    let back: MetricsReport = serde_json::from_str(&r.to_json()).unwrap();
    assert_eq!(back, r);
}

#[test]
fn confidence_order_across_scenes_drives_map() {
    let scenes = scenes();
    // Scene a: the miss (dy 5 m) is the more confident mode; scene b is
    // right. Pooled ranking for vehicles (both pairs count... b is a
    // pedestrian pair, so only a): FP 0.7 then TP 0.3: AP 1/2.
    let p =
        Predictions { scenarios: vec![entry(&scenes[0], &[(5.0, 0.7), (0.0, 0.3)]), entry(&scenes[1], &[(0.0, 1.0)])] };
    let r = score(&scenes, &p, &MetricsConfig::default()).unwrap();
    let v = breakdown(&r, "TYPE_VEHICLE_5");
    assert_eq!((v.metrics.miss_rate, v.metrics.map), (0.0, 0.5));
    assert_eq!(v.metrics.min_fde, 0.0);
    // minADE is the mean over the pair: the best mode has 0 for both.
    assert_eq!(v.metrics.min_ade, 0.0);
}

#[test]
fn padding_repeats_the_last_mode_at_confidence_zero() {
    let scenes = scenes();
    let p = Predictions {
        scenarios: vec![entry(&scenes[0], &[(0.0, 1.0), (5.0, 0.5), (5.0, 0.5)]), entry(&scenes[1], &[(0.0, 1.0)])],
    };
    let r = score(&scenes, &p, &MetricsConfig::default()).unwrap();
    assert_eq!(r.inputs.prediction_trajectory_shape[2], 3);
    assert_eq!(r.inputs.scenarios[1].num_modes, 1);
    assert_eq!(breakdown(&r, "TYPE_PEDESTRIAN_5").metrics.map, 1.0);
}

#[test]
fn errors_name_what_is_wrong() {
    let scenes = scenes();
    let config = MetricsConfig::default();
    let ok = || Predictions { scenarios: vec![entry(&scenes[0], &[(0.0, 1.0)])] };
    let err = |p: Predictions| score(&scenes, &p, &config).unwrap_err().to_string();

    let mut p = ok();
    p.scenarios[0].scenario_id = "zzz".into();
    assert_eq!(err(p), "scenarios[0]: scenario zzz is not among the scenes");

    let mut p = ok();
    p.scenarios.push(p.scenarios[0].clone());
    assert!(err(p).contains("already predicted by scenarios[0]"));

    let mut p = ok();
    p.scenarios[0].modes[0].trajectories[1].pop();
    assert_eq!(
        err(p),
        "scenarios[0] (scenario a).modes[0].trajectories[1]: 79 points, expected 80 (10 Hz, 0.1 s to 8.0 s ahead)"
    );

    let mut p = ok();
    p.scenarios[0].modes[0].trajectories[0][17][1] = f64::NAN;
    assert_eq!(err(p), "scenarios[0] (scenario a).modes[0].trajectories[0][17]: not a finite float32");

    let mut p = ok();
    p.scenarios[0].modes[0].trajectories[0][3][0] = 1e300;
    assert!(err(p).contains("trajectories[0][3]: not a finite float32"));

    let mut p = ok();
    p.scenarios[0].modes[0].confidence = f64::INFINITY;
    assert!(err(p).contains("modes[0].confidence: not a finite float32"));

    let mut p = ok();
    p.scenarios[0].modes[0].confidence = -0.5;
    assert!(err(p).contains("is negative"));

    let mut p = ok();
    p.scenarios[0].object_ids[1] = 99;
    assert_eq!(err(p), "scenarios[0] (scenario a).object_ids[1]: the scenario has no agent with id 99");

    let mut p = ok();
    p.scenarios[0].object_ids[1] = 1;
    assert!(err(p).contains("agent 1 is named twice"));

    let mut p = ok();
    p.scenarios[0].object_ids.push(2);
    assert!(err(p).contains("names 3 objects"));

    let mut p = ok();
    p.scenarios[0].modes[0].trajectories.pop();
    assert!(err(p).contains("1 trajectories, expected one per object (2)"));

    let mut p = ok();
    p.scenarios[0].modes.clear();
    assert!(err(p).contains("no joint modes"));

    let twice = vec![scenes[0].clone(), scenes[0].clone()];
    assert!(score(&twice, &ok(), &config).unwrap_err().to_string().contains("scenario a twice"));

    assert!(Predictions::from_json("{\"scenarios\": [{}]}").unwrap_err().to_string().starts_with("predictions:"));
}

#[test]
fn scene_displacements_are_what_score_averages() {
    let scenes = scenes();
    let config = MetricsConfig::default();
    // Agent 0 off by 3 m, 1 m and 6 m sideways in three modes; agent 1 exact:
    // joint FDE is the mean over the pair, so 1.5, 0.5 and 3 m; the best is
    // 0.5 m at every horizon (a constant offset), and ADE equals FDE.
    let p = entry(&scenes[0], &[(3.0, 0.5), (1.0, 0.2), (6.0, 0.3)]);
    let d = scene_displacements(&scenes[0], &p, &config).unwrap();
    assert_eq!(d.iter().map(|d| d.horizon_s).collect::<Vec<_>>(), [3.0, 5.0, 8.0]);
    for h in &d {
        assert_eq!(h.fde, [Some(1.5), Some(0.5), Some(3.0)], "{}", h.horizon_s);
        assert_eq!(h.ade, h.fde);
        assert_eq!((h.min_ade(), h.min_fde()), (Some(0.5), Some(0.5)));
    }
    // One scene scored: its breakdown's minFDE is this scene's.
    let r = score(&scenes, &Predictions { scenarios: vec![p.clone()] }, &config).unwrap();
    assert_eq!(breakdown(&r, "TYPE_VEHICLE_15").metrics.min_fde, d[2].min_fde().unwrap());

    // An invalid ground truth at 8 s makes no mode measurable there.
    let mut s = scenes[0].clone();
    s.agents[1].states[90].valid = false;
    let d = scene_displacements(&s, &p, &config).unwrap();
    assert_eq!((d[2].fde.clone(), d[2].min_fde()), (vec![None; 3], None));
    assert_eq!(d[0].min_fde(), Some(0.5));

    // Only the first max_predictions modes count, as in the mean.
    let few = MetricsConfig { max_predictions: 1, ..MetricsConfig::default() };
    assert_eq!(scene_displacements(&scenes[0], &p, &few).unwrap()[2].min_fde(), Some(1.5));
}

#[test]
fn scene_scores_resum_to_the_score_and_count_a_repeated_scene_again() {
    let mut scenes = scenes();
    scenes.push(scene("c", vec![agent(4, AgentType::Vehicle, 0.0, 10.0), agent(5, AgentType::Vehicle, 8.0, 10.0)]));
    // Scene a ranks a miss above its hit; b (pedestrians) and c are right.
    let p = Predictions {
        scenarios: vec![
            entry(&scenes[0], &[(5.0, 0.7), (0.0, 0.3)]),
            entry(&scenes[1], &[(0.0, 0.9)]),
            entry(&scenes[2], &[(0.0, 0.9)]),
        ],
    };
    let config = MetricsConfig::default();
    let whole = score(&scenes, &p, &config).unwrap();
    let (report, parts) = score_by_scene(&scenes, &p, &config).unwrap();
    assert_eq!(report, whole);
    assert_eq!(parts.len(), 3);
    assert_eq!(parts.map_averaged(0..3), whole.map_averaged);
    assert_eq!(parts.average(0..3), whole.average_over_present_breakdowns);
    // Only scene b (pedestrians): its breakdowns alone, all right.
    assert_eq!(parts.map_averaged([1]), 1.0);
    // a, b, c, a: the same as scoring a copy of a under another id.
    let mut copy = scenes[0].clone();
    copy.scenario_id = "a again".into();
    let mut copy_entry = p.scenarios[0].clone();
    copy_entry.scenario_id = copy.scenario_id.clone();
    scenes.push(copy);
    let mut tripled = p.clone();
    tripled.scenarios.push(copy_entry);
    let expected = score(&scenes, &tripled, &config).unwrap();
    assert_ne!(expected.map_averaged, whole.map_averaged, "the repeat changes the score");
    assert_eq!(parts.map_averaged([0, 1, 2, 0]), expected.map_averaged);
    assert_eq!(parts.average([0, 1, 2, 0]), expected.average_over_present_breakdowns);
}

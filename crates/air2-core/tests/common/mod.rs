//! Builders for native snapshots used across the integration tests.
#![allow(dead_code)]

use air2_core::proto::air2::v1 as api;

pub fn state(x: f64, y: f64, heading: f32) -> api::AgentState {
    api::AgentState { x, y, heading, velocity_x: 0.0, velocity_y: 0.0, length: 4.5, width: 2.0, valid: true }
}

/// An agent standing still at (x, y) for the whole history.
pub fn parked(id: i64, agent_type: api::AgentType, x: f64, y: f64, heading: f32) -> api::Agent {
    api::Agent { id, r#type: agent_type as i32, is_sdc: false, history: vec![state(x, y, heading); 11] }
}

pub fn lane(id: i64, points: &[(f64, f64)]) -> api::MapFeature {
    api::MapFeature {
        id,
        kind: api::MapFeatureKind::Lane as i32,
        womd_type: Some(api::map_feature::WomdType::LaneType(api::LaneType::SurfaceStreet as i32)),
        points: points.iter().map(|&(x, y)| api::Point2 { x, y }).collect(),
    }
}

/// Two vehicles and a lane: a valid scene.
pub fn two_cars() -> api::Scene {
    api::Scene {
        agents: vec![
            parked(1, api::AgentType::Vehicle, 100.0, 200.0, 0.3),
            parked(2, api::AgentType::Vehicle, 120.0, 210.0, -1.2),
        ],
        map_features: vec![lane(10, &[(90.0, 195.0), (140.0, 210.0)])],
        traffic_signals: vec![api::TrafficSignal { lane_id: 10, state: api::SignalState::Go as i32, stop_point: None }],
    }
}

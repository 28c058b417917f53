//! Trajectory shape buckets for mAP (the official `ClassifyTrack`).
//!
//! mAP is averaged over buckets so that a set dominated by straight driving
//! cannot hide poor turns. A joint prediction goes to one bucket: the
//! highest-priority shape of its agents' ground truth.

use super::ground_truth::Track;

/// Numbered as the official `TrajectoryType` enum.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum TrajectoryType {
    Stationary = 0,
    Straight = 1,
    StraightLeft = 2,
    StraightRight = 3,
    LeftUTurn = 4,
    LeftTurn = 5,
    RightUTurn = 6,
    RightTurn = 7,
}

impl TrajectoryType {
    pub const ALL: [TrajectoryType; 8] = [
        Self::Stationary,
        Self::Straight,
        Self::StraightLeft,
        Self::StraightRight,
        Self::LeftUTurn,
        Self::LeftTurn,
        Self::RightUTurn,
        Self::RightTurn,
    ];

    /// The official enum name.
    pub fn name(self) -> &'static str {
        match self {
            Self::Stationary => "STATIONARY",
            Self::Straight => "STRAIGHT",
            Self::StraightLeft => "STRAIGHT_LEFT",
            Self::StraightRight => "STRAIGHT_RIGHT",
            Self::LeftUTurn => "LEFT_U_TURN",
            Self::LeftTurn => "LEFT_TURN",
            Self::RightUTurn => "RIGHT_U_TURN",
            Self::RightTurn => "RIGHT_TURN",
        }
    }

    /// Which shape wins when the two agents of a pair differ (the official
    /// `GetTrajectoryTypePriority`): the rarer, harder manoeuvre.
    pub fn priority(self) -> u8 {
        match self {
            Self::Stationary => 0,
            Self::Straight => 1,
            Self::StraightRight => 2,
            Self::StraightLeft => 3,
            Self::RightTurn => 4,
            Self::LeftTurn => 5,
            Self::LeftUTurn => 6,
            Self::RightUTurn => 7,
        }
    }

    /// The bucket a shape is scored in: right U-turns are too rare for a
    /// bucket of their own and join right turns (as the official op does).
    pub fn bucket(self) -> TrajectoryType {
        if self == Self::RightUTurn { Self::RightTurn } else { self }
    }
}

/// Classifies a ground-truth track from the current step to its last valid
/// state; `None` when the current state or every later one is invalid.
///
/// Mirrors the official types: positions are double, headings and speeds
/// float, so the thresholds compare exactly as the op's do.
pub(crate) fn classify(track: &Track, current_step: usize) -> Option<TrajectoryType> {
    const MAX_SPEED_FOR_STATIONARY: f32 = 2.0;
    const MAX_DISPLACEMENT_FOR_STATIONARY: f64 = 3.0;
    const MAX_LATERAL_DISPLACEMENT_FOR_STRAIGHT: f64 = 2.5;
    const MIN_LONGITUDINAL_DISPLACEMENT_FOR_U_TURN: f32 = 0.0;
    const MAX_ABS_HEADING_DIFF_FOR_STRAIGHT: f32 = (std::f64::consts::PI / 6.0) as f32;

    let last = (current_step + 1..track.states.len()).rev().find(|&i| track.states[i].valid)?;
    let start = track.states.get(current_step).filter(|s| s.valid)?;
    let end = &track.states[last];

    let x_delta = f64::from(end.x) - f64::from(start.x);
    let y_delta = f64::from(end.y) - f64::from(start.y);
    let final_displacement = x_delta.hypot(y_delta);
    let heading_diff = normalize_angle(f64::from(end.heading - start.heading)) as f32;
    // The displacement in the agent's frame at the current step.
    let (sin, cos) = (-f64::from(start.heading)).sin_cos();
    let along = x_delta * cos - y_delta * sin;
    let across = x_delta * sin + y_delta * cos;
    let max_speed = start.speed().max(end.speed());
    let (dx, dy) = (along as f32, across as f32);

    if max_speed < MAX_SPEED_FOR_STATIONARY && final_displacement < MAX_DISPLACEMENT_FOR_STATIONARY {
        return Some(TrajectoryType::Stationary);
    }
    if heading_diff.abs() < MAX_ABS_HEADING_DIFF_FOR_STRAIGHT {
        if across.abs() < MAX_LATERAL_DISPLACEMENT_FOR_STRAIGHT {
            return Some(TrajectoryType::Straight);
        }
        return Some(if dy < 0.0 { TrajectoryType::StraightRight } else { TrajectoryType::StraightLeft });
    }
    Some(match (dy < 0.0, dx < MIN_LONGITUDINAL_DISPLACEMENT_FOR_U_TURN) {
        (true, true) => TrajectoryType::RightUTurn,
        (true, false) => TrajectoryType::RightTurn,
        (false, true) => TrajectoryType::LeftUTurn,
        (false, false) => TrajectoryType::LeftTurn,
    })
}

/// Wraps an angle to [-pi, pi).
fn normalize_angle(a: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    let r = (a + PI).rem_euclid(TAU) - PI;
    if r >= PI { r - TAU } else { r }
}

#[cfg(test)]
mod tests {
    use super::super::ground_truth::{State, Track};
    use super::*;
    use air2_core::scene::AgentType;

    /// A track that is valid at the current step 0 and at step 1, moving from
    /// the origin (heading 0, speed v0) to (x, y) with heading h and speed v1.
    fn track(v0: f32, x: f32, y: f32, h: f32, v1: f32) -> Track {
        let s = |x, y, heading, v| State { x, y, heading, velocity_x: v, valid: true, ..State::default() };
        Track { agent_type: AgentType::Vehicle, states: vec![s(0.0, 0.0, 0.0, v0), s(x, y, h, v1), State::default()] }
    }

    #[test]
    fn shapes() {
        use TrajectoryType::*;
        let deg = |d: f32| d.to_radians();
        assert_eq!(classify(&track(1.0, 2.0, 0.5, 0.0, 1.9), 0), Some(Stationary));
        // Slow but displaced 3 m or more: not stationary.
        assert_eq!(classify(&track(1.0, 3.0, 0.0, 0.0, 1.0), 0), Some(Straight));
        assert_eq!(classify(&track(10.0, 50.0, 2.4, deg(29.0), 10.0), 0), Some(Straight));
        assert_eq!(classify(&track(10.0, 50.0, 2.6, deg(10.0), 10.0), 0), Some(StraightLeft));
        assert_eq!(classify(&track(10.0, 50.0, -2.6, deg(-10.0), 10.0), 0), Some(StraightRight));
        assert_eq!(classify(&track(10.0, 20.0, 20.0, deg(90.0), 10.0), 0), Some(LeftTurn));
        assert_eq!(classify(&track(10.0, 20.0, -20.0, deg(-90.0), 10.0), 0), Some(RightTurn));
        assert_eq!(classify(&track(10.0, -1.0, 8.0, deg(180.0), 10.0), 0), Some(LeftUTurn));
        assert_eq!(classify(&track(10.0, -1.0, -8.0, deg(-180.0), 10.0), 0), Some(RightUTurn));
        assert_eq!(RightUTurn.bucket(), RightTurn);
    }

    #[test]
    fn needs_a_valid_current_and_later_state() {
        let mut t = track(10.0, 50.0, 0.0, 0.0, 10.0);
        t.states[1].valid = false;
        assert_eq!(classify(&t, 0), None);
        let mut t = track(10.0, 50.0, 0.0, 0.0, 10.0);
        t.states[0].valid = false;
        assert_eq!(classify(&t, 0), None);
    }

    #[test]
    fn priorities_order_the_rarer_shape_first() {
        use TrajectoryType::*;
        let order = [Stationary, Straight, StraightRight, StraightLeft, RightTurn, LeftTurn, LeftUTurn, RightUTurn];
        assert!(order.windows(2).all(|w| w[0].priority() < w[1].priority()));
        assert_eq!(normalize_angle(3.0 * std::f64::consts::PI), -std::f64::consts::PI);
    }
}

//! The agent frame (docs/method.md §1): origin at the agent's current centre, x
//! forward along its current heading, y to its left. Networks predict in it;
//! the trainer turns ground truth into it and the server turns predictions
//! back out of it, with this one pair of functions.

use crate::scene::{AgentType, FUTURE_STEPS, Scene, State};

/// The rotation between world axes and an agent's axes (x along its
/// heading, y to its left): the project's one world <-> agent rotation, used
/// by [`AgentFrame`], the features (`features`) and the raster's pixel
/// mapping (`raster::View`), so all three turn the same way. In f64: world
/// coordinates reach 1e7 m, where f32 keeps only metre precision.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rotation {
    cos: f64,
    sin: f64,
}

impl Rotation {
    pub fn of_heading(heading: f32) -> Self {
        let h = f64::from(heading);
        Self { cos: h.cos(), sin: h.sin() }
    }

    /// A world offset (or velocity) in the agent's axes.
    #[inline]
    pub fn to_agent(&self, dx: f64, dy: f64) -> (f64, f64) {
        (self.cos * dx + self.sin * dy, -self.sin * dx + self.cos * dy)
    }

    /// The world point at offset (u, v), in the agent's axes, from `origin`.
    #[inline]
    pub fn to_world(&self, origin: [f64; 2], u: f64, v: f64) -> [f64; 2] {
        [origin[0] + self.cos * u - self.sin * v, origin[1] + self.sin * u + self.cos * v]
    }

    /// The heading this rotation was made from, in (-pi, pi].
    pub fn heading(&self) -> f64 {
        self.sin.atan2(self.cos)
    }
}

/// A rigid transform between the world and one agent's frame.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AgentFrame {
    origin: [f64; 2],
    rotation: Rotation,
}

impl AgentFrame {
    pub fn new(current: &State) -> Self {
        Self { origin: [current.x, current.y], rotation: Rotation::of_heading(current.heading) }
    }

    /// World point -> agent frame (metres, f32: a few hundred metres at most).
    pub fn to_agent(&self, x: f64, y: f64) -> [f32; 2] {
        let (u, v) = self.rotation.to_agent(x - self.origin[0], y - self.origin[1]);
        [u as f32, v as f32]
    }

    /// Agent frame -> world point.
    pub fn to_world(&self, p: [f32; 2]) -> [f64; 2] {
        self.rotation.to_world(self.origin, f64::from(p[0]), f64::from(p[1]))
    }
}

/// The recorded future of an agent in its frame, with a validity mask
/// (steps past the end of the recording are invalid).
pub fn future_in_agent_frame(scene: &Scene, agent: usize) -> ([[f32; 2]; FUTURE_STEPS], [bool; FUTURE_STEPS]) {
    let frame = AgentFrame::new(&scene.current_state(agent));
    let future = scene.future(agent);
    let mut points = [[0.0; 2]; FUTURE_STEPS];
    let mut valid = [false; FUTURE_STEPS];
    for (t, s) in future.iter().enumerate() {
        if s.valid {
            points[t] = frame.to_agent(s.x, s.y);
            valid[t] = true;
        }
    }
    (points, valid)
}

/// One-hot agent type in head order (vehicle, pedestrian, cyclist); `None`
/// for types that are not predicted.
pub fn type_one_hot(t: AgentType) -> Option<[f32; 3]> {
    let i = AgentType::PREDICTED.iter().position(|&p| p == t)?;
    let mut v = [0.0; 3];
    v[i] = 1.0;
    Some(v)
}

/// Pair kinds of the joint heads, as in the authors' code.
pub const PAIR_KINDS: usize = 4;

/// The joint head a pair uses, from `agent`'s point of view: 0 vehicle–vehicle,
/// 1 a pair with the SDC, 2 vehicle–pedestrian, 3 anything else.
pub fn pair_kind(scene: &Scene, agent: usize, partner: usize) -> usize {
    let (a, b) = (&scene.agents[agent], &scene.agents[partner]);
    use AgentType::*;
    if a.is_sdc || b.is_sdc {
        1
    } else {
        match (a.agent_type, b.agent_type) {
            (Vehicle, Vehicle) => 0,
            (Vehicle, Pedestrian) | (Pedestrian, Vehicle) => 2,
            _ => 3,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frames_round_trip_and_put_forward_on_x_and_left_on_y() {
        let s = State { x: 1000.0, y: -2000.0, heading: 0.5, valid: true, ..State::INVALID };
        let f = AgentFrame::new(&s);
        let ahead = [1000.0 + 10.0 * 0.5f64.cos(), -2000.0 + 10.0 * 0.5f64.sin()];
        let p = f.to_agent(ahead[0], ahead[1]);
        assert!((p[0] - 10.0).abs() < 1e-4 && p[1].abs() < 1e-4, "{p:?}");
        let left = [1000.0 - 3.0 * 0.5f64.sin(), -2000.0 + 3.0 * 0.5f64.cos()];
        let q = f.to_agent(left[0], left[1]);
        assert!(q[0].abs() < 1e-4 && (q[1] - 3.0).abs() < 1e-4, "{q:?}");
        let w = f.to_world([12.5, -4.0]);
        let back = f.to_agent(w[0], w[1]);
        assert!((back[0] - 12.5).abs() < 1e-4 && (back[1] + 4.0).abs() < 1e-4);
    }

    #[test]
    fn one_hot_types() {
        assert_eq!(type_one_hot(AgentType::Pedestrian), Some([0.0, 1.0, 0.0]));
        assert_eq!(type_one_hot(AgentType::Other), None);
    }
}

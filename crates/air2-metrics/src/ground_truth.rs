//! Ground truth as the official op sees it.
//!
//! The op receives float32 tensors, so every ground-truth number is rounded
//! to f32 here exactly as the reference oracle did (positions included: at
//! several kilometres from the origin, f32 steps are about a millimetre, which
//! is visible at the 1e-4 tolerance the conformance test asks for).

use air2_core::scene::{AgentType, Scene};

/// One ground-truth state, in the op's precision.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub(crate) struct State {
    pub x: f32,
    pub y: f32,
    pub length: f32,
    pub width: f32,
    pub heading: f32,
    pub velocity_x: f32,
    pub velocity_y: f32,
    pub valid: bool,
}

impl State {
    /// Speed as the op computes it (`std::hypot` of two floats is a float).
    pub fn speed(&self) -> f32 {
        self.velocity_x.hypot(self.velocity_y)
    }
}

/// One agent of a scene: every state (history, now and future).
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct Track {
    pub agent_type: AgentType,
    pub states: Vec<State>,
}

impl Track {
    /// The state at a step; steps past the recording read as invalid.
    pub fn at(&self, step: usize) -> State {
        self.states.get(step).copied().unwrap_or_default()
    }
}

/// All agents of one scene in scene order (the op's rows).
pub(crate) fn tracks(scene: &Scene) -> Vec<Track> {
    scene
        .agents
        .iter()
        .map(|a| Track {
            agent_type: a.agent_type,
            states: a
                .states
                .iter()
                .map(|s| State {
                    x: s.x as f32,
                    y: s.y as f32,
                    length: s.length,
                    width: s.width,
                    heading: s.heading,
                    velocity_x: s.velocity_x,
                    velocity_y: s.velocity_y,
                    valid: s.valid,
                })
                .collect(),
        })
        .collect()
}

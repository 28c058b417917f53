//! The past-state feature vector of one agent (docs/method.md §3): its last 10 steps
//! in its own frame, its size, heading changes, velocities, the SDC flag and a
//! validity mask per past step.
//!
//! The networks' expert heads take this vector beside the image. The trainer
//! and the server both call [`agent_features`], and the layout travels in the
//! model's metadata as a [`FeatureLayout`], so a server refuses a model built
//! for a different vector instead of feeding it silently wrong numbers.
//!
//! Agent frame (docs/method.md §1): origin at the agent's current centre, x forward
//! along its current heading, y to its left. Values are raw SI units (metres,
//! radians, m/s); any normalisation belongs inside the network, where it is
//! exported with the weights.

use serde::{Deserialize, Serialize};

use crate::scene::{HISTORY_STEPS, Scene, State, wrap_angle};

/// Past steps in the vector: the history without the current step, which is
/// the frame's origin (its position and heading delta are always 0).
pub const PAST_STEPS: usize = HISTORY_STEPS - 1;

/// Length of the feature vector of [`FeatureLayout::current`].
pub const FEATURE_LEN: usize = FeatureLayout::current().len();

/// A contiguous run of the feature vector.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Slot {
    pub offset: usize,
    pub len: usize,
}

impl Slot {
    pub const fn end(&self) -> usize {
        self.offset + self.len
    }

    pub fn range(&self) -> std::ops::Range<usize> {
        self.offset..self.end()
    }
}

/// Where each feature sits in the vector. Per-step slots are oldest first
/// (index 0 = 1.0 s ago, index 9 = 0.1 s ago). Invalid past steps hold 0 in
/// every per-step slot and 0 in `mask`.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FeatureLayout {
    /// Past steps per per-step slot.
    pub past_steps: usize,
    /// Position x in the agent frame, metres.
    pub past_x: Slot,
    /// Position y in the agent frame, metres.
    pub past_y: Slot,
    /// Mean box length over the valid history steps (current included), metres.
    pub mean_length: Slot,
    /// Mean box width over the valid history steps (current included), metres.
    pub mean_width: Slot,
    /// Heading minus the current heading, wrapped to (-pi, pi], radians.
    pub heading_delta: Slot,
    /// Velocity rotated into the agent frame, x, m/s.
    pub velocity_x: Slot,
    /// Velocity rotated into the agent frame, y, m/s.
    pub velocity_y: Slot,
    /// 1 for the self-driving car, else 0.
    pub is_sdc: Slot,
    /// 1 where the past step is valid, else 0. Part of the same vector so
    /// the network input is one tensor and the mask cannot be dropped.
    pub mask: Slot,
}

impl FeatureLayout {
    /// The layout [`agent_features`] computes.
    pub const fn current() -> Self {
        const fn next(prev: Slot, len: usize) -> Slot {
            Slot { offset: prev.end(), len }
        }
        let past_x = Slot { offset: 0, len: PAST_STEPS };
        let past_y = next(past_x, PAST_STEPS);
        let mean_length = next(past_y, 1);
        let mean_width = next(mean_length, 1);
        let heading_delta = next(mean_width, PAST_STEPS);
        let velocity_x = next(heading_delta, PAST_STEPS);
        let velocity_y = next(velocity_x, PAST_STEPS);
        let is_sdc = next(velocity_y, 1);
        let mask = next(is_sdc, PAST_STEPS);
        FeatureLayout {
            past_steps: PAST_STEPS,
            past_x,
            past_y,
            mean_length,
            mean_width,
            heading_delta,
            velocity_x,
            velocity_y,
            is_sdc,
            mask,
        }
    }

    /// Slots by name, in vector order.
    pub fn slots(&self) -> [(&'static str, Slot); 9] {
        [
            ("past_x", self.past_x),
            ("past_y", self.past_y),
            ("mean_length", self.mean_length),
            ("mean_width", self.mean_width),
            ("heading_delta", self.heading_delta),
            ("velocity_x", self.velocity_x),
            ("velocity_y", self.velocity_y),
            ("is_sdc", self.is_sdc),
            ("mask", self.mask),
        ]
    }

    /// Length of the vector: the end of the furthest slot.
    pub const fn len(&self) -> usize {
        let ends = [
            self.past_x.end(),
            self.past_y.end(),
            self.mean_length.end(),
            self.mean_width.end(),
            self.heading_delta.end(),
            self.velocity_x.end(),
            self.velocity_y.end(),
            self.is_sdc.end(),
            self.mask.end(),
        ];
        let mut max = 0;
        let mut i = 0;
        while i < ends.len() {
            if ends[i] > max {
                max = ends[i];
            }
            i += 1;
        }
        max
    }

    pub const fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// The feature vector of one agent, laid out as [`FeatureLayout::current`].
#[derive(Clone, Debug, PartialEq)]
pub struct AgentFeatures {
    pub values: [f32; FEATURE_LEN],
}

impl AgentFeatures {
    pub fn as_slice(&self) -> &[f32] {
        &self.values
    }

    /// The named slot of the vector.
    pub fn slot(&self, slot: Slot) -> &[f32] {
        &self.values[slot.range()]
    }

    /// The per-past-step validity mask (1 valid, 0 invalid), oldest first.
    pub fn mask(&self) -> &[f32] {
        self.slot(FeatureLayout::current().mask)
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FeatureError {
    #[error("agent index {index} is not in the scene ({count} agents)")]
    NoSuchAgent { index: usize, count: usize },
    #[error("agent {id} has no valid state at the current time")]
    InvalidCurrentState { id: i64 },
}

/// Computes the past-state feature vector of `scene.agents[agent]`.
pub fn agent_features(scene: &Scene, agent: usize) -> Result<AgentFeatures, FeatureError> {
    let Some(a) = scene.agents.get(agent) else {
        return Err(FeatureError::NoSuchAgent { index: agent, count: scene.agents.len() });
    };
    let history = scene.history(agent);
    let now = history[HISTORY_STEPS - 1];
    if !now.valid {
        return Err(FeatureError::InvalidCurrentState { id: a.id });
    }

    let layout = FeatureLayout::current();
    let mut v = [0.0f32; FEATURE_LEN];
    // The offsets are small and fit f32 once rotated (in f64).
    let rotation = crate::frame::Rotation::of_heading(now.heading);
    let to_agent = |dx: f64, dy: f64| rotation.to_agent(dx, dy);

    for (i, st) in history[..PAST_STEPS].iter().enumerate() {
        if !st.valid {
            continue;
        }
        let (x, y) = to_agent(st.x - now.x, st.y - now.y);
        let (vx, vy) = to_agent(f64::from(st.velocity_x), f64::from(st.velocity_y));
        v[layout.past_x.offset + i] = x as f32;
        v[layout.past_y.offset + i] = y as f32;
        v[layout.heading_delta.offset + i] = wrap_angle(st.heading - now.heading);
        v[layout.velocity_x.offset + i] = vx as f32;
        v[layout.velocity_y.offset + i] = vy as f32;
        v[layout.mask.offset + i] = 1.0;
    }

    // Averaged because box sizes are noisy from frame to frame; the current
    // step is valid, so the count is at least 1.
    let valid: Vec<&State> = history.iter().filter(|s| s.valid).collect();
    let n = valid.len() as f32;
    v[layout.mean_length.offset] = valid.iter().map(|s| s.length).sum::<f32>() / n;
    v[layout.mean_width.offset] = valid.iter().map(|s| s.width).sum::<f32>() / n;
    v[layout.is_sdc.offset] = if a.is_sdc { 1.0 } else { 0.0 };

    Ok(AgentFeatures { values: v })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{Agent, AgentType};

    const L: FeatureLayout = FeatureLayout::current();

    fn scene(agents: Vec<Agent>) -> Scene {
        Scene {
            scenario_id: "features".into(),
            current_index: HISTORY_STEPS - 1,
            agents,
            map_features: vec![],
            signals: vec![],
            objects_of_interest: vec![],
            tracks_to_predict: vec![],
            implausible: vec![],
        }
    }

    /// An agent driving straight at `speed` along `heading`, through (x0, y0)
    /// at the current step.
    fn straight(id: i64, x0: f64, y0: f64, heading: f32, speed: f32) -> Agent {
        let states = (0..HISTORY_STEPS)
            .map(|t| {
                let dt = (t as f64 - (HISTORY_STEPS - 1) as f64) * 0.1;
                let (s, c) = f64::from(heading).sin_cos();
                State {
                    x: x0 + c * f64::from(speed) * dt,
                    y: y0 + s * f64::from(speed) * dt,
                    heading,
                    velocity_x: (c * f64::from(speed)) as f32,
                    velocity_y: (s * f64::from(speed)) as f32,
                    length: 4.5,
                    width: 2.0,
                    valid: true,
                }
            })
            .collect();
        Agent { id, agent_type: AgentType::Vehicle, is_sdc: false, states }
    }

    /// A curving, accelerating agent with varying box sizes.
    fn wiggly(id: i64) -> Agent {
        let states = (0..HISTORY_STEPS)
            .map(|t| {
                let f = t as f32;
                State {
                    x: 1000.0 + f64::from(f * f * 0.3),
                    y: -500.0 + f64::from((f * 0.7).sin() * 2.0),
                    heading: wrap_angle(2.9 + 0.08 * f),
                    velocity_x: 3.0 + f,
                    velocity_y: (f * 0.5).cos(),
                    length: 4.0 + 0.05 * f,
                    width: 1.8 + 0.01 * f,
                    valid: true,
                }
            })
            .collect();
        Agent { id, agent_type: AgentType::Cyclist, is_sdc: false, states }
    }

    fn close(a: &[f32], b: &[f32], tol: f32) -> bool {
        a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() <= tol)
    }

    #[test]
    fn layout_is_contiguous_and_matches_the_documented_counts() {
        let mut at = 0;
        for (name, slot) in L.slots() {
            assert_eq!(slot.offset, at, "{name}");
            at = slot.end();
        }
        assert_eq!(at, L.len());
        assert_eq!(L.len(), 10 + 10 + 2 + 10 + 10 + 10 + 1 + 10);
        assert_eq!(FEATURE_LEN, L.len());
        assert!(!L.is_empty());
        let json = serde_json::to_string(&L).unwrap();
        assert_eq!(serde_json::from_str::<FeatureLayout>(&json).unwrap(), L);
        let mut other = L.clone();
        other.mask.len = 11;
        assert_ne!(other, L);
        assert_ne!(other.len(), L.len());
    }

    #[test]
    fn straight_driving_agent() {
        let speed = 10.0;
        let s = scene(vec![straight(7, 123.0, -45.0, 0.7, speed)]);
        let f = agent_features(&s, 0).unwrap();
        let xs = f.slot(L.past_x);
        assert!(xs.iter().all(|&x| x < 0.0), "{xs:?}");
        assert!(xs.windows(2).all(|w| w[0] < w[1]), "{xs:?}");
        // 0.1 s ago the agent was speed * 0.1 m behind; 1 s ago, speed * 1 m.
        assert!((xs[9] + speed * 0.1).abs() < 1e-3 && (xs[0] + speed).abs() < 1e-3, "{xs:?}");
        assert!(close(f.slot(L.past_y), &[0.0; 10], 1e-4));
        assert!(close(f.slot(L.heading_delta), &[0.0; 10], 1e-6));
        assert!(close(f.slot(L.velocity_x), &[speed; 10], 1e-4));
        assert!(close(f.slot(L.velocity_y), &[0.0; 10], 1e-4));
        assert_eq!(f.slot(L.mean_length), [4.5]);
        assert_eq!(f.slot(L.mean_width), [2.0]);
        assert_eq!(f.mask(), [1.0; 10]);
        assert_eq!(f.slot(L.is_sdc), [0.0]);
    }

    #[test]
    fn agent_on_its_left_is_positive_y() {
        // Heading north (+y world), so world west (-x) is the agent's left:
        // past positions due west of now must come out at agent-frame +y.
        let mut a = straight(1, 0.0, 0.0, std::f32::consts::FRAC_PI_2, 0.0);
        for (t, st) in a.states.iter_mut().enumerate().take(PAST_STEPS) {
            st.x = -((PAST_STEPS - t) as f64);
        }
        let f = agent_features(&scene(vec![a]), 0).unwrap();
        let ys = f.slot(L.past_y);
        assert!((ys[0] - 10.0).abs() < 1e-4 && (ys[9] - 1.0).abs() < 1e-4, "{ys:?}");
        assert!(close(f.slot(L.past_x), &[0.0; 10], 1e-4));
    }

    #[test]
    fn heading_delta_wraps_across_pi() {
        let mut a = straight(1, 0.0, 0.0, 3.1, 5.0);
        a.states[0].heading = -3.1;
        let f = agent_features(&scene(vec![a]), 0).unwrap();
        let d = f.slot(L.heading_delta)[0];
        let expect = std::f32::consts::TAU - 6.2;
        assert!((d - expect).abs() < 1e-5, "{d}");
    }

    #[test]
    fn rotating_and_translating_the_world_changes_nothing() {
        let agents = vec![wiggly(1), straight(2, -20.0, 30.0, -2.0, 7.0)];
        let base = scene(agents.clone());
        for &(theta, tx, ty) in
            &[(0.9f64, 5000.0f64, -3000.0f64), (-2.5, -1.0e6, 2.0e5), (std::f64::consts::PI, 0.0, 0.0)]
        {
            let (s, c) = theta.sin_cos();
            let mut moved = base.clone();
            for a in &mut moved.agents {
                for st in &mut a.states {
                    let (x, y) = (st.x, st.y);
                    st.x = c * x - s * y + tx;
                    st.y = s * x + c * y + ty;
                    let (vx, vy) = (f64::from(st.velocity_x), f64::from(st.velocity_y));
                    st.velocity_x = (c * vx - s * vy) as f32;
                    st.velocity_y = (s * vx + c * vy) as f32;
                    st.heading = wrap_angle(st.heading + theta as f32);
                }
            }
            for i in 0..agents.len() {
                let a = agent_features(&base, i).unwrap();
                let b = agent_features(&moved, i).unwrap();
                assert!(close(a.as_slice(), b.as_slice(), 2e-3), "theta {theta}, agent {i}:\n{a:?}\n{b:?}");
            }
        }
    }

    #[test]
    fn invalid_steps_are_zero_and_masked() {
        let mut a = wiggly(3);
        for t in [0usize, 1, 4] {
            // Garbage that must not leak into any slot or the size means.
            a.states[t] = State { length: 40.0, width: 40.0, valid: false, ..a.states[t] };
        }
        let f = agent_features(&scene(vec![a.clone()]), 0).unwrap();
        let mask = f.mask();
        for (t, &m) in mask.iter().enumerate() {
            let invalid = [0, 1, 4].contains(&t);
            assert_eq!(m, if invalid { 0.0 } else { 1.0 }, "step {t}");
            for slot in [L.past_x, L.past_y, L.heading_delta, L.velocity_x, L.velocity_y] {
                let v = f.slot(slot)[t];
                if invalid {
                    assert_eq!(v, 0.0, "step {t}");
                }
            }
        }
        assert_ne!(f.slot(L.velocity_x)[2], 0.0);
        let valid: Vec<&State> = a.states.iter().filter(|s| s.valid).collect();
        let mean_len = valid.iter().map(|s| s.length).sum::<f32>() / valid.len() as f32;
        assert!((f.slot(L.mean_length)[0] - mean_len).abs() < 1e-5);
        assert!(f.slot(L.mean_width)[0] < 2.0);
    }

    #[test]
    fn steps_before_the_recording_are_invalid() {
        // Only 4 states recorded: now is index 3, 7 past steps never existed.
        let mut a = straight(1, 0.0, 0.0, 0.0, 3.0);
        a.states.drain(..7);
        let mut s = scene(vec![a]);
        s.current_index = 3;
        let f = agent_features(&s, 0).unwrap();
        assert_eq!(f.mask(), [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0]);
        assert!((f.slot(L.past_x)[7] + 0.9).abs() < 1e-4);
    }

    #[test]
    fn sdc_flag() {
        let mut sdc = straight(1, 0.0, 0.0, 0.0, 3.0);
        sdc.is_sdc = true;
        let s = scene(vec![sdc, straight(2, 9.0, 9.0, 1.0, 3.0)]);
        assert_eq!(agent_features(&s, 0).unwrap().slot(L.is_sdc), [1.0]);
        assert_eq!(agent_features(&s, 1).unwrap().slot(L.is_sdc), [0.0]);
    }

    #[test]
    fn bad_agents_are_errors() {
        let mut a = straight(42, 0.0, 0.0, 0.0, 3.0);
        a.states[HISTORY_STEPS - 1].valid = false;
        let s = scene(vec![a]);
        assert_eq!(agent_features(&s, 0), Err(FeatureError::InvalidCurrentState { id: 42 }));
        assert_eq!(agent_features(&s, 1), Err(FeatureError::NoSuchAgent { index: 1, count: 1 }));
    }
}

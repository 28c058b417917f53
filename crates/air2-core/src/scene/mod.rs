//! The scene: road users with their states, the static map and the signal
//! states at the current time, in one world frame.
//!
//! Two wire formats become a [`Scene`]: the planner's native snapshot
//! (`air2.v1.Scene`, see [`snapshot`]) and a recorded WOMD `Scenario` (see
//! [`womd`]). Both converters validate as they go (see [`validate`]), so a
//! `Scene` that exists is one the rasterizer and the networks can take:
//! finite numbers, sane sizes, unique ids, counts within limits.
//!
//! # Physically impossible states
//!
//! Real perception glitches: a track of a real WOMD scene may, for one step,
//! report a speed no road user reaches or a box longer than any truck, while
//! every number is finite and the track's other states are fine. Refusing
//! the whole scene for one such state cost the planner a prediction cycle
//! and the evaluation a whole file, for a state that is most often on some
//! car nobody asked about. So the two converters tell malformed input from
//! impossible measurements:
//!
//! - *Malformed* (NaN or infinite numbers, coordinates beyond the limit,
//!   box sizes of zero or less, wrong counts, unknown enums, duplicate ids,
//!   dangling indices) is refused, as a bug of the sender.
//! - *Impossible* (speed above [`Limits::max_speed`], box length or width
//!   above [`Limits::max_box_size`]) is not an error: the state is marked
//!   invalid (`valid = false`, so it is neither drawn nor used as a feature
//!   or a training target, like a step the agent was not observed at) and
//!   recorded in [`Scene::implausible`] with the field an error would have
//!   named.
//! - An agent to be predicted is still refused for an impossible state in
//!   the history the models read (the last [`HISTORY_STEPS`] states up to
//!   now): its prediction would start from a state we know is wrong.
//!   [`Scene::resolve_targets`] and [`Scene::resolve_pair`], the only ways
//!   the service and the trainer pick agents to predict, apply that rule,
//!   so serving and training treat the same record the same way.

pub mod decode;
pub mod snapshot;
pub mod to_snapshot;
pub mod validate;
pub mod wire;
pub mod womd;

pub use to_snapshot::womd_to_snapshot;
pub use validate::{Limits, SceneError};

/// States in a history: 10 past steps plus the current one, at 10 Hz.
pub const HISTORY_STEPS: usize = 11;
/// Predicted steps: t = 0.1 … 8.0 s at 10 Hz.
pub const FUTURE_STEPS: usize = 80;
/// Seconds between steps.
pub const STEP_SECONDS: f64 = 0.1;

/// Object types, numbered as WOMD's `Track.ObjectType`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AgentType {
    Vehicle = 1,
    Pedestrian = 2,
    Cyclist = 3,
    /// Drawn as context; never predicted.
    Other = 4,
}

impl AgentType {
    /// The three types the models predict, in head order.
    pub const PREDICTED: [AgentType; 3] = [AgentType::Vehicle, AgentType::Pedestrian, AgentType::Cyclist];

    pub fn from_code(code: i32) -> Option<Self> {
        Some(match code {
            1 => Self::Vehicle,
            2 => Self::Pedestrian,
            3 => Self::Cyclist,
            4 => Self::Other,
            _ => return None,
        })
    }

    pub fn code(self) -> i32 {
        self as i32
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Vehicle => "vehicle",
            Self::Pedestrian => "pedestrian",
            Self::Cyclist => "cyclist",
            Self::Other => "other",
        }
    }

    pub fn is_predicted(self) -> bool {
        self != Self::Other
    }
}

/// One observed box state, world frame.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct State {
    pub x: f64,
    pub y: f64,
    /// Radians, counter-clockwise from +x, wrapped to (-pi, pi].
    pub heading: f32,
    pub velocity_x: f32,
    pub velocity_y: f32,
    pub length: f32,
    pub width: f32,
    pub valid: bool,
}

impl State {
    pub const INVALID: State =
        State { x: 0.0, y: 0.0, heading: 0.0, velocity_x: 0.0, velocity_y: 0.0, length: 0.0, width: 0.0, valid: false };

    pub fn speed(&self) -> f32 {
        self.velocity_x.hypot(self.velocity_y)
    }

    /// The next [`FUTURE_STEPS`] positions at constant velocity (t = 0.1 … 8.0 s).
    pub fn constant_velocity_future(&self) -> Vec<[f64; 2]> {
        (1..=FUTURE_STEPS)
            .map(|i| {
                let t = i as f64 * STEP_SECONDS;
                [self.x + f64::from(self.velocity_x) * t, self.y + f64::from(self.velocity_y) * t]
            })
            .collect()
    }
}

/// A road user and its states (history, and the future where known).
#[derive(Clone, Debug, PartialEq)]
pub struct Agent {
    pub id: i64,
    pub agent_type: AgentType,
    pub is_sdc: bool,
    /// One state per scene time step; `Scene::current_index` is "now".
    pub states: Vec<State>,
}

/// Lane types, numbered as WOMD's `LaneCenter.LaneType`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum LaneType {
    Undefined = 0,
    Freeway = 1,
    SurfaceStreet = 2,
    BikeLane = 3,
}

/// Road line types, numbered as WOMD's `RoadLine.RoadLineType`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum RoadLineType {
    Unknown = 0,
    BrokenSingleWhite = 1,
    SolidSingleWhite = 2,
    SolidDoubleWhite = 3,
    BrokenSingleYellow = 4,
    BrokenDoubleYellow = 5,
    SolidSingleYellow = 6,
    SolidDoubleYellow = 7,
    PassingDoubleYellow = 8,
}

/// Road edge types, numbered as WOMD's `RoadEdge.RoadEdgeType`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum RoadEdgeType {
    Unknown = 0,
    Boundary = 1,
    Median = 2,
}

impl LaneType {
    pub fn from_code(code: i32) -> Option<Self> {
        [Self::Undefined, Self::Freeway, Self::SurfaceStreet, Self::BikeLane].get(usize::try_from(code).ok()?).copied()
    }
}

impl RoadLineType {
    pub const ALL: [RoadLineType; 9] = [
        Self::Unknown,
        Self::BrokenSingleWhite,
        Self::SolidSingleWhite,
        Self::SolidDoubleWhite,
        Self::BrokenSingleYellow,
        Self::BrokenDoubleYellow,
        Self::SolidSingleYellow,
        Self::SolidDoubleYellow,
        Self::PassingDoubleYellow,
    ];

    pub fn from_code(code: i32) -> Option<Self> {
        Self::ALL.get(usize::try_from(code).ok()?).copied()
    }
}

impl RoadEdgeType {
    pub fn from_code(code: i32) -> Option<Self> {
        [Self::Unknown, Self::Boundary, Self::Median].get(usize::try_from(code).ok()?).copied()
    }
}

/// What a map feature is, with its WOMD type.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum FeatureKind {
    Lane(LaneType),
    RoadLine(RoadLineType),
    RoadEdge(RoadEdgeType),
    StopSign,
    Crosswalk,
    SpeedBump,
    Driveway,
}

impl FeatureKind {
    /// Polygons are closed: their last point joins the first.
    pub fn is_polygon(self) -> bool {
        matches!(self, Self::Crosswalk | Self::SpeedBump | Self::Driveway)
    }
}

/// Axis-aligned bounds of a feature, world frame; used to cull the map.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Bounds {
    pub min_x: f64,
    pub min_y: f64,
    pub max_x: f64,
    pub max_y: f64,
}

impl Bounds {
    pub fn of(points: &[[f64; 2]]) -> Bounds {
        let mut b =
            Bounds { min_x: f64::INFINITY, min_y: f64::INFINITY, max_x: f64::NEG_INFINITY, max_y: f64::NEG_INFINITY };
        for &[x, y] in points {
            b.min_x = b.min_x.min(x);
            b.min_y = b.min_y.min(y);
            b.max_x = b.max_x.max(x);
            b.max_y = b.max_y.max(y);
        }
        b
    }

    pub fn intersects(&self, o: &Bounds) -> bool {
        self.min_x <= o.max_x && o.min_x <= self.max_x && self.min_y <= o.max_y && o.min_y <= self.max_y
    }
}

/// A static map element: a polyline, a polygon, or (stop sign) a point.
#[derive(Clone, Debug, PartialEq)]
pub struct MapFeature {
    pub id: i64,
    pub kind: FeatureKind,
    pub points: Vec<[f64; 2]>,
    pub bounds: Bounds,
}

impl MapFeature {
    pub fn new(id: i64, kind: FeatureKind, points: Vec<[f64; 2]>) -> Self {
        let bounds = Bounds::of(&points);
        Self { id, kind, points, bounds }
    }
}

/// Traffic signal states, numbered as WOMD's `TrafficSignalLaneState.State`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum SignalState {
    Unknown = 0,
    ArrowStop = 1,
    ArrowCaution = 2,
    ArrowGo = 3,
    Stop = 4,
    Caution = 5,
    Go = 6,
    FlashingStop = 7,
    FlashingCaution = 8,
}

impl SignalState {
    pub fn from_code(code: i32) -> Option<Self> {
        [
            Self::Unknown,
            Self::ArrowStop,
            Self::ArrowCaution,
            Self::ArrowGo,
            Self::Stop,
            Self::Caution,
            Self::Go,
            Self::FlashingStop,
            Self::FlashingCaution,
        ]
        .get(usize::try_from(code).ok()?)
        .copied()
    }
}

/// The state of the signal controlling one lane, at the current time.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Signal {
    pub lane_id: i64,
    pub state: SignalState,
}

/// A state that was well-formed but physically impossible (see the module
/// documentation): the converter turned it into an invalid state.
#[derive(Clone, Debug, PartialEq)]
pub struct ImplausibleState {
    /// Index into `Scene::agents`.
    pub agent: usize,
    /// Index into that agent's `states`.
    pub step: usize,
    /// The request path of the offending value, as an error would name it,
    /// e.g. `scene.snapshot.agents[3].history[10].velocity_x`.
    pub field: String,
    /// What was impossible about it, e.g. `speed 108 m/s exceeds the limit
    /// of 100 m/s`.
    pub reason: String,
}

/// A validated scene.
#[derive(Clone, Debug, PartialEq)]
pub struct Scene {
    /// WOMD scenario id, or empty for a snapshot.
    pub scenario_id: String,
    /// Index of "now" in every agent's `states`.
    pub current_index: usize,
    pub agents: Vec<Agent>,
    pub map_features: Vec<MapFeature>,
    /// Signal states at the current time.
    pub signals: Vec<Signal>,
    /// WOMD `objects_of_interest` (agent ids); empty for a snapshot.
    pub objects_of_interest: Vec<i64>,
    /// WOMD `tracks_to_predict` as agent ids; empty for a snapshot.
    pub tracks_to_predict: Vec<i64>,
    /// States that were physically impossible and are now invalid, by agent
    /// then step (see the module documentation).
    pub implausible: Vec<ImplausibleState>,
}

impl Scene {
    pub fn agent_index(&self, id: i64) -> Option<usize> {
        self.agents.iter().position(|a| a.id == id)
    }

    /// The agent's state at the current time.
    pub fn current_state(&self, agent: usize) -> State {
        self.agents[agent].states.get(self.current_index).copied().unwrap_or(State::INVALID)
    }

    /// The 11 history states (oldest first, last = now); steps before the
    /// start of the recording are invalid.
    pub fn history(&self, agent: usize) -> [State; HISTORY_STEPS] {
        let states = &self.agents[agent].states;
        std::array::from_fn(|i| {
            (self.current_index + i + 1)
                .checked_sub(HISTORY_STEPS)
                .and_then(|t| states.get(t))
                .copied()
                .unwrap_or(State::INVALID)
        })
    }

    /// The recorded future (up to 80 states after now); empty for a snapshot.
    pub fn future(&self, agent: usize) -> &[State] {
        let states = &self.agents[agent].states;
        let start = (self.current_index + 1).min(states.len());
        &states[start..(start + FUTURE_STEPS).min(states.len())]
    }

    /// How many states the converter found physically impossible and turned
    /// invalid: what a response reports as `implausible_states_ignored`.
    /// Once the agents to predict are resolved, none of these is in their
    /// history, so all are of other agents, or in a record's future, which
    /// the server does not read.
    pub fn implausible_count(&self) -> usize {
        self.implausible.len()
    }

    /// The first physically impossible state of `agent` among the history
    /// states the models read (the last [`HISTORY_STEPS`] up to now), if any.
    /// An agent with one cannot be predicted; one in its future only makes
    /// that step unobserved (not a training target, not scored).
    pub fn implausible_in_history(&self, agent: usize) -> Option<&ImplausibleState> {
        let first = (self.current_index + 1).saturating_sub(HISTORY_STEPS);
        self.implausible.iter().find(|r| r.agent == agent && (first..=self.current_index).contains(&r.step))
    }

    /// Resolves the ids of agents to predict, checking that each exists, is
    /// distinct, is of a predicted type, has no physically impossible state
    /// in its history and is valid now. `field` names the request field the
    /// ids came from, for errors; an impossible state is refused with its
    /// own field named (`scene.snapshot.agents[1].history[10].velocity_x`),
    /// since that is what the client has to fix.
    pub fn resolve_targets(&self, ids: &[i64], field: &str) -> Result<Vec<usize>, SceneError> {
        let mut out = Vec::with_capacity(ids.len());
        for (i, &id) in ids.iter().enumerate() {
            let at = || format!("{field}[{i}]");
            if let Some(j) = ids[..i].iter().position(|&o| o == id) {
                return Err(SceneError::invalid(at(), format!("agent {id} is already named by {field}[{j}]")));
            }
            let idx = self
                .agent_index(id)
                .ok_or_else(|| SceneError::invalid(at(), format!("no agent with id {id} in the scene")))?;
            let agent = &self.agents[idx];
            if !agent.agent_type.is_predicted() {
                return Err(SceneError::invalid(
                    at(),
                    format!("agent {id} is of type other; only vehicles, pedestrians and cyclists are predicted"),
                ));
            }
            // Before the validity check: an impossible current state is
            // invalid now, and "no valid state" would hide why.
            if let Some(r) = self.implausible_in_history(idx) {
                return Err(SceneError::invalid(
                    r.field.clone(),
                    format!(
                        "{} (agent {id}, named by {}, is to be predicted; only states of other agents may be \
                         physically impossible)",
                        r.reason,
                        at()
                    ),
                ));
            }
            if !self.current_state(idx).valid {
                return Err(SceneError::invalid(at(), format!("agent {id} has no valid state at the current time")));
            }
            out.push(idx);
        }
        Ok(out)
    }

    /// Resolves the interacting pair: exactly two distinct predictable agents,
    /// by the rules of [`Scene::resolve_targets`].
    pub fn resolve_pair(&self, ids: &[i64], field: &str) -> Result<[usize; 2], SceneError> {
        if ids.len() != 2 {
            return Err(SceneError::invalid(field, format!("must name exactly 2 agents, got {}", ids.len())));
        }
        let v = self.resolve_targets(ids, field)?;
        Ok([v[0], v[1]])
    }

    /// The pair a recorded scene is about, for the tools that pick it
    /// themselves (`air2 predict` without `--agents`, the trainer's `eval`
    /// and `stats`): its `objects_of_interest`, or where it names none (as
    /// WOMD's non-interactive scenes), the first two of its
    /// `tracks_to_predict`; resolved by [`Scene::resolve_pair`].
    pub fn interacting_pair(&self) -> Result<[usize; 2], SceneError> {
        if !self.objects_of_interest.is_empty() {
            return self.resolve_pair(&self.objects_of_interest, "objects_of_interest");
        }
        if self.tracks_to_predict.len() < 2 {
            return Err(SceneError::invalid(
                "objects_of_interest",
                format!("is empty, and tracks_to_predict names {} agent(s): no pair", self.tracks_to_predict.len()),
            ));
        }
        self.resolve_pair(&self.tracks_to_predict[..2], "tracks_to_predict")
    }
}

/// Wraps an angle to (-pi, pi].
pub fn wrap_angle(a: f32) -> f32 {
    use std::f32::consts::{PI, TAU};
    if a > -PI && a <= PI {
        return a;
    }
    let r = (a + PI).rem_euclid(TAU) - PI;
    if r <= -PI { r + TAU } else { r }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrap_angle_lands_in_range() {
        for a in [-100.0f32, -7.0, -3.2, 0.0, 3.0, 3.2, 6.3, 1000.0] {
            let w = wrap_angle(a);
            assert!(w > -std::f32::consts::PI - 1e-6 && w <= std::f32::consts::PI, "{a} -> {w}");
            assert!(
                ((a - w) / std::f32::consts::TAU).fract().abs() < 1e-3
                    || ((a - w) / std::f32::consts::TAU).fract().abs() > 0.999,
                "{a} -> {w}"
            );
        }
        assert_eq!(wrap_angle(1.0), 1.0);
    }
}

//! Limits and checks shared by both scene converters.
//!
//! Every error names the offending field as a path into the request
//! (`scene.snapshot.agents[3].history[10].x`), because the client needs to
//! know what to fix; the server maps them all to INVALID_ARGUMENT. Limits are
//! configurable (`[limits]` in the server config) and bound the work and the
//! memory one request can cost.

use super::State;

/// Bounds on what one scene may hold.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Limits {
    pub max_agents: usize,
    /// States per agent (a WOMD track has 91).
    pub max_steps: usize,
    pub max_map_features: usize,
    /// Points over all map features.
    pub max_map_points: usize,
    pub max_signals: usize,
    /// Largest |x| or |y| accepted (metres).
    pub max_abs_coordinate: f64,
    /// Largest box length or width accepted (metres).
    pub max_box_size: f32,
    /// Largest speed accepted (m/s).
    pub max_speed: f32,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            max_agents: 1024,
            max_steps: 200,
            max_map_features: 20_000,
            max_map_points: 1_000_000,
            max_signals: 4096,
            max_abs_coordinate: 1.0e7,
            max_box_size: 50.0,
            max_speed: 100.0,
        }
    }
}

/// Why a scene was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SceneError {
    #[error("{field}: {reason}")]
    Invalid { field: String, reason: String },
    #[error("{field}: {count} exceeds the limit of {limit}")]
    TooMany { field: String, count: usize, limit: usize },
    #[error("{field}: not a valid serialized WOMD Scenario: {reason}")]
    Decode { field: String, reason: String },
}

impl SceneError {
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::Invalid { field: field.into(), reason: reason.into() }
    }

    /// The request field the error is about.
    pub fn field(&self) -> &str {
        match self {
            Self::Invalid { field, .. } | Self::TooMany { field, .. } | Self::Decode { field, .. } => field,
        }
    }
}

pub(crate) fn check_count(field: impl FnOnce() -> String, count: usize, limit: usize) -> Result<(), SceneError> {
    if count > limit { Err(SceneError::TooMany { field: field(), count, limit }) } else { Ok(()) }
}

/// Names of a state's fields in the wire format being converted.
pub(crate) struct StateFieldNames {
    pub x: &'static str,
    pub y: &'static str,
    pub heading: &'static str,
    pub velocity_x: &'static str,
    pub velocity_y: &'static str,
    pub length: &'static str,
    pub width: &'static str,
}

/// Checks a valid state; invalid states are not looked at (they may hold
/// anything).
pub(crate) fn check_state(
    s: &State,
    limits: &Limits,
    names: &StateFieldNames,
    at: &dyn Fn() -> String,
) -> Result<(), SceneError> {
    if !s.valid {
        return Ok(());
    }
    let err = |name: &str, reason: String| SceneError::invalid(format!("{}.{name}", at()), reason);
    for (name, v) in [(names.x, s.x), (names.y, s.y)] {
        check_coordinate(v, limits).map_err(|r| err(name, r))?;
    }
    let finite = [(names.heading, s.heading), (names.velocity_x, s.velocity_x), (names.velocity_y, s.velocity_y)];
    for (name, v) in finite {
        if !v.is_finite() {
            return Err(err(name, format!("not finite ({v})")));
        }
    }
    if s.speed() > limits.max_speed {
        return Err(err(
            names.velocity_x,
            format!("speed {} m/s exceeds the limit of {} m/s", s.speed(), limits.max_speed),
        ));
    }
    for (name, v) in [(names.length, s.length), (names.width, s.width)] {
        if !(v.is_finite() && v > 0.0 && v <= limits.max_box_size) {
            return Err(err(name, format!("box size {v} m is not in (0, {}]", limits.max_box_size)));
        }
    }
    Ok(())
}

pub(crate) fn check_coordinate(v: f64, limits: &Limits) -> Result<(), String> {
    if !v.is_finite() {
        Err(format!("not finite ({v})"))
    } else if v.abs() > limits.max_abs_coordinate {
        Err(format!("|{v}| exceeds the limit of {} m", limits.max_abs_coordinate))
    } else {
        Ok(())
    }
}

/// Checks the cross-agent rules: unique ids, at most one SDC.
pub(crate) fn check_agents(agents: &[super::Agent], field: &str) -> Result<(), SceneError> {
    let mut seen = std::collections::HashMap::with_capacity(agents.len());
    let mut sdc = None;
    for (i, a) in agents.iter().enumerate() {
        if let Some(j) = seen.insert(a.id, i) {
            return Err(SceneError::invalid(
                format!("{field}[{i}].id"),
                format!("duplicate id {} (also {field}[{j}])", a.id),
            ));
        }
        if a.is_sdc {
            if let Some(j) = sdc {
                return Err(SceneError::invalid(
                    format!("{field}[{i}].is_sdc"),
                    format!("only one agent may be the SDC ({field}[{j}] is too)"),
                ));
            }
            sdc = Some(i);
        }
    }
    Ok(())
}

/// Checks unique map feature ids.
pub(crate) fn check_feature_ids(features: &[super::MapFeature], field: &str) -> Result<(), SceneError> {
    let mut seen = std::collections::HashMap::with_capacity(features.len());
    for (i, f) in features.iter().enumerate() {
        if let Some(j) = seen.insert(f.id, i) {
            return Err(SceneError::invalid(
                format!("{field}[{i}].id"),
                format!("duplicate id {} (also {field}[{j}])", f.id),
            ));
        }
    }
    Ok(())
}

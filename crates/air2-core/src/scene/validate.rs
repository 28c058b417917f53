//! Limits and checks shared by both scene converters.
//!
//! Every error names the offending field as a path into the request
//! (`scene.snapshot.agents[3].history[10].x`), because the client needs to
//! know what to fix; the server maps them all to INVALID_ARGUMENT. Limits are
//! configurable (`[limits]` in the server config) and bound the work and the
//! memory one request can cost.
//!
//! A state's checks come in two kinds. *Malformed* input (a number that is
//! not finite, a coordinate beyond `max_abs_coordinate`, a box size that is
//! zero, i.e. unset in proto3, or negative) is a bug in whatever produced the
//! message and refuses the scene. A *physically impossible* measurement (a
//! speed above `max_speed`, a box longer or wider than `max_box_size`) is
//! what real perception emits now and then: `check_state` reports it as an
//! `Implausibility` instead, the converter marks the state invalid and
//! records it in `Scene::implausible`, and only an agent that is to be
//! predicted is refused for one (`Scene::resolve_targets`).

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
    /// Largest plausible box length or width (metres). A state beyond it is
    /// well-formed but impossible: it is treated as invalid, and refused only
    /// in the history of an agent to be predicted.
    pub max_box_size: f32,
    /// Largest plausible speed (m/s); beyond it, as for `max_box_size`.
    pub max_speed: f32,
    /// Pixels one image of the scene may plot (`raster::DrawBudget`): what
    /// bounds a request's raster CPU by the image, not by its map.
    pub max_drawn_pixels: u64,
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
            max_drawn_pixels: crate::raster::DEFAULT_MAX_DRAWN_PIXELS,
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

/// A well-formed state that no road user can be in: the field of its first
/// violation and the reasons for all of them.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Implausibility {
    pub field: String,
    pub reason: String,
}

/// Checks a valid state; invalid states are not looked at (they may hold
/// anything). Malformed numbers are an error; a well-formed but physically
/// impossible state comes back as `Ok(Some(..))` for the caller to mark
/// invalid and record. Every malformed check runs first, so a state that is
/// both (a 400 m/s box with a NaN heading) is refused.
pub(crate) fn check_state(
    s: &State,
    limits: &Limits,
    names: &StateFieldNames,
    at: &dyn Fn() -> String,
) -> Result<Option<Implausibility>, SceneError> {
    if !s.valid {
        return Ok(None);
    }
    let path = |name: &str| format!("{}.{name}", at());
    let err = |name: &str, reason: String| SceneError::invalid(path(name), reason);
    for (name, v) in [(names.x, s.x), (names.y, s.y)] {
        check_coordinate(v, limits).map_err(|r| err(name, r))?;
    }
    let finite = [(names.heading, s.heading), (names.velocity_x, s.velocity_x), (names.velocity_y, s.velocity_y)];
    for (name, v) in finite {
        if !v.is_finite() {
            return Err(err(name, format!("not finite ({v})")));
        }
    }
    let sizes = [(names.length, s.length), (names.width, s.width)];
    for (name, v) in sizes {
        // Zero is what an unset proto3 field reads as: the producer forgot
        // the box, which is a bug to report, not a measurement.
        if !(v.is_finite() && v > 0.0) {
            return Err(err(name, format!("box size {v} m is not a positive number")));
        }
    }

    let mut found: Vec<(&str, String)> = Vec::new();
    // Finite components can still overflow to an infinite speed; that is
    // above any limit too.
    if s.speed() > limits.max_speed {
        found
            .push((names.velocity_x, format!("speed {} m/s exceeds the limit of {} m/s", s.speed(), limits.max_speed)));
    }
    for (name, v) in sizes {
        if v > limits.max_box_size {
            found.push((name, format!("box size {v} m exceeds the limit of {} m", limits.max_box_size)));
        }
    }
    let mut found = found.into_iter();
    Ok(found.next().map(|(name, mut reason)| {
        // The field names the first violation; any further one is named in
        // the reason, so none is lost.
        for (other, r) in found {
            reason += &format!("; {other}: {r}");
        }
        Implausibility { field: path(name), reason }
    }))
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

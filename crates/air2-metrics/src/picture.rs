//! Pictures of what the joint model answers, for people: one PNG of a scene
//! with the pair's joint modes drawn over it, so that an engineer puzzled by
//! an answer of the service (`air2 predict`) and a developer looking for
//! where AIR² loses to constant velocity (`air2-train eval --png`) can look
//! instead of reading 960 numbers of JSON.
//!
//! It is not the rasterizer ([`air2_core::raster`]): that draws what the network
//! *sees*, in the agent's frame and AIR's colours, and must stay bit-stable.
//! This draws what it *answers*, in the world frame, north up, with one
//! constant metres-per-pixel in x and y ([`Frame`]), centred on the midpoint
//! of the pair's current positions and scaled so that both histories, every
//! drawn mode and the logged future fit with a margin. Both binaries call
//! [`draw`] on a [`Scene`] and a [`ScenarioPrediction`] (the metrics' type
//! for joint modes in the world frame), so the CLI and the evaluation show
//! the same picture of the same numbers.
//!
//! What is drawn, bottom to top:
//! - the map in greys (lanes, road lines, road edges, polygons, stop signs),
//!   so that only the predictions are in colour; signals are not drawn;
//! - every other agent's box at the current time, light grey;
//! - the pair's boxes, dark, and their 1 s histories as solid dark lines;
//! - the joint modes, last first (the service answers most confident first,
//!   so the best ends on top): one colour per mode ([`mode_colour`]), both
//!   agents' trajectories in it, and the two endpoints of the mode marked
//!   with discs of that colour and joined by a thin line, so the pairing is
//!   visible. Each mode is drawn opaque on a layer of its own and then laid
//!   on the picture with the opacity of its confidence ([`mode_opacity`]),
//!   so a mode is one even tint even where its own lines cross; then the
//!   pair's box outlines again, so a cyclist under six modes still shows;
//! - the logged future, where the scene has one, as a dashed black line on
//!   top of everything, so no mode hides the truth;
//! - a legend on a translucent panel in the top-left corner: per drawn
//!   mode, in the modes' order, a swatch of its colour at its opacity and a
//!   bar whose length is proportional to its confidence
//!   ([`LEGEND_BAR_LENGTH`] pixels for 1).
//!   There is no text (no font crate): the numbers are in the table the
//!   callers print next to the picture.

use tiny_skia::{
    Color, FillRule, LineCap, LineJoin, Paint, PathBuilder, Pixmap, PixmapPaint, Rect, Stroke, StrokeDash, Transform,
};

use crate::{JointMode, ScenarioPrediction};
use air2_core::raster::{Raster, Rgb};
use air2_core::scene::{Bounds, FeatureKind, Scene, State};

/// Where nothing is drawn.
pub const BACKGROUND: Rgb = [255, 255, 255];
/// Width of a mode's trajectories, pixels.
pub const MODE_LINE_WIDTH: f32 = 2.5;
/// Width of the line joining a mode's two endpoints, pixels.
pub const PAIR_LINE_WIDTH: f32 = 1.25;
/// Radius of the disc marking a mode's endpoint, pixels.
pub const ENDPOINT_RADIUS: f32 = 4.0;
/// Colour and width of the pair's histories (solid).
pub const HISTORY: Rgb = [70, 70, 70];
pub const HISTORY_LINE_WIDTH: f32 = 2.5;
/// Colour, width and dash pattern (on, off; pixels) of the logged future.
pub const FUTURE: Rgb = [0, 0, 0];
pub const FUTURE_LINE_WIDTH: f32 = 2.0;
pub const FUTURE_DASH: [f32; 2] = [8.0, 6.0];
/// The legend's panel: its top-left corner, the height of one row, the
/// swatch's side and the bar's height and length at confidence 1, pixels.
pub const LEGEND_ORIGIN: (f32, f32) = (8.0, 8.0);
pub const LEGEND_ROW: f32 = 16.0;
pub const LEGEND_SWATCH: f32 = 12.0;
pub const LEGEND_BAR_HEIGHT: f32 = 8.0;
pub const LEGEND_BAR_LENGTH: f32 = 160.0;
/// Inner padding of the legend panel and the gap between swatch and bar.
const LEGEND_PAD: f32 = 6.0;

/// The modes' colours, in mode order (the matplotlib "tab10" set without
/// its grey, which the map uses): saturated and distinct from each other,
/// from the map's greys and from the black of the logged future.
const MODE_COLOURS: [Rgb; 9] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [188, 189, 34],
    [23, 190, 207],
];

/// Map colours: greys, darker for what bounds the road.
const LANE: Rgb = [200, 200, 200];
const ROAD_LINE: Rgb = [165, 165, 165];
const ROAD_EDGE: Rgb = [95, 95, 95];
const POLYGON: Rgb = [185, 185, 200];
const STOP_SIGN: Rgb = [120, 120, 120];
const OTHER_AGENT: Rgb = [190, 190, 190];
const PAIR_AGENT: Rgb = [45, 45, 45];

/// Picture size and view fitting.
#[derive(Clone, Debug, PartialEq)]
pub struct PictureConfig {
    /// Width and height, pixels.
    pub size: u32,
    /// Pixels kept free around everything the view is fitted to.
    pub margin: f32,
    /// The narrowest view, metres: a pair standing still still shows its
    /// street rather than two boxes filling the picture.
    pub min_span_m: f64,
    /// At most this many modes are drawn, the first in the order given (the
    /// service answers most confident first); beyond the palette's nine
    /// colours modes would look alike.
    pub max_modes: usize,
}

impl Default for PictureConfig {
    fn default() -> Self {
        Self { size: 800, margin: 40.0, min_span_m: 40.0, max_modes: MODE_COLOURS.len() }
    }
}

/// Why a picture could not be drawn. Fields name the prediction's parts as
/// [`crate`] does (`object_ids[1]`, `modes[2].trajectories[0]`).
#[derive(Debug, thiserror::Error)]
pub enum PictureError {
    #[error("invalid picture config: {0}")]
    Config(String),
    #[error("{field}: {reason}")]
    Invalid { field: String, reason: String },
}

/// World metres to picture pixels: north up, the same scale in x and y.
/// Pixel coordinates are tiny-skia's (pixel `(c, r)` covers `[c, c + 1) x
/// [r, r + 1)`), so the centre of the view is at `(size / 2, size / 2)`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Frame {
    /// World point at the picture's centre.
    pub centre: [f64; 2],
    pub metres_per_pixel: f64,
    pub size: u32,
}

impl Frame {
    /// World point -> (column, row).
    pub fn to_pixel(&self, x: f64, y: f64) -> (f32, f32) {
        let half = f64::from(self.size) / 2.0;
        (
            (half + (x - self.centre[0]) / self.metres_per_pixel) as f32,
            (half - (y - self.centre[1]) / self.metres_per_pixel) as f32,
        )
    }

    /// World bounds of the picture, grown by `margin` pixels.
    fn world_bounds(&self, margin: f64) -> Bounds {
        let half = (f64::from(self.size) / 2.0 + margin) * self.metres_per_pixel;
        Bounds {
            min_x: self.centre[0] - half,
            min_y: self.centre[1] - half,
            max_x: self.centre[0] + half,
            max_y: self.centre[1] + half,
        }
    }
}

/// A drawn picture and the view it was drawn in.
#[derive(Clone, Debug)]
pub struct Picture {
    pub image: Raster,
    pub frame: Frame,
    /// Modes drawn: the first `min(modes, max_modes)` of the prediction.
    pub modes_drawn: usize,
}

impl Picture {
    pub fn to_png(&self) -> Vec<u8> {
        self.image.to_png()
    }
}

/// The colour of mode `k` (0 = the first mode of the prediction).
pub fn mode_colour(k: usize) -> Rgb {
    MODE_COLOURS[k % MODE_COLOURS.len()]
}

/// A name for [`mode_colour`] `k`, for tables printed beside a picture.
pub fn mode_colour_name(k: usize) -> &'static str {
    ["blue", "orange", "green", "red", "purple", "brown", "pink", "olive", "cyan"][k % MODE_COLOURS.len()]
}

/// The opacity a mode of `confidence` is drawn with when the most confident
/// drawn mode has `top`: 1 for the top mode, down to 0.35 for a mode of
/// confidence 0, linear in between; never fainter, or a mode of the six
/// could vanish into the map. All 1 when every confidence is 0.
pub fn mode_opacity(confidence: f64, top: f64) -> f32 {
    if top > 0.0 { (0.35 + 0.65 * (confidence / top).clamp(0.0, 1.0)) as f32 } else { 1.0 }
}

fn paint(c: Rgb) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color_rgba8(c[0], c[1], c[2], 255);
    p.anti_alias = true;
    p
}

fn stroke(width: f32) -> Stroke {
    Stroke { width, line_cap: LineCap::Round, line_join: LineJoin::Round, ..Stroke::default() }
}

/// Adds the polyline through `points` to `pb`.
fn add_polyline(pb: &mut PathBuilder, points: impl IntoIterator<Item = (f32, f32)>) {
    for (i, (c, r)) in points.into_iter().enumerate() {
        if i == 0 { pb.move_to(c, r) } else { pb.line_to(c, r) }
    }
}

/// Adds the agent box of state `s` (length along its heading).
fn add_box(pb: &mut PathBuilder, frame: &Frame, s: &State) {
    let (sin, cos) = f64::from(s.heading).sin_cos();
    let (l, w) = (f64::from(s.length) / 2.0, f64::from(s.width) / 2.0);
    for (i, (u, v)) in [(l, w), (-l, w), (-l, -w), (l, -w)].into_iter().enumerate() {
        let (c, r) = frame.to_pixel(s.x + u * cos - v * sin, s.y + u * sin + v * cos);
        if i == 0 { pb.move_to(c, r) } else { pb.line_to(c, r) }
    }
    pb.close();
}

/// The runs of consecutive valid states of `states`, as world points: a
/// track with a gap is drawn as two lines, not one across the gap.
fn valid_runs(states: &[State]) -> Vec<Vec<[f64; 2]>> {
    let mut runs: Vec<Vec<[f64; 2]>> = vec![Vec::new()];
    for s in states {
        match (s.valid, runs.last_mut()) {
            (true, Some(run)) => run.push([s.x, s.y]),
            (false, Some(run)) if !run.is_empty() => runs.push(Vec::new()),
            _ => {}
        }
    }
    runs.retain(|r| !r.is_empty());
    runs
}

/// Draws `prediction` over `scene`. The prediction's `object_ids` name two
/// agents of the scene valid now, each mode has one trajectory per agent in
/// that order, and every point is finite (what the metrics ask too, except
/// that any number of points is drawn).
pub fn draw(scene: &Scene, prediction: &ScenarioPrediction, config: &PictureConfig) -> Result<Picture, PictureError> {
    let pair = check(scene, prediction, config)?;
    let modes = &prediction.modes[..prediction.modes.len().min(config.max_modes)];
    let now = pair.iter().map(|&a| scene.current_state(a)).collect::<Vec<_>>();
    let histories = pair.iter().map(|&a| valid_runs(&scene.history(a))).collect::<Vec<_>>();
    // The logged future starts at the current position when its first step
    // is valid, so the dashes leave from the agent as the modes do.
    let futures = pair
        .iter()
        .zip(&now)
        .map(|(&a, s)| {
            let future = scene.future(a);
            let mut runs = valid_runs(future);
            if future.first().is_some_and(|f| f.valid) {
                runs[0].insert(0, [s.x, s.y]);
            }
            runs
        })
        .collect::<Vec<_>>();
    let frame = fit(config, &now, &histories, &futures, modes);

    let mut pixmap = Pixmap::new(config.size, config.size).expect("a validated size");
    pixmap.fill(Color::from_rgba8(BACKGROUND[0], BACKGROUND[1], BACKGROUND[2], 255));
    draw_map(&mut pixmap, scene, &frame);

    let (mut others, mut own) = (PathBuilder::new(), PathBuilder::new());
    let cull = frame.world_bounds(50.0);
    for i in 0..scene.agents.len() {
        let s = scene.current_state(i);
        if s.valid && !pair.contains(&i) && cull.intersects(&Bounds::of(&[[s.x, s.y]])) {
            add_box(&mut others, &frame, &s);
        }
    }
    for s in &now {
        add_box(&mut own, &frame, s);
    }
    let own = own.finish();
    for (path, colour) in [(others.finish(), OTHER_AGENT), (own.clone(), PAIR_AGENT)] {
        if let Some(path) = path {
            pixmap.fill_path(&path, &paint(colour), FillRule::Winding, Transform::identity(), None);
        }
    }
    let mut history = PathBuilder::new();
    for run in histories.iter().flatten() {
        add_polyline(&mut history, run.iter().map(|&[x, y]| frame.to_pixel(x, y)));
    }
    if let Some(path) = history.finish() {
        pixmap.stroke_path(&path, &paint(HISTORY), &stroke(HISTORY_LINE_WIDTH), Transform::identity(), None);
    }

    let top = modes.iter().map(|m| m.confidence).fold(0.0, f64::max);
    draw_modes(&mut pixmap, &frame, &now, modes, top);
    // The pair's outlines again over the modes: a small box (a cyclist, a
    // pedestrian) would otherwise vanish under the starts of six modes.
    if let Some(path) = &own {
        pixmap.stroke_path(path, &paint(PAIR_AGENT), &stroke(1.5), Transform::identity(), None);
    }
    let mut future = PathBuilder::new();
    for run in futures.iter().flatten() {
        add_polyline(&mut future, run.iter().map(|&[x, y]| frame.to_pixel(x, y)));
    }
    if let Some(path) = future.finish() {
        let dashed = Stroke {
            width: FUTURE_LINE_WIDTH,
            line_cap: LineCap::Butt,
            line_join: LineJoin::Round,
            dash: StrokeDash::new(FUTURE_DASH.to_vec(), 0.0),
            ..Stroke::default()
        };
        pixmap.stroke_path(&path, &paint(FUTURE), &dashed, Transform::identity(), None);
    }

    draw_legend(&mut pixmap, modes.iter().map(|m| m.confidence), top);
    Ok(Picture { image: Raster::from_pixmap(pixmap), frame, modes_drawn: modes.len() })
}

/// The scene rows of the prediction's pair, once the config and the
/// prediction are known to be drawable.
fn check(scene: &Scene, prediction: &ScenarioPrediction, config: &PictureConfig) -> Result<[usize; 2], PictureError> {
    if !(64..=8192).contains(&config.size) {
        return Err(PictureError::Config(format!("size {} is not within 64..=8192 pixels", config.size)));
    }
    if !(config.margin >= 0.0 && config.margin < config.size as f32 / 4.0) {
        return Err(PictureError::Config(format!(
            "margin {} is not within 0 and a quarter of the size",
            config.margin
        )));
    }
    if !(config.min_span_m.is_finite() && config.min_span_m > 0.0) || config.max_modes == 0 {
        return Err(PictureError::Config("min_span_m must be positive and max_modes at least 1".into()));
    }
    let invalid = |field: String, reason: String| PictureError::Invalid { field, reason };
    let mut pair = Vec::with_capacity(prediction.object_ids.len());
    for (n, &id) in prediction.object_ids.iter().enumerate() {
        let field = || format!("object_ids[{n}]");
        let a = scene.agent_index(id).ok_or_else(|| invalid(field(), format!("no agent with id {id} in the scene")))?;
        if !scene.current_state(a).valid {
            return Err(invalid(field(), format!("agent {id} has no valid state at the current time")));
        }
        pair.push(a);
    }
    if pair.len() != 2 || pair[0] == pair[1] {
        return Err(invalid("object_ids".into(), format!("{:?} is not two distinct agents", prediction.object_ids)));
    }
    for (m, mode) in prediction.modes.iter().enumerate().take(config.max_modes) {
        if !(mode.confidence.is_finite() && mode.confidence >= 0.0) {
            return Err(invalid(format!("modes[{m}].confidence"), format!("{} is not >= 0", mode.confidence)));
        }
        if mode.trajectories.len() != 2 {
            return Err(invalid(
                format!("modes[{m}].trajectories"),
                format!("{} trajectories, expected one per agent (2)", mode.trajectories.len()),
            ));
        }
        for (n, t) in mode.trajectories.iter().enumerate() {
            if let Some(i) = t.iter().position(|p| !(p[0].is_finite() && p[1].is_finite())) {
                return Err(invalid(format!("modes[{m}].trajectories[{n}][{i}]"), "not a finite point".into()));
            }
        }
    }
    Ok([pair[0], pair[1]])
}

/// The modes, last first (the service's order is most confident first, so
/// the best ends on top), each drawn opaque on a layer of its own and laid
/// on the picture at its opacity.
fn draw_modes(pixmap: &mut Pixmap, frame: &Frame, now: &[State], modes: &[JointMode], top: f64) {
    let mut layer = Pixmap::new(frame.size, frame.size).expect("a validated size");
    for (k, mode) in modes.iter().enumerate().rev() {
        layer.fill(Color::TRANSPARENT);
        let colour = paint(mode_colour(k));
        let mut lines = PathBuilder::new();
        let mut ends = Vec::with_capacity(2);
        for (s, t) in now.iter().zip(&mode.trajectories) {
            add_polyline(
                &mut lines,
                std::iter::once([s.x, s.y]).chain(t.iter().copied()).map(|[x, y]| frame.to_pixel(x, y)),
            );
            ends.push(t.last().map_or(frame.to_pixel(s.x, s.y), |&[x, y]| frame.to_pixel(x, y)));
        }
        if let Some(path) = lines.finish() {
            layer.stroke_path(&path, &colour, &stroke(MODE_LINE_WIDTH), Transform::identity(), None);
        }
        let mut join = PathBuilder::new();
        add_polyline(&mut join, ends.iter().copied());
        if let Some(path) = join.finish() {
            layer.stroke_path(&path, &colour, &stroke(PAIR_LINE_WIDTH), Transform::identity(), None);
        }
        let mut discs = PathBuilder::new();
        for &(c, r) in &ends {
            discs.push_circle(c, r, ENDPOINT_RADIUS);
        }
        if let Some(path) = discs.finish() {
            layer.fill_path(&path, &colour, FillRule::Winding, Transform::identity(), None);
        }
        let opacity = PixmapPaint { opacity: mode_opacity(mode.confidence, top), ..PixmapPaint::default() };
        pixmap.draw_pixmap(0, 0, layer.as_ref(), &opacity, Transform::identity(), None);
    }
}

/// The view: centred on the midpoint of the pair now, with the scale at
/// which the farthest point of the histories, the drawn modes and the
/// logged future (plus the larger box's half diagonal) is `margin` pixels
/// inside the picture's edge, or `min_span_m` across, whichever is wider.
fn fit(
    config: &PictureConfig,
    now: &[State],
    histories: &[Vec<Vec<[f64; 2]>>],
    futures: &[Vec<Vec<[f64; 2]>>],
    modes: &[JointMode],
) -> Frame {
    let centre = [(now[0].x + now[1].x) / 2.0, (now[0].y + now[1].y) / 2.0];
    let points = histories
        .iter()
        .chain(futures)
        .flatten()
        .flatten()
        .chain(modes.iter().flat_map(|m| m.trajectories.iter().flatten()))
        .copied()
        .chain(now.iter().map(|s| [s.x, s.y]));
    let reach = points.fold(0.0f64, |r, [x, y]| r.max((x - centre[0]).abs()).max((y - centre[1]).abs()));
    let boxes = now.iter().map(|s| 0.5 * f64::from(s.length.hypot(s.width))).fold(0.0, f64::max);
    let span = (2.0 * (reach + boxes)).max(config.min_span_m);
    let usable = f64::from(config.size) - 2.0 * f64::from(config.margin);
    Frame { centre, metres_per_pixel: span / usable, size: config.size }
}

fn draw_map(pixmap: &mut Pixmap, scene: &Scene, frame: &Frame) {
    let cull = frame.world_bounds(10.0);
    // One path per colour, as the rasterizer batches: a WOMD map is
    // hundreds of features and thousands of points.
    let mut paths: [(PathBuilder, Rgb, f32); 4] = [
        (PathBuilder::new(), LANE, 1.0),
        (PathBuilder::new(), POLYGON, 1.0),
        (PathBuilder::new(), ROAD_LINE, 1.0),
        (PathBuilder::new(), ROAD_EDGE, 1.5),
    ];
    let mut stop_signs = PathBuilder::new();
    let stop_radius = (1.0 / frame.metres_per_pixel).max(2.0) as f32;
    for f in scene.map_features.iter().filter(|f| f.bounds.intersects(&cull)) {
        let pb = match f.kind {
            FeatureKind::StopSign => {
                let (c, r) = frame.to_pixel(f.points[0][0], f.points[0][1]);
                stop_signs.push_circle(c, r, stop_radius);
                continue;
            }
            FeatureKind::Lane(_) => &mut paths[0].0,
            FeatureKind::Crosswalk | FeatureKind::SpeedBump | FeatureKind::Driveway => &mut paths[1].0,
            FeatureKind::RoadLine(_) => &mut paths[2].0,
            FeatureKind::RoadEdge(_) => &mut paths[3].0,
        };
        add_polyline(pb, f.points.iter().map(|&[x, y]| frame.to_pixel(x, y)));
        if f.kind.is_polygon() {
            pb.close();
        }
    }
    for (pb, colour, width) in paths {
        if let Some(path) = pb.finish() {
            pixmap.stroke_path(&path, &paint(colour), &stroke(width), Transform::identity(), None);
        }
    }
    if let Some(path) = stop_signs.finish() {
        pixmap.fill_path(&path, &paint(STOP_SIGN), FillRule::Winding, Transform::identity(), None);
    }
}

/// The legend row of mode `k`: the swatch's and the full-length bar's
/// rectangles (left, top, width, height), for the drawing and the tests.
pub fn legend_row(k: usize) -> ([f32; 4], [f32; 4]) {
    let (x0, y0) = LEGEND_ORIGIN;
    let top = y0 + LEGEND_PAD + k as f32 * LEGEND_ROW;
    let swatch = [x0 + LEGEND_PAD, top, LEGEND_SWATCH, LEGEND_SWATCH];
    let bar_left = x0 + 2.0 * LEGEND_PAD + LEGEND_SWATCH;
    let bar = [bar_left, top + (LEGEND_SWATCH - LEGEND_BAR_HEIGHT) / 2.0, LEGEND_BAR_LENGTH, LEGEND_BAR_HEIGHT];
    (swatch, bar)
}

/// The legend panel's rectangle for `rows` modes (left, top, width, height).
pub fn legend_panel(rows: usize) -> [f32; 4] {
    let (x0, y0) = LEGEND_ORIGIN;
    let width = 3.0 * LEGEND_PAD + LEGEND_SWATCH + LEGEND_BAR_LENGTH;
    [x0, y0, width, 2.0 * LEGEND_PAD + rows as f32 * LEGEND_ROW - (LEGEND_ROW - LEGEND_SWATCH)]
}

fn draw_legend(pixmap: &mut Pixmap, confidences: impl ExactSizeIterator<Item = f64>, top: f64) {
    let rows = confidences.len();
    if rows == 0 {
        return;
    }
    let rect = |[l, t, w, h]: [f32; 4]| Rect::from_xywh(l, t, w, h);
    // A translucent panel: the legend stays readable over the map and the
    // corner of the scene under it still shows.
    let mut panel = paint(BACKGROUND);
    panel.set_color_rgba8(BACKGROUND[0], BACKGROUND[1], BACKGROUND[2], 220);
    if let Some(r) = rect(legend_panel(rows)) {
        pixmap.fill_rect(r, &panel, Transform::identity(), None);
        let path = PathBuilder::from_rect(r);
        pixmap.stroke_path(&path, &paint(LANE), &stroke(1.0), Transform::identity(), None);
    }
    for (k, confidence) in confidences.enumerate() {
        let (swatch, [l, t, _, h]) = legend_row(k);
        let c = mode_colour(k);
        let mut faded = paint(c);
        faded.set_color_rgba8(c[0], c[1], c[2], (255.0 * mode_opacity(confidence, top)).round() as u8);
        if let Some(r) = rect(swatch) {
            pixmap.fill_rect(r, &faded, Transform::identity(), None);
        }
        let length = LEGEND_BAR_LENGTH * confidence.clamp(0.0, 1.0) as f32;
        if let Some(r) = rect([l, t, length, h]) {
            pixmap.fill_rect(r, &paint(c), Transform::identity(), None);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use air2_core::scene::{Agent, AgentType, FUTURE_STEPS, MapFeature};

    /// The fixture's world origin: far from (0, 0), so a frame that forgot
    /// to subtract its centre draws nothing where the tests look.
    const O: [f64; 2] = [1000.0, -2000.0];
    /// Both agents' boxes, metres.
    const LENGTH: f32 = 4.5;
    const WIDTH: f32 = 2.0;

    fn at(x: f64, y: f64) -> [f64; 2] {
        [O[0] + x, O[1] + y]
    }

    /// Straight from `from` to `to` over `steps` states after the first.
    fn line(from: [f64; 2], to: [f64; 2], steps: usize) -> Vec<[f64; 2]> {
        (1..=steps)
            .map(|i| {
                let f = i as f64 / steps as f64;
                [from[0] + f * (to[0] - from[0]), from[1] + f * (to[1] - from[1])]
            })
            .collect()
    }

    fn agent(id: i64, history_from: [f64; 2], now: [f64; 2], future_to: [f64; 2]) -> Agent {
        let heading = (now[1] - history_from[1]).atan2(now[0] - history_from[0]) as f32;
        let state =
            |[x, y]: [f64; 2]| State { x, y, heading, length: LENGTH, width: WIDTH, valid: true, ..State::INVALID };
        let mut states = vec![state(history_from)];
        states.extend(line(history_from, now, 10).into_iter().map(state));
        states.extend(line(now, future_to, FUTURE_STEPS).into_iter().map(state));
        Agent { id, agent_type: AgentType::Vehicle, is_sdc: false, states }
    }

    /// Agent 1 at (0, 0) came from the west, agent 2 at (20, 0) from the
    /// east; their logged futures go south-west and south-east. A parked car
    /// and a lane lie where no mode goes.
    fn scene() -> Scene {
        let parked = at(45.0, -25.0);
        Scene {
            scenario_id: "fixture".into(),
            current_index: 10,
            agents: vec![
                agent(1, at(-5.0, 0.0), at(0.0, 0.0), at(-30.0, -15.0)),
                agent(2, at(25.0, 0.0), at(20.0, 0.0), at(50.0, -15.0)),
                Agent {
                    id: 3,
                    agent_type: AgentType::Vehicle,
                    is_sdc: false,
                    states: vec![
                        State {
                            x: parked[0],
                            y: parked[1],
                            length: 4.5,
                            width: 2.0,
                            valid: true,
                            ..State::INVALID
                        };
                        91
                    ],
                },
            ],
            map_features: vec![MapFeature::new(
                10,
                FeatureKind::Lane(air2_core::scene::LaneType::SurfaceStreet),
                vec![at(-30.0, -38.0), at(50.0, -38.0)],
            )],
            signals: vec![],
            objects_of_interest: vec![1, 2],
            tracks_to_predict: vec![],
            implausible: vec![],
        }
    }

    /// The modes' endpoints (agent 1, agent 2) and confidences: north,
    /// south, and a wider fan north, none crossing another.
    const MODES: [([f64; 2], [f64; 2], f64); 3] =
        [([0.0, 28.0], [20.0, 28.0], 0.6), ([0.0, -30.0], [20.0, -30.0], 0.25), ([-15.0, 35.0], [35.0, 35.0], 0.15)];

    fn prediction() -> ScenarioPrediction {
        ScenarioPrediction {
            scenario_id: "fixture".into(),
            object_ids: vec![1, 2],
            modes: MODES
                .iter()
                .map(|&(a, b, confidence)| JointMode {
                    confidence,
                    trajectories: vec![
                        line(at(0.0, 0.0), at(a[0], a[1]), FUTURE_STEPS),
                        line(at(20.0, 0.0), at(b[0], b[1]), FUTURE_STEPS),
                    ],
                })
                .collect(),
        }
    }

    /// How much of `colour` a pixel holds over the background (its
    /// coverage times its opacity, 0..1), or `None` if it is not a blend of
    /// the background and that colour (another colour, or a mix).
    fn tint(p: Rgb, colour: Rgb) -> Option<f64> {
        let d: Vec<f64> = (0..3).map(|i| f64::from(p[i]) - f64::from(BACKGROUND[i])).collect();
        let e: Vec<f64> = (0..3).map(|i| f64::from(colour[i]) - f64::from(BACKGROUND[i])).collect();
        let t = d.iter().zip(&e).map(|(d, e)| d * e).sum::<f64>() / e.iter().map(|e| e * e).sum::<f64>();
        // 6 levels: rounding of the layer, of the opacity and of the blend.
        let fits = d.iter().zip(&e).all(|(d, e)| (d - t * e).abs() <= 6.0);
        (fits && t > 0.0).then_some(t)
    }

    /// Distance from `p` to the segment `a`-`b` (pixels).
    fn to_segment(p: (f32, f32), a: (f32, f32), b: (f32, f32)) -> f32 {
        let (dx, dy) = (b.0 - a.0, b.1 - a.1);
        let l2 = dx * dx + dy * dy;
        let t = if l2 > 0.0 { (((p.0 - a.0) * dx + (p.1 - a.1) * dy) / l2).clamp(0.0, 1.0) } else { 0.0 };
        (p.0 - a.0 - t * dx).hypot(p.1 - a.1 - t * dy)
    }

    /// Mode `k` as drawn shapes, pixels: how far `p` is outside the nearest
    /// (negative inside).
    fn outside_mode(f: &Frame, k: usize, p: (f32, f32)) -> f32 {
        let (a, b, _) = MODES[k];
        let px = |q: [f64; 2]| f.to_pixel(O[0] + q[0], O[1] + q[1]);
        let (a0, b0, a1, b1) = (px([0.0, 0.0]), px([20.0, 0.0]), px(a), px(b));
        let lines = to_segment(p, a0, a1).min(to_segment(p, b0, b1)) - MODE_LINE_WIDTH / 2.0;
        let join = to_segment(p, a1, b1) - PAIR_LINE_WIDTH / 2.0;
        let discs = to_segment(p, a1, a1).min(to_segment(p, b1, b1)) - ENDPOINT_RADIUS;
        lines.min(join).min(discs)
    }

    /// Pixels within this of an agent's current centre are left out of the
    /// counts: there the boxes, histories and every mode's start overlap.
    fn start_radius(f: &Frame) -> f32 {
        (0.5 * f64::from(LENGTH.hypot(WIDTH)) / f.metres_per_pixel) as f32 + 8.0
    }

    fn near_start(f: &Frame, p: (f32, f32)) -> bool {
        let r = start_radius(f);
        [[0.0, 0.0], [20.0, 0.0]].iter().any(|q| {
            let c = f.to_pixel(O[0] + q[0], O[1] + q[1]);
            (p.0 - c.0).hypot(p.1 - c.1) < r
        })
    }

    fn in_rect(p: (f32, f32), [l, t, w, h]: [f32; 4]) -> bool {
        p.0 >= l && p.0 < l + w && p.1 >= t && p.1 < t + h
    }

    /// Every pixel centre of the picture with its colour.
    fn pixels(p: &Picture) -> impl Iterator<Item = ((f32, f32), Rgb)> + '_ {
        let n = p.image.width();
        (0..n * n).map(move |i| {
            let (c, r) = (i % n, i / n);
            ((c as f32 + 0.5, r as f32 + 0.5), p.image.rgb(c, r))
        })
    }

    #[test]
    fn the_view_is_north_up_with_one_scale_centred_on_the_pair() {
        let p = draw(&scene(), &prediction(), &PictureConfig::default()).unwrap();
        let f = p.frame;
        assert_eq!((p.image.width(), p.image.height(), p.modes_drawn), (800, 800, 3));
        assert_eq!(f.centre, at(10.0, 0.0));
        // The farthest point is 40 m from the centre (x = -30 and 50), plus
        // the box's half diagonal, across 800 - 2 x 40 pixels.
        let half_diagonal = 0.5 * f64::from(LENGTH.hypot(WIDTH));
        assert!((f.metres_per_pixel - 2.0 * (40.0 + half_diagonal) / 720.0).abs() < 1e-12);
        assert_eq!(f.to_pixel(O[0] + 10.0, O[1]), (400.0, 400.0));
        let k = (10.0 / f.metres_per_pixel) as f32;
        let (east, north) = (f.to_pixel(O[0] + 20.0, O[1]), f.to_pixel(O[0] + 10.0, O[1] + 10.0));
        assert!((east.0 - 400.0 - k).abs() < 1e-3 && east.1 == 400.0, "east is +column: {east:?}");
        assert!((400.0 - north.1 - k).abs() < 1e-3 && north.0 == 400.0, "north is -row: {north:?}");
        // Mode 0 goes north from agent 1: its colour is above the agent.
        let (c, r) = f.to_pixel(O[0], O[1] + 14.0);
        assert!(tint(p.image.rgb(c as u32, r as u32), mode_colour(0)).is_some_and(|t| t > 0.9));
    }

    #[test]
    fn each_mode_has_the_pixels_of_its_lines_and_none_elsewhere() {
        let p = draw(&scene(), &prediction(), &PictureConfig::default()).unwrap();
        let f = p.frame;
        let panel = legend_panel(MODES.len());
        let top = MODES[0].2;
        for (k, &(a, b, confidence)) in MODES.iter().enumerate() {
            let colour = mode_colour(k);
            let alpha = f64::from(mode_opacity(confidence, top));
            let (mut count, mut deepest, mut stray, mut hollow, mut join) = (0usize, 0.0f64, 0, 0, 0);
            let mut ink = 0.0f64;
            let px = |q: [f64; 2]| f.to_pixel(O[0] + q[0], O[1] + q[1]);
            let (a1, b1) = (px(a), px(b));
            for (c, rgb) in pixels(&p) {
                if near_start(&f, c) || in_rect(c, panel) {
                    continue;
                }
                // Half the mode's opacity: the pixel is at least half covered.
                let ours = tint(rgb, colour).filter(|&t| t >= 0.5 * alpha);
                let d = outside_mode(&f, k, c);
                if let Some(t) = tint(rgb, colour).filter(|_| d <= 1.5) {
                    ink += t / alpha;
                }
                if let Some(t) = ours {
                    count += 1;
                    deepest = deepest.max(t);
                    // Anti-aliasing reaches a pixel beyond the outline; 1.5
                    // px out there is no paint of this mode.
                    stray += usize::from(d > 1.5);
                    let on_join = to_segment(c, a1, b1) < 1.0
                        && to_segment(c, a1, a1).min(to_segment(c, b1, b1)) > ENDPOINT_RADIUS + 1.0;
                    join += usize::from(on_join);
                } else if d < -0.75 {
                    // Whole pixels inside a line are the mode's colour.
                    hollow += 1;
                }
            }
            assert_eq!(stray, 0, "mode {k}: pixels of its colour where it is not drawn");
            assert_eq!(hollow, 0, "mode {k}: pixels inside its lines without its colour");
            assert!((deepest - alpha).abs() < 0.03, "mode {k}: drawn at opacity {deepest}, expected {alpha}");
            // The expected area: both trajectories from the start circle to
            // the endpoint disc, the two discs, the join between the discs.
            let (r0, r) = (start_radius(&f), ENDPOINT_RADIUS);
            let lengths = [to_segment(px([0.0, 0.0]), a1, a1), to_segment(px([20.0, 0.0]), b1, b1)];
            let lines: f32 = lengths.iter().map(|l| l - r0 - r).sum();
            let span = to_segment(a1, b1, b1) - 2.0 * r;
            let discs = 2.0 * std::f32::consts::PI * r * r;
            let expected = lines * MODE_LINE_WIDTH + discs + span * PAIR_LINE_WIDTH;
            // A pixel counts when at least half covered. Across a band w px
            // wide that is w rounded either way, up to half a pixel for the
            // 2.5 px trajectories (2 or 3 rows) and 0.75 px for the 1.25 px
            // join (1 or 2), per pixel of length; the discs' rims round by
            // up to half a pixel of their circumference.
            let tolerance = 0.5 * lines + 0.75 * span + std::f32::consts::PI * r + 8.0;
            assert!(
                (count as f32 - expected).abs() <= tolerance,
                "mode {k}: {count} pixels, expected {expected:.0} ± {tolerance:.0}"
            );
            // Summing each pixel's coverage (its tint over the mode's
            // opacity) undoes the rounding: that is the painted area, up to
            // the colour's rounding to 8 bits and the approximation of the
            // line ends inside the discs (r x w each); 3% covers both.
            assert!(
                (ink as f32 - expected).abs() <= 0.03 * expected,
                "mode {k}: painted area {ink:.0} px, expected {expected:.0}"
            );
            // The pairing line is there, over (nearly) its whole length.
            assert!(join as f32 >= 0.9 * span, "mode {k}: {join} pixels on the join of {span:.0}");
        }
    }

    #[test]
    fn the_logged_future_is_dashed_where_it_is_and_nowhere_else() {
        let s = scene();
        let p = draw(&s, &prediction(), &PictureConfig::default()).unwrap();
        let f = p.frame;
        let dark = |rgb: Rgb| rgb.iter().all(|&v| v < 100);
        let period = FUTURE_DASH[0] + FUTURE_DASH[1];
        for (now, end) in [([0.0, 0.0], [-30.0, -15.0]), ([20.0, 0.0], [50.0, -15.0])] {
            let (a, b) = (f.to_pixel(O[0] + now[0], O[1] + now[1]), f.to_pixel(O[0] + end[0], O[1] + end[1]));
            let length = to_segment(a, b, b);
            // Walk the centre line from outside the box to the end.
            let (mut on, mut runs, mut last) = (0, 0, false);
            let steps = ((length - start_radius(&f)) * 2.0) as usize;
            for i in 0..steps {
                let d = start_radius(&f) + i as f32 / 2.0;
                let q = (a.0 + (b.0 - a.0) * d / length, a.1 + (b.1 - a.1) * d / length);
                let is_dark = dark(p.image.rgb(q.0 as u32, q.1 as u32));
                on += usize::from(is_dark);
                runs += usize::from(is_dark && !last);
                last = is_dark;
            }
            let share = on as f32 / steps as f32;
            let want = FUTURE_DASH[0] / period;
            assert!((share - want).abs() < 0.12, "dashes cover {share:.2} of the future, expected {want:.2}");
            let dashes = (length - start_radius(&f)) / period;
            assert!((runs as f32 - dashes).abs() <= 2.0, "{runs} dashes, expected {dashes:.1}");
        }
        // Dark pixels only on the futures, the histories and the boxes.
        let stray = pixels(&p)
            .filter(|&(c, rgb)| {
                let on = |from: [f64; 2], to: [f64; 2]| {
                    let (a, b) = (f.to_pixel(O[0] + from[0], O[1] + from[1]), f.to_pixel(O[0] + to[0], O[1] + to[1]));
                    to_segment(c, a, b) < FUTURE_LINE_WIDTH.max(HISTORY_LINE_WIDTH) / 2.0 + 1.5
                };
                dark(rgb)
                    && !near_start(&f, c)
                    && ![
                        ([0.0, 0.0], [-30.0, -15.0]),
                        ([20.0, 0.0], [50.0, -15.0]),
                        ([-5.0, 0.0], [0.0, 0.0]),
                        ([25.0, 0.0], [20.0, 0.0]),
                    ]
                    .iter()
                    .any(|&(a, b)| on(a, b))
            })
            .count();
        assert_eq!(stray, 0, "dark pixels away from the futures, histories and boxes");

        // Without a logged future (a snapshot), no dashes at all.
        let mut snapshot = s.clone();
        for a in &mut snapshot.agents {
            a.states.truncate(11);
        }
        let q = draw(&snapshot, &prediction(), &PictureConfig::default()).unwrap();
        let (a, b) = (q.frame.to_pixel(O[0] - 20.0, O[1] - 10.0), q.frame.to_pixel(O[0] + 40.0, O[1] - 10.0));
        assert!(!dark(q.image.rgb(a.0 as u32, a.1 as u32)) && !dark(q.image.rgb(b.0 as u32, b.1 as u32)));
    }

    #[test]
    fn the_legend_bars_are_proportional_to_the_confidences() {
        let p = draw(&scene(), &prediction(), &PictureConfig::default()).unwrap();
        for (k, &(_, _, confidence)) in MODES.iter().enumerate() {
            let (swatch, bar) = legend_row(k);
            let colour = mode_colour(k);
            let full = pixels(&p).filter(|&(c, rgb)| in_rect(c, bar) && tint(rgb, colour).is_some_and(|t| t > 0.5));
            let want = confidence as f32 * LEGEND_BAR_LENGTH * LEGEND_BAR_HEIGHT;
            // The bar's end column is partly covered: one column either way.
            let got = full.count() as f32;
            assert!((got - want).abs() <= LEGEND_BAR_HEIGHT, "bar {k}: {got} pixels, expected {want}");
            let alpha = f64::from(mode_opacity(confidence, MODES[0].2));
            let shade = pixels(&p)
                .filter(|&(c, rgb)| in_rect(c, swatch) && tint(rgb, colour).is_some_and(|t| (t - alpha).abs() < 0.03));
            assert_eq!(shade.count() as f32, LEGEND_SWATCH * LEGEND_SWATCH, "swatch {k} at the mode's opacity");
        }
    }

    #[test]
    fn the_map_and_other_agents_are_drawn_in_grey() {
        let p = draw(&scene(), &prediction(), &PictureConfig::default()).unwrap();
        // The lane is 1 px wide: its darkest pixel across it is the lane's
        // grey, or lighter where anti-aliasing split it over two rows.
        let (c, r) = p.frame.to_pixel(O[0] + 10.0, O[1] - 38.0);
        let across: Vec<Rgb> = (r as u32 - 2..=r as u32 + 2).map(|row| p.image.rgb(c as u32, row)).collect();
        let darkest = across.iter().min_by_key(|rgb| rgb[0]).unwrap();
        assert!(darkest[0] == darkest[1] && darkest[1] == darkest[2] && darkest[0] < 235, "{across:?}");
        assert!(darkest[0] >= LANE[0]);
        let (c, r) = p.frame.to_pixel(O[0] + 45.0, O[1] - 25.0);
        assert_eq!(p.image.rgb(c as u32, r as u32), OTHER_AGENT);
    }

    #[test]
    fn bad_predictions_are_named() {
        let s = scene();
        let err = |p: ScenarioPrediction| draw(&s, &p, &PictureConfig::default()).unwrap_err().to_string();
        let mut p = prediction();
        p.object_ids[1] = 9;
        assert_eq!(err(p), "object_ids[1]: no agent with id 9 in the scene");
        let mut p = prediction();
        p.object_ids[1] = 1;
        assert!(err(p).contains("not two distinct agents"));
        let mut p = prediction();
        p.modes[2].trajectories.pop();
        assert_eq!(err(p), "modes[2].trajectories: 1 trajectories, expected one per agent (2)");
        let mut p = prediction();
        p.modes[1].trajectories[0][5][1] = f64::NAN;
        assert_eq!(err(p), "modes[1].trajectories[0][5]: not a finite point");
        let mut p = prediction();
        p.modes[0].confidence = -1.0;
        assert!(err(p).starts_with("modes[0].confidence"));
        let small = PictureConfig { size: 10, ..PictureConfig::default() };
        assert!(draw(&s, &prediction(), &small).unwrap_err().to_string().contains("size 10"));
    }

    #[test]
    fn only_max_modes_are_drawn() {
        let config = PictureConfig { max_modes: 1, ..PictureConfig::default() };
        let p = draw(&scene(), &prediction(), &config).unwrap();
        assert_eq!(p.modes_drawn, 1);
        let second = pixels(&p).filter(|&(_, rgb)| tint(rgb, mode_colour(1)).is_some_and(|t| t > 0.3)).count();
        assert_eq!(second, 0, "mode 1 is not drawn");
    }
}

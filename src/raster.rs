//! The rasterizer: one agent's scene as the 224x448 RGB bird's-eye image the
//! networks see (DESIGN §2), drawn with tiny-skia.
//!
//! Layers, as AIR draws them: the road (map polylines and polygons coloured
//! by type, lanes recoloured by their signal at the current step), then the
//! agents' boxes over the 11 history frames, oldest first, each frame fading
//! what came before by 0.85. Where the agent layer is non-zero (per channel)
//! it replaces the road. The image's agent is green, everyone else yellow;
//! in "green" interaction mode the partner is green too. The re-rasterized
//! interaction input is the base image plus an overlay of the partner's
//! predicted path ([`Rasterizer::overlay`]), not a second full drawing.
//!
//! Every number that shapes the image is in [`RasterConfig`], which travels in
//! the exported models' metadata so trainer and server cannot disagree.
//!
//! Speed: the map is culled by feature bounds against the view, segments are
//! batched into one path per colour, and each history frame's boxes are one
//! fill per colour, so a WOMD-sized scene costs a few dozen draw calls.

use serde::{Deserialize, Serialize};
use tiny_skia::{FillRule, Paint, PathBuilder, Pixmap, Stroke, Transform};

use crate::scene::{
    Bounds, FUTURE_STEPS, FeatureKind, HISTORY_STEPS, LaneType, RoadEdgeType, Scene, SignalState, State,
};

pub type Rgb = [u8; 3];

/// Colours of everything drawn. Defaults follow AIR (DESIGN §2).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Palette {
    pub lane_undefined: Rgb,
    pub lane_freeway: Rgb,
    pub lane_surface_street: Rgb,
    pub lane_bike: Rgb,
    /// Indexed by WOMD `RoadLineType` (0 unknown … 8 passing double yellow).
    pub road_lines: [Rgb; 9],
    pub road_edge_boundary: Rgb,
    pub road_edge_median: Rgb,
    pub stop_sign: Rgb,
    pub crosswalk: Rgb,
    pub speed_bump: Rgb,
    pub driveway: Rgb,
    /// Lanes whose signal is in a stop state (stop, arrow stop, flashing stop).
    pub signal_stop: Rgb,
    pub signal_caution: Rgb,
    pub signal_go: Rgb,
    pub signal_unknown: Rgb,
    /// Every agent but the image's own (and its partner in green mode).
    pub agent_other: Rgb,
    pub agent_self: Rgb,
    /// The partner's predicted path in re-rasterized mode.
    pub overlay: Rgb,
}

impl Default for Palette {
    fn default() -> Self {
        Self {
            lane_undefined: [217, 221, 255],
            lane_freeway: [255, 255, 255],
            lane_surface_street: [217, 221, 255],
            lane_bike: [0, 128, 255],
            road_lines: [
                [128, 128, 128], // unknown
                [200, 200, 200], // broken single white
                [255, 255, 255], // solid single white
                [255, 255, 255], // solid double white
                [200, 200, 0],   // broken single yellow
                [200, 170, 0],   // broken double yellow
                [255, 255, 0],   // solid single yellow
                [255, 200, 0],   // solid double yellow
                [255, 170, 0],   // passing double yellow
            ],
            road_edge_boundary: [128, 0, 255],
            road_edge_median: [128, 0, 255],
            stop_sign: [255, 0, 0],
            crosswalk: [0, 0, 255],
            speed_bump: [153, 128, 153],
            driveway: [96, 96, 96],
            signal_stop: [255, 0, 0],
            signal_caution: [255, 255, 0],
            signal_go: [0, 255, 0],
            signal_unknown: [255, 255, 255],
            agent_other: [255, 255, 0],
            agent_self: [0, 255, 0],
            overlay: [255, 155, 55],
        }
    }
}

/// Raster geometry and style. `Default` is AIR's: 224 rows x 448 columns,
/// 2.5 px/m, the agent at column 112, row 112, heading along +column.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RasterConfig {
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    pub pixels_per_metre: f32,
    /// Pixel column of the agent's current centre.
    pub agent_column: f32,
    /// Pixel row of the agent's current centre.
    pub agent_row: f32,
    /// History frames drawn (oldest first, ending at the current step).
    pub history_frames: usize,
    /// Factor the agent layer is multiplied by before each frame is drawn.
    pub history_fade: f32,
    /// Anti-alias the agents' boxes. Off by default, like OpenCV's
    /// `fillPoly`: every pixel is then wholly one frame's colour, so the
    /// 0.85 fade is exact, and solid fills take tiny-skia's memset path.
    pub agent_anti_alias: bool,
    /// Radius of the disc drawn for a stop sign (metres).
    pub stop_sign_radius: f32,
    /// Re-rasterization: every `overlay_stride`-th step of the 10 Hz
    /// prediction, starting at step `overlay_stride - 1` (2 Hz: 0.5 … 8.0 s).
    pub overlay_stride: usize,
    pub overlay_line_width: f32,
    /// Brightness factor per segment away from now.
    pub overlay_fade: f32,
    pub palette: Palette,
}

impl Default for RasterConfig {
    fn default() -> Self {
        Self {
            width: 448,
            height: 224,
            pixels_per_metre: 2.5,
            agent_column: 112.0,
            agent_row: 112.0,
            history_frames: HISTORY_STEPS,
            history_fade: 0.85,
            agent_anti_alias: false,
            stop_sign_radius: 1.0,
            overlay_stride: 5,
            overlay_line_width: 2.0,
            overlay_fade: 0.9,
            palette: Palette::default(),
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RasterError {
    #[error("raster config: {0}")]
    Config(String),
    #[error("agent index {0} is not in the scene")]
    NoSuchAgent(usize),
    #[error("agent {0} has no valid state at the current time")]
    InvalidCurrentState(i64),
    #[error("overlay trajectory has {got} points, expected {FUTURE_STEPS}")]
    OverlayLength { got: usize },
}

impl RasterConfig {
    pub fn validate(&self) -> Result<(), RasterError> {
        let bad = |m: &str| Err(RasterError::Config(m.into()));
        if !(1..=4096).contains(&self.width) || !(1..=4096).contains(&self.height) {
            return bad("width and height must be in 1..=4096");
        }
        if !(self.pixels_per_metre.is_finite() && self.pixels_per_metre > 0.0) {
            return bad("pixels_per_metre must be positive");
        }
        if !(self.agent_column.is_finite() && self.agent_row.is_finite()) {
            return bad("agent_column and agent_row must be finite");
        }
        if !(1..=HISTORY_STEPS).contains(&self.history_frames) {
            return bad("history_frames must be in 1..=11");
        }
        for (name, f) in [("history_fade", self.history_fade), ("overlay_fade", self.overlay_fade)] {
            if !(f.is_finite() && (0.0..=1.0).contains(&f)) {
                return Err(RasterError::Config(format!("{name} must be in [0, 1]")));
            }
        }
        for (name, w) in [("overlay_line_width", self.overlay_line_width), ("stop_sign_radius", self.stop_sign_radius)]
        {
            if !(w.is_finite() && w > 0.0 && w <= 100.0) {
                return Err(RasterError::Config(format!("{name} must be in (0, 100]")));
            }
        }
        if !(1..=FUTURE_STEPS).contains(&self.overlay_stride) {
            return bad("overlay_stride must be in 1..=80");
        }
        Ok(())
    }

    /// Values per image in the network's CHW float layout.
    pub fn chw_len(&self) -> usize {
        3 * self.width as usize * self.height as usize
    }
}

/// The agent frame as pixels: AIR's mapping of a world offset (dx, dy) to
/// `col = c0 + k (c dx + s dy)`, `row = r0 + k (-s dx + c dy)`, so the agent's
/// heading points along +column and its left is +row.
#[derive(Clone, Copy, Debug)]
pub struct View {
    origin: [f64; 2],
    cos: f64,
    sin: f64,
    scale: f64,
    column: f64,
    row: f64,
}

impl View {
    pub fn new(config: &RasterConfig, x: f64, y: f64, heading: f32) -> Self {
        let h = f64::from(heading);
        Self {
            origin: [x, y],
            cos: h.cos(),
            sin: h.sin(),
            scale: f64::from(config.pixels_per_metre),
            column: f64::from(config.agent_column),
            row: f64::from(config.agent_row),
        }
    }

    /// World point -> (column, row).
    #[inline]
    pub fn to_pixel(&self, x: f64, y: f64) -> (f32, f32) {
        let (dx, dy) = (x - self.origin[0], y - self.origin[1]);
        (
            (self.column + self.scale * (self.cos * dx + self.sin * dy)) as f32,
            (self.row + self.scale * (-self.sin * dx + self.cos * dy)) as f32,
        )
    }

    /// (column, row) -> world point.
    pub fn to_world(&self, column: f64, row: f64) -> (f64, f64) {
        let u = (column - self.column) / self.scale;
        let v = (row - self.row) / self.scale;
        (self.origin[0] + u * self.cos - v * self.sin, self.origin[1] + u * self.sin + v * self.cos)
    }

    /// World-frame bounds of the image, grown by `margin` pixels.
    pub fn world_bounds(&self, width: u32, height: u32, margin: f64) -> Bounds {
        let (w, h) = (f64::from(width) + margin, f64::from(height) + margin);
        let corners = [(-margin, -margin), (w, -margin), (-margin, h), (w, h)].map(|(c, r)| {
            let (x, y) = self.to_world(c, r);
            [x, y]
        });
        Bounds::of(&corners)
    }
}

/// A finished image: RGBA8 with alpha 255 everywhere (tiny-skia's pixmap).
#[derive(Clone, Debug, PartialEq)]
pub struct Raster {
    pixmap: Pixmap,
}

impl Raster {
    pub fn width(&self) -> u32 {
        self.pixmap.width()
    }

    pub fn height(&self) -> u32 {
        self.pixmap.height()
    }

    /// RGB at (column, row).
    pub fn rgb(&self, column: u32, row: u32) -> Rgb {
        let p = self.pixmap.pixel(column, row).expect("pixel inside the image");
        [p.red(), p.green(), p.blue()]
    }

    /// Writes the image as float32 CHW with values in [0, 1], the networks'
    /// input layout; `out` must hold `3 * width * height` values.
    pub fn write_chw(&self, out: &mut [f32]) {
        let n = (self.width() * self.height()) as usize;
        assert_eq!(out.len(), 3 * n, "CHW buffer size");
        let (r, rest) = out.split_at_mut(n);
        let (g, b) = rest.split_at_mut(n);
        for (i, px) in self.pixmap.data().chunks_exact(4).enumerate() {
            r[i] = unit(px[0]);
            g[i] = unit(px[1]);
            b[i] = unit(px[2]);
        }
    }

    /// The same layout as [`Raster::write_chw`] in bytes, for compact
    /// training shards; [`unit`] turns each byte into the network's value.
    pub fn write_chw_u8(&self, out: &mut [u8]) {
        let n = (self.width() * self.height()) as usize;
        assert_eq!(out.len(), 3 * n, "CHW buffer size");
        for (i, px) in self.pixmap.data().chunks_exact(4).enumerate() {
            out[i] = px[0];
            out[n + i] = px[1];
            out[2 * n + i] = px[2];
        }
    }

    pub fn to_chw(&self) -> Vec<f32> {
        let mut v = vec![0.0; 3 * (self.width() * self.height()) as usize];
        self.write_chw(&mut v);
        v
    }

    /// PNG for people (448 wide, 224 high by default).
    pub fn to_png(&self) -> Vec<u8> {
        self.pixmap.encode_png().expect("encoding an in-memory pixmap cannot fail")
    }
}

/// A stored byte as the network's input value, in [0, 1]: the one
/// conversion training (from shards) and serving (from rasters) share.
#[inline]
pub fn unit(v: u8) -> f32 {
    f32::from(v) * (1.0 / 255.0)
}

/// Draws scenes into images with one fixed configuration.
#[derive(Clone, Debug)]
pub struct Rasterizer {
    config: RasterConfig,
}

/// Our pixel coordinates put pixel centres on integers (as AIR's OpenCV
/// drawing does: "column 112" is the centre of pixel 112); tiny-skia puts
/// them at +0.5, so every draw call shifts by half a pixel.
const PIXEL_CENTRES: Transform = Transform { sx: 1.0, kx: 0.0, ky: 0.0, sy: 1.0, tx: 0.5, ty: 0.5 };

fn paint(c: Rgb, scale: f32) -> Paint<'static> {
    let s = |v: u8| (f32::from(v) * scale).round().clamp(0.0, 255.0) as u8;
    let mut p = Paint::default();
    p.set_color_rgba8(s(c[0]), s(c[1]), s(c[2]), 255);
    p.anti_alias = true;
    p
}

impl Rasterizer {
    pub fn new(config: RasterConfig) -> Result<Self, RasterError> {
        config.validate()?;
        Ok(Self { config })
    }

    pub fn config(&self) -> &RasterConfig {
        &self.config
    }

    /// The view centred on `agent`'s current state.
    pub fn view(&self, scene: &Scene, agent: usize) -> Result<View, RasterError> {
        let a = scene.agents.get(agent).ok_or(RasterError::NoSuchAgent(agent))?;
        let s = scene.current_state(agent);
        if !s.valid {
            return Err(RasterError::InvalidCurrentState(a.id));
        }
        Ok(View::new(&self.config, s.x, s.y, s.heading))
    }

    /// The base image of `agent`. `partner`, if given, is drawn green too
    /// (AIR²'s "green" interaction input).
    pub fn render(&self, scene: &Scene, agent: usize, partner: Option<usize>) -> Result<Raster, RasterError> {
        let view = self.view(scene, agent)?;
        if let Some(p) = partner {
            scene.agents.get(p).ok_or(RasterError::NoSuchAgent(p))?;
        }
        let (w, h) = (self.config.width, self.config.height);
        let mut road = Pixmap::new(w, h).expect("validated size");
        road.fill(tiny_skia::Color::BLACK);
        self.draw_road(&mut road, scene, &view);
        let mut agents = Pixmap::new(w, h).expect("validated size");
        self.draw_agents(&mut agents, scene, &view, agent, partner);
        // Per channel: where the agent layer is non-zero it replaces the road.
        // The agent layer is premultiplied on transparent black, so its RGB is
        // exactly what AIR's layer drawn on a black canvas holds.
        for (r, a) in road.data_mut().chunks_exact_mut(4).zip(agents.data().chunks_exact(4)) {
            // Premultiplied: zero alpha means all channels are zero.
            if a[3] == 0 {
                continue;
            }
            for c in 0..3 {
                if a[c] != 0 {
                    r[c] = a[c];
                }
            }
        }
        Ok(Raster { pixmap: road })
    }

    /// Re-rasterization: `base` (the image of `agent`) plus the partner's
    /// predicted future `trajectory` (80 world points at 10 Hz), drawn at 2 Hz
    /// as 15 fading segments from the far end to the near end.
    pub fn overlay(
        &self,
        base: &Raster,
        scene: &Scene,
        agent: usize,
        trajectory: &[[f64; 2]],
    ) -> Result<Raster, RasterError> {
        if trajectory.len() != FUTURE_STEPS {
            return Err(RasterError::OverlayLength { got: trajectory.len() });
        }
        let view = self.view(scene, agent)?;
        let stride = self.config.overlay_stride;
        let pts: Vec<(f32, f32)> =
            trajectory.iter().skip(stride - 1).step_by(stride).map(|&[x, y]| view.to_pixel(x, y)).collect();
        let mut pixmap = base.pixmap.clone();
        let stroke = Stroke { width: self.config.overlay_line_width, ..Stroke::default() };
        for i in (0..pts.len().saturating_sub(1)).rev() {
            let (a, b) = (pts[i], pts[i + 1]);
            if !segment_may_show(a, b, self.config.width, self.config.height, stroke.width) {
                continue;
            }
            let mut pb = PathBuilder::new();
            pb.move_to(a.0, a.1);
            pb.line_to(b.0, b.1);
            if let Some(path) = pb.finish() {
                let p = paint(self.config.palette.overlay, self.config.overlay_fade.powi(i as i32));
                pixmap.stroke_path(&path, &p, &stroke, PIXEL_CENTRES, None);
            }
        }
        Ok(Raster { pixmap })
    }

    fn lane_colour(&self, kind: FeatureKind, signal: Option<SignalState>) -> Rgb {
        let p = &self.config.palette;
        if let Some(s) = signal {
            use SignalState::*;
            return match s {
                Stop | ArrowStop | FlashingStop => p.signal_stop,
                Caution | ArrowCaution | FlashingCaution => p.signal_caution,
                Go | ArrowGo => p.signal_go,
                Unknown => p.signal_unknown,
            };
        }
        match kind {
            FeatureKind::Lane(LaneType::Undefined) => p.lane_undefined,
            FeatureKind::Lane(LaneType::Freeway) => p.lane_freeway,
            FeatureKind::Lane(LaneType::SurfaceStreet) => p.lane_surface_street,
            FeatureKind::Lane(LaneType::BikeLane) => p.lane_bike,
            FeatureKind::RoadLine(t) => p.road_lines[t as usize],
            FeatureKind::RoadEdge(RoadEdgeType::Median) => p.road_edge_median,
            FeatureKind::RoadEdge(_) => p.road_edge_boundary,
            FeatureKind::StopSign => p.stop_sign,
            FeatureKind::Crosswalk => p.crosswalk,
            FeatureKind::SpeedBump => p.speed_bump,
            FeatureKind::Driveway => p.driveway,
        }
    }

    fn draw_road(&self, pixmap: &mut Pixmap, scene: &Scene, view: &View) {
        let (w, h) = (self.config.width, self.config.height);
        let cull = view.world_bounds(w, h, 3.0);
        let mut stop_signs = PathBuilder::new();
        let radius = self.config.stop_sign_radius * self.config.pixels_per_metre;
        let mut lines = LinePainter { data: pixmap.data_mut(), width: w as i32, height: h as i32, colour: [0; 3] };
        for f in &scene.map_features {
            if !f.bounds.intersects(&cull) {
                continue;
            }
            if f.kind == FeatureKind::StopSign {
                let (c, r) = view.to_pixel(f.points[0][0], f.points[0][1]);
                stop_signs.push_circle(c, r, radius);
                continue;
            }
            let signal = match f.kind {
                FeatureKind::Lane(_) => scene.signals.iter().find(|s| s.lane_id == f.id).map(|s| s.state),
                _ => None,
            };
            lines.colour = self.lane_colour(f.kind, signal);
            lines.polyline(f.points.iter().map(|&[x, y]| view.to_pixel(x, y)), f.kind.is_polygon());
        }
        if let Some(path) = stop_signs.finish() {
            pixmap.fill_path(&path, &paint(self.config.palette.stop_sign, 1.0), FillRule::Winding, PIXEL_CENTRES, None);
        }
    }

    fn draw_agents(&self, pixmap: &mut Pixmap, scene: &Scene, view: &View, agent: usize, partner: Option<usize>) {
        let cfg = &self.config;
        let (w, h) = (cfg.width, cfg.height);
        let k = cfg.pixels_per_metre;
        let frames = cfg.history_frames;
        let green = |i: usize| i == agent || Some(i) == partner;
        let histories: Vec<[State; HISTORY_STEPS]> = (0..scene.agents.len()).map(|i| scene.history(i)).collect();
        for f in 0..frames {
            let step = HISTORY_STEPS - frames + f;
            // Drawing frame f at fade^(frames-1-f) equals AIR's "multiply the
            // layer, then draw" (the fade is linear), without touching every
            // pixel eleven times.
            let scale = cfg.history_fade.powi((frames - 1 - f) as i32);
            let mut others = PathBuilder::new();
            let mut own = PathBuilder::new();
            for (i, hist) in histories.iter().enumerate() {
                let s = &hist[step];
                if !s.valid {
                    continue;
                }
                let (c, r) = view.to_pixel(s.x, s.y);
                let reach = 0.5 * s.length.hypot(s.width) * k + 2.0;
                if c + reach < 0.0 || r + reach < 0.0 || c - reach > w as f32 || r - reach > h as f32 {
                    continue;
                }
                let pb = if green(i) { &mut own } else { &mut others };
                add_box(pb, view, s, k);
            }
            for (pb, colour) in [(others, cfg.palette.agent_other), (own, cfg.palette.agent_self)] {
                if let Some(path) = pb.finish() {
                    let mut paint = paint(colour, scale);
                    paint.anti_alias = cfg.agent_anti_alias;
                    pixmap.fill_path(&path, &paint, FillRule::Winding, PIXEL_CENTRES, None);
                }
            }
        }
    }
}

/// Adds an oriented box as a closed subpath, in pixels.
fn add_box(pb: &mut PathBuilder, view: &View, s: &State, k: f32) {
    let (c, r) = view.to_pixel(s.x, s.y);
    // The box's axes in pixel space: heading relative to the view's, with the
    // view's mirror (row = left) applied.
    let rel = f64::from(s.heading) - view.sin.atan2(view.cos);
    let (sin, cos) = (rel.sin() as f32, rel.cos() as f32);
    let (hl, hw) = (0.5 * s.length * k, 0.5 * s.width * k);
    let fwd = (cos * hl, sin * hl);
    let left = (-sin * hw, cos * hw);
    pb.move_to(c + fwd.0 + left.0, r + fwd.1 + left.1);
    pb.line_to(c + fwd.0 - left.0, r + fwd.1 - left.1);
    pb.line_to(c - fwd.0 - left.0, r - fwd.1 - left.1);
    pb.line_to(c - fwd.0 + left.0, r - fwd.1 + left.1);
    pb.close();
}

/// Whether a segment's bounds touch the image (grown by `pad`).
#[inline]
fn segment_may_show(a: (f32, f32), b: (f32, f32), w: u32, h: u32, pad: f32) -> bool {
    !((a.0 < -pad && b.0 < -pad)
        || (a.1 < -pad && b.1 < -pad)
        || (a.0 > w as f32 + pad && b.0 > w as f32 + pad)
        || (a.1 > h as f32 + pad && b.1 > h as f32 + pad))
}

/// Anti-aliased 1 px lines (Xiaolin Wu's algorithm) straight into an opaque
/// RGBA8 buffer, source-over with the pixel's coverage, like OpenCV's
/// `LINE_AA` that AIR drew with. Written here rather than using tiny-skia's
/// hairline stroker because that one runs its general blending pipeline per
/// pixel: on the real WOMD scene it cost ~1 ms of a 1.4 ms raster, this
/// costs a small fraction of it (benches/raster.rs).
struct LinePainter<'a> {
    data: &'a mut [u8],
    width: i32,
    height: i32,
    colour: Rgb,
}

impl LinePainter<'_> {
    #[inline]
    fn plot(&mut self, x: i32, y: i32, coverage: f32) {
        if x < 0 || y < 0 || x >= self.width || y >= self.height || coverage <= 0.0 {
            return;
        }
        let i = 4 * (y * self.width + x) as usize;
        let a = coverage.min(1.0);
        for c in 0..3 {
            let d = f32::from(self.data[i + c]);
            self.data[i + c] = (d + (f32::from(self.colour[c]) - d) * a + 0.5) as u8;
        }
    }

    /// Draws one segment; `with_end` false leaves out the pixel of its end
    /// point, so joined segments do not blend their shared pixel twice.
    fn segment(&mut self, a: (f32, f32), b: (f32, f32), with_end: bool) {
        let (mut x0, mut y0, mut x1, mut y1) = (a.0, a.1, b.0, b.1);
        let steep = (y1 - y0).abs() > (x1 - x0).abs();
        if steep {
            std::mem::swap(&mut x0, &mut y0);
            std::mem::swap(&mut x1, &mut y1);
        }
        let reversed = x0 > x1;
        if reversed {
            std::mem::swap(&mut x0, &mut x1);
            std::mem::swap(&mut y0, &mut y1);
        }
        let (mut from, mut to) = (x0.round() as i32, x1.round() as i32);
        if !with_end {
            // After the swap the end point is the left end when reversed.
            if reversed { from += 1 } else { to -= 1 }
        }
        let (major, minor) = if steep { (self.height, self.width) } else { (self.width, self.height) };
        let gradient = if x1 - x0 > 1e-6 { (y1 - y0) / (x1 - x0) } else { 0.0 };
        for x in from.max(0)..=to.min(major - 1) {
            let y = y0 + gradient * (x as f32 - x0);
            let yf = y.floor();
            let (yi, f) = (yf as i32, y - yf);
            if yi < -1 || yi >= minor {
                continue;
            }
            if steep {
                self.plot(yi, x, 1.0 - f);
                self.plot(yi + 1, x, f);
            } else {
                self.plot(x, yi, 1.0 - f);
                self.plot(x, yi + 1, f);
            }
        }
    }

    /// Draws a polyline (closed: back to its first point), skipping segments
    /// wholly off one side of the image.
    fn polyline(&mut self, pts: impl Iterator<Item = (f32, f32)>, closed: bool) {
        let (w, h) = (self.width as f32 + 2.0, self.height as f32 + 2.0);
        let off = |a: (f32, f32), b: (f32, f32)| {
            (a.0 < -2.0 && b.0 < -2.0) || (a.1 < -2.0 && b.1 < -2.0) || (a.0 > w && b.0 > w) || (a.1 > h && b.1 > h)
        };
        // A segment is drawn once the next is known: only the last of a run
        // of visible segments includes its end pixel.
        let mut pending: Option<((f32, f32), (f32, f32))> = None;
        let (mut first, mut prev, mut count) = (None, None, 0);
        let step = |this: &mut Self, pending: &mut Option<_>, a, b| {
            if off(a, b) {
                if let Some((s, e)) = pending.take() {
                    this.segment(s, e, true);
                }
            } else if let Some((s, e)) = pending.replace((a, b)) {
                this.segment(s, e, false);
            }
        };
        for p in pts {
            count += 1;
            match prev {
                None => first = Some(p),
                Some(a) => step(self, &mut pending, a, p),
            }
            prev = Some(p);
        }
        let closing = closed && count > 2 && first != prev;
        if let (true, Some(a), Some(b)) = (closing, prev, first) {
            step(self, &mut pending, a, b);
        }
        if let Some((s, e)) = pending {
            // A polygon's closing segment ends on its first, drawn, pixel.
            self.segment(s, e, !closing);
        } else if let (1, Some(p)) = (count, first) {
            self.plot(p.0.round() as i32, p.1.round() as i32, 1.0);
        }
    }
}

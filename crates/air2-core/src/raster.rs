//! The rasterizer: one agent's scene as the 224x448 RGB bird's-eye image the
//! networks see (docs/method.md §2), drawn with tiny-skia.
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
//!
//! Work: what an image costs is bounded by the image, not by the request. A
//! snapshot may carry a million map points, and a lane zig-zagging across the
//! view plots hundreds of pixels per point (seconds per image), so every
//! plotted pixel is counted against a [`DrawBudget`]: past its `max_pixels`
//! the image is refused ([`RasterError::TooMuchToDraw`]) within one more
//! segment, and its cancel flag is polled inside the drawing loops, every few
//! thousand pixels or segments. Segments are clipped to the view before they
//! are walked, so only what can show is counted. Real WOMD scenes plot a small
//! fraction of [`DEFAULT_MAX_DRAWN_PIXELS`].

use serde::{Deserialize, Serialize};
use tiny_skia::{FillRule, Paint, PathBuilder, Pixmap, Stroke, Transform};

use crate::cancel::Cancel;
use crate::scene::{
    Bounds, FUTURE_STEPS, FeatureKind, HISTORY_STEPS, LaneType, RoadEdgeType, Scene, Signal, SignalState, State,
};

pub type Rgb = [u8; 3];

/// Colours of everything drawn. Defaults follow AIR (docs/method.md §2).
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
    #[error("drawing was cancelled")]
    Cancelled,
    /// `pixels` is the count when drawing stopped: past `limit` by at most
    /// one segment, disc or box.
    #[error(
        "the map features and agents in agent {agent_id}'s view would draw more than {limit} pixels \
         (stopped at {pixels}); send only the map around the agents"
    )]
    TooMuchToDraw { agent_id: i64, pixels: u64, limit: u64 },
}

/// The pixels one image may plot by default: about 10 times the most that
/// any predictable agent's image of the real WOMD scenes in ../shared/womd
/// plots (`measure_pixels_drawn_by_real_scenes` below), and 14 image areas,
/// so no real scene comes near it, while a lane zig-zagging across the view
/// is refused after a few thousand of its segments. An overlay in the
/// default configuration (15 segments of 2 px) cannot reach it.
pub const DEFAULT_MAX_DRAWN_PIXELS: u64 = 1_400_000;

/// The work one image may cost: pixels plotted (each step along a line; for
/// a stop sign's disc, an agent's box or an overlay stroke, the pixels it
/// can cover in the image), and a flag that stops the drawing once nobody
/// waits for it. `max_pixels` applies to each call on its own.
#[derive(Clone, Debug)]
pub struct DrawBudget {
    pub max_pixels: u64,
    pub cancel: Option<Cancel>,
}

impl DrawBudget {
    /// No limit and no flag: what [`Rasterizer::render`] and
    /// [`Rasterizer::overlay`] draw with, for the trainer's own scenes.
    pub const UNLIMITED: DrawBudget = DrawBudget { max_pixels: u64::MAX, cancel: None };

    pub fn new(max_pixels: u64, cancel: Option<Cancel>) -> Self {
        Self { max_pixels, cancel }
    }

    pub fn unlimited() -> Self {
        Self::UNLIMITED
    }
}

impl Default for DrawBudget {
    /// [`DEFAULT_MAX_DRAWN_PIXELS`], not cancellable.
    fn default() -> Self {
        Self::new(DEFAULT_MAX_DRAWN_PIXELS, None)
    }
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
    rotation: crate::frame::Rotation,
    scale: f64,
    column: f64,
    row: f64,
}

impl View {
    pub fn new(config: &RasterConfig, x: f64, y: f64, heading: f32) -> Self {
        Self {
            origin: [x, y],
            rotation: crate::frame::Rotation::of_heading(heading),
            scale: f64::from(config.pixels_per_metre),
            column: f64::from(config.agent_column),
            row: f64::from(config.agent_row),
        }
    }

    /// World point -> (column, row).
    #[inline]
    pub fn to_pixel(&self, x: f64, y: f64) -> (f32, f32) {
        let (u, v) = self.rotation.to_agent(x - self.origin[0], y - self.origin[1]);
        ((self.column + self.scale * u) as f32, (self.row + self.scale * v) as f32)
    }

    /// (column, row) -> world point.
    pub fn to_world(&self, column: f64, row: f64) -> (f64, f64) {
        let u = (column - self.column) / self.scale;
        let v = (row - self.row) / self.scale;
        let [x, y] = self.rotation.to_world(self.origin, u, v);
        (x, y)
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
    /// Wraps a finished drawing of another module (`air2_metrics::picture`);
    /// it must be opaque, as every `Raster` is.
    pub fn from_pixmap(pixmap: Pixmap) -> Raster {
        Raster { pixmap }
    }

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

    /// The same layout as [`Raster::append_chw`] in bytes, for compact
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
        let mut v = Vec::new();
        self.append_chw(&mut v);
        v
    }

    /// Appends the image as float32 CHW with values in [0, 1], the
    /// networks' input layout (a batch's images one after another). Appended,
    /// not written into a zeroed buffer: zeroing a request's 2.4 MB of images
    /// first cost as much as converting them (perf, `air2 serve` on real-1).
    pub fn append_chw(&self, out: &mut Vec<f32>) {
        let n = self.chw_len();
        out.reserve(n);
        let start = out.len();
        self.write_chw(&mut out.spare_capacity_mut()[..n]);
        // SAFETY: `write_chw` wrote all `n` floats after `start`.
        unsafe { out.set_len(start + n) };
    }

    /// Floats in [`Raster::append_chw`]'s layout: 3 x height x width.
    pub fn chw_len(&self) -> usize {
        3 * (self.width() * self.height()) as usize
    }

    /// Writes every one of `out`'s [`Raster::chw_len`] floats, in
    /// [`Raster::append_chw`]'s layout: the one float conversion. Into
    /// uninitialised memory, so a caller can fill a batch's tensor from
    /// several threads without zeroing it first ([`crate::tensors`]).
    pub fn write_chw(&self, out: &mut [std::mem::MaybeUninit<f32>]) {
        let (px, _) = self.pixmap.data().as_chunks::<4>();
        assert_eq!(out.len(), 3 * px.len(), "CHW buffer size");
        for (c, plane) in out.chunks_exact_mut(px.len()).enumerate() {
            // A pixel as one little-endian word, its channel shifted out:
            // this compiles to whole-vector shifts and conversions, where
            // picking every fourth byte did not (2.6x faster, same floats:
            // `unit` of the same byte).
            let shift = 8 * c;
            for (o, p) in plane.iter_mut().zip(px) {
                o.write(unit((u32::from_le_bytes(*p) >> shift) as u8));
            }
        }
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
    /// (AIR²'s "green" interaction input). Unbounded: for scenes the caller
    /// trusts; requests go through [`Rasterizer::render_within`].
    pub fn render(&self, scene: &Scene, agent: usize, partner: Option<usize>) -> Result<Raster, RasterError> {
        self.render_within(scene, agent, partner, &DrawBudget::UNLIMITED)
    }

    /// [`Rasterizer::render`] within `budget`: the same pixels, or
    /// [`RasterError::TooMuchToDraw`] / [`RasterError::Cancelled`] once the
    /// budget is spent or its flag is up.
    pub fn render_within(
        &self,
        scene: &Scene,
        agent: usize,
        partner: Option<usize>,
        budget: &DrawBudget,
    ) -> Result<Raster, RasterError> {
        self.render_metered(scene, agent, partner, &mut Meter::new(budget))
    }

    fn render_metered(
        &self,
        scene: &Scene,
        agent: usize,
        partner: Option<usize>,
        meter: &mut Meter,
    ) -> Result<Raster, RasterError> {
        let view = self.view(scene, agent)?;
        if let Some(p) = partner {
            scene.agents.get(p).ok_or(RasterError::NoSuchAgent(p))?;
        }
        let agent_id = scene.agents[agent].id;
        meter.poll().map_err(|s| meter.error(s, agent_id))?;
        let (w, h) = (self.config.width, self.config.height);
        let mut road = Pixmap::new(w, h).expect("validated size");
        road.fill(tiny_skia::Color::BLACK);
        self.draw_road(&mut road, scene, &view, meter).map_err(|s| meter.error(s, agent_id))?;
        let mut agents = Pixmap::new(w, h).expect("validated size");
        self.draw_agents(&mut agents, scene, &view, agent, partner, meter).map_err(|s| meter.error(s, agent_id))?;
        replace_where_drawn(road.data_mut(), agents.data());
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
        self.overlay_within(base, scene, agent, trajectory, &DrawBudget::UNLIMITED)
    }

    /// [`Rasterizer::overlay`] within `budget`. Each segment is charged the
    /// pixels its stroke can cover in the image.
    pub fn overlay_within(
        &self,
        base: &Raster,
        scene: &Scene,
        agent: usize,
        trajectory: &[[f64; 2]],
        budget: &DrawBudget,
    ) -> Result<Raster, RasterError> {
        self.overlay_metered(base.clone(), scene, agent, trajectory, &mut Meter::new(budget))
    }

    /// [`Rasterizer::overlay_within`] drawn onto `base` itself, which the
    /// caller no longer needs: the server's re-rasterization, where copying
    /// each 400 kB base image first was measurable.
    pub fn overlay_onto(
        &self,
        base: Raster,
        scene: &Scene,
        agent: usize,
        trajectory: &[[f64; 2]],
        budget: &DrawBudget,
    ) -> Result<Raster, RasterError> {
        self.overlay_metered(base, scene, agent, trajectory, &mut Meter::new(budget))
    }

    fn overlay_metered(
        &self,
        base: Raster,
        scene: &Scene,
        agent: usize,
        trajectory: &[[f64; 2]],
        meter: &mut Meter,
    ) -> Result<Raster, RasterError> {
        if trajectory.len() != FUTURE_STEPS {
            return Err(RasterError::OverlayLength { got: trajectory.len() });
        }
        let view = self.view(scene, agent)?;
        let agent_id = scene.agents[agent].id;
        meter.poll().map_err(|s| meter.error(s, agent_id))?;
        let (w, h) = (self.config.width, self.config.height);
        let stride = self.config.overlay_stride;
        let pts: Vec<(f32, f32)> =
            trajectory.iter().skip(stride - 1).step_by(stride).map(|&[x, y]| view.to_pixel(x, y)).collect();
        let mut pixmap = base.pixmap;
        let stroke = Stroke { width: self.config.overlay_line_width, ..Stroke::default() };
        for i in (0..pts.len().saturating_sub(1)).rev() {
            let (a, b) = (pts[i], pts[i + 1]);
            if !segment_may_show(a, b, w, h, stroke.width) {
                continue;
            }
            // A stroke covers its length by its width, plus a pixel of
            // anti-aliasing around; a straight segment crosses the image
            // over its diagonal at most.
            let pad = 0.5 * stroke.width + 1.0;
            let reach = (a.0 - b.0).hypot(a.1 - b.1).min((w as f32).hypot(h as f32)) + 2.0 * pad;
            let bbox =
                clipped_area((a.0.min(b.0) - pad, a.0.max(b.0) + pad), (a.1.min(b.1) - pad, a.1.max(b.1) + pad), w, h);
            meter.charge(bbox.min((reach * 2.0 * pad).ceil() as u64)).map_err(|s| meter.error(s, agent_id))?;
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

    fn draw_road(&self, pixmap: &mut Pixmap, scene: &Scene, view: &View, meter: &mut Meter) -> Result<(), Stop> {
        let (w, h) = (self.config.width, self.config.height);
        let cull = view.world_bounds(w, h, 3.0);
        let mut stop_signs = PathBuilder::new();
        let radius = self.config.stop_sign_radius * self.config.pixels_per_metre;
        let signals = SignalTable::new(&scene.signals);
        let mut lines =
            LinePainter { data: pixmap.data_mut(), width: w as i32, height: h as i32, colour: [0; 3], meter };
        for f in &scene.map_features {
            if !f.bounds.intersects(&cull) {
                continue;
            }
            if f.kind == FeatureKind::StopSign {
                let (c, r) = view.to_pixel(f.points[0][0], f.points[0][1]);
                let reach = radius + 1.0;
                lines.meter.charge(clipped_area((c - reach, c + reach), (r - reach, r + reach), w, h))?;
                stop_signs.push_circle(c, r, radius);
                continue;
            }
            let signal = match f.kind {
                FeatureKind::Lane(_) => signals.get(f.id),
                _ => None,
            };
            lines.colour = self.lane_colour(f.kind, signal);
            lines.polyline(f.points.iter().map(|&[x, y]| view.to_pixel(x, y)), f.kind.is_polygon())?;
        }
        if let Some(path) = stop_signs.finish() {
            pixmap.fill_path(&path, &paint(self.config.palette.stop_sign, 1.0), FillRule::Winding, PIXEL_CENTRES, None);
        }
        Ok(())
    }

    fn draw_agents(
        &self,
        pixmap: &mut Pixmap,
        scene: &Scene,
        view: &View,
        agent: usize,
        partner: Option<usize>,
        meter: &mut Meter,
    ) -> Result<(), Stop> {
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
                // The box and a pixel around it, or its clipped bounding
                // square where less. Not the square alone: it is 3 times a
                // car's area and more a truck's, and a real scene draws
                // a thousand boxes and more (11 frames of ~100 agents).
                let area = (s.length * k + 2.0) * (s.width * k + 2.0);
                let bbox = clipped_area((c - reach, c + reach), (r - reach, r + reach), w, h);
                meter.charge(bbox.min(area.ceil() as u64))?;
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
        Ok(())
    }
}

/// Each lane's signal, found by lane id: built once per image, so thousands
/// of lanes against thousands of signals cost a sort and a binary search
/// each, not their product.
struct SignalTable(Vec<(i64, SignalState)>);

impl SignalTable {
    fn new(signals: &[Signal]) -> Self {
        let mut v: Vec<(i64, SignalState)> = signals.iter().map(|s| (s.lane_id, s.state)).collect();
        // A stable sort and `dedup` (which keeps the first of a run) leave the
        // first signal listed for a lane: what a linear search finds.
        v.sort_by_key(|&(id, _)| id);
        v.dedup_by_key(|&mut (id, _)| id);
        Self(v)
    }

    fn get(&self, lane_id: i64) -> Option<SignalState> {
        self.0.binary_search_by_key(&lane_id, |&(id, _)| id).ok().map(|i| self.0[i].1)
    }
}

/// Why a metered drawing stopped.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Stop {
    Cancelled,
    TooMuch,
}

/// Pixels plotted (or, in a polyline, points passed) between two looks at
/// the cancel flag: a relaxed atomic load every few microseconds of drawing.
const POLL_EVERY: u64 = 4096;

/// Counts an image's pixels against its [`DrawBudget`].
struct Meter<'a> {
    drawn: u64,
    limit: u64,
    cancel: Option<&'a Cancel>,
    /// The next count at which to compare with the limit and poll: one test
    /// per charge does both.
    next_check: u64,
}

impl<'a> Meter<'a> {
    fn new(budget: &'a DrawBudget) -> Self {
        let mut meter = Self { drawn: 0, limit: budget.max_pixels, cancel: budget.cancel.as_ref(), next_check: 0 };
        meter.schedule();
        meter
    }

    fn schedule(&mut self) {
        self.next_check = self.limit.saturating_add(1).min(self.drawn.saturating_add(POLL_EVERY));
    }

    /// Called before drawing what plots `pixels`, so an image is refused
    /// before the segment or shape that would take it past the limit.
    #[inline]
    fn charge(&mut self, pixels: u64) -> Result<(), Stop> {
        self.drawn = self.drawn.saturating_add(pixels);
        if self.drawn < self.next_check { Ok(()) } else { self.check() }
    }

    #[cold]
    fn check(&mut self) -> Result<(), Stop> {
        if self.drawn > self.limit {
            return Err(Stop::TooMuch);
        }
        self.schedule();
        self.poll()
    }

    fn poll(&self) -> Result<(), Stop> {
        match self.cancel {
            Some(c) if c.is_cancelled() => Err(Stop::Cancelled),
            _ => Ok(()),
        }
    }

    fn error(&self, stop: Stop, agent_id: i64) -> RasterError {
        match stop {
            Stop::Cancelled => RasterError::Cancelled,
            Stop::TooMuch => RasterError::TooMuchToDraw { agent_id, pixels: self.drawn, limit: self.limit },
        }
    }
}

/// Pixels of the box `cols` x `rows` (pixel coordinates) inside a `w` x `h`
/// image, rounded up: what a fill of a shape within it can touch.
fn clipped_area(cols: (f32, f32), rows: (f32, f32), w: u32, h: u32) -> u64 {
    let extent = |(lo, hi): (f32, f32), n: u32| (hi.min(n as f32) - lo.max(0.0)).max(0.0).ceil() as u64;
    extent(cols, w) * extent(rows, h)
}

/// Per channel: where the agent layer is non-zero it replaces the road.
/// The agent layer is premultiplied on transparent black, so its RGB is
/// exactly what AIR's layer drawn on a black canvas holds. Not inlined: in
/// the metered drawing around it this loop compiled a third slower.
///
/// A pixel at a time as one little-endian word (R, G, B, A from the low
/// byte), with a mask of its non-zero RGB bytes: no branch per pixel, so it
/// compiles to vector code (the per-byte version was ~5% of a base image).
#[inline(never)]
fn replace_where_drawn(road: &mut [u8], agents: &[u8]) {
    let (road, _) = road.as_chunks_mut::<4>();
    let (agents, _) = agents.as_chunks::<4>();
    for (r, a) in road.iter_mut().zip(agents) {
        let (rv, av) = (u32::from_le_bytes(*r), u32::from_le_bytes(*a));
        // The high bit of each byte: that byte of `av` is not zero (its low
        // seven bits carry into it, or it was set); no carry crosses bytes.
        let nonzero = ((av & 0x7f7f_7f7f).wrapping_add(0x7f7f_7f7f) | av) & 0x8080_8080;
        // 0xff on each such byte of R, G and B; the road's alpha stays.
        let mask = (nonzero >> 7).wrapping_mul(0xff) & 0x00ff_ffff;
        *r = ((rv & !mask) | (av & mask)).to_le_bytes();
    }
}

/// Adds an oriented box as a closed subpath, in pixels.
fn add_box(pb: &mut PathBuilder, view: &View, s: &State, k: f32) {
    let (c, r) = view.to_pixel(s.x, s.y);
    // The box's axes in pixel space: heading relative to the view's, with the
    // view's mirror (row = left) applied.
    let rel = f64::from(s.heading) - view.rotation.heading();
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

/// `y.floor() as i32` without the libm call (x86-64's baseline has no
/// rounding instruction, and this runs for every pixel of every line):
/// truncation, then one down for negative non-integers. Saturates as the
/// cast does; NaN gives 0 as the cast does.
#[inline(always)]
fn floor_i32(y: f32) -> i32 {
    let t = y as i32;
    if (t as f32) > y { t.saturating_sub(1) } else { t }
}

/// `x.round() as i32` (half away from zero, saturating, NaN to 0) without
/// the libm call, for the same reason as [`floor_i32`]: truncation, then
/// one step away from zero where the part cut off is half or more. That
/// part is exact: below 2^23 a float minus its truncation loses no bits,
/// and from there on every float is an integer.
#[inline(always)]
fn round_i32(x: f32) -> i32 {
    let t = x as i32;
    let cut = x - t as f32;
    if cut >= 0.5 {
        t.saturating_add(1)
    } else if cut <= -0.5 {
        t.saturating_sub(1)
    } else {
        t
    }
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
struct LinePainter<'a, 'm, 'c> {
    data: &'a mut [u8],
    width: i32,
    height: i32,
    colour: Rgb,
    meter: &'m mut Meter<'c>,
}

impl LinePainter<'_, '_, '_> {
    #[inline(always)]
    fn plot(&mut self, x: i32, y: i32, coverage: f32) {
        if x < 0 || y < 0 || x >= self.width || y >= self.height || coverage <= 0.0 {
            return;
        }
        let i = 4 * (y * self.width + x) as usize;
        let a = coverage.min(1.0);
        let Some(px) = self.data.get_mut(i..i + 3) else { return };
        // One expression per channel over fixed-size arrays: LLVM packs
        // the three into one vector operation. Same f32 operations in the
        // same order as a channel at a time, so the same bytes.
        let d = [f32::from(px[0]), f32::from(px[1]), f32::from(px[2])];
        let c = [f32::from(self.colour[0]), f32::from(self.colour[1]), f32::from(self.colour[2])];
        for k in 0..3 {
            px[k] = (d[k] + (c[k] - d[k]) * a + 0.5) as u8;
        }
    }

    /// Draws one segment; `with_end` false leaves out the pixel of its end
    /// point, so joined segments do not blend their shared pixel twice.
    fn segment(&mut self, a: (f32, f32), b: (f32, f32), with_end: bool) -> Result<(), Stop> {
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
        let (mut from, mut to) = (round_i32(x0), round_i32(x1));
        if !with_end {
            // After the swap the end point is the left end when reversed.
            if reversed { from = from.saturating_add(1) } else { to = to.saturating_sub(1) }
        }
        let (major, minor) = if steep { (self.height, self.width) } else { (self.width, self.height) };
        let gradient = if x1 - x0 > 1e-6 { (y1 - y0) / (x1 - x0) } else { 0.0 };
        let (mut lo, mut hi) = (from.max(0), to.min(major - 1));
        // Short segments (most of a map's) are walked whole: clipping costs
        // two divisions, more than the few steps it could save.
        if hi > lo.saturating_add(16) && gradient != 0.0 {
            // Only steps whose row lands in [-1, minor) plot anything: solve
            // the line for the steps a margin outside those rows. The margin
            // covers the f32 rounding of the loop's own `y` at these
            // magnitudes (a few ulps of the largest coordinate), so the
            // pixels are exactly those of walking the whole major span.
            let margin = 2.0 + 1e-6 * (x0.abs() + x1.abs() + y0.abs() + y1.abs());
            let at = |row: f32| x0 + (row - y0) / gradient;
            let (p, q) = (at(-1.0 - margin), at(minor as f32 + margin));
            let (p, q) = if p <= q { (p, q) } else { (q, p) };
            if p.is_finite() && q.is_finite() {
                lo = lo.max((p.floor() as i32).saturating_sub(1));
                hi = hi.min((q.ceil() as i32).saturating_add(1));
            }
        }
        if hi >= lo {
            self.meter.charge((hi - lo + 1) as u64)?;
        }
        for x in lo..=hi {
            let y = y0 + gradient * (x as f32 - x0);
            let yi = floor_i32(y);
            if yi < -1 || yi >= minor {
                continue;
            }
            // yi is in [-1, minor): exactly representable, so this is
            // y - floor(y).
            let f = y - yi as f32;
            if steep {
                self.plot(yi, x, 1.0 - f);
                self.plot(yi + 1, x, f);
            } else {
                self.plot(x, yi, 1.0 - f);
                self.plot(x, yi + 1, f);
            }
        }
        Ok(())
    }

    /// Draws a polyline (closed: back to its first point), skipping segments
    /// wholly off one side of the image.
    fn polyline(&mut self, pts: impl Iterator<Item = (f32, f32)>, closed: bool) -> Result<(), Stop> {
        let (w, h) = (self.width as f32 + 2.0, self.height as f32 + 2.0);
        let off = |a: (f32, f32), b: (f32, f32)| {
            (a.0 < -2.0 && b.0 < -2.0) || (a.1 < -2.0 && b.1 < -2.0) || (a.0 > w && b.0 > w) || (a.1 > h && b.1 > h)
        };
        // A segment is drawn once the next is known: only the last of a run
        // of visible segments includes its end pixel.
        let mut pending: Option<((f32, f32), (f32, f32))> = None;
        let (mut first, mut prev, mut count) = (None, None, 0);
        let step = |this: &mut Self, pending: &mut Option<_>, a, b| -> Result<(), Stop> {
            if off(a, b) {
                if let Some((s, e)) = pending.take() {
                    this.segment(s, e, true)?;
                }
            } else if let Some((s, e)) = pending.replace((a, b)) {
                this.segment(s, e, false)?;
            }
            Ok(())
        };
        for p in pts {
            count += 1;
            // Points off the image plot nothing but still cost a transform
            // and a test each: a million of them take milliseconds.
            if count % POLL_EVERY as usize == 0 {
                self.meter.poll()?;
            }
            match prev {
                None => first = Some(p),
                Some(a) => step(self, &mut pending, a, p)?,
            }
            prev = Some(p);
        }
        let closing = closed && count > 2 && first != prev;
        if let (true, Some(a), Some(b)) = (closing, prev, first) {
            step(self, &mut pending, a, b)?;
        }
        if let Some((s, e)) = pending {
            // A polygon's closing segment ends on its first, drawn, pixel.
            self.segment(s, e, !closing)?;
        } else if let (1, Some(p)) = (count, first) {
            self.meter.charge(1)?;
            self.plot(round_i32(p.0), round_i32(p.1), 1.0);
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::Limits;

    /// The segment walk as it was before clipping to the view's rows: the
    /// reference the clipped one must match pixel for pixel.
    fn walk_whole_span(data: &mut [u8], width: i32, height: i32, colour: Rgb, a: (f32, f32), b: (f32, f32), end: bool) {
        let mut meter = Meter::new(&DrawBudget::UNLIMITED);
        let mut p = LinePainter { data, width, height, colour, meter: &mut meter };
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
        if !end {
            if reversed { from += 1 } else { to -= 1 }
        }
        let (major, minor) = if steep { (p.height, p.width) } else { (p.width, p.height) };
        let gradient = if x1 - x0 > 1e-6 { (y1 - y0) / (x1 - x0) } else { 0.0 };
        for x in from.max(0)..=to.min(major - 1) {
            let y = y0 + gradient * (x as f32 - x0);
            let yf = y.floor();
            let (yi, f) = (yf as i32, y - yf);
            if yi < -1 || yi >= minor {
                continue;
            }
            if steep {
                p.plot(yi, x, 1.0 - f);
                p.plot(yi + 1, x, f);
            } else {
                p.plot(x, yi, 1.0 - f);
                p.plot(x, yi + 1, f);
            }
        }
    }

    /// splitmix64 in [0, 1).
    fn uniform(state: &mut u64) -> f64 {
        *state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = *state;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }

    #[test]
    fn rounding_without_libm_is_rounding() {
        let mut state = 7u64;
        let mut cases: Vec<f32> = vec![
            0.0,
            -0.0,
            0.5,
            -0.5,
            1.5,
            -1.5,
            2.5,
            -2.5,
            0.49999997,
            -0.49999997,
            8388607.5,
            8388608.0,
            2147483520.0,
            2147483648.0,
            -2147483648.0,
            3e9,
            -3e9,
            f32::MAX,
            f32::MIN,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
            f32::MIN_POSITIVE,
            1e-40,
        ];
        for _ in 0..200_000 {
            // Every kind of float: random bit patterns, and pixel-sized values.
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            cases.push(f32::from_bits((state >> 32) as u32));
            cases.push(((state >> 11) as f64 / (1u64 << 53) as f64 * 4000.0 - 2000.0) as f32);
        }
        for x in cases {
            assert_eq!(round_i32(x), x.round() as i32, "{x:e} ({:#x})", x.to_bits());
        }
    }

    #[test]
    fn the_agent_layer_replaces_the_road_per_channel_where_it_is_not_zero() {
        // The per-byte rule. (The loop this replaced also skipped pixels of
        // zero alpha, which in a premultiplied layer hold zeros only.)
        fn reference(road: &mut [u8], agents: &[u8]) {
            for (r, a) in road.chunks_exact_mut(4).zip(agents.chunks_exact(4)) {
                for c in 0..3 {
                    if a[c] != 0 {
                        r[c] = a[c];
                    }
                }
            }
        }
        let mut state = 11u64;
        let mut byte = |zero_every: u64| {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            if (state >> 40).is_multiple_of(zero_every) { 0 } else { (state >> 33) as u8 }
        };
        let n = 4 * 5000;
        let road: Vec<u8> = (0..n).map(|i| if i % 4 == 3 { 255 } else { byte(5) }).collect();
        let mut agents: Vec<u8> = (0..n).map(|_| byte(2)).collect();
        agents[..8].copy_from_slice(&[0x80, 0x01, 0x7f, 0x00, 0xff, 0x00, 0x00, 0x01]);
        let (mut want, mut got) = (road.clone(), road.clone());
        reference(&mut want, &agents);
        replace_where_drawn(&mut got, &agents);
        assert_eq!(got, want);
        assert!(got.chunks_exact(4).all(|p| p[3] == 255), "the road stays opaque");
    }

    #[test]
    fn clipping_to_the_view_plots_exactly_what_walking_the_whole_span_plots() {
        let (w, h) = (448, 224);
        let mut rng = 7;
        let mut clipped_steps = 0;
        // Scales from sub-pixel to the largest coordinates a scene may have
        // (1e7 m at 2.5 px/m), where f32 keeps only a few bits of a pixel.
        for scale in [0.5, 5.0, 300.0, 1e4, 1e6, 2.5e7] {
            let mut ours = vec![0u8; 4 * w * h];
            let mut theirs = ours.clone();
            let mut meter = Meter::new(&DrawBudget::UNLIMITED);
            for i in 0..4000 {
                let mut point = |spread: f64| {
                    let c = 224.0 + spread * (2.0 * uniform(&mut rng) - 1.0);
                    let r = 112.0 + spread * (2.0 * uniform(&mut rng) - 1.0);
                    (c as f32, r as f32)
                };
                let (a, b) = (point(scale), point(scale));
                // Some along the axes and through the image's corners too.
                let b = match i % 8 {
                    0 => (a.0, b.1),
                    1 => (b.0, a.1),
                    2 => (a.0 + (b.1 - a.1), b.1),
                    _ => b,
                };
                let colour = [(i % 251) as u8, (i * 7 % 253) as u8, (i * 13 % 255) as u8];
                let before = meter.drawn;
                let mut p =
                    LinePainter { data: &mut ours, width: w as i32, height: h as i32, colour, meter: &mut meter };
                p.segment(a, b, i % 3 != 0).unwrap();
                walk_whole_span(&mut theirs, w as i32, h as i32, colour, a, b, i % 3 != 0);
                let major = if (b.1 - a.1).abs() > (b.0 - a.0).abs() { h } else { w };
                assert!(meter.drawn - before <= major as u64, "a segment walks at most the image");
                clipped_steps += meter.drawn - before;
            }
            assert!(ours == theirs, "scale {scale}: clipping changed pixels");
        }
        assert!(clipped_steps > 0);
    }

    /// One lane of `n` points zig-zagging across the whole width of agent
    /// 0's view, on a scene of two cars.
    fn zigzag(n: usize) -> Scene {
        let snapshot = crate::proto::air2::v1::Scene {
            agents: [(1, 0.0), (2, 20.0)]
                .map(|(id, x)| crate::proto::air2::v1::Agent {
                    id,
                    r#type: crate::proto::air2::v1::AgentType::Vehicle as i32,
                    is_sdc: false,
                    history: vec![
                        crate::proto::air2::v1::AgentState {
                            x,
                            y: 0.0,
                            heading: 0.0,
                            velocity_x: 0.0,
                            velocity_y: 0.0,
                            length: 4.5,
                            width: 2.0,
                            valid: true,
                        };
                        HISTORY_STEPS
                    ],
                })
                .to_vec(),
            ..Default::default()
        };
        let mut s = Scene::from_snapshot(&snapshot, &Limits::default(), "scene").unwrap();
        let view = Rasterizer::new(RasterConfig::default()).unwrap().view(&s, 0).unwrap();
        let points = (0..n)
            .map(|i| {
                let (x, y) = view.to_world(if i % 2 == 0 { 0.0 } else { 447.0 }, (i * 37 % 224) as f64);
                [x, y]
            })
            .collect();
        s.map_features.push(crate::scene::MapFeature::new(9, FeatureKind::Lane(LaneType::SurfaceStreet), points));
        s
    }

    #[test]
    fn a_raised_flag_stops_a_polyline_within_one_poll_interval() {
        let s = zigzag(1_000_000);
        let r = Rasterizer::new(RasterConfig::default()).unwrap();
        let view = r.view(&s, 0).unwrap();
        let cancel = Cancel::new();
        cancel.cancel();
        let budget = DrawBudget::new(u64::MAX, Some(cancel));
        let mut meter = Meter::new(&budget);
        let mut data = vec![0u8; 4 * 448 * 224];
        let mut lines = LinePainter { data: &mut data, width: 448, height: 224, colour: [255; 3], meter: &mut meter };
        // Straight into the feature's loop, past the checks before drawing.
        let f = &s.map_features[0];
        let got = lines.polyline(f.points.iter().map(|&[x, y]| view.to_pixel(x, y)), false);
        assert_eq!(got, Err(Stop::Cancelled));
        assert!(meter.drawn <= POLL_EVERY + 448, "stopped after {} pixels", meter.drawn);
    }

    #[test]
    fn the_signal_table_finds_the_first_signal_listed_for_each_lane() {
        use SignalState::*;
        let states = [Stop, Caution, Go, ArrowStop, Unknown];
        let mut rng = 3;
        for len in [0, 1, 2, 7, 100, 4096] {
            let signals: Vec<Signal> = (0..len)
                .map(|i| Signal {
                    // Few distinct ids, so most lanes have several signals.
                    lane_id: (uniform(&mut rng) * (len as f64 / 3.0 + 1.0)) as i64 - 5,
                    state: states[i % states.len()],
                })
                .collect();
            let table = SignalTable::new(&signals);
            for id in -10..len as i64 {
                let linear = signals.iter().find(|s| s.lane_id == id).map(|s| s.state);
                assert_eq!(table.get(id), linear, "lane {id} of {len} signals");
            }
        }
    }

    /// What one image's drawing counts.
    struct Drawn {
        agent_id: i64,
        /// The whole base image.
        total: u64,
        /// Its map layer alone.
        road: u64,
        /// The overlay of the agent's constant-velocity future.
        overlay: u64,
    }

    /// The counts of every predictable agent's images of `s`.
    fn pixels_drawn(r: &Rasterizer, s: &Scene) -> Vec<Drawn> {
        let mut out = Vec::new();
        for a in 0..s.agents.len() {
            if !s.agents[a].agent_type.is_predicted() || !s.current_state(a).valid {
                continue;
            }
            let mut total = Meter::new(&DrawBudget::UNLIMITED);
            let base = r.render_metered(s, a, None, &mut total).unwrap();
            let mut road = Meter::new(&DrawBudget::UNLIMITED);
            let mut pixmap = Pixmap::new(r.config.width, r.config.height).unwrap();
            r.draw_road(&mut pixmap, s, &r.view(s, a).unwrap(), &mut road).unwrap();
            let mut overlay = Meter::new(&DrawBudget::UNLIMITED);
            r.overlay_metered(base.clone(), s, a, &s.current_state(a).constant_velocity_future(), &mut overlay)
                .unwrap();
            out.push(Drawn { agent_id: s.agents[a].id, total: total.drawn, road: road.drawn, overlay: overlay.drawn });
        }
        out
    }

    fn real_scenes(file: &str) -> Option<impl Iterator<Item = Scene>> {
        let path = crate::fixture::shared_data(&format!("womd/{file}"))?;
        let records = crate::tfrecord::RecordReader::open(&path).unwrap();
        Some(records.map(|rec| Scene::from_womd_bytes(&rec.unwrap(), &Limits::default(), "scenario").unwrap()))
    }

    /// The default leaves real scenes an order of magnitude of room (the
    /// largest image of real-dev-62 plots about 10 times less).
    #[test]
    fn a_real_scene_plots_a_tenth_of_the_default_budget_or_less() {
        let Some(scenes) = real_scenes("real-1.tfrecord") else { return };
        let r = Rasterizer::new(RasterConfig::default()).unwrap();
        for s in scenes {
            for d in pixels_drawn(&r, &s) {
                assert!(d.total <= DEFAULT_MAX_DRAWN_PIXELS / 10, "agent {} plots {}", d.agent_id, d.total);
            }
        }
    }

    /// What `DEFAULT_MAX_DRAWN_PIXELS` was chosen from: the pixels plotted by
    /// every predictable agent's images of the fixtures and the real scenes.
    /// Prints; `cargo test -p air2 --lib raster::tests::measure -- --ignored
    /// --nocapture`.
    #[test]
    #[ignore = "a measurement over ../shared/womd, half a minute unoptimised"]
    fn measure_pixels_drawn_by_real_scenes() {
        let r = Rasterizer::new(RasterConfig::default()).unwrap();
        let measure = |name: &str, scenes: &mut dyn Iterator<Item = Scene>| {
            let (mut images, mut sum, mut at) = (0u64, 0u64, String::new());
            let (mut max, mut max_road, mut max_overlay) = (0, 0, 0);
            for (k, s) in scenes.enumerate() {
                for d in pixels_drawn(&r, &s) {
                    (images, sum) = (images + 1, sum + d.total);
                    if d.total > max {
                        (max, at) = (d.total, format!("scene {k} agent {}, map {}", d.agent_id, d.road));
                    }
                    (max_road, max_overlay) = (max_road.max(d.road), max_overlay.max(d.overlay));
                }
            }
            eprintln!(
                "{name}: {images} images, mean {} max {max} ({at}), max map layer {max_road}, max overlay {max_overlay}",
                sum / images.max(1)
            );
            max
        };
        let fixture = |spec| Scene::from_womd(&crate::fixture::scenario(&spec), &Limits::default(), "s").unwrap();
        let spec = crate::fixture::FixtureSpec::womd_sized;
        measure("fixture womd_sized(1..=3)", &mut (1..=3).map(|k| fixture(spec(k))));
        measure("fixture small(1)", &mut std::iter::once(fixture(crate::fixture::FixtureSpec::small(1))));
        let mut most = 0;
        for file in ["real-1.tfrecord", "real-dev-62.tfrecord.gz"] {
            if let Some(mut scenes) = real_scenes(file) {
                most = most.max(measure(file, &mut scenes));
            }
        }
        eprintln!("largest real image: {most} pixels; default {DEFAULT_MAX_DRAWN_PIXELS}");
    }
}

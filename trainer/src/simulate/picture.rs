//! A top-down picture of a scenario for people: the map, every agent's whole
//! recorded track (the pair in red and cyan, others grey) and the boxes at
//! the current step, north up. Used for the template gallery of docs/simulator.md.

use air2_core::scene::{FeatureKind, Scene};
use tiny_skia::{Color, FillRule, Paint, PathBuilder, Pixmap, Stroke, Transform};

const SIZE: u32 = 600;
const SCALE: f32 = 4.0;

fn paint(r: u8, g: u8, b: u8) -> Paint<'static> {
    let mut p = Paint::default();
    p.set_color_rgba8(r, g, b, 255);
    p.anti_alias = true;
    p
}

/// Draws `scene` centred between the two agents of `pair` (indices).
pub fn draw(scene: &Scene, pair: [usize; 2]) -> Pixmap {
    let (a, b) = (scene.current_state(pair[0]), scene.current_state(pair[1]));
    let centre = [(a.x + b.x) / 2.0, (a.y + b.y) / 2.0];
    let to_px = |x: f64, y: f64| {
        (SIZE as f32 / 2.0 + SCALE * (x - centre[0]) as f32, SIZE as f32 / 2.0 - SCALE * (y - centre[1]) as f32)
    };
    let mut pm = Pixmap::new(SIZE, SIZE).unwrap();
    pm.fill(Color::from_rgba8(20, 20, 28, 255));
    let thin = Stroke { width: 1.0, ..Stroke::default() };
    for f in &scene.map_features {
        let colour = match f.kind {
            FeatureKind::Lane(_) => paint(90, 90, 110),
            FeatureKind::RoadLine(t) if (t as i32) >= 4 => paint(230, 200, 40),
            FeatureKind::RoadLine(_) => paint(220, 220, 220),
            FeatureKind::RoadEdge(_) => paint(150, 60, 230),
            FeatureKind::Crosswalk => paint(60, 90, 255),
            FeatureKind::SpeedBump => paint(170, 140, 170),
            FeatureKind::StopSign => paint(255, 0, 0),
            FeatureKind::Driveway => paint(100, 100, 100),
        };
        let mut pb = PathBuilder::new();
        if f.kind == FeatureKind::StopSign {
            let (x, y) = to_px(f.points[0][0], f.points[0][1]);
            pb.push_circle(x, y, 4.0);
            if let Some(p) = pb.finish() {
                pm.fill_path(&p, &colour, FillRule::Winding, Transform::identity(), None);
            }
            continue;
        }
        for (i, p) in f.points.iter().enumerate() {
            let (x, y) = to_px(p[0], p[1]);
            if i == 0 { pb.move_to(x, y) } else { pb.line_to(x, y) }
        }
        if f.kind.is_polygon() {
            pb.close();
        }
        if let Some(p) = pb.finish() {
            pm.stroke_path(&p, &colour, &thin, Transform::identity(), None);
        }
    }
    for (i, agent) in scene.agents.iter().enumerate() {
        let colour = if i == pair[0] {
            paint(255, 60, 60)
        } else if i == pair[1] {
            paint(40, 230, 230)
        } else {
            paint(140, 140, 140)
        };
        let mut track = PathBuilder::new();
        let mut pen = false;
        for s in &agent.states {
            if !s.valid {
                pen = false;
                continue;
            }
            let (x, y) = to_px(s.x, s.y);
            if pen {
                track.line_to(x, y)
            } else {
                track.move_to(x, y)
            }
            pen = true;
        }
        if let Some(p) = track.finish() {
            let w = if pair.contains(&i) { 2.0 } else { 1.0 };
            pm.stroke_path(&p, &colour, &Stroke { width: w, ..Stroke::default() }, Transform::identity(), None);
        }
        let s = scene.current_state(i);
        if s.valid {
            let (c, h) = (to_px(s.x, s.y), -f64::from(s.heading));
            let (ch, sh) = (h.cos() as f32, h.sin() as f32);
            let (l, w) = (s.length * SCALE / 2.0, s.width * SCALE / 2.0);
            let mut pb = PathBuilder::new();
            for (k, (u, v)) in [(1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0)].into_iter().enumerate() {
                let (x, y) = (c.0 + u * l * ch - v * w * sh, c.1 + u * l * sh + v * w * ch);
                if k == 0 { pb.move_to(x, y) } else { pb.line_to(x, y) }
            }
            pb.close();
            if let Some(p) = pb.finish() {
                pm.fill_path(&p, &colour, FillRule::Winding, Transform::identity(), None);
            }
        }
    }
    pm
}

//! A PNG of a run's loss curves (total, classification, regression; log
//! scale) from its JSONL log, for a glance at whether training works.

use std::path::Path;

use anyhow::Context;
use tiny_skia::{Color, Paint, PathBuilder, Pixmap, Stroke, Transform};

pub fn loss_curves(log: &Path, png: &Path) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(log).with_context(|| format!("reading {}", log.display()))?;
    let rows: Vec<serde_json::Value> = text.lines().filter_map(|l| serde_json::from_str(l).ok()).collect();
    let (w, h) = (800u32, 400u32);
    let mut pm = Pixmap::new(w, h).unwrap();
    pm.fill(Color::WHITE);
    let series = [("loss", [30u8, 30, 30]), ("cls", [220, 60, 40]), ("reg", [40, 90, 220])];
    let values: Vec<Vec<(f64, f64)>> = series
        .iter()
        .map(|(k, _)| {
            rows.iter()
                .filter_map(|r| Some((r["step"].as_f64()?, r[*k].as_f64().filter(|v| *v > 0.0)?.log10())))
                .collect()
        })
        .collect();
    let all: Vec<&(f64, f64)> = values.iter().flatten().collect();
    if all.is_empty() {
        pm.save_png(png)?;
        return Ok(());
    }
    let (x0, x1) = all.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |m, p| (m.0.min(p.0), m.1.max(p.0)));
    let (y0, y1) = all.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |m, p| (m.0.min(p.1), m.1.max(p.1)));
    let px = |(x, y): (f64, f64)| {
        let fx = if x1 > x0 { (x - x0) / (x1 - x0) } else { 0.5 };
        let fy = if y1 > y0 { (y - y0) / (y1 - y0) } else { 0.5 };
        (20.0 + fx as f32 * (w as f32 - 40.0), h as f32 - 20.0 - fy as f32 * (h as f32 - 40.0))
    };
    for (vals, (_, colour)) in values.iter().zip(series) {
        let mut pb = PathBuilder::new();
        for (i, &p) in vals.iter().enumerate() {
            let (x, y) = px(p);
            if i == 0 { pb.move_to(x, y) } else { pb.line_to(x, y) }
        }
        let mut paint = Paint::default();
        paint.set_color_rgba8(colour[0], colour[1], colour[2], 255);
        paint.anti_alias = true;
        if let Some(path) = pb.finish() {
            pm.stroke_path(&path, &paint, &Stroke { width: 1.5, ..Stroke::default() }, Transform::identity(), None);
        }
    }
    pm.save_png(png).with_context(|| format!("writing {}", png.display()))?;
    Ok(())
}

//! `air2-train anchors`: the anchor set of a model (docs/method.md §4), fitted with
//! the root library's masked K-Means on the ground-truth futures of marginal
//! shards, per type (32 vehicle, 8 pedestrian, 30 cyclist), written as JSON
//! (the form it takes in model metadata) with a PNG per type.

use std::path::{Path, PathBuf};

use anyhow::Context;
use tiny_skia::{Color, Paint, PathBuilder, Pixmap, Stroke, Transform};

use air2_core::anchors::{
    ANCHORS_PER_TYPE, AnchorBase, AnchorSet, KMeansConfig, MaskedTrajectory, TypeAnchors, is_corrupt, kmeans,
};
use air2_core::scene::AgentType;

use crate::examples::Shard;

/// Members per anchor, largest first, per type.
pub type ClusterSizes = Vec<(AgentType, Vec<usize>)>;

/// Fits the anchors as offsets from `base`; returns them and, per type, the
/// cluster sizes.
pub fn fit(shards: &[PathBuf], seed: u64, base: AnchorBase) -> anyhow::Result<(AnchorSet, ClusterSizes)> {
    let mut per_type: [Vec<MaskedTrajectory>; 3] = Default::default();
    let mut dropped = [0usize; 3];
    for dir in shards {
        let shard = Shard::open(dir)?;
        for i in 0..shard.meta.rows {
            // The corruption test reads the ground truth itself (its jumps),
            // the clustering its deviation from the base.
            let truth = shard.trajectory(i);
            let t = shard.agent_type(i);
            if is_corrupt(&truth) {
                dropped[t] += 1;
                continue;
            }
            per_type[t].push(base.deviation(&truth, &shard.features(i)));
        }
    }
    let mut heads = Vec::new();
    let mut sizes = Vec::new();
    for (t, (agent_type, k)) in ANCHORS_PER_TYPE.iter().enumerate() {
        let samples = &mut per_type[t];
        let dropped = dropped[t];
        let cfg = KMeansConfig { seed: seed.wrapping_add(agent_type.code() as u64), ..KMeansConfig::default() };
        let c = kmeans(samples, *k, &cfg).with_context(|| format!("{} anchors", agent_type.name()))?;
        tracing::info!(
            r#type = agent_type.name(),
            samples = samples.len(),
            dropped_corrupt = dropped,
            anchors = c.centroids.len(),
            iterations = c.iterations,
            converged = c.converged,
            "k-means"
        );
        sizes.push((*agent_type, c.sizes.clone()));
        heads.push(TypeAnchors::new(c.centroids)?);
    }
    let mut heads = heads.into_iter();
    let set = AnchorSet {
        vehicle: heads.next().unwrap(),
        pedestrian: heads.next().unwrap(),
        cyclist: heads.next().unwrap(),
        base,
    };
    for t in AgentType::PREDICTED {
        if set.get(t).is_some_and(|h| h.count() == 0) {
            anyhow::bail!("no {} trajectories in the shards: cannot fit its anchors", t.name());
        }
    }
    Ok((set, sizes))
}

/// A picture of one head's anchors in the agent frame (x forward = right).
pub fn picture(head: &TypeAnchors, path: &Path) -> anyhow::Result<()> {
    let (w, h) = (600u32, 400u32);
    let mut pm = Pixmap::new(w, h).unwrap();
    pm.fill(Color::from_rgba8(250, 250, 250, 255));
    let reach = head.real().iter().flatten().map(|p| p[0].abs().max(p[1].abs() * 1.5)).fold(5.0f32, f32::max);
    let scale = 0.9 * w as f32 / (reach * 1.1);
    let to_px = |p: [f32; 2]| (40.0 + scale * p[0], h as f32 / 2.0 - scale * p[1]);
    for (i, a) in head.real().iter().enumerate() {
        let mut pb = PathBuilder::new();
        pb.move_to(to_px([0.0, 0.0]).0, to_px([0.0, 0.0]).1);
        for p in a {
            let (x, y) = to_px(*p);
            pb.line_to(x, y);
        }
        let mut paint = Paint::default();
        let hue = i as f32 / head.count().max(1) as f32;
        paint.set_color_rgba8((255.0 * hue) as u8, 80, (255.0 * (1.0 - hue)) as u8, 255);
        paint.anti_alias = true;
        if let Some(path) = pb.finish() {
            pm.stroke_path(&path, &paint, &Stroke { width: 1.5, ..Stroke::default() }, Transform::identity(), None);
        }
    }
    pm.save_png(path).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

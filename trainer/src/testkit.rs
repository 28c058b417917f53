//! Test helpers shared by the trainer's unit tests: an anchor set and
//! training units made from the repository's fixture scenes by the same
//! code as `air2-train examples`.

use air2_core::anchors::{AnchorSet, TypeAnchors};
use air2_core::raster::{RasterConfig, Rasterizer};

use crate::data::{Unit, UnitKind, assign_anchors};
use crate::examples::scene_examples;

/// Anchors fanning out ahead of the agent: 32 vehicle, 8 pedestrian, 30 cyclist.
pub fn anchor_set() -> AnchorSet {
    let head = |n: usize| {
        TypeAnchors::new(
            (0..n)
                .map(|k| {
                    std::array::from_fn(|t| [(t + 1) as f32 * 0.1 * (k + 1) as f32, (k as f32 - 2.0) * 0.02 * t as f32])
                })
                .collect(),
        )
        .unwrap()
    };
    AnchorSet { vehicle: head(32), pedestrian: head(8), cyclist: head(30), base: Default::default() }
}

/// Up to `n` units of real rasters from `tests/fixtures/intersections.tfrecord`.
pub fn fixture_units(unit: UnitKind, n: usize) -> Vec<Unit> {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../tests/fixtures/intersections.tfrecord");
    let r = Rasterizer::new(RasterConfig::default()).unwrap();
    let anchors = anchor_set();
    let mut units = Vec::new();
    for scenario in air2_core::tfrecord::read_scenarios(path).unwrap() {
        let scene = air2_core::scene::Scene::from_womd(&scenario, &Default::default(), "s").unwrap();
        let examples = scene_examples(&r, &scene, unit.scene_kind(), None).unwrap().examples;
        for rows in unit.group(examples) {
            if units.len() < n
                && let Some(anchors) = assign_anchors(&anchors, &rows)
            {
                units.push(Unit { rows, anchors });
            }
        }
    }
    assert!(units.len() == n, "the fixture gave {} units, wanted {n}", units.len());
    units
}

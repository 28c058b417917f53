//! Oriented boxes and their overlap, for the metric's overlap rate
//! (`air2-metrics`), and the same test between two predicted paths, which
//! the joint decoding (`tensors::JointSpec::decode`) uses to demote pairs of
//! futures that run into each other (`paths_overlap`): one geometry, and
//! one list of the steps it is checked at ([`metric_steps`]), so "overlap"
//! means the same to the metric and to the model.
//!
//! Two boxes overlap when their intersection has positive area (touching
//! edges do not count), as in the official `Polygon2d` test.

pub type Point = [f64; 2];

/// The steps of an 80-step (10 Hz) future that the WOMD metric evaluates:
/// its 2 Hz points, t = 0.5, 1.0 … 8.0 s (indices 4, 9 … 79). The metric's
/// default configuration (`air2_metrics::MetricsConfig`) is tested to give
/// the same list.
pub fn metric_steps() -> impl Iterator<Item = usize> {
    (4..crate::scene::FUTURE_STEPS).step_by(5)
}

/// An oriented box as its 4 corners, counter-clockwise.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OrientedBox {
    pub corners: [Point; 4],
}

impl OrientedBox {
    pub fn new(center: Point, heading: f64, length: f64, width: f64) -> Self {
        let (sin, cos) = heading.sin_cos();
        let (hl, hw) = (length / 2.0, width / 2.0);
        let along = [cos * hl, sin * hl];
        let across = [-sin * hw, cos * hw];
        let corner =
            |a: f64, b: f64| [center[0] + a * along[0] + b * across[0], center[1] + a * along[1] + b * across[1]];
        Self { corners: [corner(1.0, 1.0), corner(-1.0, 1.0), corner(-1.0, -1.0), corner(1.0, -1.0)] }
    }

    pub fn overlaps(&self, other: &OrientedBox) -> bool {
        // Cheap reject first: most pairs of agents are far apart.
        let (a, b) = (bounds(&self.corners), bounds(&other.corners));
        if a[0] > b[2] || b[0] > a[2] || a[1] > b[3] || b[1] > a[3] {
            return false;
        }
        intersection_area(&self.corners, &other.corners) > 0.0
    }
}

/// Heading of a predicted path at a point, from its neighbours: forward
/// difference at the start, backward at the end, else the circular mean of
/// the two (`AverageAngle` of the official utils).
pub fn path_heading(path: &[[f64; 2]], i: usize) -> f64 {
    let angle = |a: [f64; 2], b: [f64; 2]| (b[1] - a[1]).atan2(b[0] - a[0]);
    if i == 0 {
        angle(path[0], path[1])
    } else if i == path.len() - 1 {
        angle(path[i - 1], path[i])
    } else {
        let (next, prev) = (angle(path[i], path[i + 1]), angle(path[i - 1], path[i]));
        (next.sin() + prev.sin()).atan2(next.cos() + prev.cos())
    }
}

/// Whether two agents' boxes, moving along `a` and `b` (world points, one per
/// future step) with their (length, width), overlap at any of `steps`. The
/// heading at a step is the path's, as the overlap rate takes it.
pub fn paths_overlap(
    a: &[Point],
    size_a: (f64, f64),
    b: &[Point],
    size_b: (f64, f64),
    steps: impl IntoIterator<Item = usize>,
) -> bool {
    if a.len() < 2 || b.len() < 2 {
        return false;
    }
    let reach = (size_a.0.hypot(size_a.1) + size_b.0.hypot(size_b.1)) / 2.0;
    steps.into_iter().filter(|&s| s < a.len() && s < b.len()).any(|s| {
        // Farther apart than the two half-diagonals: no corner can touch.
        if (a[s][0] - b[s][0]).hypot(a[s][1] - b[s][1]) > reach {
            return false;
        }
        let box_a = OrientedBox::new(a[s], path_heading(a, s), size_a.0, size_a.1);
        let box_b = OrientedBox::new(b[s], path_heading(b, s), size_b.0, size_b.1);
        box_a.overlaps(&box_b)
    })
}

/// [min_x, min_y, max_x, max_y].
fn bounds(p: &[Point]) -> [f64; 4] {
    p.iter().fold([f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY], |b, q| {
        [b[0].min(q[0]), b[1].min(q[1]), b[2].max(q[0]), b[3].max(q[1])]
    })
}

fn cross(o: Point, a: Point, b: Point) -> f64 {
    (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
}

/// Signed area (positive for counter-clockwise).
fn area(p: &[Point]) -> f64 {
    let n = p.len();
    (0..n).map(|i| p[i][0] * p[(i + 1) % n][1] - p[(i + 1) % n][0] * p[i][1]).sum::<f64>() / 2.0
}

/// Area of the intersection of two convex counter-clockwise polygons
/// (Sutherland-Hodgman clipping). Coordinates are taken relative to the first
/// polygon's first corner: world coordinates reach kilometres, and products of
/// such numbers would lose the centimetres that decide a near miss.
pub fn intersection_area(a: &[Point], b: &[Point]) -> f64 {
    let Some(&origin) = a.first() else { return 0.0 };
    let local = |p: &[Point]| p.iter().map(|q| [q[0] - origin[0], q[1] - origin[1]]).collect::<Vec<_>>();
    let (subject, clip) = (local(a), local(b));
    // A degenerate box (zero length or width, as an invalid state has) has
    // no area to share, and its edges would not bound a half-plane.
    if area(&subject) <= 0.0 || area(&clip) <= 0.0 {
        return 0.0;
    }
    let mut out = subject;
    for i in 0..clip.len() {
        let (e0, e1) = (clip[i], clip[(i + 1) % clip.len()]);
        let input = std::mem::take(&mut out);
        for j in 0..input.len() {
            let (p, q) = (input[j], input[(j + 1) % input.len()]);
            let (cp, cq) = (cross(e0, e1, p), cross(e0, e1, q));
            if cp >= 0.0 {
                out.push(p);
            }
            if (cp >= 0.0) != (cq >= 0.0) {
                let t = cp / (cp - cq);
                out.push([p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])]);
            }
        }
        if out.len() < 3 {
            return 0.0;
        }
    }
    area(&out).max(0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overlap_needs_positive_area() {
        let a = OrientedBox::new([0.0, 0.0], 0.0, 4.0, 2.0);
        // Half overlapping along x: 2 x 2 = 4 m².
        let b = OrientedBox::new([2.0, 0.0], 0.0, 4.0, 2.0);
        assert!((intersection_area(&a.corners, &b.corners) - 4.0).abs() < 1e-12);
        assert!(a.overlaps(&b));
        // Touching end to end: no overlap.
        let c = OrientedBox::new([4.0, 0.0], 0.0, 4.0, 2.0);
        assert!(!a.overlaps(&c));
        // A diamond near a's corner (2, 1): the bounding boxes overlap, the
        // boxes do not (the corner is 1 m from the diamond's centre in L1,
        // the diamond reaches 0.71 m).
        let d = OrientedBox::new([2.5, 1.5], std::f64::consts::FRAC_PI_4, 1.0, 1.0);
        assert!(!a.overlaps(&d));
        let d = OrientedBox::new([2.3, 1.3], std::f64::consts::FRAC_PI_4, 1.0, 1.0);
        assert!(a.overlaps(&d));
        // Crossing at right angles, far from the origin.
        let e = OrientedBox::new([9000.0, -7000.0], 0.3, 4.0, 2.0);
        let f = OrientedBox::new([9000.0, -7000.0], 0.3 + std::f64::consts::FRAC_PI_2, 4.0, 2.0);
        assert!((intersection_area(&e.corners, &f.corners) - 4.0).abs() < 1e-6);
        // A zero-size box (an invalid state's) never overlaps.
        assert!(!a.overlaps(&OrientedBox::new([0.0, 0.0], 0.0, 0.0, 0.0)));
    }

    #[test]
    fn paths_overlap_where_the_boxes_meet() {
        // Two 4 x 2 m cars on the x axis, one driving at 10 m/s from x = 0,
        // the other standing... then at x = 30: they meet near step 30.
        let moving: Vec<Point> = (0..80).map(|t| [t as f64, 0.0]).collect();
        let parked: Vec<Point> = (0..80).map(|t| [30.0 + 1e-3 * t as f64, 0.0]).collect();
        let beside: Vec<Point> = (0..80).map(|t| [30.0 + 1e-3 * t as f64, 2.5]).collect();
        let car = (4.0, 2.0);
        assert!(paths_overlap(&moving, car, &parked, car, 0..80));
        assert!(!paths_overlap(&moving, car, &parked, car, 0..20), "apart until step 26");
        assert!(!paths_overlap(&moving, car, &beside, car, 0..80), "a lane apart");
        assert!(!paths_overlap(&moving[..1], car, &parked, car, 0..80), "a point has no heading");
    }
}

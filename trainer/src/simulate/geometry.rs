//! Polylines with arc length: the paths agents drive and walk along, and the
//! map geometry they are drawn from. Points are metres in the map's local
//! frame (the scenario's world transform is applied only when writing).

pub type P2 = [f64; 2];

/// A polyline with cumulative arc length, queried by distance along it.
#[derive(Clone, Debug)]
pub struct Path {
    pub points: Vec<P2>,
    /// `s[i]` = distance from the start to `points[i]`.
    pub s: Vec<f64>,
}

impl Path {
    pub fn new(points: Vec<P2>) -> Self {
        let mut s = Vec::with_capacity(points.len());
        let mut acc = 0.0;
        for (i, p) in points.iter().enumerate() {
            if i > 0 {
                acc += dist(points[i - 1], *p);
            }
            s.push(acc);
        }
        Self { points, s }
    }

    pub fn length(&self) -> f64 {
        *self.s.last().unwrap_or(&0.0)
    }

    fn segment(&self, s: f64) -> usize {
        match self.s.binary_search_by(|v| v.partial_cmp(&s).unwrap()) {
            Ok(i) => i.min(self.points.len().saturating_sub(2)),
            Err(i) => i.saturating_sub(1).min(self.points.len().saturating_sub(2)),
        }
    }

    /// Position at distance `s` (extrapolated linearly beyond the ends).
    pub fn at(&self, s: f64) -> P2 {
        if self.points.len() < 2 {
            return self.points[0];
        }
        let i = self.segment(s);
        let (a, b) = (self.points[i], self.points[i + 1]);
        let len = self.s[i + 1] - self.s[i];
        let t = if len > 1e-9 { (s - self.s[i]) / len } else { 0.0 };
        [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])]
    }

    /// Tangent heading at distance `s`.
    pub fn heading(&self, s: f64) -> f64 {
        if self.points.len() < 2 {
            return 0.0;
        }
        let i = self.segment(s);
        let (a, b) = (self.points[i], self.points[i + 1]);
        (b[1] - a[1]).atan2(b[0] - a[0])
    }

    /// Unsigned curvature (1/m) around `s`, from headings 2 m apart.
    pub fn curvature(&self, s: f64) -> f64 {
        let d = 2.0;
        let dh = wrap(self.heading(s + d) - self.heading(s - d));
        dh.abs() / (2.0 * d)
    }

    /// This path followed by `next` (joined end to start).
    pub fn join(&self, next: &Path) -> Path {
        let mut pts = self.points.clone();
        let skip = usize::from(pts.last().is_some_and(|l| dist(*l, next.points[0]) < 1e-6));
        pts.extend_from_slice(&next.points[skip..]);
        Path::new(pts)
    }

    /// Points every `spacing` metres (the last point kept).
    pub fn resampled(&self, spacing: f64) -> Vec<P2> {
        let n = ((self.length() / spacing).ceil() as usize).max(1);
        (0..=n).map(|i| self.at(self.length() * i as f64 / n as f64)).collect()
    }

    /// The polyline shifted `offset` metres to the left of its direction.
    pub fn offset(&self, offset: f64) -> Path {
        let n = self.points.len();
        let pts = (0..n)
            .map(|i| {
                let h = self.heading(self.s[i].min(self.length() - 1e-6).max(0.0));
                let p = self.points[i];
                [p[0] - offset * h.sin(), p[1] + offset * h.cos()]
            })
            .collect();
        Path::new(pts)
    }

    pub fn reversed(&self) -> Path {
        Path::new(self.points.iter().rev().copied().collect())
    }
}

pub fn dist(a: P2, b: P2) -> f64 {
    (a[0] - b[0]).hypot(a[1] - b[1])
}

pub fn wrap(a: f64) -> f64 {
    let r = (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
    if r <= -std::f64::consts::PI { r + std::f64::consts::TAU } else { r }
}

/// A straight line from `a` to `b`, points every `spacing` metres.
pub fn line(a: P2, b: P2, spacing: f64) -> Path {
    let n = ((dist(a, b) / spacing).ceil() as usize).max(1);
    Path::new(
        (0..=n).map(|i| i as f64 / n as f64).map(|t| [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])]).collect(),
    )
}

/// A cubic Bézier from `a` (leaving along heading `ha`) to `b` (arriving
/// along heading `hb`): the shape of turning connectors and lane changes.
pub fn connector(a: P2, ha: f64, b: P2, hb: f64, spacing: f64) -> Path {
    let d = dist(a, b) * 0.4;
    let c1 = [a[0] + d * ha.cos(), a[1] + d * ha.sin()];
    let c2 = [b[0] - d * hb.cos(), b[1] - d * hb.sin()];
    // Dense first, then resample evenly.
    let dense: Vec<P2> = (0..=200)
        .map(|i| {
            let t = i as f64 / 200.0;
            let u = 1.0 - t;
            let w = [u * u * u, 3.0 * u * u * t, 3.0 * u * t * t, t * t * t];
            [
                w[0] * a[0] + w[1] * c1[0] + w[2] * c2[0] + w[3] * b[0],
                w[0] * a[1] + w[1] * c1[1] + w[2] * c2[1] + w[3] * b[1],
            ]
        })
        .collect();
    Path::new(Path::new(dense).resampled(spacing))
}

/// An arc of a straight-ish road: from `a` along heading `h`, `length`
/// metres, bending by `bend` radians in total (0 = straight).
pub fn road(a: P2, h: f64, length: f64, bend: f64, spacing: f64) -> Path {
    let n = ((length / spacing).ceil() as usize).max(1);
    let mut pts = vec![a];
    let step = length / n as f64;
    let (mut p, mut heading) = (a, h);
    for _ in 0..n {
        heading += bend / n as f64 / 2.0;
        p = [p[0] + step * heading.cos(), p[1] + step * heading.sin()];
        heading += bend / n as f64 / 2.0;
        pts.push(p);
    }
    Path::new(pts)
}

/// Whether two oriented boxes (centre, heading, length, width) overlap
/// (separating axis test).
pub fn boxes_overlap(a: (P2, f64, f64, f64), b: (P2, f64, f64, f64)) -> bool {
    let axes = |h: f64| [(h.cos(), h.sin()), (-h.sin(), h.cos())];
    let corners = |(c, h, l, w): (P2, f64, f64, f64)| {
        let (ch, sh) = (h.cos(), h.sin());
        [(1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0)]
            .map(|(u, v)| [c[0] + u * l / 2.0 * ch - v * w / 2.0 * sh, c[1] + u * l / 2.0 * sh + v * w / 2.0 * ch])
    };
    let (ca, cb) = (corners(a), corners(b));
    for (ax, ay) in axes(a.1).into_iter().chain(axes(b.1)) {
        let proj = |cs: &[P2; 4]| {
            let v: Vec<f64> = cs.iter().map(|p| p[0] * ax + p[1] * ay).collect();
            (v.iter().cloned().fold(f64::INFINITY, f64::min), v.iter().cloned().fold(f64::NEG_INFINITY, f64::max))
        };
        let ((a0, a1), (b0, b1)) = (proj(&ca), proj(&cb));
        if a1 < b0 || b1 < a0 {
            return false;
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arc_length_queries() {
        let p = line([0.0, 0.0], [10.0, 0.0], 0.5);
        assert!((p.length() - 10.0).abs() < 1e-9);
        assert_eq!(p.at(2.5), [2.5, 0.0]);
        assert!((p.heading(3.0)).abs() < 1e-12);
        let q = road([0.0, 0.0], 0.0, 20.0, std::f64::consts::FRAC_PI_2, 0.5);
        assert!((q.heading(q.length()) - std::f64::consts::FRAC_PI_2).abs() < 0.05);
        assert!((q.curvature(10.0) - std::f64::consts::FRAC_PI_2 / 20.0).abs() < 0.01);
    }

    #[test]
    fn overlap_test() {
        let a = ([0.0, 0.0], 0.0, 4.0, 2.0);
        assert!(boxes_overlap(a, ([3.9, 0.0], 0.0, 4.0, 2.0)));
        assert!(!boxes_overlap(a, ([4.1, 0.0], 0.0, 4.0, 2.0)));
        assert!(!boxes_overlap(a, ([0.0, 2.1], 0.3, 1.0, 1.0)));
        assert!(boxes_overlap(a, ([2.0, 1.0], 0.785, 1.0, 1.0)));
    }
}

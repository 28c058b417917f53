//! The trajectory decoder of AIR (docs/method.md §5): a uniform cubic B-spline with
//! [`NUM_CONTROL_POINTS`] control points per axis, sampled at the 80 future
//! steps, so decoding is one constant 80x8 matrix, [`BASIS`].
//!
//! The network predicts control points as a residual on its anchor:
//! trajectory = anchor + B · controls, in the agent frame. The trainer bakes
//! [`BASIS`] into the exported graph (the server reads the graph's decoded
//! trajectories) and into its training loss; [`decode`] is the same product
//! for tests and tools. All read the matrix from here, so they cannot
//! disagree.

use crate::scene::FUTURE_STEPS;

/// Control points per axis.
pub const NUM_CONTROL_POINTS: usize = 8;

/// Sampled positions: one per future step.
pub const NUM_POSITIONS: usize = FUTURE_STEPS;

/// A cubic segment spans 4 control points, so 8 control points give 5 knot
/// spans; the 80 positions run over [0, 5) in steps of 5/80.
const SPANS: usize = NUM_CONTROL_POINTS - 3;

/// The decoding matrix, row-major: `BASIS[i][k]` is the weight of control
/// point `k` at future step `i` (t = 0.1 (i + 1) s). Rows sum to 1.
pub const BASIS: [[f32; NUM_CONTROL_POINTS]; NUM_POSITIONS] = basis();

const fn basis() -> [[f32; NUM_CONTROL_POINTS]; NUM_POSITIONS] {
    let mut m = [[0.0f32; NUM_CONTROL_POINTS]; NUM_POSITIONS];
    let mut i = 0;
    while i < NUM_POSITIONS {
        // p = i * 5 / 80 in exact integer arithmetic, so floor(p) has no
        // rounding edge at the knots.
        let num = i * SPANS;
        let j = num / NUM_POSITIONS;
        let t = (num % NUM_POSITIONS) as f64 / NUM_POSITIONS as f64;
        let (t2, t3) = (t * t, t * t * t);
        let u = 1.0 - t;
        m[i][j] = (u * u * u / 6.0) as f32;
        m[i][j + 1] = ((3.0 * t3 - 6.0 * t2 + 4.0) / 6.0) as f32;
        m[i][j + 2] = ((-3.0 * t3 + 3.0 * t2 + 3.0 * t + 1.0) / 6.0) as f32;
        m[i][j + 3] = (t3 / 6.0) as f32;
        i += 1;
    }
    m
}

/// Decodes control points into the residual trajectory (80 points, agent
/// frame, metres), to be added to the anchor.
pub fn decode(
    controls_x: &[f32; NUM_CONTROL_POINTS],
    controls_y: &[f32; NUM_CONTROL_POINTS],
) -> [[f32; 2]; NUM_POSITIONS] {
    std::array::from_fn(|i| {
        let row = &BASIS[i];
        let dot = |c: &[f32; NUM_CONTROL_POINTS]| row.iter().zip(c).map(|(w, c)| w * c).sum::<f32>();
        [dot(controls_x), dot(controls_y)]
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_row_sums_to_one_and_weights_are_in_unit_interval() {
        for (i, row) in BASIS.iter().enumerate() {
            let s: f32 = row.iter().sum();
            assert!((s - 1.0).abs() < 1e-6, "row {i} sums to {s}");
            assert!(row.iter().all(|&w| (0.0..=1.0).contains(&w)), "row {i}: {row:?}");
            // A cubic touches at most 4 consecutive control points.
            assert!(row.iter().filter(|&&w| w != 0.0).count() <= 4, "row {i}: {row:?}");
        }
    }

    #[test]
    fn first_point_is_the_knot_average_of_the_first_three_controls() {
        let cx = [3.0, 1.5, 7.0, 100.0, 100.0, 100.0, 100.0, 100.0];
        let cy = [0.5, 2.0, -4.0, -100.0, 9.0, 9.0, 9.0, 9.0];
        let p = decode(&cx, &cy)[0];
        assert!((p[0] - (3.0 + 4.0 * 1.5 + 7.0) / 6.0).abs() < 1e-5, "{p:?}");
        assert!((p[1] - (0.5 + 4.0 * 2.0 - 4.0) / 6.0).abs() < 1e-5, "{p:?}");
    }

    #[test]
    fn last_position_is_inside_the_last_span() {
        // p_79 = 79 * 5 / 80 = 4.9375: j = 4, t = 0.9375, control points 4..7.
        let t = 0.9375f64;
        let expect = [(1.0 - t).powi(3) / 6.0, 0.0, 0.0, t.powi(3) / 6.0];
        assert!((f64::from(BASIS[79][4]) - expect[0]).abs() < 1e-6);
        assert!((f64::from(BASIS[79][7]) - expect[3]).abs() < 1e-6);
        assert!(BASIS[79][..4].iter().all(|&w| w == 0.0));
    }

    #[test]
    fn constant_controls_decode_to_a_constant() {
        let traj = decode(&[2.5; 8], &[-1.25; 8]);
        for (i, p) in traj.iter().enumerate() {
            assert!((p[0] - 2.5).abs() < 1e-5 && (p[1] + 1.25).abs() < 1e-5, "step {i}: {p:?}");
        }
    }

    #[test]
    fn linear_controls_decode_to_a_linear_trajectory() {
        // A uniform cubic B-spline reproduces linear functions: with control
        // point k at a + b k, the curve at parameter p is a + b (p + 1).
        let (ax, bx, ay, by) = (1.0f32, 2.0f32, -3.0f32, 0.5f32);
        let cx: [f32; 8] = std::array::from_fn(|k| ax + bx * k as f32);
        let cy: [f32; 8] = std::array::from_fn(|k| ay + by * k as f32);
        let traj = decode(&cx, &cy);
        for (i, p) in traj.iter().enumerate() {
            let s = i as f32 * 5.0 / 80.0 + 1.0;
            assert!((p[0] - (ax + bx * s)).abs() < 1e-4, "step {i}: {p:?}");
            assert!((p[1] - (ay + by * s)).abs() < 1e-4, "step {i}: {p:?}");
        }
        // Equal spacing between consecutive points.
        for w in traj.windows(3) {
            assert!(((w[2][0] - w[1][0]) - (w[1][0] - w[0][0])).abs() < 1e-4);
        }
    }
}

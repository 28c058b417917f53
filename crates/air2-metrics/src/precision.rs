//! Average precision over joint modes (the official `ComputePrCurve` and
//! `ComputeMeanAveragePrecision`).
//!
//! Each scene contributes one ground-truth "object" (the pair's true joint
//! future) and up to K detections (its modes, scored by confidence). AP is the
//! PASCAL VOC all-points interpolated area under the precision/recall curve,
//! pooled over all scenes of a bucket, so it rewards confidences that rank
//! matching modes above non-matching ones across scenes, not just within one.

use std::cmp::Ordering;

use super::trajectory_type::TrajectoryType;

/// One joint mode's outcome.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct Sample {
    pub confidence: f32,
    pub true_positive: bool,
}

/// The samples of one trajectory-shape bucket.
#[derive(Clone, Debug, Default, PartialEq)]
pub(crate) struct Bucket {
    pub samples: Vec<Sample>,
    /// Scenes with at least one measurable mode: the possible true positives.
    pub num_ground_truth: usize,
}

impl Bucket {
    pub fn extend(&mut self, other: Bucket) {
        self.samples.extend(other.samples);
        self.num_ground_truth += other.num_ground_truth;
    }
}

/// One bucket per [`TrajectoryType`] (indexed by its number).
pub(crate) type Buckets = [Bucket; TrajectoryType::ALL.len()];

/// All-points interpolated AP. Precision and recall are float and their
/// products are taken in float before summing in double, as the official
/// code does.
pub(crate) fn average_precision(samples: &[Sample], num_ground_truth: usize) -> f64 {
    if samples.is_empty() {
        return 0.0;
    }
    let mut sorted = samples.to_vec();
    // Descending confidence; at equal confidence false positives first, so
    // that ties cannot flatter a prediction. (Confidences are finite; -0 and
    // 0 tie, as in C++.)
    sorted.sort_by(|a, b| {
        b.confidence.partial_cmp(&a.confidence).unwrap_or(Ordering::Equal).then(a.true_positive.cmp(&b.true_positive))
    });
    let mut true_positives = 0usize;
    let curve: Vec<(f32, f32)> = sorted
        .iter()
        .enumerate()
        .map(|(i, s)| {
            true_positives += usize::from(s.true_positive);
            let tp = true_positives as f32;
            (tp / (i + 1) as f32, tp / num_ground_truth as f32)
        })
        .collect();
    // Walk right to left, keeping the best precision seen so far (the
    // interpolated precision), and add its rectangle each time it rises.
    let (mut best_precision, mut best_recall) = curve[curve.len() - 1];
    let mut total = 0.0f64;
    for &(precision, recall) in curve.iter().rev() {
        if precision > best_precision {
            total += f64::from(best_precision * (best_recall - recall));
            (best_precision, best_recall) = (precision, recall);
        }
    }
    total + f64::from(best_recall * best_precision)
}

/// Mean AP over the buckets that received samples (the official
/// `ComputeMapMetric`), and each of those buckets' AP.
pub(crate) fn mean_average_precision(buckets: &Buckets) -> (f64, Vec<(TrajectoryType, f64)>) {
    let per_bucket: Vec<(TrajectoryType, f64)> = TrajectoryType::ALL
        .iter()
        .zip(buckets)
        .filter(|(_, b)| !b.samples.is_empty())
        .map(|(&t, b)| (t, average_precision(&b.samples, b.num_ground_truth)))
        .collect();
    if per_bucket.is_empty() {
        return (0.0, per_bucket);
    }
    (per_bucket.iter().map(|(_, ap)| ap).sum::<f64>() / per_bucket.len() as f64, per_bucket)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(confidence: f32, true_positive: bool) -> Sample {
        Sample { confidence, true_positive }
    }

    #[test]
    fn hand_made_precision_recall() {
        // Ranked TP, FP, TP, FP with 3 scenes: precision 1, 1/2, 2/3, 1/2 at
        // recall 1/3, 1/3, 2/3, 2/3. Interpolated: 1 up to recall 1/3, 2/3 up
        // to 2/3, nothing after: AP = 1/3 + 1/3 * 2/3 = 5/9.
        let samples = [s(0.6, false), s(0.9, true), s(0.7, true), s(0.8, false)];
        assert!((average_precision(&samples, 3) - 5.0 / 9.0).abs() < 1e-6);
        // All modes right and first: AP 1.
        assert!((average_precision(&[s(0.5, true), s(0.4, true)], 2) - 1.0).abs() < 1e-12);
        // Nothing right: AP 0.
        assert_eq!(average_precision(&[s(0.5, false), s(0.4, false)], 2), 0.0);
        assert_eq!(average_precision(&[], 2), 0.0);
    }

    #[test]
    fn ties_rank_false_positives_first() {
        // Equal confidence: FP before TP gives precision 1/2 at recall 1.
        assert!((average_precision(&[s(0.5, true), s(0.5, false)], 1) - 0.5).abs() < 1e-12);
        // The ground-truth mode at the lowest confidence of its scene: a
        // perfect set of positions still scores low.
        let samples = [s(0.35, false), s(0.25, false), s(0.18, false), s(0.12, false), s(0.02, true)];
        assert!((average_precision(&samples, 1) - 0.2).abs() < 1e-6);
    }

    #[test]
    fn mean_over_non_empty_buckets() {
        let mut buckets: Buckets = Default::default();
        buckets[TrajectoryType::Straight as usize] = Bucket { samples: vec![s(0.9, true)], num_ground_truth: 1 };
        buckets[TrajectoryType::LeftTurn as usize] = Bucket { samples: vec![s(0.9, false)], num_ground_truth: 1 };
        let (map, per) = mean_average_precision(&buckets);
        assert!((map - 0.5).abs() < 1e-12);
        assert_eq!(per, vec![(TrajectoryType::Straight, 1.0), (TrajectoryType::LeftTurn, 0.0)]);
        assert_eq!(mean_average_precision(&Default::default()).0, 0.0);
    }
}

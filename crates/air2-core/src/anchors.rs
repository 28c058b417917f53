//! Anchor trajectories (docs/method.md §4): per object type, the K-Means centres of
//! the ground-truth futures (80 points, agent frame), which the networks
//! predict residuals on, and the assignment of a ground truth to its nearest
//! anchor (docs/method.md §4).
//!
//! Ground truth is often partly invalid, so everything is masked: the
//! distance is the squared L2 over the valid steps only, and a centre is,
//! per step, the mean of its members that are valid there. The trainer fits
//! an [`AnchorSet`] here and exports it in the model's metadata; the server
//! and the loss read the same set, and both assign with the same
//! [`masked_distance`], so the anchor a loss trained on is the one served.
//!
//! Heads are padded to [`K`] = 32 slots: real anchors occupy the first
//! `count` slots, the rest are zeros and masked out ([`TypeAnchors::slot_mask`]).
//!
//! An anchor is an offset from a [`AnchorBase`]: the agent-frame origin (the
//! paper's anchors) or the agent's constant-velocity extrapolation, a
//! kinematic prior computed from the feature vector. With the latter the
//! K-Means runs on the futures' deviations from constant velocity, so one
//! anchor is "keeps going" at every speed and the others are the ways real
//! agents deviate from it (braking, turning, pulling away). The base travels
//! in the anchor set, so trainer and graph add the same offsets.

use serde::{Deserialize, Serialize};

use crate::features::{FEATURE_LEN, FeatureLayout};
use crate::scene::{AgentType, FUTURE_STEPS, STEP_SECONDS};

/// Anchor slots per head (the largest per-type count).
pub const K: usize = 32;

/// Real anchors per predicted type, in head order ([`AgentType::PREDICTED`]).
pub const ANCHORS_PER_TYPE: [(AgentType, usize); 3] =
    [(AgentType::Vehicle, 32), (AgentType::Pedestrian, 8), (AgentType::Cyclist, 30)];

/// A larger jump between consecutive valid ground-truth steps (0.1 s apart,
/// i.e. above 60 m/s) is a tracking error, not motion.
pub const MAX_STEP_JUMP_M: f32 = 6.0;

/// 80 future points (t = 0.1 … 8.0 s), agent frame, metres.
pub type Points = [[f32; 2]; FUTURE_STEPS];
/// Validity per future step.
pub type Mask = [bool; FUTURE_STEPS];

/// The number of real anchors of a predicted type; `None` for [`AgentType::Other`].
pub fn anchors_per_type(agent_type: AgentType) -> Option<usize> {
    ANCHORS_PER_TYPE.iter().find(|(t, _)| *t == agent_type).map(|&(_, k)| k)
}

/// One ground-truth future with its validity mask. Values at invalid steps
/// are never read (WOMD leaves them empty or garbage).
#[derive(Clone, Debug, PartialEq)]
pub struct MaskedTrajectory {
    pub points: Points,
    pub valid: Mask,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AnchorError {
    #[error("trajectory {sample}: step {step} is valid but not finite")]
    NonFinite { sample: usize, step: usize },
    #[error("agent type {} has no anchors; only vehicles, pedestrians and cyclists are predicted", .0.name())]
    NotPredicted(AgentType),
    #[error("the {} head has no real anchors", .0.name())]
    NoAnchors(AgentType),
    #[error("{got} anchors exceed the {K} slots of a head")]
    TooMany { got: usize },
    #[error("anchor set: {0}")]
    Shape(String),
}

/// Squared L2 distance over the steps where `valid` is true. All-invalid
/// gives 0: such a trajectory carries no information about its anchor.
pub fn masked_distance(points: &Points, valid: &Mask, anchor: &Points) -> f32 {
    let mut d = 0.0f32;
    for t in 0..FUTURE_STEPS {
        if valid[t] {
            let dx = points[t][0] - anchor[t][0];
            let dy = points[t][1] - anchor[t][1];
            d += dx * dx + dy * dy;
        }
    }
    d
}

/// True when the trajectory has a non-finite valid point, or jumps more than
/// [`MAX_STEP_JUMP_M`] per step between consecutive valid steps.
///
/// The agent's current position (the frame's origin, step -1) counts as the
/// first valid step, so a corrupt first future point is caught too. Across a
/// gap of n invalid steps the allowed jump is (n + 1) x 6 m: the same speed
/// limit, since a real agent moves on while it is unobserved.
pub fn is_corrupt(trajectory: &MaskedTrajectory) -> bool {
    let mut prev_step = -1i64;
    let mut prev = [0.0f32; 2];
    for t in 0..FUTURE_STEPS {
        if !trajectory.valid[t] {
            continue;
        }
        let p = trajectory.points[t];
        if !(p[0].is_finite() && p[1].is_finite()) {
            return true;
        }
        let steps = (t as i64 - prev_step) as f32;
        if (p[0] - prev[0]).hypot(p[1] - prev[1]) > MAX_STEP_JUMP_M * steps {
            return true;
        }
        prev_step = t as i64;
        prev = p;
    }
    false
}

/// Removes the corrupt trajectories ([`is_corrupt`]), keeping the order of
/// the rest; returns how many were dropped.
pub fn drop_corrupt(samples: &mut Vec<MaskedTrajectory>) -> usize {
    let before = samples.len();
    samples.retain(|s| !is_corrupt(s));
    before - samples.len()
}

/// K-Means settings.
#[derive(Clone, Debug, PartialEq)]
pub struct KMeansConfig {
    /// Seeds the initialisation; equal seeds and inputs give equal results.
    pub seed: u64,
    /// Lloyd iterations at most (assign + update).
    pub max_iterations: usize,
}

impl Default for KMeansConfig {
    fn default() -> Self {
        Self { seed: 0x4149_5232, max_iterations: 100 }
    }
}

/// The result of [`kmeans`]. Centroids are sorted by cluster size, largest
/// first (ties keep initialisation order), so slot 0 is the commonest motion.
#[derive(Clone, Debug, PartialEq)]
pub struct Clustering {
    pub centroids: Vec<Points>,
    /// Per input sample, its centroid; `None` for samples with no valid step.
    pub assignments: Vec<Option<usize>>,
    /// Members per centroid.
    pub sizes: Vec<usize>,
    /// Lloyd iterations run.
    pub iterations: usize,
    /// Whether the assignments stopped changing before the iteration cap.
    pub converged: bool,
}

/// Masked K-Means with k-means++ initialisation.
///
/// Initialisation: the first centre is a uniformly drawn sample, each next
/// one a sample drawn with probability proportional to its masked distance
/// to the nearest centre so far, from a splitmix64 stream seeded by
/// `config.seed`. A centre made from a sample takes its valid points and
/// fills its invalid steps by linear interpolation between the neighbouring
/// valid steps, holding the first/last valid point at the ends, so no
/// masked value is ever read. When every sample is at distance 0 from some
/// centre, no more centres are drawn: fewer than `k` distinct samples give
/// fewer than `k` centroids.
///
/// Lloyd: assign each sample to its nearest centre (lowest index on ties);
/// stop when no assignment changes or after `config.max_iterations`
/// updates; update each centre per step to the mean of its members valid
/// at that step, keeping the old value where none is (empty clusters too).
///
/// Samples with no valid step are left out (assigned `None`). Errors if a
/// valid point is not finite.
pub fn kmeans(samples: &[MaskedTrajectory], k: usize, config: &KMeansConfig) -> Result<Clustering, AnchorError> {
    for (i, s) in samples.iter().enumerate() {
        if let Some(step) = (0..FUTURE_STEPS).find(|&t| s.valid[t] && !s.points[t].iter().all(|v| v.is_finite())) {
            return Err(AnchorError::NonFinite { sample: i, step });
        }
    }
    let active: Vec<usize> = (0..samples.len()).filter(|&i| samples[i].valid.iter().any(|&v| v)).collect();
    let mut out = Clustering {
        centroids: vec![],
        assignments: vec![None; samples.len()],
        sizes: vec![],
        iterations: 0,
        converged: true,
    };
    if k == 0 || active.is_empty() {
        return Ok(out);
    }

    let dist = |i: usize, c: &Points| masked_distance(&samples[i].points, &samples[i].valid, c);

    // k-means++ initialisation.
    let mut rng = SplitMix64(config.seed);
    let first = active[rng.below(active.len())];
    let mut centroids = vec![filled(&samples[first])];
    let mut d2: Vec<f64> = active.iter().map(|&i| f64::from(dist(i, &centroids[0]))).collect();
    while centroids.len() < k {
        let total: f64 = d2.iter().sum();
        if total.is_nan() || total <= 0.0 {
            break;
        }
        let target = rng.next_f64() * total;
        let mut acc = 0.0;
        // Rounding can leave `target` just past the last sum; the last
        // sample with weight is then the right pick.
        let mut pick = d2.iter().rposition(|&d| d > 0.0).unwrap_or(0);
        for (a, &d) in d2.iter().enumerate() {
            acc += d;
            if d > 0.0 && acc > target {
                pick = a;
                break;
            }
        }
        let c = filled(&samples[active[pick]]);
        for (a, &i) in active.iter().enumerate() {
            d2[a] = d2[a].min(f64::from(dist(i, &c)));
        }
        centroids.push(c);
    }

    // Lloyd iterations.
    let nearest = |i: usize, centroids: &[Points]| {
        let mut best = (0, f32::INFINITY);
        for (j, c) in centroids.iter().enumerate() {
            let d = dist(i, c);
            if d < best.1 {
                best = (j, d);
            }
        }
        best.0
    };
    let mut assign = vec![usize::MAX; active.len()];
    out.converged = false;
    loop {
        let mut changed = false;
        for (a, &i) in active.iter().enumerate() {
            let j = nearest(i, &centroids);
            if j != assign[a] {
                assign[a] = j;
                changed = true;
            }
        }
        if !changed {
            out.converged = true;
            break;
        }
        if out.iterations == config.max_iterations {
            break;
        }
        // f64 sums: a WOMD-sized cluster has ~10^5 members.
        let mut sum = vec![[[0.0f64; 2]; FUTURE_STEPS]; centroids.len()];
        let mut n = vec![[0u32; FUTURE_STEPS]; centroids.len()];
        for (a, &i) in active.iter().enumerate() {
            let s = &samples[i];
            for t in (0..FUTURE_STEPS).filter(|&t| s.valid[t]) {
                sum[assign[a]][t][0] += f64::from(s.points[t][0]);
                sum[assign[a]][t][1] += f64::from(s.points[t][1]);
                n[assign[a]][t] += 1;
            }
        }
        for (j, c) in centroids.iter_mut().enumerate() {
            for t in (0..FUTURE_STEPS).filter(|&t| n[j][t] > 0) {
                let m = f64::from(n[j][t]);
                c[t] = [(sum[j][t][0] / m) as f32, (sum[j][t][1] / m) as f32];
            }
        }
        out.iterations += 1;
    }

    let mut sizes = vec![0usize; centroids.len()];
    for &j in &assign {
        sizes[j] += 1;
    }
    let mut order: Vec<usize> = (0..centroids.len()).collect();
    order.sort_by_key(|&j| std::cmp::Reverse(sizes[j]));
    let mut rank = vec![0; centroids.len()];
    for (r, &j) in order.iter().enumerate() {
        rank[j] = r;
    }
    out.centroids = order.iter().map(|&j| centroids[j]).collect();
    out.sizes = order.iter().map(|&j| sizes[j]).collect();
    for (a, &i) in active.iter().enumerate() {
        out.assignments[i] = Some(rank[assign[a]]);
    }
    Ok(out)
}

/// A sample as a full trajectory: valid points kept, invalid steps
/// interpolated between valid neighbours, held at the ends. Needs at least
/// one valid step.
fn filled(s: &MaskedTrajectory) -> Points {
    let mut out = s.points;
    let valid: Vec<usize> = (0..FUTURE_STEPS).filter(|&t| s.valid[t]).collect();
    let (Some(&first), Some(&last)) = (valid.first(), valid.last()) else {
        return [[0.0; 2]; FUTURE_STEPS];
    };
    for p in &mut out[..first] {
        *p = s.points[first];
    }
    for p in &mut out[last + 1..] {
        *p = s.points[last];
    }
    for w in valid.windows(2) {
        let (a, b) = (w[0], w[1]);
        for (p, t) in out[a + 1..b].iter_mut().zip(a + 1..) {
            let f = (t - a) as f32 / (b - a) as f32;
            *p = std::array::from_fn(|d| s.points[a][d] + f * (s.points[b][d] - s.points[a][d]));
        }
    }
    out
}

/// The anchors of one head: [`K`] slots, the first `count` real, the rest
/// zeros. Serialized as `{"count": n, "anchors": [[[x, y] x 80] x 32]}`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "TypeAnchorsRepr", into = "TypeAnchorsRepr")]
pub struct TypeAnchors {
    count: usize,
    anchors: Vec<Points>,
}

impl TypeAnchors {
    /// A head with `real` anchors (at most [`K`], finite), padded to K slots.
    pub fn new(real: Vec<Points>) -> Result<Self, AnchorError> {
        if real.len() > K {
            return Err(AnchorError::TooMany { got: real.len() });
        }
        for (i, a) in real.iter().enumerate() {
            if let Some(step) = a.iter().position(|p| !(p[0].is_finite() && p[1].is_finite())) {
                return Err(AnchorError::NonFinite { sample: i, step });
            }
        }
        let count = real.len();
        let mut anchors = real;
        anchors.resize(K, [[0.0; 2]; FUTURE_STEPS]);
        Ok(Self { count, anchors })
    }

    /// Fits `k` anchors (at most [`K`]) to the samples with [`kmeans`].
    pub fn fit(samples: &[MaskedTrajectory], k: usize, config: &KMeansConfig) -> Result<Self, AnchorError> {
        if k > K {
            return Err(AnchorError::TooMany { got: k });
        }
        Self::new(kmeans(samples, k, config)?.centroids)
    }

    /// Real anchors.
    pub fn count(&self) -> usize {
        self.count
    }

    /// All [`K`] slots, padding included.
    pub fn slots(&self) -> &[Points] {
        &self.anchors
    }

    /// The real anchors.
    pub fn real(&self) -> &[Points] {
        &self.anchors[..self.count]
    }

    /// True for the slots that hold a real anchor.
    pub fn slot_mask(&self) -> [bool; K] {
        std::array::from_fn(|j| j < self.count)
    }

    /// All slots flattened, shaped `[K, 80, 2]` row-major.
    pub fn to_flat(&self) -> Vec<f32> {
        self.anchors.iter().flatten().flatten().copied().collect()
    }

    /// The real anchor nearest by [`masked_distance`] (lowest slot on ties);
    /// `None` when the head has no real anchor. An all-invalid mask is at
    /// distance 0 from every anchor and gets slot 0.
    pub fn nearest(&self, points: &Points, valid: &Mask) -> Option<usize> {
        let mut best: Option<(usize, f32)> = None;
        for (j, a) in self.real().iter().enumerate() {
            let d = masked_distance(points, valid, a);
            if best.is_none_or(|(_, b)| d < b) {
                best = Some((j, d));
            }
        }
        best.map(|(j, _)| j)
    }
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct TypeAnchorsRepr {
    count: usize,
    anchors: Vec<Vec<[f32; 2]>>,
}

impl From<TypeAnchors> for TypeAnchorsRepr {
    fn from(t: TypeAnchors) -> Self {
        Self { count: t.count, anchors: t.anchors.iter().map(|a| a.to_vec()).collect() }
    }
}

impl TryFrom<TypeAnchorsRepr> for TypeAnchors {
    type Error = AnchorError;

    fn try_from(r: TypeAnchorsRepr) -> Result<Self, AnchorError> {
        if r.anchors.len() != K {
            return Err(AnchorError::Shape(format!("{} anchor slots, expected {K}", r.anchors.len())));
        }
        if r.count > K {
            return Err(AnchorError::TooMany { got: r.count });
        }
        let mut anchors = Vec::with_capacity(K);
        for (j, a) in r.anchors.into_iter().enumerate() {
            let points: Points = a.try_into().map_err(|a: Vec<[f32; 2]>| {
                AnchorError::Shape(format!("anchor {j} has {} points, expected {FUTURE_STEPS}", a.len()))
            })?;
            if let Some(step) = points.iter().position(|p| !(p[0].is_finite() && p[1].is_finite())) {
                return Err(AnchorError::NonFinite { sample: j, step });
            }
            anchors.push(points);
        }
        Ok(Self { count: r.count, anchors })
    }
}

/// What a trajectory is the anchor plus residual *on*: an offset per future
/// step, a linear function of the agent's feature vector, which the network
/// graph adds to every mode (`features @ matrix()`) and the trainer
/// subtracts from the ground truth before fitting and assigning anchors.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AnchorBase {
    /// No offset: trajectory = anchor + residual (the paper's anchors, and
    /// every model exported before the base existed).
    #[default]
    Origin,
    /// Constant velocity: trajectory = v t + anchor + residual, with v the
    /// agent-frame velocity of the newest past step (0.1 s ago, the feature
    /// slots `velocity_x` / `velocity_y`; the current step is the frame's
    /// origin and carries no velocity in the vector). An invalid newest past
    /// step holds 0 there, so its base is the origin.
    LastVelocity,
}

impl AnchorBase {
    /// Feature indices of the velocity the base extrapolates, if any.
    fn velocity_slots(self) -> Option<(usize, usize)> {
        let l = FeatureLayout::current();
        match self {
            Self::Origin => None,
            Self::LastVelocity => Some((l.velocity_x.end() - 1, l.velocity_y.end() - 1)),
        }
    }

    /// The base as a linear map, row-major `[FEATURE_LEN, FUTURE_STEPS * 2]`:
    /// `offsets = features @ matrix`, point `i` in columns `2i` (x), `2i+1`
    /// (y). All zeros for [`AnchorBase::Origin`].
    pub fn matrix(self) -> Vec<f32> {
        let mut m = vec![0f32; FEATURE_LEN * FUTURE_STEPS * 2];
        if let Some((vx, vy)) = self.velocity_slots() {
            for i in 0..FUTURE_STEPS {
                let t = (i + 1) as f32 * STEP_SECONDS as f32;
                m[vx * FUTURE_STEPS * 2 + 2 * i] = t;
                m[vy * FUTURE_STEPS * 2 + 2 * i + 1] = t;
            }
        }
        m
    }

    /// The base's offsets for one feature vector (what `matrix` computes).
    pub fn offsets(self, features: &[f32]) -> Points {
        match self.velocity_slots() {
            None => [[0.0; 2]; FUTURE_STEPS],
            Some((vx, vy)) => {
                let (vx, vy) = (features[vx], features[vy]);
                std::array::from_fn(|i| {
                    let t = (i + 1) as f32 * STEP_SECONDS as f32;
                    [vx * t, vy * t]
                })
            }
        }
    }

    /// A ground truth as the anchors see it: minus the base's offsets.
    pub fn deviation(self, trajectory: &MaskedTrajectory, features: &[f32]) -> MaskedTrajectory {
        let o = self.offsets(features);
        MaskedTrajectory {
            points: std::array::from_fn(|i| [trajectory.points[i][0] - o[i][0], trajectory.points[i][1] - o[i][1]]),
            valid: trajectory.valid,
        }
    }
}

/// The anchors of every predicted type; part of the model (its metadata).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AnchorSet {
    pub vehicle: TypeAnchors,
    pub pedestrian: TypeAnchors,
    pub cyclist: TypeAnchors,
    /// What the anchors are offsets from; absent in older models (origin).
    #[serde(default)]
    pub base: AnchorBase,
}

impl AnchorSet {
    /// Fits each head with its [`ANCHORS_PER_TYPE`] count. Each type's seed
    /// is `config.seed` plus its WOMD type code, so the heads draw
    /// independent streams. Clean the samples first with [`drop_corrupt`].
    pub fn fit(
        vehicle: &[MaskedTrajectory],
        pedestrian: &[MaskedTrajectory],
        cyclist: &[MaskedTrajectory],
        config: &KMeansConfig,
    ) -> Result<Self, AnchorError> {
        let head = |t: AgentType, samples: &[MaskedTrajectory]| {
            let cfg = KMeansConfig { seed: config.seed.wrapping_add(t.code() as u64), ..config.clone() };
            TypeAnchors::fit(samples, anchors_per_type(t).unwrap_or(0), &cfg)
        };
        Ok(Self {
            vehicle: head(AgentType::Vehicle, vehicle)?,
            pedestrian: head(AgentType::Pedestrian, pedestrian)?,
            cyclist: head(AgentType::Cyclist, cyclist)?,
            base: AnchorBase::Origin,
        })
    }

    /// The head of a type; `None` for [`AgentType::Other`].
    pub fn get(&self, agent_type: AgentType) -> Option<&TypeAnchors> {
        match agent_type {
            AgentType::Vehicle => Some(&self.vehicle),
            AgentType::Pedestrian => Some(&self.pedestrian),
            AgentType::Cyclist => Some(&self.cyclist),
            AgentType::Other => None,
        }
    }

    /// The ground-truth anchor (docs/method.md §4): the nearest real anchor of the
    /// type's head by masked squared L2 (padded slots never win). Errors on a
    /// non-finite valid point (reported as sample 0), on [`AgentType::Other`]
    /// and on a head without real anchors.
    pub fn nearest_anchor(&self, agent_type: AgentType, points: &Points, valid: &Mask) -> Result<usize, AnchorError> {
        if let Some(step) =
            (0..FUTURE_STEPS).find(|&t| valid[t] && !(points[t][0].is_finite() && points[t][1].is_finite()))
        {
            return Err(AnchorError::NonFinite { sample: 0, step });
        }
        let head = self.get(agent_type).ok_or(AnchorError::NotPredicted(agent_type))?;
        head.nearest(points, valid).ok_or(AnchorError::NoAnchors(agent_type))
    }
}

/// splitmix64 (Steele, Lea, Flood 2014): tiny, seedable, and the same on
/// every platform, which is all the initialisation needs.
struct SplitMix64(u64);

impl SplitMix64 {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in [0, n), n > 0.
    fn below(&mut self, n: usize) -> usize {
        ((u128::from(self.next_u64()) * n as u128) >> 64) as usize
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn traj(f: impl FnMut(usize) -> [f32; 2]) -> Points {
        std::array::from_fn(f)
    }

    fn all_valid(points: Points) -> MaskedTrajectory {
        MaskedTrajectory { points, valid: [true; FUTURE_STEPS] }
    }

    /// Three motions far apart: fast straight, a left curve, nearly stopped.
    fn prototypes() -> [Points; 3] {
        [
            traj(|t| [1.0 * (t + 1) as f32, 0.0]),
            traj(|t| [0.5 * (t + 1) as f32, 0.005 * ((t + 1) * (t + 1)) as f32]),
            traj(|t| [0.01 * (t + 1) as f32, 0.0]),
        ]
    }

    /// `per` noisy copies of each prototype (uniform +-0.3 m), each step
    /// invalid with probability 0.2 (step 0 always valid). Returns the
    /// samples and each one's prototype.
    fn toy_set(per: usize, seed: u64) -> (Vec<MaskedTrajectory>, Vec<usize>) {
        let mut rng = SplitMix64(seed);
        let mut out = vec![];
        let mut label = vec![];
        for _ in 0..per {
            for (p, proto) in prototypes().iter().enumerate() {
                let mut noise = || (rng.next_f64() as f32 - 0.5) * 0.6;
                let points = traj(|t| [proto[t][0] + noise(), proto[t][1] + noise()]);
                let valid: Mask = std::array::from_fn(|t| t == 0 || rng.next_f64() >= 0.2);
                out.push(MaskedTrajectory { points, valid });
                label.push(p);
            }
        }
        (out, label)
    }

    #[test]
    fn recovers_three_separated_clusters() {
        let protos = prototypes();
        for seed in 0..6 {
            let (samples, label) = toy_set(20, 100 + seed);
            let c = kmeans(&samples, 3, &KMeansConfig { seed, ..Default::default() }).unwrap();
            assert!(c.converged, "seed {seed}");
            assert_eq!(c.centroids.len(), 3);
            assert_eq!(c.sizes, [20, 20, 20], "seed {seed}");
            // Each prototype's samples share one cluster, a different one per prototype.
            let mut cluster_of = [usize::MAX; 3];
            for (s, &p) in label.iter().enumerate() {
                let j = c.assignments[s].unwrap();
                if cluster_of[p] == usize::MAX {
                    cluster_of[p] = j;
                }
                assert_eq!(cluster_of[p], j, "seed {seed}, sample {s}");
            }
            assert!(cluster_of[0] != cluster_of[1] && cluster_of[1] != cluster_of[2] && cluster_of[0] != cluster_of[2]);
            // A mean of points within 0.3 m of the prototype is within 0.3 m too.
            for p in 0..3 {
                let centre = &c.centroids[cluster_of[p]];
                for t in 0..FUTURE_STEPS {
                    for d in 0..2 {
                        assert!((centre[t][d] - protos[p][t][d]).abs() <= 0.3 + 1e-4, "seed {seed}, step {t}");
                    }
                }
            }
        }
    }

    #[test]
    fn update_is_the_availability_weighted_mean_per_step() {
        // One cluster: A valid everywhere at (1, 2); B valid only on the
        // first half at (3, 6). First half: the mean (2, 4); second half: A.
        let a = all_valid(traj(|_| [1.0, 2.0]));
        let b = MaskedTrajectory { points: traj(|_| [3.0, 6.0]), valid: std::array::from_fn(|t| t < 40) };
        let c = kmeans(&[a, b], 1, &KMeansConfig::default()).unwrap();
        let centre = c.centroids[0];
        for (t, p) in centre.iter().enumerate() {
            let expect = if t < 40 { [2.0, 4.0] } else { [1.0, 2.0] };
            assert!((p[0] - expect[0]).abs() < 1e-6 && (p[1] - expect[1]).abs() < 1e-6, "{t}");
        }
    }

    #[test]
    fn steps_no_member_sees_keep_a_finite_value() {
        // Every sample is invalid after step 30; the centre there is filled
        // from its seed sample and never divided by zero.
        let (mut samples, _) = toy_set(5, 3);
        for s in &mut samples {
            for t in 30..FUTURE_STEPS {
                s.valid[t] = false;
                s.points[t] = [f32::NAN, f32::NAN];
            }
        }
        let c = kmeans(&samples, 3, &KMeansConfig::default()).unwrap();
        assert!(c.centroids.iter().flatten().flatten().all(|v| v.is_finite()));
    }

    #[test]
    fn masked_steps_are_ignored() {
        let (samples, _) = toy_set(10, 7);
        let mut corrupted = samples.clone();
        for (i, s) in corrupted.iter_mut().enumerate() {
            for t in (0..FUTURE_STEPS).filter(|&t| !s.valid[t]) {
                s.points[t] = if (i + t) % 2 == 0 { [f32::NAN, f32::INFINITY] } else { [1e6, -1e6] };
            }
        }
        assert_ne!(samples, corrupted);
        let cfg = KMeansConfig { seed: 11, ..Default::default() };
        let a = kmeans(&samples, 5, &cfg).unwrap();
        let b = kmeans(&corrupted, 5, &cfg).unwrap();
        assert_eq!(a, b);

        let set = AnchorSet::fit(&samples, &samples[..4], &samples[..10], &cfg).unwrap();
        let set2 = AnchorSet::fit(&corrupted, &corrupted[..4], &corrupted[..10], &cfg).unwrap();
        assert_eq!(set, set2);
        for (s, c) in samples.iter().zip(&corrupted) {
            for t in AgentType::PREDICTED {
                assert_eq!(
                    set.nearest_anchor(t, &s.points, &s.valid).unwrap(),
                    set.nearest_anchor(t, &c.points, &c.valid).unwrap()
                );
            }
        }
    }

    #[test]
    fn deterministic_for_a_seed() {
        let (samples, _) = toy_set(15, 5);
        let cfg = KMeansConfig { seed: 99, max_iterations: 50 };
        assert_eq!(kmeans(&samples, 8, &cfg).unwrap(), kmeans(&samples, 8, &cfg).unwrap());
        assert_eq!(
            AnchorSet::fit(&samples, &samples, &samples, &cfg).unwrap(),
            AnchorSet::fit(&samples, &samples, &samples, &cfg).unwrap()
        );
    }

    #[test]
    fn fewer_samples_than_k() {
        let distinct: Vec<MaskedTrajectory> =
            (0..5).map(|i| all_valid(traj(|t| [i as f32 * 3.0 * (t + 1) as f32 * 0.1, i as f32]))).collect();
        let dupes = vec![distinct[2].clone(); 3];
        let set = AnchorSet::fit(&distinct, &[], &dupes, &KMeansConfig::default()).unwrap();
        assert_eq!(set.vehicle.count(), 5);
        assert_eq!(set.pedestrian.count(), 0);
        assert_eq!(set.cyclist.count(), 1);
        for head in [&set.vehicle, &set.pedestrian, &set.cyclist] {
            assert_eq!(head.slots().len(), K);
            assert!(head.to_flat().iter().all(|v| v.is_finite()));
            assert_eq!(head.to_flat().len(), K * FUTURE_STEPS * 2);
        }
        let mask = set.vehicle.slot_mask();
        assert!(mask[..5].iter().all(|&m| m) && mask[5..].iter().all(|&m| !m));
        // Each distinct sample became an anchor of its own.
        for s in &distinct {
            let j = set.nearest_anchor(AgentType::Vehicle, &s.points, &s.valid).unwrap();
            assert_eq!(masked_distance(&s.points, &s.valid, &set.vehicle.real()[j]), 0.0);
        }
        let s = &distinct[0];
        assert_eq!(
            set.nearest_anchor(AgentType::Pedestrian, &s.points, &s.valid),
            Err(AnchorError::NoAnchors(AgentType::Pedestrian))
        );
        assert_eq!(
            set.nearest_anchor(AgentType::Other, &s.points, &s.valid),
            Err(AnchorError::NotPredicted(AgentType::Other))
        );
        // Samples with no valid step carry nothing and are left out.
        let empty = MaskedTrajectory { points: [[0.0; 2]; FUTURE_STEPS], valid: [false; FUTURE_STEPS] };
        let c = kmeans(&[empty], 4, &KMeansConfig::default()).unwrap();
        assert!(c.centroids.is_empty() && c.assignments == [None]);
    }

    #[test]
    fn nearest_anchor_skips_padded_slots_and_uses_the_mask() {
        let far = traj(|t| [(t + 1) as f32, 50.0]);
        let mid = traj(|t| [(t + 1) as f32 * 0.5, -20.0]);
        let head = TypeAnchors::new(vec![far, mid]).unwrap();
        let set =
            AnchorSet { vehicle: head.clone(), pedestrian: head.clone(), cyclist: head, base: AnchorBase::Origin };
        // A stationary agent is nearest to the zero padding, which must not win.
        let zero = [[0.0; 2]; FUTURE_STEPS];
        let j = set.nearest_anchor(AgentType::Vehicle, &zero, &[true; FUTURE_STEPS]).unwrap();
        assert_eq!(j, 1);
        // Equal to `far` on its valid first half, to `mid` on the masked rest.
        let gt = traj(|t| if t < 40 { far[t] } else { mid[t] });
        let valid: Mask = std::array::from_fn(|t| t < 40);
        assert_eq!(set.nearest_anchor(AgentType::Cyclist, &gt, &valid).unwrap(), 0);
        assert_eq!(set.nearest_anchor(AgentType::Cyclist, &gt, &[true; FUTURE_STEPS]).unwrap(), 1);
        let mut bad = gt;
        bad[3] = [f32::NAN, 0.0];
        assert!(matches!(
            set.nearest_anchor(AgentType::Vehicle, &bad, &valid),
            Err(AnchorError::NonFinite { step: 3, .. })
        ));
        let mut masked_bad = gt;
        masked_bad[60] = [f32::NAN, 0.0];
        assert_eq!(set.nearest_anchor(AgentType::Vehicle, &masked_bad, &valid).unwrap(), 0);
    }

    #[test]
    fn jump_filter() {
        let smooth = all_valid(traj(|t| [2.0 * (t + 1) as f32, 0.0]));
        assert!(!is_corrupt(&smooth));

        let mut jump = smooth.clone();
        jump.points[50][1] = 6.5;
        assert!(is_corrupt(&jump));

        // Within 6 m of the previous step: kept.
        let mut near = smooth.clone();
        near.points[50][1] = 5.0;
        assert!(!is_corrupt(&near));

        // The same 6.5 m offset on an invalid step is not looked at.
        let mut masked = jump.clone();
        masked.valid[50] = false;
        assert!(!is_corrupt(&masked));

        // Across a gap of 2 invalid steps, up to 18 m is motion, 19 m a jump.
        let mut gap = MaskedTrajectory { points: [[0.0; 2]; FUTURE_STEPS], valid: [false; FUTURE_STEPS] };
        gap.valid[10] = true;
        gap.valid[13] = true;
        gap.points[10] = [0.0, 0.0];
        gap.points[13] = [17.9, 0.0];
        // Step 10 is 11 steps after the origin, so (0, 0) is fine.
        assert!(!is_corrupt(&gap));
        gap.points[13] = [19.0, 0.0];
        assert!(is_corrupt(&gap));

        // A first future point 7 m from the current position is a jump.
        let mut start = smooth.clone();
        start.points[0] = [7.0, 0.0];
        start.points[1] = [8.0, 0.0];
        assert!(is_corrupt(&start));

        let mut nan = smooth.clone();
        nan.points[20][0] = f32::NAN;
        assert!(is_corrupt(&nan));

        let mut all = vec![smooth.clone(), jump, near.clone(), nan, masked.clone()];
        assert_eq!(drop_corrupt(&mut all), 2);
        assert_eq!(all, [smooth, near, masked]);
    }

    #[test]
    fn non_finite_valid_input_is_an_error() {
        let (mut samples, _) = toy_set(2, 1);
        samples[4].valid[7] = true;
        samples[4].points[7] = [f32::NAN, 0.0];
        assert_eq!(kmeans(&samples, 2, &KMeansConfig::default()), Err(AnchorError::NonFinite { sample: 4, step: 7 }));
        assert!(matches!(TypeAnchors::new(vec![samples[4].points]), Err(AnchorError::NonFinite { .. })));
        assert_eq!(TypeAnchors::new(vec![[[0.0; 2]; FUTURE_STEPS]; K + 1]), Err(AnchorError::TooMany { got: K + 1 }));
    }

    #[test]
    fn anchor_set_round_trips_through_json_and_rejects_bad_shapes() {
        let (samples, _) = toy_set(4, 2);
        let set = AnchorSet::fit(&samples, &samples[..2], &samples, &KMeansConfig::default()).unwrap();
        let json = serde_json::to_value(&set).unwrap();
        assert_eq!(json["pedestrian"]["count"], 2);
        assert_eq!(json["vehicle"]["anchors"].as_array().unwrap().len(), K);
        assert_eq!(json["vehicle"]["anchors"][0].as_array().unwrap().len(), FUTURE_STEPS);
        let back: AnchorSet = serde_json::from_value(json.clone()).unwrap();
        assert_eq!(back, set);

        let mut short = json.clone();
        short["cyclist"]["anchors"][3].as_array_mut().unwrap().pop();
        assert!(serde_json::from_value::<AnchorSet>(short).unwrap_err().to_string().contains("anchor 3 has 79 points"));
        let mut few = json.clone();
        few["vehicle"]["anchors"].as_array_mut().unwrap().pop();
        assert!(serde_json::from_value::<AnchorSet>(few).is_err());
        let mut count = json.clone();
        count["vehicle"]["count"] = 33.into();
        assert!(serde_json::from_value::<AnchorSet>(count).is_err());
        let mut extra = json;
        extra["vehicle"]["k"] = 1.into();
        assert!(serde_json::from_value::<AnchorSet>(extra).is_err());
    }

    #[test]
    fn per_type_counts() {
        assert_eq!(anchors_per_type(AgentType::Vehicle), Some(32));
        assert_eq!(anchors_per_type(AgentType::Pedestrian), Some(8));
        assert_eq!(anchors_per_type(AgentType::Cyclist), Some(30));
        assert_eq!(anchors_per_type(AgentType::Other), None);
        assert!(ANCHORS_PER_TYPE.iter().all(|&(_, k)| k <= K));
        assert_eq!(ANCHORS_PER_TYPE.map(|(t, _)| t), AgentType::PREDICTED);
    }

    #[test]
    fn last_velocity_base_is_the_feature_velocity_times_time_and_its_matrix_agrees() {
        let l = crate::features::FeatureLayout::current();
        let mut f: Vec<f32> = (0..FEATURE_LEN).map(|i| (i as f32 * 0.71).sin()).collect();
        f[l.velocity_x.end() - 1] = 8.0;
        f[l.velocity_y.end() - 1] = -0.5;
        let o = AnchorBase::LastVelocity.offsets(&f);
        assert!((o[0][0] - 0.8).abs() < 1e-5 && (o[0][1] + 0.05).abs() < 1e-5, "{:?}", o[0]);
        assert!((o[79][0] - 64.0).abs() < 1e-4 && (o[79][1] + 4.0).abs() < 1e-4, "{:?}", o[79]);
        // features @ matrix is the same offsets (what the graph computes).
        let m = AnchorBase::LastVelocity.matrix();
        for i in 0..FUTURE_STEPS {
            for axis in 0..2 {
                let v: f32 = (0..FEATURE_LEN).map(|r| f[r] * m[r * FUTURE_STEPS * 2 + 2 * i + axis]).sum();
                assert!((v - o[i][axis]).abs() < 1e-4, "step {i} axis {axis}: {v} vs {}", o[i][axis]);
            }
        }
        // Only the two velocity entries feed the base.
        f[l.velocity_x.end() - 2] = 100.0;
        f[l.past_x.offset] = 100.0;
        assert_eq!(AnchorBase::LastVelocity.offsets(&f), o);
        assert!(AnchorBase::Origin.matrix().iter().all(|&v| v == 0.0));
        assert_eq!(AnchorBase::Origin.offsets(&f), [[0.0; 2]; FUTURE_STEPS]);
        let t = all_valid(traj(|i| [i as f32, 1.0]));
        let d = AnchorBase::LastVelocity.deviation(&t, &f);
        for ((dev, off), truth) in d.points.iter().zip(&o).zip(&t.points) {
            assert!((dev[0] + off[0] - truth[0]).abs() < 1e-4 && (dev[1] + off[1] - truth[1]).abs() < 1e-4);
        }
    }

    #[test]
    fn an_anchor_set_without_a_base_reads_as_origin_and_an_unknown_base_is_refused() {
        let (samples, _) = toy_set(10, 7);
        let set = AnchorSet::fit(&samples, &samples[..4], &samples[..10], &KMeansConfig::default()).unwrap();
        let mut json = serde_json::to_value(&set).unwrap();
        assert_eq!(json["base"], "origin");
        json.as_object_mut().unwrap().remove("base");
        let back: AnchorSet = serde_json::from_value(json.clone()).unwrap();
        assert_eq!(back.base, AnchorBase::Origin);
        json["base"] = "last_velocity".into();
        let back: AnchorSet = serde_json::from_value(json.clone()).unwrap();
        assert_eq!(back.base, AnchorBase::LastVelocity);
        json["base"] = "constant_acceleration".into();
        assert!(serde_json::from_value::<AnchorSet>(json).is_err());
    }
}

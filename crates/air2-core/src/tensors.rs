//! The tensors of a model call and the code on either side of it: the
//! pre-processing of a scene into [`Rows`] ([`AirSpec::rows`],
//! [`JointSpec::rows`]: raster, features and one-hot types, in the
//! contract's tensor layouts), the [`Backend`] trait that turns rows into
//! [`Outputs`], and decoding ([`AirSpec::decode`], [`JointSpec::decode`]:
//! masked softmax, the joint grid of docs/method.md §8 with the model's
//! fitted temperature and collision penalty, `contract::Decoding`, agent
//! frame to world).
//!
//! The server's batcher concatenates the rows of concurrent requests and
//! splits the outputs back; the trainer's evaluation calls the same code.
//! Only a backend knows an inference engine (the server's is ONNX Runtime).
//! Keeping rows flat (the exact tensor layout) makes batching a memcpy and
//! the backend trivial. Everything a spec needs comes from the model's
//! metadata (the contract), never from configuration.

use crate::anchors::K;
use crate::contract::{ContractError, ModelKind, ModelMetadata, RasterMode};
use crate::features::{FeatureError, agent_features};
use crate::frame::{AgentFrame, PAIR_KINDS, pair_kind, type_one_hot};
use crate::raster::{DrawBudget, Raster, RasterError, Rasterizer};
use crate::scene::{FUTURE_STEPS, Scene};

#[derive(Debug, thiserror::Error)]
pub enum InferenceError {
    /// The inference engine failed to load or run a model (the backend's
    /// own message).
    #[error("{0}")]
    Runtime(String),
    #[error(transparent)]
    Contract(#[from] ContractError),
    #[error("expected an {expected:?} model, the file holds {got:?}")]
    Kind { expected: ModelKind, got: ModelKind },
    #[error(transparent)]
    Raster(#[from] RasterError),
    #[error(transparent)]
    Features(#[from] FeatureError),
    #[error("agent {0} is not of a predicted type")]
    NotPredicted(i64),
    /// A backend's call failed.
    #[error("inference: {0}")]
    Run(String),
}

/// One agent's marginal prediction, most likely mode first.
#[derive(Clone, Debug)]
pub struct Marginal {
    /// Softmax probability per real anchor, sorted descending.
    pub probabilities: Vec<f32>,
    /// Anchor index of each mode (same order).
    pub anchors: Vec<usize>,
    /// World-frame trajectories, 80 points each (same order).
    pub trajectories: Vec<Vec<[f64; 2]>>,
}

/// One joint outcome of a pair, most likely first.
#[derive(Clone, Debug)]
pub struct JointMode {
    /// Probability under the softmax over all real anchor pairs.
    pub confidence: f32,
    /// Anchor of each agent.
    pub anchors: [usize; 2],
    /// World-frame trajectory of each agent, 80 points.
    pub trajectories: [Vec<[f64; 2]>; 2],
}

#[derive(Clone, Debug)]
pub struct JointPrediction {
    pub modes: Vec<JointMode>,
    /// Each agent's marginal modes (from the joint model's own marginal head).
    pub marginals: [Marginal; 2],
}

/// Softmax over the first `n` logits, descending with their indices.
pub fn ranked_softmax(logits: &[f32], n: usize) -> Vec<(usize, f32)> {
    let mut out: Vec<(usize, f32)> = softmax(&logits[..n.min(logits.len())]).into_iter().enumerate().collect();
    out.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
    out
}

fn softmax(v: &[f32]) -> Vec<f32> {
    let m = v.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let e: Vec<f32> = v.iter().map(|l| (l - m).exp()).collect();
    let z: f32 = e.iter().sum();
    e.iter().map(|x| x / z).collect()
}

/// The joint grid of a pair (docs/method.md §8.3): agent 1's grid transposed and
/// averaged with agent 0's, over the `n0 x n1` real cells, softmaxed;
/// returns (probability, i, j) for every cell, most likely first.
pub fn joint_grid(j0: &[f32], j1: &[f32], k: usize, n0: usize, n1: usize) -> Vec<(f32, usize, usize)> {
    let mut cells = joint_probabilities(j0, j1, k, n0, n1, 1.0);
    cells.sort_by(|a, b| b.0.total_cmp(&a.0).then((a.1, a.2).cmp(&(b.1, b.2))));
    cells
}

/// [`joint_grid`] in row-major cell order (unsorted), the averaged logits
/// divided by `temperature`.
fn joint_probabilities(
    j0: &[f32],
    j1: &[f32],
    k: usize,
    n0: usize,
    n1: usize,
    temperature: f32,
) -> Vec<(f32, usize, usize)> {
    let mut cells: Vec<(f32, usize, usize)> = Vec::with_capacity(n0 * n1);
    for i in 0..n0 {
        for j in 0..n1 {
            cells.push(((j0[i * k + j] + j1[j * k + i]) / (2.0 * temperature), i, j));
        }
    }
    let p = softmax(&cells.iter().map(|c| c.0).collect::<Vec<_>>());
    for (c, p) in cells.iter_mut().zip(p) {
        c.0 = p;
    }
    cells
}

/// Model inputs for `n` images, in the contract's tensor layouts.
#[derive(Clone, Debug, Default)]
pub struct Rows {
    pub n: usize,
    /// The length of one image (3 * H * W).
    pub chw: usize,
    pub height: usize,
    pub width: usize,
    pub image: Vec<f32>,
    pub features: Vec<f32>,
    pub agent_type: Vec<f32>,
    /// AIR² only (empty for AIR).
    pub partner_type: Vec<f32>,
    /// AIR² only (empty for AIR).
    pub pair_kind: Vec<f32>,
}

impl Rows {
    pub fn new(height: usize, width: usize) -> Self {
        Self { height, width, chw: 3 * height * width, ..Self::default() }
    }

    /// Appends `other`'s rows (same geometry) after these.
    pub fn extend(&mut self, other: &Rows) {
        debug_assert_eq!(self.chw, other.chw);
        self.n += other.n;
        self.image.extend_from_slice(&other.image);
        self.features.extend_from_slice(&other.features);
        self.agent_type.extend_from_slice(&other.agent_type);
        self.partner_type.extend_from_slice(&other.partner_type);
        self.pair_kind.extend_from_slice(&other.pair_kind);
    }

    /// Row `i` alone, as a batch of one.
    pub fn row(&self, i: usize) -> Rows {
        assert!(i < self.n, "row {i} of {}", self.n);
        let part = |v: &[f32]| {
            let len = v.len() / self.n.max(1);
            v[i * len..(i + 1) * len].to_vec()
        };
        Rows {
            n: 1,
            chw: self.chw,
            height: self.height,
            width: self.width,
            image: part(&self.image),
            features: part(&self.features),
            agent_type: part(&self.agent_type),
            partner_type: part(&self.partner_type),
            pair_kind: part(&self.pair_kind),
        }
    }

    pub fn is_joint(&self) -> bool {
        !self.pair_kind.is_empty()
    }
}

/// Model outputs for `n` rows.
#[derive(Clone, Debug, Default)]
pub struct Outputs {
    pub n: usize,
    /// [n, K]
    pub logits: Vec<f32>,
    /// [n, K, 80, 2]
    pub trajectories: Vec<f32>,
    /// [n, K, K] for AIR², empty for AIR.
    pub joint_logits: Vec<f32>,
}

pub const TRAJ_ROW: usize = K * FUTURE_STEPS * 2;

impl Outputs {
    /// Rows `start..start + n` as their own outputs (splitting a batch).
    pub fn slice(&self, start: usize, n: usize) -> Outputs {
        let joint = if self.joint_logits.is_empty() {
            Vec::new()
        } else {
            self.joint_logits[start * K * K..(start + n) * K * K].to_vec()
        };
        Outputs {
            n,
            logits: self.logits[start * K..(start + n) * K].to_vec(),
            trajectories: self.trajectories[start * TRAJ_ROW..(start + n) * TRAJ_ROW].to_vec(),
            joint_logits: joint,
        }
    }

    pub fn row_logits(&self, row: usize) -> &[f32] {
        &self.logits[row * K..(row + 1) * K]
    }

    /// Anchor `m`'s trajectory of `row`, agent frame, 80 (x, y) pairs flat.
    pub fn row_trajectory(&self, row: usize, m: usize) -> &[f32] {
        let base = row * TRAJ_ROW + m * FUTURE_STEPS * 2;
        &self.trajectories[base..base + FUTURE_STEPS * 2]
    }

    pub fn row_joint(&self, row: usize) -> &[f32] {
        &self.joint_logits[row * K * K..(row + 1) * K * K]
    }
}

/// Runs a batch of rows. Implementations are used from one thread at a time
/// (ONNX Runtime's `Session::run` takes `&mut self`); the service keeps a
/// pool of them.
pub trait Backend: Send {
    fn run(&mut self, rows: &Rows) -> Result<Outputs, InferenceError>;
}

/// Most joint cells checked for collisions per pair; the rest (only reached
/// when nearly every likely pair collides) keep their order unchecked, so a
/// degenerate scene costs at most this many path tests.
const COLLISION_CHECKS: usize = 256;

/// The `num_modes` best of `cells` (sorted by descending probability) after
/// multiplying the confidence of every cell for which `collides(i, j)` by
/// `penalty` (docs/method.md §8.4). Exact within the first
/// [`COLLISION_CHECKS`] cells: a penalty only lowers a score, so once
/// `num_modes` scores beat the next cell's probability nothing further can
/// enter.
fn rank_with_penalty(
    cells: &[(f32, usize, usize)],
    num_modes: usize,
    penalty: f32,
    mut collides: impl FnMut(usize, usize) -> bool,
) -> Vec<(f32, usize, usize)> {
    if penalty >= 1.0 || num_modes == 0 {
        return cells.iter().take(num_modes).copied().collect();
    }
    let mut ranked: Vec<(f32, usize, usize)> = Vec::new();
    for (checked, &(p, i, j)) in cells.iter().enumerate() {
        let settled = ranked.len() >= num_modes && ranked[num_modes - 1].0 >= p;
        if settled {
            break;
        }
        let score = if checked < COLLISION_CHECKS && collides(i, j) { p * penalty } else { p };
        // Insert after equal scores: ties keep the grid's order.
        let at = ranked.partition_point(|r| r.0 >= score);
        ranked.insert(at, (score, i, j));
    }
    ranked.truncate(num_modes);
    ranked
}

fn world_trajectory(frame: &AgentFrame, flat: &[f32]) -> Vec<[f64; 2]> {
    (0..FUTURE_STEPS).map(|t| frame.to_world([flat[2 * t], flat[2 * t + 1]])).collect()
}

fn one_hot(scene: &Scene, a: usize) -> Result<[f32; 3], InferenceError> {
    let agent = &scene.agents[a];
    type_one_hot(agent.agent_type).ok_or(InferenceError::NotPredicted(agent.id))
}

/// Draws an image from each of `items` (with its index) and appends each to
/// `image` as CHW floats in order, each converted by the thread that drew
/// it straight into its part of `image` (converting is 1.2 MB an image, so
/// it is neither serial nor a copy). With `split`, the second half is
/// drawn on a second thread ([`crate::threads::join`]): a pair's two base
/// images take the time of one where a core is free (a request alone on
/// the server). Not worth it below a few tenths of a millisecond an
/// image: starting the thread and waking the other core cost ~0.1 ms on
/// the 2-core VMs measured. The images are independent (each has its own
/// drawing budget). On an error `image` is left as it was.
fn draw_into<I: Send>(
    mut items: Vec<I>,
    split: bool,
    chw: usize,
    image: &mut Vec<f32>,
    draw: impl Fn(usize, I) -> Result<Raster, RasterError> + Sync,
) -> Result<Vec<Raster>, InferenceError> {
    let n = items.len();
    let start = image.len();
    image.reserve(n * chw);
    let spare = &mut image.spare_capacity_mut()[..n * chw];
    let run = |first: usize, items: Vec<I>, out: &mut [std::mem::MaybeUninit<f32>]| {
        items
            .into_iter()
            .zip(out.chunks_exact_mut(chw))
            .enumerate()
            .map(|(i, (item, out))| {
                let r = draw(first + i, item)?;
                if r.chw_len() != chw {
                    return Err(InferenceError::Run(format!("an image of {} values, not {chw}", r.chw_len())));
                }
                r.write_chw(out);
                Ok(r)
            })
            .collect::<Result<Vec<Raster>, InferenceError>>()
    };
    let images = if n < 2 || !split {
        run(0, items, spare)?
    } else {
        let half = n / 2;
        let (first, second) = spare.split_at_mut(half * chw);
        let rest = items.split_off(half);
        let (out, more) = crate::threads::join(|| run(0, items, first), || run(half, rest, second));
        let mut out = out?;
        out.extend(more?);
        out
    };
    // SAFETY: `run` returned an image for each of the `n` chunks of `chw`
    // floats after `start` only after writing that chunk whole.
    assert_eq!(images.len(), n);
    unsafe { image.set_len(start + n * chw) };
    Ok(images)
}

/// The rasterizer of a model's contract, once its kind is the expected one.
fn rasterizer_for(metadata: &ModelMetadata, expected: ModelKind) -> Result<Rasterizer, InferenceError> {
    if metadata.kind != expected {
        return Err(InferenceError::Kind { expected, got: metadata.kind });
    }
    Ok(Rasterizer::new(metadata.raster.clone())?)
}

/// Pre- and post-processing of an AIR (marginal) model, from its contract.
pub struct AirSpec {
    pub metadata: ModelMetadata,
    rasterizer: Rasterizer,
}

impl AirSpec {
    pub fn new(metadata: ModelMetadata) -> Result<Self, InferenceError> {
        let rasterizer = rasterizer_for(&metadata, ModelKind::Air)?;
        Ok(Self { metadata, rasterizer })
    }

    pub fn rasterizer(&self) -> &Rasterizer {
        &self.rasterizer
    }

    /// The rows of `agents`' base images, and the images themselves (the
    /// re-rasterized AIR² input draws on top of them).
    pub fn rows(&self, scene: &Scene, agents: &[usize]) -> Result<(Rows, Vec<Raster>), InferenceError> {
        self.rows_within(scene, agents, &DrawBudget::unlimited())
    }

    /// [`AirSpec::rows`] within a drawing budget per image (the server's).
    pub fn rows_within(
        &self,
        scene: &Scene,
        agents: &[usize],
        budget: &DrawBudget,
    ) -> Result<(Rows, Vec<Raster>), InferenceError> {
        let c = self.rasterizer.config();
        let mut rows = Rows::new(c.height as usize, c.width as usize);
        for &a in agents {
            rows.agent_type.extend_from_slice(&one_hot(scene, a)?);
            rows.features.extend_from_slice(agent_features(scene, a)?.as_slice());
        }
        let images = draw_into(agents.to_vec(), true, rows.chw, &mut rows.image, |_, a| {
            self.rasterizer.render_within(scene, a, None, budget)
        })?;
        rows.n = agents.len();
        Ok((rows, images))
    }

    /// Decodes `out` (the rows of `agents`, in order).
    pub fn decode(&self, scene: &Scene, agents: &[usize], out: &Outputs) -> Vec<Marginal> {
        agents
            .iter()
            .enumerate()
            .map(|(row, &a)| {
                let frame = AgentFrame::new(&scene.current_state(a));
                let count = self.metadata.anchors.get(scene.agents[a].agent_type).map_or(0, |h| h.count());
                let ranked = ranked_softmax(out.row_logits(row), count);
                Marginal {
                    probabilities: ranked.iter().map(|r| r.1).collect(),
                    anchors: ranked.iter().map(|r| r.0).collect(),
                    trajectories: ranked
                        .iter()
                        .map(|&(m, _)| world_trajectory(&frame, out.row_trajectory(row, m)))
                        .collect(),
                }
            })
            .collect()
    }
}

/// The re-rasterized input of a pair: each agent's base image and each
/// agent's predicted future (80 world points), drawn on the other's image.
/// The bases are drawn on in place (they are not needed afterwards).
pub type Rerasterized<'a> = (Vec<Raster>, [&'a [[f64; 2]]; 2]);

/// Pre- and post-processing of an AIR² (joint) model, from its contract.
pub struct JointSpec {
    pub metadata: ModelMetadata,
    rasterizer: Rasterizer,
}

impl JointSpec {
    pub fn new(metadata: ModelMetadata) -> Result<Self, InferenceError> {
        let rasterizer = rasterizer_for(&metadata, ModelKind::Air2)?;
        Ok(Self { metadata, rasterizer })
    }

    pub fn raster_mode(&self) -> RasterMode {
        self.metadata.raster_mode.unwrap_or(RasterMode::Green)
    }

    /// Checks that `air` can draw the partners of this model's inputs: the
    /// same raster config and, given `air_sha256` (`contract::sha256_hex` of
    /// the AIR model's .onnx file), the very AIR model that drew this
    /// model's training images (`ModelMetadata::check_partner_air`). The
    /// server always gives the digest; `JointModel::load` holds no file
    /// bytes of its AIR model and checks the raster config only.
    pub fn check_air(&self, air: Option<&AirSpec>, air_sha256: Option<&str>) -> Result<(), InferenceError> {
        if self.raster_mode() != RasterMode::Rerasterized {
            return Ok(());
        }
        let mismatch = |m: &str| Err(InferenceError::Contract(ContractError::Mismatch(m.into())));
        match air {
            None => mismatch("a re-rasterized AIR² model needs its AIR model to draw partners"),
            Some(a) if a.metadata.raster != self.metadata.raster => {
                mismatch("the AIR and AIR² models were trained with different raster configs")
            }
            Some(a) => match air_sha256 {
                Some(sha) => Ok(self.metadata.check_partner_air(&a.metadata, sha)?),
                None => Ok(()),
            },
        }
    }

    /// Checks that `other` can be averaged with this model (an ensemble):
    /// same raster, raster mode and anchors, so anchor i means the same.
    pub fn check_ensemble(&self, other: &ModelMetadata) -> Result<(), InferenceError> {
        let m = &self.metadata;
        if other.raster != m.raster
            || other.raster_mode != m.raster_mode
            || other.anchors != m.anchors
            || other.decoding != m.decoding
        {
            return Err(InferenceError::Contract(ContractError::Mismatch(format!(
                "ensemble member {} {} differs from {} {} in raster config, raster mode, anchors or decoding",
                other.name, other.version, m.name, m.version
            ))));
        }
        Ok(())
    }

    /// The two rows of `pair` (agent 0's image first). Green mode draws the
    /// partner green; re-rasterized mode draws `overlay[k]`, the partner's
    /// predicted future, on `bases[k]`, agent k's base image.
    pub fn rows(
        &self,
        scene: &Scene,
        pair: [usize; 2],
        rerasterized: Option<Rerasterized<'_>>,
    ) -> Result<Rows, InferenceError> {
        self.rows_within(scene, pair, rerasterized, &DrawBudget::unlimited())
    }

    /// [`JointSpec::rows`] within a drawing budget per image (the server's).
    pub fn rows_within(
        &self,
        scene: &Scene,
        pair: [usize; 2],
        rerasterized: Option<Rerasterized<'_>>,
        budget: &DrawBudget,
    ) -> Result<Rows, InferenceError> {
        let c = self.rasterizer.config();
        let mut rows = Rows::new(c.height as usize, c.width as usize);
        match rerasterized {
            Some((bases, futures)) => {
                if bases.len() != 2 {
                    return Err(InferenceError::Run(format!("a pair has 2 base images, got {}", bases.len())));
                }
                // One thread: an overlay and its conversion take ~0.1 ms,
                // less than a second thread costs (benches/prepare.rs).
                draw_into(bases, false, rows.chw, &mut rows.image, |k, base| {
                    self.rasterizer.overlay_onto(base, scene, pair[k], futures[1 - k], budget)
                })?
            }
            None => draw_into(pair.to_vec(), true, rows.chw, &mut rows.image, |k, a| {
                self.rasterizer.render_within(scene, a, Some(pair[1 - k]), budget)
            })?,
        };
        for k in 0..2 {
            let (a, b) = (pair[k], pair[1 - k]);
            rows.features.extend_from_slice(agent_features(scene, a)?.as_slice());
            rows.agent_type.extend_from_slice(&one_hot(scene, a)?);
            rows.partner_type.extend_from_slice(&one_hot(scene, b)?);
            let mut pk = [0f32; PAIR_KINDS];
            pk[pair_kind(scene, a, b)] = 1.0;
            rows.pair_kind.extend_from_slice(&pk);
        }
        rows.n = 2;
        Ok(rows)
    }

    /// Decodes the outputs of one or more models (an ensemble: joint and
    /// marginal probabilities and each anchor's trajectory are averaged over
    /// the models) for `pair`, keeping the `num_modes` best joint modes
    /// under the model's `decoding` (temperature, collision penalty).
    pub fn decode(&self, scene: &Scene, pair: [usize; 2], outs: &[Outputs], num_modes: usize) -> JointPrediction {
        let k_all = self.metadata.num_anchors;
        let decoding = self.metadata.decoding;
        let counts = pair.map(|a| self.metadata.anchors.get(scene.agents[a].agent_type).map_or(0, |h| h.count()));
        let frames = pair.map(|a| AgentFrame::new(&scene.current_state(a)));
        let m = outs.len() as f32;
        // Mean over models of each anchor's agent-frame trajectory, in world
        // coordinates: every one is needed (the marginals list them all).
        let trajectories: [Vec<Vec<[f64; 2]>>; 2] = std::array::from_fn(|row| {
            (0..counts[row])
                .map(|anchor| {
                    let mut acc = vec![0f32; FUTURE_STEPS * 2];
                    for o in outs {
                        for (s, v) in acc.iter_mut().zip(o.row_trajectory(row, anchor)) {
                            *s += v / m;
                        }
                    }
                    world_trajectory(&frames[row], &acc)
                })
                .collect()
        });
        let mut cells = vec![(0f32, 0usize, 0usize); counts[0] * counts[1]];
        for o in outs {
            for (acc, c) in cells.iter_mut().zip(joint_probabilities(
                o.row_joint(0),
                o.row_joint(1),
                k_all,
                counts[0],
                counts[1],
                decoding.temperature,
            )) {
                *acc = (acc.0 + c.0 / m, c.1, c.2);
            }
        }
        cells.sort_by(|a, b| b.0.total_cmp(&a.0).then((a.1, a.2).cmp(&(b.1, b.2))));
        let sizes = pair.map(|a| {
            let s = scene.current_state(a);
            (f64::from(s.length), f64::from(s.width))
        });
        let ranked = rank_with_penalty(&cells, num_modes, decoding.collision_penalty, |i, j| {
            let (a, b) = (&trajectories[0][i], &trajectories[1][j]);
            crate::geometry::paths_overlap(a, sizes[0], b, sizes[1], crate::geometry::metric_steps())
        });
        let modes = ranked
            .iter()
            .map(|&(p, i, j)| JointMode {
                confidence: p,
                anchors: [i, j],
                trajectories: [trajectories[0][i].clone(), trajectories[1][j].clone()],
            })
            .collect();
        let marginal = |row: usize| {
            let mut p = vec![0f32; counts[row]];
            for o in outs {
                for (acc, v) in p.iter_mut().zip(softmax(&o.row_logits(row)[..counts[row]])) {
                    *acc += v / m;
                }
            }
            let mut ranked: Vec<(usize, f32)> = p.into_iter().enumerate().collect();
            ranked.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
            Marginal {
                probabilities: ranked.iter().map(|r| r.1).collect(),
                anchors: ranked.iter().map(|r| r.0).collect(),
                trajectories: ranked.iter().map(|r| trajectories[row][r.0].clone()).collect(),
            }
        };
        JointPrediction { modes, marginals: [marginal(0), marginal(1)] }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 4 x 2 opaque image whose pixel i is (seed + i, 2 seed + i, 255 - seed - i).
    fn tiny(seed: u8) -> Raster {
        let mut p = tiny_skia::Pixmap::new(4, 2).unwrap();
        for (i, px) in p.data_mut().chunks_exact_mut(4).enumerate() {
            let i = i as u8;
            px.copy_from_slice(&[seed + i, 2 * seed + i, 255 - seed - i, 255]);
        }
        Raster::from_pixmap(p)
    }

    #[test]
    fn images_drawn_on_two_threads_land_in_order_after_what_the_tensor_held() {
        for (n, split) in [0usize, 1, 2, 3, 5].into_iter().flat_map(|n| [(n, false), (n, true)]) {
            let mut image = vec![-1.0f32; 3];
            let seeds: Vec<u8> = (0..n as u8).map(|k| 10 * k + 1).collect();
            let drawn = draw_into(seeds.clone(), split, 24, &mut image, |k, seed| {
                assert_eq!(seeds[k], seed, "each item comes with its index");
                Ok(tiny(seed))
            })
            .unwrap();
            let mut expected = vec![-1.0f32; 3];
            for &seed in &seeds {
                expected.extend(tiny(seed).to_chw());
            }
            assert_eq!(image, expected, "{n} images, split {split}");
            assert_eq!(drawn, seeds.iter().map(|&s| tiny(s)).collect::<Vec<_>>());
        }
    }

    #[test]
    fn a_failed_image_leaves_the_tensor_as_it_was() {
        for (bad, split) in (0..3).flat_map(|b| [(b, false), (b, true)]) {
            let mut image = vec![-1.0f32; 3];
            let err = draw_into(vec![1u8, 2, 3], split, 24, &mut image, |k, seed| {
                if k == bad { Err(RasterError::NoSuchAgent(k)) } else { Ok(tiny(seed)) }
            })
            .unwrap_err();
            assert!(err.to_string().contains(&bad.to_string()), "{err}");
            assert_eq!(image, [-1.0; 3], "image {bad} failed");
        }
        // An image of another size than the tensor's is refused, not written.
        let mut image = Vec::new();
        let err = draw_into(vec![1u8, 2], true, 12, &mut image, |_, s| Ok(tiny(s))).unwrap_err();
        assert!(err.to_string().contains("24 values, not 12"), "{err}");
        assert!(image.is_empty());
    }

    #[test]
    fn ranked_softmax_ignores_padding_and_sorts() {
        let r = ranked_softmax(&[0.0, 2.0, 1.0, 100.0], 3);
        assert_eq!(r.iter().map(|x| x.0).collect::<Vec<_>>(), [1, 2, 0]);
        let s: f32 = r.iter().map(|x| x.1).sum();
        assert!((s - 1.0).abs() < 1e-6);
        assert!(r[0].1 > r[1].1 && r[1].1 > r[2].1);
    }

    #[test]
    fn opposite_joint_grids_average_to_even_odds() {
        // Two "models" over a 1 x 2 grid with opposite preferences: their
        // ensemble's probabilities (the mean) are even.
        let k = crate::anchors::K;
        let mk = |bias: f32| {
            let mut o = Outputs {
                n: 2,
                logits: vec![0.0; 2 * k],
                trajectories: vec![bias; 2 * k * FUTURE_STEPS * 2],
                joint_logits: vec![0.0; 2 * k * k],
            };
            o.joint_logits[1] = bias; // agent 0's (0, 1)
            o
        };
        let (a, b) = (mk(2.0), mk(-2.0));
        let pa = joint_probabilities(a.row_joint(0), a.row_joint(1), k, 1, 2, 1.0);
        let pb = joint_probabilities(b.row_joint(0), b.row_joint(1), k, 1, 2, 1.0);
        assert!(pa[1].0 > 0.6 && pb[1].0 < 0.4);
        assert!(((pa[1].0 + pb[1].0) / 2.0 - 0.5).abs() < 1e-6);
        // A temperature flattens (above 1) or sharpens (below 1) the grid.
        let hot = joint_probabilities(a.row_joint(0), a.row_joint(1), k, 1, 2, 4.0);
        let cold = joint_probabilities(a.row_joint(0), a.row_joint(1), k, 1, 2, 0.25);
        assert!(hot[1].0 > 0.5 && hot[1].0 < pa[1].0 && cold[1].0 > pa[1].0, "{hot:?} {pa:?} {cold:?}");
    }

    #[test]
    fn colliding_pairs_rank_below_ones_that_pass() {
        let cells = [(0.4, 0, 0), (0.3, 0, 1), (0.2, 1, 0), (0.1, 1, 1)];
        // Off: the grid's order, nothing checked.
        let off = rank_with_penalty(&cells, 3, 1.0, |_, _| panic!("not checked when off"));
        assert_eq!(off, cells[..3]);
        // (0, 0) collides: at penalty 0.4 it scores 0.16, below (0, 1) and
        // (1, 0).
        let mut checked = Vec::new();
        let r = rank_with_penalty(&cells, 2, 0.4, |i, j| {
            checked.push((i, j));
            (i, j) == (0, 0)
        });
        assert_eq!(r, [(0.3, 0, 1), (0.2, 1, 0)]);
        assert_eq!(checked, [(0, 0), (0, 1), (1, 0)], "(1, 1) at 0.1 cannot enter the top 2");
        assert!(rank_with_penalty(&cells, 0, 0.5, |_, _| true).is_empty());
        // Every pair collides: the order is kept, scaled.
        let all = rank_with_penalty(&cells, 4, 0.1, |_, _| true);
        assert_eq!(all.iter().map(|c| (c.1, c.2)).collect::<Vec<_>>(), [(0, 0), (0, 1), (1, 0), (1, 1)]);
        assert!((all[0].0 - 0.04).abs() < 1e-7);
    }
}

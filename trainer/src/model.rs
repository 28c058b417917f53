//! The AIR network (docs/method.md §6.1) in burn, and its export to ONNX.
//!
//! Image -> CNN backbone -> global average pooling -> shared FFN (300, ReLU)
//! -> one expert head per agent type: Linear(shared) + FFN(past-state
//! features) -> K logits and K x 2 x 8 B-spline control points. The head is
//! selected by the one-hot agent type, so one graph serves every type; the
//! type's padded anchors are masked in the logits, and each anchor's
//! trajectory is the anchor plus the decoded spline residual. All of that is
//! in the graph (burn and ONNX alike), so the server only reads
//! `logits` and `trajectories` (see `air2_core::contract::io`).

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Linear, LinearConfig, PaddingConfig2d};
use burn::tensor::activation::{relu, sigmoid, silu};
use burn::tensor::{Device, Tensor, TensorData};

use air2_core::anchors::{AnchorBase, AnchorSet, K};
use air2_core::contract::io;
use air2_core::features::FEATURE_LEN;
use air2_core::scene::{AgentType, FUTURE_STEPS};
use air2_core::spline::{BASIS, NUM_CONTROL_POINTS};
use air2_onnx::{Dim, GraphBuilder};

/// Channels of the `small` backbone's 3x3 stride-2 convolutions.
pub const SMALL_CHANNELS: [usize; 5] = [16, 32, 64, 96, 128];
/// Width of the shared FFN (the paper's 300).
pub const SHARED: usize = 300;
/// Width of each expert head.
pub const HEAD: usize = 128;
/// Values per anchor of the regression output: 2 axes x 8 control points.
pub const CONTROLS: usize = 2 * NUM_CONTROL_POINTS;

/// EfficientNet-style MBConv stages: (out channels, stride, expansion).
pub const EFFICIENT_BLOCKS: [(usize, usize, usize); 9] =
    [(24, 1, 1), (32, 2, 4), (32, 1, 4), (48, 2, 4), (48, 1, 4), (96, 2, 4), (96, 1, 4), (128, 2, 6), (128, 1, 6)];
/// Channels of the efficient backbone's stem and head convolutions.
pub const EFFICIENT_STEM: usize = 24;
pub const EFFICIENT_HEAD: usize = 256;

/// Which backbone a run uses (`backbone` in the config).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BackboneKind {
    /// Five 3x3 stride-2 convolutions with ReLU: trains in minutes on CPU.
    Small,
    /// EfficientNet-style: a stride-2 stem, MBConv blocks (1x1 expansion,
    /// 3x3 depthwise, squeeze-excitation, 1x1 projection, residual where
    /// shapes allow) with SiLU, a 1x1 head; for GPU-scale runs. No batch
    /// normalisation (not needed at these depths; keeps export simple).
    Efficient,
}

impl BackboneKind {
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "small" => Some(Self::Small),
            "efficient" => Some(Self::Efficient),
            _ => None,
        }
    }
}

fn conv(cin: usize, cout: usize, k: usize, stride: usize, groups: usize, device: &Device) -> Conv2d {
    let p = k / 2;
    Conv2dConfig::new([cin, cout], [k, k])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
        .with_groups(groups)
        .init(device)
}

/// One MBConv block.
#[derive(Module, Debug)]
pub struct MbConv {
    expand: Option<Conv2d>,
    depthwise: Conv2d,
    se_reduce: Linear,
    se_expand: Linear,
    project: Conv2d,
}

impl MbConv {
    fn new(cin: usize, cout: usize, stride: usize, expansion: usize, device: &Device) -> Self {
        let mid = cin * expansion;
        Self {
            expand: (expansion != 1).then(|| conv(cin, mid, 1, 1, 1, device)),
            depthwise: conv(mid, mid, 3, stride, mid, device),
            se_reduce: LinearConfig::new(mid, (cin / 4).max(4)).init(device),
            se_expand: LinearConfig::new((cin / 4).max(4), mid).init(device),
            project: conv(mid, cout, 1, 1, 1, device),
        }
    }

    fn residual(&self) -> bool {
        let cin = match &self.expand {
            Some(e) => e.weight.shape()[1],
            None => self.depthwise.weight.shape()[0],
        };
        self.depthwise.stride == [1, 1] && self.project.weight.shape()[0] == cin
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let mut h = x.clone();
        if let Some(e) = &self.expand {
            h = silu(e.forward(h));
        }
        h = silu(self.depthwise.forward(h));
        let [n, c, _, _] = h.dims();
        let s: Tensor<2> = h.clone().mean_dims(&[2, 3]).reshape([n, c]);
        let s: Tensor<4> = sigmoid(self.se_expand.forward(silu(self.se_reduce.forward(s)))).reshape([n, c, 1, 1]);
        let h = self.project.forward(h * s);
        if self.residual() { h + x } else { h }
    }
}

#[derive(Module, Debug)]
pub struct Backbone {
    /// Small: all five convolutions. Efficient: stem and head.
    convs: Vec<Conv2d>,
    /// Efficient only.
    blocks: Vec<MbConv>,
}

impl Backbone {
    pub fn new(kind: BackboneKind, device: &Device) -> Self {
        match kind {
            BackboneKind::Small => {
                let mut convs = Vec::new();
                let mut cin = 3;
                for &c in &SMALL_CHANNELS {
                    convs.push(conv(cin, c, 3, 2, 1, device));
                    cin = c;
                }
                Self { convs, blocks: vec![] }
            }
            BackboneKind::Efficient => {
                let stem = conv(3, EFFICIENT_STEM, 3, 2, 1, device);
                let mut blocks = Vec::new();
                let mut cin = EFFICIENT_STEM;
                for &(c, s, e) in &EFFICIENT_BLOCKS {
                    blocks.push(MbConv::new(cin, c, s, e, device));
                    cin = c;
                }
                let head = conv(cin, EFFICIENT_HEAD, 1, 1, 1, device);
                Self { convs: vec![stem, head], blocks }
            }
        }
    }

    pub fn kind(&self) -> BackboneKind {
        if self.blocks.is_empty() { BackboneKind::Small } else { BackboneKind::Efficient }
    }

    pub fn out_channels(&self) -> usize {
        match self.kind() {
            BackboneKind::Small => SMALL_CHANNELS[SMALL_CHANNELS.len() - 1],
            BackboneKind::Efficient => EFFICIENT_HEAD,
        }
    }

    /// [N, 3, H, W] -> pooled [N, C].
    pub fn forward(&self, x: Tensor<4>) -> Tensor<2> {
        let mut x = x;
        match self.kind() {
            BackboneKind::Small => {
                for c in &self.convs {
                    x = relu(c.forward(x));
                }
            }
            BackboneKind::Efficient => {
                x = silu(self.convs[0].forward(x));
                for b in &self.blocks {
                    x = b.forward(x);
                }
                x = silu(self.convs[1].forward(x));
            }
        }
        let [n, c, _, _] = x.dims();
        x.mean_dims(&[2, 3]).reshape([n, c])
    }

    fn onnx(&self, g: &mut GraphBuilder, image: &str) -> String {
        let mut x = image.to_string();
        match self.kind() {
            BackboneKind::Small => {
                for c in &self.convs {
                    x = onnx_conv(g, c, &x);
                    x = g.relu(&x);
                }
            }
            BackboneKind::Efficient => {
                x = onnx_conv(g, &self.convs[0], &x);
                x = onnx_silu(g, &x);
                for b in &self.blocks {
                    let input = x.clone();
                    let mut h = x;
                    if let Some(e) = &b.expand {
                        h = onnx_conv(g, e, &h);
                        h = onnx_silu(g, &h);
                    }
                    h = onnx_conv(g, &b.depthwise, &h);
                    h = onnx_silu(g, &h);
                    let s = g.global_average_pool(&h);
                    let s = linear(g, &b.se_reduce, &s);
                    let s = onnx_silu(g, &s);
                    let s = linear(g, &b.se_expand, &s);
                    let s = g.op("Sigmoid", &[&s], vec![]);
                    let s = g.reshape(&s, &[0, -1, 1, 1]);
                    let h2 = g.mul(&h, &s);
                    let mut out = onnx_conv(g, &b.project, &h2);
                    if b.residual() {
                        out = g.add(&out, &input);
                    }
                    x = out;
                }
                x = onnx_conv(g, &self.convs[1], &x);
                x = onnx_silu(g, &x);
            }
        }
        g.global_average_pool(&x)
    }
}

/// A burn `Conv2d` as an ONNX Conv (same weight layout, stride, padding,
/// groups).
fn onnx_conv(g: &mut GraphBuilder, c: &Conv2d, x: &str) -> String {
    let w = c.weight.val();
    let shape: [usize; 4] = w.dims();
    let wv = tensor_vec(w);
    let bv = c.bias.as_ref().map(|b| tensor_vec(b.val()));
    let pad = match c.padding {
        PaddingConfig2d::Explicit(t, l, _, _) => [t, l],
        _ => [c.kernel_size[0] / 2, c.kernel_size[1] / 2],
    };
    g.conv2d(x, &wv, bv.as_deref(), shape, c.stride, pad, c.groups)
}

/// SiLU as x * sigmoid(x) (opset 17 has no Silu).
fn onnx_silu(g: &mut GraphBuilder, x: &str) -> String {
    let s = g.op("Sigmoid", &[x], vec![]);
    g.mul(x, &s)
}

#[derive(Module, Debug)]
pub struct ExpertHead {
    image: Linear,
    past1: Linear,
    past2: Linear,
    logits: Linear,
    controls: Linear,
}

impl ExpertHead {
    fn new(device: &Device) -> Self {
        Self {
            image: LinearConfig::new(SHARED, HEAD).init(device),
            past1: LinearConfig::new(FEATURE_LEN, HEAD).init(device),
            past2: LinearConfig::new(HEAD, HEAD).init(device),
            logits: LinearConfig::new(HEAD, K).init(device),
            controls: LinearConfig::new(HEAD, K * CONTROLS).init(device),
        }
    }

    fn forward(&self, shared: Tensor<2>, features: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let past = self.past2.forward(relu(self.past1.forward(features)));
        let h = relu(self.image.forward(shared) + past);
        (self.logits.forward(h.clone()), self.controls.forward(h))
    }
}

/// Constants of the graph: per-type anchors and masks, the spline basis.
#[derive(Clone, Debug)]
pub struct Constants {
    /// [3, K * 80 * 2] anchors, types in head order.
    pub anchors: Vec<f32>,
    /// [3, K]: 0 for real anchors, `io::MASKED` for padded ones.
    pub mask: Vec<f32>,
    /// [FEATURE_LEN, 80 * 2]: the anchor base as a linear map of the
    /// features (`AnchorBase::matrix`); `None` for the origin, whose graph
    /// has no such node (the graph of every model exported before the base).
    pub base: Option<Vec<f32>>,
}

impl Constants {
    pub fn new(set: &AnchorSet) -> Self {
        let mut anchors = Vec::with_capacity(3 * K * FUTURE_STEPS * 2);
        let mut mask = Vec::with_capacity(3 * K);
        for t in AgentType::PREDICTED {
            let head = set.get(t).expect("predicted types have heads");
            anchors.extend(head.to_flat());
            mask.extend(head.slot_mask().map(|real| if real { 0.0 } else { io::MASKED }));
        }
        let base = (set.base != AnchorBase::Origin).then(|| set.base.matrix());
        Self { anchors, mask, base }
    }

    /// The spline basis transposed: [8, 80], so that controls @ basis_t
    /// decodes [.., 8] into [.., 80].
    pub fn basis_t() -> Vec<f32> {
        let mut b = vec![0f32; NUM_CONTROL_POINTS * FUTURE_STEPS];
        for (i, row) in BASIS.iter().enumerate() {
            for (k, w) in row.iter().enumerate() {
                b[k * FUTURE_STEPS + i] = *w;
            }
        }
        b
    }
}

/// What the network gives for a batch.
pub struct AirOutput {
    /// [N, K], padded anchors masked.
    pub logits: Tensor<2>,
    /// [N, K, 80, 2], agent frame.
    pub trajectories: Tensor<4>,
    /// [N, SHARED]: the shared features (AIR²'s joint head builds on them).
    pub shared: Tensor<2>,
    /// [N, C]: the pooled image embedding.
    pub pooled: Tensor<2>,
}

#[derive(Module, Debug)]
pub struct AirNet {
    backbone: Backbone,
    shared: Linear,
    heads: Vec<ExpertHead>,
}

/// Sum over types of `onehot[:, t] * outs[t]`: the head selection, written
/// the same way in burn and in ONNX.
pub fn select<const D: usize>(onehot: &Tensor<2>, outs: Vec<Tensor<D>>) -> Tensor<D> {
    let n = onehot.dims()[0];
    let mut acc: Option<Tensor<D>> = None;
    for (t, o) in outs.into_iter().enumerate() {
        let mut shape = [1usize; D];
        shape[0] = n;
        let w: Tensor<D> = onehot.clone().narrow(1, t, 1).reshape(shape);
        let term = o * w;
        acc = Some(match acc {
            None => term,
            Some(a) => a + term,
        });
    }
    acc.expect("three heads")
}

impl AirNet {
    /// Channels of the pooled image embedding.
    pub fn pooled_channels(&self) -> usize {
        self.backbone.out_channels()
    }

    pub fn new(kind: BackboneKind, device: &Device) -> Self {
        let backbone = Backbone::new(kind, device);
        let shared = LinearConfig::new(backbone.out_channels(), SHARED).init(device);
        Self { backbone, shared, heads: (0..3).map(|_| ExpertHead::new(device)).collect() }
    }

    /// image [N, 3, H, W], features [N, F], agent_type one-hot [N, 3].
    pub fn forward(&self, image: Tensor<4>, features: Tensor<2>, agent_type: Tensor<2>, c: &Constants) -> AirOutput {
        let device = image.device();
        let n = image.dims()[0];
        let pooled = self.backbone.forward(image);
        let shared = relu(self.shared.forward(pooled.clone()));
        let (mut logits, mut controls) = (Vec::new(), Vec::new());
        for h in &self.heads {
            let (l, r) = h.forward(shared.clone(), features.clone());
            logits.push(l);
            controls.push(r);
        }
        let logits = select(&agent_type, logits);
        let controls = select(&agent_type, controls);
        let mask = Tensor::<2>::from_data(TensorData::new(c.mask.clone(), [3, K]), &device);
        let logits = logits + agent_type.clone().matmul(mask);
        let anchors = Tensor::<2>::from_data(TensorData::new(c.anchors.clone(), [3, K * FUTURE_STEPS * 2]), &device);
        let anchors: Tensor<4> = agent_type.matmul(anchors).reshape([n, K, FUTURE_STEPS, 2]);
        let basis =
            Tensor::<2>::from_data(TensorData::new(Constants::basis_t(), [NUM_CONTROL_POINTS, FUTURE_STEPS]), &device);
        let residual: Tensor<4> =
            controls.reshape([n * K * 2, NUM_CONTROL_POINTS]).matmul(basis).reshape([n, K, 2, FUTURE_STEPS]);
        let mut trajectories = anchors + residual.swap_dims(2, 3);
        if let Some(base) = &c.base {
            let base = Tensor::<2>::from_data(TensorData::new(base.clone(), [FEATURE_LEN, FUTURE_STEPS * 2]), &device);
            let offsets: Tensor<4> = features.matmul(base).reshape([n, 1, FUTURE_STEPS, 2]).repeat_dim(1, K);
            trajectories = trajectories + offsets;
        }
        AirOutput { logits, trajectories, shared, pooled }
    }

    /// The ONNX graph of this network (inference mode), inputs and outputs
    /// named as `air2_core::contract::io` says.
    pub fn to_onnx(&self, c: &Constants, height: usize, width: usize, metadata: &[(&str, String)]) -> Vec<u8> {
        let mut g = GraphBuilder::new("air");
        let batch = Dim::Named("batch");
        let image =
            g.input(io::IMAGE, &[batch.clone(), Dim::Fixed(3), Dim::Fixed(height as i64), Dim::Fixed(width as i64)]);
        let features = g.input(io::FEATURES, &[batch.clone(), Dim::Fixed(FEATURE_LEN as i64)]);
        let agent_type = g.input(io::AGENT_TYPE, &[batch.clone(), Dim::Fixed(3)]);
        let out = self.onnx_body(&mut g, &image, &features, &agent_type, c);
        g.output(io::LOGITS, &out.logits, &[batch.clone(), Dim::Fixed(K as i64)]);
        g.output(
            io::TRAJECTORIES,
            &out.trajectories,
            &[batch, Dim::Fixed(K as i64), Dim::Fixed(FUTURE_STEPS as i64), Dim::Fixed(2)],
        );
        g.finish("air2-train", metadata)
    }

    /// Adds the network to `g`; returns the names of its outputs.
    pub fn onnx_body(
        &self,
        g: &mut GraphBuilder,
        image: &str,
        features: &str,
        agent_type: &str,
        c: &Constants,
    ) -> OnnxOutputs {
        let pooled = self.backbone.onnx(g, image);
        let shared = linear(g, &self.shared, &pooled);
        let shared = g.relu(&shared);
        let (mut logits, mut controls) = (Vec::new(), Vec::new());
        for h in &self.heads {
            let past = linear(g, &h.past1, features);
            let past = g.relu(&past);
            let past = linear(g, &h.past2, &past);
            let img = linear(g, &h.image, &shared);
            let hidden = g.add(&img, &past);
            let hidden = g.relu(&hidden);
            logits.push(linear(g, &h.logits, &hidden));
            controls.push(linear(g, &h.controls, &hidden));
        }
        let logits = onnx_select(g, agent_type, &logits);
        let controls = onnx_select(g, agent_type, &controls);
        let mask = g.constant("anchor_mask", &[3, K as i64], &c.mask);
        let mask = g.op("MatMul", &[agent_type, &mask], vec![]);
        let logits = g.add(&logits, &mask);
        let anchors = g.constant("anchors", &[3, (K * FUTURE_STEPS * 2) as i64], &c.anchors);
        let anchors = g.op("MatMul", &[agent_type, &anchors], vec![]);
        let anchors = g.reshape(&anchors, &[-1, K as i64, FUTURE_STEPS as i64, 2]);
        let basis =
            g.constant("spline_basis_t", &[NUM_CONTROL_POINTS as i64, FUTURE_STEPS as i64], &Constants::basis_t());
        let per_axis = g.reshape(&controls, &[-1, K as i64, 2, NUM_CONTROL_POINTS as i64]);
        let residual = g.op("MatMul", &[&per_axis, &basis], vec![]);
        let residual = g.op("Transpose", &[&residual], vec![air2_onnx::attr_ints("perm", &[0, 1, 3, 2])]);
        let mut trajectories = g.add(&anchors, &residual);
        if let Some(base) = &c.base {
            let base = g.constant("anchor_base", &[FEATURE_LEN as i64, (FUTURE_STEPS * 2) as i64], base);
            let offsets = g.op("MatMul", &[features, &base], vec![]);
            // [N, 1, 80, 2]: Add broadcasts it over the K modes.
            let offsets = g.reshape(&offsets, &[-1, 1, FUTURE_STEPS as i64, 2]);
            trajectories = g.add(&trajectories, &offsets);
        }
        OnnxOutputs { logits, trajectories, shared, pooled }
    }
}

/// Value names of the network's outputs inside a graph.
pub struct OnnxOutputs {
    pub logits: String,
    pub trajectories: String,
    pub shared: String,
    pub pooled: String,
}

pub fn tensor_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().expect("float tensor")
}

/// A burn `Linear` as an ONNX Gemm (burn stores weights [in, out]).
pub fn linear(g: &mut GraphBuilder, l: &Linear, x: &str) -> String {
    let w = l.weight.val();
    let [d_in, d_out] = w.dims();
    let wv = tensor_vec(w);
    let bv = l.bias.as_ref().map(|b| tensor_vec(b.val()));
    g.linear(x, &wv, bv.as_deref(), d_in, d_out)
}

/// `select` in ONNX: sum over t of (onehot @ e_t) * outs[t].
pub fn onnx_select(g: &mut GraphBuilder, onehot: &str, outs: &[String]) -> String {
    let mut acc: Option<String> = None;
    for (t, o) in outs.iter().enumerate() {
        let mut e = vec![0f32; outs.len()];
        e[t] = 1.0;
        let e = g.constant("type_select", &[outs.len() as i64, 1], &e);
        let w = g.op("MatMul", &[onehot, &e], vec![]);
        let term = g.mul(o, &w);
        acc = Some(match acc {
            None => term,
            Some(a) => g.add(&a, &term),
        });
    }
    acc.expect("at least one head")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testkit::anchor_set;
    use burn::optim::{AdamWConfig, GradientsParams};
    use burn::tensor::Distribution;
    use ort::value::Tensor as OrtTensor;

    fn max_diff(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
    }

    #[test]
    fn burn_and_onnx_runtime_agree_small() {
        parity(BackboneKind::Small, AnchorBase::Origin);
    }

    #[test]
    fn burn_and_onnx_runtime_agree_efficient() {
        parity(BackboneKind::Efficient, AnchorBase::Origin);
    }

    #[test]
    fn burn_and_onnx_runtime_agree_with_a_constant_velocity_base() {
        parity(BackboneKind::Small, AnchorBase::LastVelocity);
    }

    /// burn's forward pass and ONNX Runtime's on the exported graph agree,
    /// for a model trained a few steps, on random inputs and a real raster.
    fn parity(kind: BackboneKind, base: AnchorBase) {
        let (h, w) = (224, 448);
        let anchors = AnchorSet { base, ..anchor_set() };
        let consts = Constants::new(&anchors);
        let ad = Device::flex().autodiff();
        let mut model = crate::train::init_model(&ad, 3, kind);
        let mut optim = AdamWConfig::new().init();
        for _ in 0..2 {
            let image = Tensor::<4>::random([2, 3, h, w], Distribution::Uniform(0.0, 1.0), &ad);
            let features = Tensor::<2>::random([2, FEATURE_LEN], Distribution::Normal(0.0, 1.0), &ad);
            let onehot = Tensor::<2>::from_data(TensorData::new(vec![1.0f32, 0.0, 0.0, 0.0, 0.0, 1.0], [2, 3]), &ad);
            let out = model.forward(image, features, onehot, &consts);
            let loss = out.logits.slice([0..2, 0..8]).exp().mean() + out.trajectories.square().mean();
            let grads = GradientsParams::from_grads(loss.backward(), &model);
            model = optim.step(1e-3, model, grads);
        }
        let model = model.valid();
        let onnx = model.to_onnx(&consts, h, w, &[]);
        let mut session = air2::runtime::session_from_memory(&onnx, &air2::runtime::SessionOptions::default()).unwrap();
        let device = Device::flex();

        // A real raster of the shipped fixture plus a random image.
        let scenario = &air2_core::tfrecord::read_scenarios(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../tests/fixtures/intersections.tfrecord"
        ))
        .unwrap()[0];
        let scene = air2_core::scene::Scene::from_womd(scenario, &air2_core::scene::Limits::default(), "s").unwrap();
        let agent = scene.agent_index(scene.objects_of_interest[0]).unwrap();
        let raster = air2_core::raster::Rasterizer::new(air2_core::raster::RasterConfig::default()).unwrap();
        let mut image = raster.render(&scene, agent, None).unwrap().to_chw();
        image.extend((0..3 * h * w).map(|i| ((i * 7919) % 1000) as f32 / 1000.0));
        let mut features = air2_core::features::agent_features(&scene, agent).unwrap().as_slice().to_vec();
        features.extend((0..FEATURE_LEN).map(|i| (i as f32 * 0.37).sin() * 3.0));
        let onehot = vec![0.0f32, 1.0, 0.0, 0.0, 0.0, 1.0];

        let out = model.forward(
            Tensor::from_data(TensorData::new(image.clone(), [2, 3, h, w]), &device),
            Tensor::from_data(TensorData::new(features.clone(), [2, FEATURE_LEN]), &device),
            Tensor::from_data(TensorData::new(onehot.clone(), [2, 3]), &device),
            &consts,
        );
        let burn_logits = tensor_vec(out.logits);
        let burn_traj = tensor_vec(out.trajectories);

        let outputs = session
            .run(ort::inputs![
                io::IMAGE => OrtTensor::from_array(([2usize, 3, h, w], image)).unwrap(),
                io::FEATURES => OrtTensor::from_array(([2usize, FEATURE_LEN], features)).unwrap(),
                io::AGENT_TYPE => OrtTensor::from_array(([2usize, 3], onehot)).unwrap(),
            ])
            .unwrap();
        let (_, ort_logits) = outputs[io::LOGITS].try_extract_tensor::<f32>().unwrap();
        let (shape, ort_traj) = outputs[io::TRAJECTORIES].try_extract_tensor::<f32>().unwrap();
        assert_eq!(&shape[..], &[2, K as i64, FUTURE_STEPS as i64, 2]);
        // Real anchors: pedestrian (8) for row 0, cyclist (30) for row 1.
        let real = |row: usize, n: usize| (row * K..row * K + n).collect::<Vec<_>>();
        for (row, n) in [(0, 8), (1, 30)] {
            let b: Vec<f32> = real(row, n).iter().map(|&i| burn_logits[i]).collect();
            let o: Vec<f32> = real(row, n).iter().map(|&i| ort_logits[i]).collect();
            assert!(max_diff(&b, &o) < 1e-4, "logits differ by {}", max_diff(&b, &o));
            for i in row * K + n..(row + 1) * K {
                assert!(burn_logits[i] < -1e8 && ort_logits[i] < -1e8, "padded anchors are masked");
            }
        }
        let d = max_diff(&burn_traj, ort_traj);
        assert!(d < 1e-4, "trajectories differ by {d}");
        // The trajectories are anchors plus a residual, not just anchors.
        assert!(burn_traj.iter().any(|v| v.abs() > 0.01));
    }

    #[test]
    fn zero_controls_give_the_anchors_and_masks_follow_the_type() {
        let anchors = anchor_set();
        let c = Constants::new(&anchors);
        assert_eq!(c.anchors.len(), 3 * K * FUTURE_STEPS * 2);
        assert_eq!(c.mask[..32].iter().filter(|&&m| m == 0.0).count(), 32);
        assert_eq!(c.mask[32..64].iter().filter(|&&m| m == 0.0).count(), 8);
        assert_eq!(c.mask[64..].iter().filter(|&&m| m == 0.0).count(), 30);
        // basis_t is BASIS transposed.
        let bt = Constants::basis_t();
        assert_eq!(bt[3 * FUTURE_STEPS + 17], BASIS[17][3]);
        assert!(c.base.is_none(), "an origin base adds no node");
    }

    /// With zero controls each mode is its anchor plus the base's offsets,
    /// the same offsets the library computes for the trainer's targets.
    #[test]
    fn a_velocity_base_shifts_every_mode_by_the_library_offsets() {
        let anchors = AnchorSet { base: AnchorBase::LastVelocity, ..anchor_set() };
        let c = Constants::new(&anchors);
        let device = Device::flex();
        let model = crate::train::init_model(&device, 3, BackboneKind::Small);
        let features: Vec<f32> = (0..2 * FEATURE_LEN).map(|i| (i as f32 * 0.37).sin() * 3.0).collect();
        let onehot = vec![1.0f32, 0.0, 0.0, 0.0, 0.0, 1.0];
        let run = |c: &Constants| {
            tensor_vec(
                model
                    .forward(
                        Tensor::zeros([2, 3, 224, 448], &device),
                        Tensor::from_data(TensorData::new(features.clone(), [2, FEATURE_LEN]), &device),
                        Tensor::from_data(TensorData::new(onehot.clone(), [2, 3]), &device),
                        c,
                    )
                    .trajectories,
            )
        };
        let with = run(&c);
        let without = run(&Constants::new(&anchor_set()));
        for row in 0..2 {
            let o = AnchorBase::LastVelocity.offsets(&features[row * FEATURE_LEN..(row + 1) * FEATURE_LEN]);
            assert!(o[79][0].abs() > 1.0, "the test features move the agent");
            for k in [0, 7, K - 1] {
                for i in [0, 40, 79] {
                    for (a, offset) in o[i].iter().enumerate() {
                        let at = ((row * K + k) * FUTURE_STEPS + i) * 2 + a;
                        assert!((with[at] - without[at] - offset).abs() < 1e-3, "row {row} mode {k} step {i}");
                    }
                }
            }
        }
    }
}

//! Data parallel gradients: one step's global batch split over D devices.
//!
//! Device d of D takes units d, d+D, d+2D, ... of the batch the sampler drew
//! (the sampler does not know D), runs forward and backward on a replica of
//! the model forked onto it, and scales its loss by its share of the batch
//! (n_d / B). The gradients are summed on the main device (the first), so
//! their sum is the gradient of the global batch's mean loss, and one
//! optimizer step follows there. A D-device run therefore equals the
//! 1-device run on the same global batch up to the order of float sums, and
//! checkpoints and `--resume` do not depend on D.
//!
//! Summing on the main device works on every backend; burn 0.22's on-device
//! all-reduce exists for CUDA (NCCL) only. At this model size (about 10 MB
//! of gradients) the copies cost little against a step.

use burn::module::Module;
use burn::optim::{GradientsAccumulator, GradientsParams};
use burn::tensor::{Device, Tensor};

/// The devices of a run: each opened without autodiff (`inner`, where
/// gradients live) and with it (where replicas train).
#[derive(Clone)]
pub struct Devices {
    pub inner: Vec<Device>,
    pub autodiff: Vec<Device>,
}

impl Devices {
    pub fn new(inner: Vec<Device>) -> Self {
        let autodiff = inner.iter().map(|d| d.clone().autodiff()).collect();
        Self { inner, autodiff }
    }

    /// The main device (with autodiff): the model and the optimizer live here.
    pub fn main(&self) -> &Device {
        &self.autodiff[0]
    }

    pub fn len(&self) -> usize {
        self.inner.len()
    }
}

/// The gradients of the batch-mean loss over `units`, and the batch means of
/// the values `losses` returns (its first is the loss to differentiate).
/// `losses(replica, units, device)` computes batch means over its `units`.
pub fn gradients<M, U, F>(model: &M, devices: &Devices, units: &[U], losses: F) -> (GradientsParams, Vec<f32>)
where
    M: Module + Sync,
    U: Sync,
    F: Fn(&M, &[&U], &Device) -> Vec<Tensor<1>> + Sync,
{
    let d_count = devices.len();
    let total = units.len() as f32;
    let share = |d: usize| -> Vec<&U> { units.iter().skip(d).step_by(d_count).collect() };
    let run = |d: usize| -> Option<(GradientsParams, Vec<f32>)> {
        let mine = share(d);
        if mine.is_empty() {
            return None;
        }
        let device = &devices.autodiff[d];
        let replica = if d == 0 { model.clone() } else { model.clone().fork(device) };
        let scale = mine.len() as f32 / total;
        let values = losses(&replica, &mine, device);
        let logged = values.iter().map(|v| v.clone().into_scalar::<f32>() * scale).collect();
        let loss = values.into_iter().next().expect("a loss");
        // With one device the scale is 1 and the loss is left as it is.
        let loss = if d_count == 1 { loss } else { loss * scale };
        let grads = GradientsParams::from_grads(loss.backward(), &replica);
        let grads = if d == 0 { grads } else { grads.to_device(&devices.inner[0], &replica) };
        Some((grads, logged))
    };
    let parts: Vec<(GradientsParams, Vec<f32>)> = if d_count == 1 {
        run(0).into_iter().collect()
    } else {
        // One thread per device, so that devices compute at the same time.
        std::thread::scope(|scope| {
            let handles: Vec<_> = (0..d_count).map(|d| scope.spawn(move || run(d))).collect();
            handles.into_iter().filter_map(|h| h.join().expect("a replica's thread panicked")).collect()
        })
    };
    let mut parts = parts.into_iter();
    let (first, mut logged) = parts.next().expect("a non-empty batch");
    if d_count == 1 {
        return (first, logged);
    }
    let mut acc = GradientsAccumulator::<M>::new();
    acc.accumulate(model, first);
    for (grads, values) in parts {
        acc.accumulate(model, grads);
        for (l, v) in logged.iter_mut().zip(values) {
            *l += v;
        }
    }
    (acc.grads(), logged)
}

#[cfg(test)]
mod tests {
    use burn::module::{ModuleVisitor, Param};

    use super::*;
    use crate::data::Unit;
    use crate::model::{AirNet, BackboneKind, Constants};
    use crate::testkit::{anchor_set, fixture_units};
    use crate::train::{air_loss, batch, init_model};

    /// Every parameter's gradient, in the module's order.
    struct Collect<'a>(&'a GradientsParams, Vec<Vec<f32>>);
    impl ModuleVisitor for Collect<'_> {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            let g = self.0.get::<D>(p.id).expect("a gradient for every parameter");
            self.1.push(crate::model::tensor_vec(g));
        }
    }

    /// The data parallel step's promise: two devices, each with its share of
    /// the global batch, give the gradient and the loss of one device with
    /// all of it, up to float summation order. (Two replicas on the one
    /// CPU device: the split, scaling and summing are what is tested; the
    /// Vulkan tests check the devices compute alike.)
    #[test]
    fn two_devices_give_the_one_device_gradient_and_loss() {
        let anchors = anchor_set();
        let consts = Constants::new(&anchors);
        let raster = air2_core::raster::RasterConfig::default();
        // 3 units: the shares are unequal (2 and 1).
        let units = fixture_units(crate::data::UnitKind::Agent, 3);
        let one = Devices::new(vec![Device::flex()]);
        let two = Devices::new(vec![Device::flex(), Device::flex()]);
        let model = init_model(one.main(), 7, BackboneKind::Small);
        let losses = |m: &AirNet, u: &[&Unit], d: &Device| {
            let b = batch(u, &raster, d);
            let out = m.forward(b.image.clone(), b.features.clone(), b.agent_type.clone(), &consts);
            let (l, c, r) = air_loss(&out, &b, 60.0);
            vec![l, c, r]
        };
        let (g1, v1) = gradients(&model, &one, &units, losses);
        let (g2, v2) = gradients(&model, &two, &units, losses);
        for (a, b) in v1.iter().zip(&v2) {
            assert!((a - b).abs() <= 1e-5 * a.abs().max(1.0), "losses {v1:?} vs {v2:?}");
        }
        let (mut c1, mut c2) = (Collect(&g1, vec![]), Collect(&g2, vec![]));
        model.visit(&mut c1);
        model.visit(&mut c2);
        assert_eq!(c1.1.len(), c2.1.len());
        let mut worst = 0f32;
        for (a, b) in c1.1.iter().zip(&c2.1) {
            let scale = a.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
            let diff = a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs()));
            worst = worst.max(diff / scale);
        }
        // Relative to each parameter's largest gradient: summation order
        // moves the last bits (about 1e-7); a wrong share or scale moves
        // everything by tens of percent.
        assert!(worst < 1e-4, "largest relative gradient difference {worst}");
    }
}

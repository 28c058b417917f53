//! The GPU code path checked on machines without a GPU: Mesa's lavapipe is a
//! Vulkan device that runs on the CPU (Debian's `mesa-vulkan-drivers`,
//! which `.ci/run` installs), so burn's Vulkan backend runs here the
//! kernels it runs on a GPU. Built with the `vulkan` feature only. Without
//! a Vulkan device the tests skip with a message, except under `CI`, where
//! they fail.

use burn::module::Module;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::Device;

use crate::data::{Unit, UnitKind};
use crate::device::DeviceSpec;
use crate::model::{AirNet, BackboneKind, Constants, tensor_vec};
use crate::testkit::{anchor_set, fixture_units};
use crate::train::{air_loss, batch, init_model, verify_export};

/// lavapipe (or the device `AIR2_TEST_VULKAN_DEVICE` names, e.g. `vulkan:0`
/// to run these checks on a real GPU), or `None` (skip) where there is no
/// such device outside CI.
fn lavapipe() -> Option<Device> {
    let spec = std::env::var("AIR2_TEST_VULKAN_DEVICE").unwrap_or_else(|_| "vulkan:cpu".into());
    match DeviceSpec::parse(&spec).unwrap().open() {
        Ok(d) => Some(d),
        Err(e) if air2_core::fixture::under_ci() => {
            panic!("CI is set but there is no Vulkan CPU device ({e}): install mesa-vulkan-drivers")
        }
        Err(e) => {
            eprintln!("SKIP: no Vulkan CPU device ({e}); `apt-get install mesa-vulkan-drivers` provides lavapipe");
            None
        }
    }
}

fn forward(model: &AirNet, units: &[&Unit], consts: &Constants, device: &Device) -> (Vec<f32>, Vec<f32>) {
    let b = batch(units, &air2_core::raster::RasterConfig::default(), device);
    let out = model.forward(b.image, b.features, b.agent_type, consts);
    (tensor_vec(out.logits), tensor_vec(out.trajectories))
}

/// Largest |a - b| over the entries that are not masked anchors.
fn worst(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).filter(|(x, _)| x.abs() < 1e8).fold(0f32, |m, (x, y)| m.max((x - y).abs()))
}

/// The same weights compute the same outputs on Vulkan as on the CPU, on
/// real rasters. Tolerance: both are f32, and the backends differ only in
/// the order of the sums in convolutions and matrix products (up to a few
/// thousand terms each) and in fused multiply-adds, about 1e-6 relative
/// per layer; outputs are trajectories of up to ~100 m, so 1e-3 m leaves
/// room while a wrong kernel (a transposed weight, a missed bias) is off by
/// metres.
#[test]
fn vulkan_forward_matches_flex_on_the_same_weights() {
    let Some(vk) = lavapipe() else { return };
    let anchors = anchor_set();
    let consts = Constants::new(&anchors);
    let units = fixture_units(UnitKind::Agent, 3);
    let refs: Vec<&Unit> = units.iter().collect();
    for backbone in [BackboneKind::Small, BackboneKind::Efficient] {
        let model = init_model(&Device::flex(), 11, backbone);
        let (l_cpu, t_cpu) = forward(&model, &refs, &consts, &Device::flex());
        let (l_vk, t_vk) = forward(&model.clone().to_device(&vk), &refs, &consts, &vk);
        let (dl, dt) = (worst(&l_cpu, &l_vk), worst(&t_cpu, &t_vk));
        eprintln!("{backbone:?}: logits differ by {dl:e}, trajectories by {dt:e}");
        assert!(dl < 1e-3 && dt < 1e-3, "{backbone:?}: logits {dl}, trajectories {dt}");
        assert!(t_cpu.iter().any(|v| v.abs() > 0.1), "outputs that are all ~0 would prove nothing");
    }
}

/// A few AIR steps on Vulkan lower the loss, and the exported model computes
/// in ONNX Runtime (CPU) what burn computes on the Vulkan device, to 1e-4,
/// the bar every export meets.
#[test]
fn training_on_vulkan_lowers_the_loss_and_exports_what_onnx_runtime_computes() {
    let Some(vk) = lavapipe() else { return };
    let anchors = anchor_set();
    let consts = Constants::new(&anchors);
    let raster = air2_core::raster::RasterConfig::default();
    let units = fixture_units(UnitKind::Agent, 4);
    let refs: Vec<&Unit> = units.iter().collect();
    let ad = vk.clone().autodiff();
    let mut model = init_model(&ad, 5, BackboneKind::Small);
    let mut optim = AdamWConfig::new().init();
    let mut losses = Vec::new();
    for _ in 0..6 {
        let b = batch(&refs, &raster, &ad);
        let out = model.forward(b.image.clone(), b.features.clone(), b.agent_type.clone(), &consts);
        let (loss, _, _) = air_loss(&out, &b, 60.0);
        losses.push(loss.clone().into_scalar::<f32>());
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        model = optim.step(1e-3, model, grads);
    }
    eprintln!("losses on Vulkan: {losses:?}");
    assert!(losses.iter().all(|l| l.is_finite()), "{losses:?}");
    assert!(losses[5] < 0.9 * losses[0], "six steps on one batch should fit it: {losses:?}");
    let valid = model.valid();
    let onnx = valid.to_onnx(&consts, raster.height as usize, raster.width as usize, &[]);
    let diff = verify_export(&valid, &anchors, &onnx, &units, &raster, &vk).unwrap();
    eprintln!("ONNX Runtime vs burn on Vulkan: {diff:e}");
    assert!(diff <= 1e-4, "export differs from burn on Vulkan by {diff}");
}

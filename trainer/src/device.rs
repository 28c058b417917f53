//! Which burn devices a training run computes on: the `device` key of
//! `air.toml` and `joint.toml` (and `--device`), parsed and opened here.
//!
//! The network, losses and loops are written once against burn's
//! `Device`; this module is the only place that names a backend. `flex`
//! (burn's CPU backend) is always built; `vulkan` needs the trainer's
//! `vulkan` cargo feature (off by default, so a CPU build carries no GPU
//! stack). Several devices, comma-separated, train data parallel
//! (`crate::parallel`).

use std::collections::HashMap;
use std::sync::{Mutex, OnceLock};

use burn::tensor::Device;

/// The default `device`: the CPU backend, which every build has.
pub const DEFAULT: &str = "flex";

/// One device of a run, as written in the config.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub enum DeviceSpec {
    /// burn's pure-Rust CPU backend.
    Flex,
    /// A Vulkan adapter through burn's wgpu backend (SPIR-V kernels).
    Vulkan(VulkanAdapter),
}

/// Which Vulkan adapter: wgpu counts each adapter type from zero on its own.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub enum VulkanAdapter {
    /// `vulkan`: the best adapter wgpu finds (a discrete GPU first).
    Best,
    /// `vulkan:N`: the N-th discrete GPU.
    Discrete(usize),
    /// `vulkan:integrated:N`.
    Integrated(usize),
    /// `vulkan:virtual:N` (e.g. a vGPU in a VM).
    Virtual(usize),
    /// `vulkan:cpu`: a software device such as Mesa's lavapipe, which the
    /// tests use to run the GPU code path on machines without a GPU.
    Cpu,
}

#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    #[error(
        "device `{0}`: expected `flex`, `vulkan`, `vulkan:N`, `vulkan:integrated:N`, `vulkan:virtual:N` or `vulkan:cpu`"
    )]
    Unknown(String),
    #[error("device: empty list (expected e.g. `flex` or `vulkan:0,vulkan:1`)")]
    Empty,
    #[cfg_attr(feature = "vulkan", allow(dead_code))]
    #[error(
        "device `{0}`: this air2-train was built without Vulkan; rebuild with `cargo build --release -p air2-train --features vulkan`"
    )]
    NotBuilt(String),
    #[error("device `{spec}`: {message}")]
    #[cfg_attr(not(feature = "vulkan"), allow(dead_code))]
    Unavailable { spec: String, message: String },
    #[error(
        "device `{0}`: CUDA is not built: burn 0.22's CUDA backend downloads LLVM while it builds (see deploy/TRAINING.md)"
    )]
    Cuda(String),
}

impl DeviceSpec {
    pub fn parse(s: &str) -> Result<Self, DeviceError> {
        let unknown = || DeviceError::Unknown(s.to_string());
        let index = |v: &str| v.parse::<usize>().map_err(|_| unknown());
        let parts: Vec<&str> = s.trim().split(':').collect();
        Ok(match parts.as_slice() {
            ["flex"] => Self::Flex,
            ["vulkan"] => Self::Vulkan(VulkanAdapter::Best),
            ["vulkan", "cpu"] => Self::Vulkan(VulkanAdapter::Cpu),
            ["vulkan", "integrated", n] => Self::Vulkan(VulkanAdapter::Integrated(index(n)?)),
            ["vulkan", "virtual", n] => Self::Vulkan(VulkanAdapter::Virtual(index(n)?)),
            ["vulkan", n] => Self::Vulkan(VulkanAdapter::Discrete(index(n)?)),
            ["cuda", ..] => return Err(DeviceError::Cuda(s.to_string())),
            _ => return Err(unknown()),
        })
    }

    /// The spec as the config writes it.
    pub fn name(&self) -> String {
        match self {
            Self::Flex => "flex".into(),
            Self::Vulkan(VulkanAdapter::Best) => "vulkan".into(),
            Self::Vulkan(VulkanAdapter::Discrete(n)) => format!("vulkan:{n}"),
            Self::Vulkan(VulkanAdapter::Integrated(n)) => format!("vulkan:integrated:{n}"),
            Self::Vulkan(VulkanAdapter::Virtual(n)) => format!("vulkan:virtual:{n}"),
            Self::Vulkan(VulkanAdapter::Cpu) => "vulkan:cpu".into(),
        }
    }

    /// The device (without autodiff), opened once per process: wgpu's
    /// runtime refuses a second initialisation of the same adapter, and a
    /// run may name one device several times (replicas on one GPU).
    pub fn open(&self) -> Result<Device, DeviceError> {
        static OPEN: OnceLock<Mutex<HashMap<DeviceSpec, Device>>> = OnceLock::new();
        let mut open = OPEN.get_or_init(Default::default).lock().unwrap_or_else(|p| p.into_inner());
        if let Some(d) = open.get(self) {
            return Ok(d.clone());
        }
        let device = match self {
            Self::Flex => Device::flex(),
            Self::Vulkan(adapter) => open_vulkan(self, adapter)?,
        };
        open.insert(self.clone(), device.clone());
        Ok(device)
    }
}

#[cfg(feature = "vulkan")]
fn open_vulkan(spec: &DeviceSpec, adapter: &VulkanAdapter) -> Result<Device, DeviceError> {
    use burn::tensor::DeviceKind;
    use burn::tensor::wgpu::WgpuBackend;
    let kind = match adapter {
        VulkanAdapter::Best => DeviceKind::DefaultDevice,
        VulkanAdapter::Discrete(n) => DeviceKind::DiscreteGpu(*n),
        VulkanAdapter::Integrated(n) => DeviceKind::IntegratedGpu(*n),
        VulkanAdapter::Virtual(n) => DeviceKind::VirtualGpu(*n),
        VulkanAdapter::Cpu => DeviceKind::Cpu,
    };
    // The fallible initialisation: a missing loader, driver or adapter is an
    // error naming the device, not a panic at the first tensor.
    Device::wgpu_options()
        .device_kind(kind)
        .graphics_api(WgpuBackend::Vulkan)
        .init()
        .map_err(|e| DeviceError::Unavailable { spec: spec.name(), message: e.to_string() })
}

#[cfg(not(feature = "vulkan"))]
fn open_vulkan(spec: &DeviceSpec, _: &VulkanAdapter) -> Result<Device, DeviceError> {
    Err(DeviceError::NotBuilt(spec.name()))
}

/// The devices of a `device` value: one spec, or several separated by commas.
pub fn parse_list(s: &str) -> Result<Vec<DeviceSpec>, DeviceError> {
    let specs: Vec<DeviceSpec> =
        s.split(',').filter(|p| !p.trim().is_empty()).map(DeviceSpec::parse).collect::<Result<_, _>>()?;
    if specs.is_empty() {
        return Err(DeviceError::Empty);
    }
    Ok(specs)
}

/// Opens every device of a `device` value, in order (the first is the main
/// device: the optimizer steps there).
pub fn open_list(s: &str) -> Result<Vec<Device>, DeviceError> {
    parse_list(s)?.iter().map(DeviceSpec::open).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn specs_parse_and_print_back() {
        for s in ["flex", "vulkan", "vulkan:0", "vulkan:3", "vulkan:integrated:1", "vulkan:virtual:0", "vulkan:cpu"] {
            assert_eq!(DeviceSpec::parse(s).unwrap().name(), s);
        }
        assert_eq!(parse_list("vulkan:0, vulkan:1").unwrap().len(), 2);
        for bad in ["", "gpu", "vulkan:x", "vulkan:-1", "flex:0", "vulkan:integrated"] {
            assert!(matches!(parse_list(bad), Err(DeviceError::Unknown(_) | DeviceError::Empty)), "{bad}");
        }
        assert!(matches!(DeviceSpec::parse("cuda:0"), Err(DeviceError::Cuda(_))));
    }

    #[cfg(not(feature = "vulkan"))]
    #[test]
    fn vulkan_without_the_feature_says_how_to_build_it() {
        let e = DeviceSpec::parse("vulkan:0").unwrap().open().unwrap_err().to_string();
        assert!(e.contains("--features vulkan"), "{e}");
    }
}

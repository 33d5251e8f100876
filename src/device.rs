//! Choosing where the networks and the FLAME layer run: `cpu` (burn's flex backend, every
//! target) or `wgpu` (WebGPU/Vulkan/Metal through burn-wgpu, with the `wgpu` feature).

use burn::tensor::Device;

use crate::error::{Result, SmirkError};

/// Parse `cpu` or `wgpu`.
pub fn parse_device(name: &str) -> Result<Device> {
    match name {
        "cpu" => Ok(Device::flex()),
        #[cfg(feature = "wgpu")]
        "wgpu" => Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice)),
        #[cfg(not(feature = "wgpu"))]
        "wgpu" => Err(SmirkError::Invalid(
            "this build has no wgpu backend: rebuild with `--features wgpu`".into(),
        )),
        other => Err(SmirkError::Invalid(format!(
            "unknown device {other:?}: use cpu or wgpu"
        ))),
    }
}

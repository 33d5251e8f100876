//! Choosing where the networks and the FLAME layer run: `cpu` (burn's flex backend, every
//! target) or `wgpu` (WebGPU/Vulkan/Metal through burn-wgpu, with the `wgpu` feature).

use burn::tensor::{Device, Tensor};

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

/// A tensor's values on the host as `f32`, whatever its stored precision (synchronous: the CPU
/// backend, or native wgpu; the pipeline awaits its readbacks instead).
pub fn to_host<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .map_err(|e| SmirkError::Backend(format!("{e:?}")))
}

/// [`to_host`] awaited, for backends that read back asynchronously (a browser's WebGPU); a GPU
/// failure is a [`SmirkError::Backend`].
pub async fn to_host_async<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>> {
    t.into_data_async()
        .await
        .map_err(|e| SmirkError::Backend(format!("reading a result back: {e:?}")))?
        .convert::<f32>()
        .try_into_vec::<f32>()
        .map_err(|e| SmirkError::Backend(format!("{e:?}")))
}

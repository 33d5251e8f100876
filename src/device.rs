//! Choosing where the networks and the FLAME layer run: `cpu` (burn's flex backend, every
//! target) or `wgpu` (WebGPU/Vulkan/Metal through burn-wgpu, with the `wgpu` feature).

use burn::tensor::{Device, Tensor};

use crate::error::{Result, SmirkError};

/// How many threads the CPU backend computes on natively: `0` every core (the default, or
/// `RAYON_NUM_THREADS` when it is set), else `n`. Call it once, before the first model runs
/// (the pool is made then and cannot change after). Builds without the `threads` feature, and
/// wasm, compute on the calling thread: there only `0` and `1` are accepted.
pub fn set_threads(n: usize) -> Result<()> {
    #[cfg(all(feature = "threads", not(target_arch = "wasm32")))]
    {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global()
            .map_err(|e| {
                SmirkError::Invalid(format!(
                    "cannot set {n} threads: {e} (set them before the first model runs)"
                ))
            })
    }
    #[cfg(not(all(feature = "threads", not(target_arch = "wasm32"))))]
    match n {
        0 | 1 => Ok(()),
        _ => Err(SmirkError::Invalid(format!(
            "cannot use {n} threads: this build computes on one (native builds have the \
             `threads` feature by default)"
        ))),
    }
}

/// The threads the CPU backend computes on: rayon's pool natively with the `threads` feature,
/// else 1.
pub fn threads() -> usize {
    #[cfg(all(feature = "threads", not(target_arch = "wasm32")))]
    return rayon::current_num_threads();
    #[cfg(not(all(feature = "threads", not(target_arch = "wasm32"))))]
    1
}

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

//! burn's wgpu runtime on the browser's WebGPU, once per page, and the GPU rasterizer on the
//! same device and queue (burn hands out its `WgpuSetup`, so nothing is created twice).

use std::cell::RefCell;
use std::rc::Rc;

use burn::tensor::Device;
use burn::tensor::wgpu::WgpuSetup;

use crate::render::gpu::GpuRenderer;

pub struct WebGpu {
    pub device: Device,
    pub setup: WgpuSetup,
    pub renderer: GpuRenderer,
    pub adapter: String,
    /// Why the GPU is no longer used in this page, once a call on it failed.
    pub failed: RefCell<Option<String>>,
}

thread_local! {
    static WEBGPU: RefCell<Option<Rc<WebGpu>>> = const { RefCell::new(None) };
}

pub fn get() -> Option<Rc<WebGpu>> {
    WEBGPU.with(|w| w.borrow().clone())
}

fn adapter_name(setup: &WgpuSetup) -> String {
    let i = setup.adapter.get_info();
    let name = [i.name.as_str(), i.driver.as_str(), i.driver_info.as_str()]
        .into_iter()
        .filter(|s| !s.is_empty())
        .collect::<Vec<_>>()
        .join(", ");
    let name = if name.is_empty() {
        format!("vendor {:#x}", i.vendor)
    } else {
        name
    };
    format!("{name} ({:?}, {:?})", i.backend, i.device_type)
}

/// Start burn's wgpu runtime and the rasterizer (once; later calls return the first).
pub async fn init() -> Result<Rc<WebGpu>, String> {
    if let Some(w) = get() {
        return Ok(w);
    }
    let (device, setup) = Device::wgpu_options()
        .init_with_setup_async()
        .await
        .map_err(|e| format!("burn-wgpu could not start on WebGPU: {e}"))?;
    let renderer = GpuRenderer::new(setup.device.clone(), setup.queue.clone())
        .await
        .map_err(|e| e.to_string())?;
    let w = Rc::new(WebGpu {
        adapter: adapter_name(&setup),
        device,
        setup,
        renderer,
        failed: RefCell::new(None),
    });
    WEBGPU.with(|c| *c.borrow_mut() = Some(w.clone()));
    Ok(w)
}

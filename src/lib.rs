//! smirk: SMIRK (CVPR 2024, "3D Facial Expressions through Analysis-by-Neural-Synthesis") in
//! Rust. One photo in → FLAME parameters, mesh and shaded render; edited parameters in → a
//! re-synthesised photo. The core works on bytes so it runs natively and in WebAssembly.

pub mod alloc;
pub mod bundle;
pub mod camera;
pub mod crop;
pub mod device;
pub mod diff_render;
pub mod encoder;
pub mod error;
pub mod evaluate;
pub mod flame;
#[cfg(feature = "wgpu")]
pub mod gpu_render;
pub mod image_io;
pub mod io;
pub mod kernels;
pub mod masking;
pub mod mirror;
pub mod model_data;
pub mod obj;
pub mod params;
pub mod pipeline;
pub mod render;
pub mod translator;
pub mod views;
#[cfg(target_arch = "wasm32")]
pub mod wasm;
pub mod weights;

pub use error::{Result, SmirkError};

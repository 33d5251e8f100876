//! SMIRK's monochrome face render: the CPU rasteriser (its items are re-exported here), its
//! differentiable form for training ([`diff`]) and, with the `wgpu` feature, the same render on
//! the GPU (`gpu`).

pub mod diff;
#[cfg(feature = "wgpu")]
pub mod gpu;
mod raster;

pub use raster::*;

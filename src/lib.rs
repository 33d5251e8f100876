//! smirk: SMIRK (CVPR 2024, "3D Facial Expressions through Analysis-by-Neural-Synthesis") in
//! Rust. One photo in → FLAME parameters, mesh and shaded render; edited parameters in → a
//! re-synthesised photo. The core works on bytes so it runs natively and in WebAssembly.
//!
//! The modules follow the data flow and import only downward: the plain types ([`error`],
//! [`camera`], [`device`], [`params`]) → [`io`] (file formats) → [`kernels`] (CPU kernels, a
//! leaf) → [`model`] (FLAME, encoder, translator, their weights and bundles) → [`render`] and
//! [`image`] (rasteriser, crop, masks) → [`pipeline`] → [`eval`] and the bindings. The map is in
//! `docs/architecture.md`.

pub mod camera;
pub mod device;
pub mod error;
pub mod params;

pub mod io;
pub mod kernels;
pub mod model;

pub mod image;
pub mod render;

pub mod pipeline;

pub mod eval;
pub mod track;
#[cfg(target_arch = "wasm32")]
pub mod wasm;

pub use error::{Result, SmirkError};

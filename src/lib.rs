//! smirk: SMIRK (CVPR 2024, "3D Facial Expressions through Analysis-by-Neural-Synthesis") in
//! Rust. One photo in → FLAME parameters, mesh and shaded render; edited parameters in → a
//! re-synthesised photo. The core works on bytes so it runs natively and in WebAssembly.

pub mod encoder;
pub mod error;
pub mod model_data;
pub mod translator;
pub mod weights;

pub use error::{Result, SmirkError};

//! CPU kernels for inference: the convolutions the encoder (depthwise 3x3, pointwise 1x1) and
//! the translator (dense 3x3 by Winograd F(2x2, 3x3), 2x2 transposed) spend their time in, on
//! one image at a time, with bias, activation and skip fused into each convolution's output
//! pass: the translator's in CHW here, the encoder's channels-last in [`hwc`] (natively with
//! AVX-512 or AVX2 its large inverted-residual blocks fused over bands of rows). Hand-written
//! because burn flex's convolutions are general purpose (an NHWC copy per call, separate bias
//! and activation passes, no Winograd). Matrix products go to the `gemm` crate natively
//! (AVX-512 / AVX2+FMA picked at run time) and to `tiled` in wasm (compiled there only). The
//! element-wise loops are written as slice zips so that they vectorise. This module is a leaf:
//! it knows no model. `model::encoder::cpu` and `model::translator::cpu` build the networks on
//! it from their folded burn modules; the pipeline runs them when the device is burn's CPU
//! backend.

pub mod alloc;
pub mod chw;
mod dense;
#[cfg(target_arch = "x86_64")]
pub mod direct;
mod fmap;
pub mod hwc;
#[cfg(target_arch = "x86_64")]
mod isa;
mod matmul;
mod ops;
mod parallel;
#[cfg(test)]
mod tests;
#[cfg(any(test, all(target_arch = "wasm32", target_feature = "simd128")))]
pub mod tiled;

pub use chw::{Conv1x1, ConvTranspose2x2, Winograd3x3, max_pool2};
pub use dense::Dense;
pub(crate) use fmap::*;
pub use fmap::{Fmap, pooled_floats};
#[cfg(target_arch = "x86_64")]
pub(crate) use isa::Isa;
pub(crate) use matmul::*;
pub(crate) use ops::*;
pub(crate) use parallel::*;

/// What follows a convolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Act {
    None,
    Relu,
    Sigmoid,
}

/// How a 3x3 convolution pads its input by one pixel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pad {
    Zero,
    /// `torch.nn.ReflectionPad2d(1)` (the edge pixel is not repeated).
    Reflect,
}

//! The encoder's kernels in channels-last layout (`[h, w, c]`): MobileNet's maps get small and
//! deep (7x7 by 960 channels at the end), where a per-channel plane loop spends its time on
//! borders and set-up; channels-last, a depthwise convolution is one vector loop over the
//! channels of each pixel with the nine taps' weights held in registers, and a pointwise one
//! is the same matrix product as in CHW with the operands' strides swapped. Natively with
//! AVX-512 or AVX2 the blocks at 28x28 and up run fused over bands of rows ([`fused_block`]):
//! layer by layer, those are bound by moving maps of up to 3 MiB, not by arithmetic.

mod depthwise;
#[cfg(target_arch = "x86_64")]
mod fused;
mod pointwise;
mod stem;
#[cfg(test)]
mod tests;
#[cfg(target_arch = "x86_64")]
mod x86;

pub use depthwise::DepthwiseHwc;
#[cfg(target_arch = "x86_64")]
pub use fused::fused_block;
pub use pointwise::PointwiseHwc;
pub use stem::StemConv;
#[cfg(target_arch = "x86_64")]
pub(crate) use {fused::*, stem::*, x86::*};

#[cfg(target_arch = "x86_64")]
use super::Isa;
use super::{Act, Fmap, recycle, same_padding, scratch};
#[cfg(not(all(target_arch = "wasm32", target_feature = "simd128")))]
use super::{bias_act, matmul_raw, scratch_written};

/// One image's feature map, `[h, w, c]` row-major (channels-last).
#[derive(Debug, Clone, PartialEq)]
pub struct Hwc {
    pub h: usize,
    pub w: usize,
    pub c: usize,
    pub data: Vec<f32>,
}

impl Hwc {
    /// A map whose every value the caller writes (contents unspecified until then).
    fn scratch(h: usize, w: usize, c: usize) -> Self {
        Hwc {
            h,
            w,
            c,
            data: scratch(h * w * c),
        }
    }

    pub fn from_chw(x: &Fmap) -> Hwc {
        let n = x.h * x.w;
        let mut out = Hwc::scratch(x.h, x.w, x.c);
        for (p, px) in out.data.chunks_exact_mut(x.c.max(1)).enumerate() {
            for (c, v) in px.iter_mut().enumerate() {
                *v = x.data[c * n + p];
            }
        }
        out
    }

    pub fn to_chw(&self) -> Fmap {
        let n = self.h * self.w;
        let mut data = vec![0.0; self.data.len()];
        for (p, px) in self.data.chunks_exact(self.c.max(1)).enumerate() {
            for (c, v) in px.iter().enumerate() {
                data[c * n + p] = *v;
            }
        }
        Fmap {
            c: self.c,
            h: self.h,
            w: self.w,
            data,
        }
    }

    /// Global average pooling: one value per channel.
    pub fn mean_pool(&self) -> Vec<f32> {
        let mut sum = vec![0.0f32; self.c];
        for px in self.data.chunks_exact(self.c.max(1)) {
            super::add_assign(&mut sum, px);
        }
        let n = (self.h * self.w) as f32;
        sum.iter_mut().for_each(|v| *v /= n);
        sum
    }
}

impl Drop for Hwc {
    fn drop(&mut self) {
        recycle(std::mem::take(&mut self.data));
    }
}

/// Whether the pointwise products run on `kernels::tiled` (wasm only) (wasm with SIMD128) rather than gemm.
pub(super) const TILED: bool = cfg!(all(target_arch = "wasm32", target_feature = "simd128"));

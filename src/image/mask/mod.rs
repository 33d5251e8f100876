//! The translator's second input (the official `src/utils/masking.py`): the photo with the face
//! hidden, plus a sparse set of face pixels sampled on the mesh; and the cycle path's pixel
//! transfer between two meshes.
//!
//! Follows the official `masking_utils` / `create_mask`: convex-hull mask filled as OpenCV's
//! `fillConvexPoly` does, dilation by max-pooling, triangle sampling weighted by region × screen
//! area × facing, uniform barycentrics, and truncation of sampled points to integer pixels.
//! Randomness comes from a caller-supplied [`RngCore`] (use `rand_chacha::ChaCha8Rng::
//! seed_from_u64` for reproducible runs; the masking noise takes that one, whose stream it can
//! skip ahead); nothing here touches OS randomness.

mod hull;
mod masked;
mod sample;
#[cfg(test)]
mod tests;

pub use hull::*;
pub use masked::*;
pub use sample::*;

use std::collections::BTreeMap;

use rand_chacha::ChaCha8Rng;
use rand_core::RngCore;

use crate::camera::{check_points3, clamp_pixel, ndc_to_pixel_index};
use crate::error::{Result, SmirkError};
use crate::render::check_mesh;

/// Dilation radius of the hull hole used in training and in the demo (`mask_dilation_radius`).
pub const DILATION_RADIUS: usize = 10;

/// Fraction of the crop's pixels sampled as extra points (`mask_ratio`).
pub const MASK_RATIO: f32 = 0.01;

/// Region weights for triangle sampling, applied in this order, later entries overwriting
/// earlier ones where regions overlap (the official `area_weights` dict, in insertion order).
/// Triangles in no listed region (including `left_eyeball`, which the official list omits) get 0.
pub const REGION_WEIGHTS: [(&str, f32); 12] = [
    ("neck", 0.0),
    ("right_eyeball", 0.0),
    ("right_ear", 0.0),
    ("lips", 0.5),
    ("nose", 0.5),
    ("left_ear", 0.0),
    ("eye_region", 1.0),
    ("forehead", 1.0),
    ("left_eye_region", 1.0),
    ("right_eye_region", 1.0),
    ("face_clean", 1.0),
    ("cleaner_lips", 1.0),
];

/// A sampled point in integer pixels of the crop: `x`, `y` clamped into the image, `z` the
/// screen depth mapped like a coordinate (`⌊(1 + Z)/2 · size⌋`, not clamped; unused downstream).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PixelPoint {
    pub x: usize,
    pub y: usize,
    pub z: i64,
}

/// Points sampled on a mesh: triangle `faces[k]` at barycentric `bary[k]`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct MeshSamples {
    pub faces: Vec<u32>,
    pub bary: Vec<[f32; 3]>,
}

/// Training-time perturbations of the extra points (the official `masking` arguments).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MaskingNoise {
    /// Standard deviation of the multiplicative N(1, σ) noise on the extra points; 0 disables it.
    pub extra_noise_std: f32,
    /// Probability of each pixel centring an 11 x 11 patch whose extra points are removed.
    pub random_mask: f32,
}

impl MaskingNoise {
    /// No noise: the deterministic part of the official `masking` (`extra_noise=False, random_mask=0`).
    pub const NONE: Self = Self {
        extra_noise_std: 0.0,
        random_mask: 0.0,
    };
    /// The reconstruction path's defaults (`extra_noise=True, random_mask=0.01`).
    pub const TRAINING: Self = Self {
        extra_noise_std: 0.05,
        random_mask: 0.01,
    };
    /// The cycle path's settings (`random_mask=0.005`).
    pub const CYCLE: Self = Self {
        extra_noise_std: 0.05,
        random_mask: 0.005,
    };
}

/// Number of extra points for a mask ratio: `int(ratio · size²)` (0.01 at 224 → 501).
pub fn num_sample_points(ratio: f32, size: usize) -> usize {
    (ratio as f64 * (size * size) as f64) as usize
}

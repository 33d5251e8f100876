//! The official training augmentations (`datasets/base_dataset.py`: an albumentations
//! `Compose` of seven photometric transforms and one `ShiftScaleRotate`), applied consistently to
//! the crop, its hull mask and its landmarks.
//!
//! Images are planar CHW f32 in [0, 1] (`3 x size x size`), masks `size x size` with SMIRK's
//! convention (1 outside the face, 0 inside), points `(x, y)` in crop pixels with pixel centres
//! on integers. The photometric transforms touch only the image; the affine one moves all three.
//! All randomness comes from the caller's RNG (the batch's `ChaCha8Rng`), drawn only for the
//! transforms that fire, like albumentations.
//!
//! Against albumentations on uint8 images, everything is computed in f32 on [0, 1], clamped
//! after each step but not rounded to 8 bits between steps; `colour.rs` and `clahe.rs` say
//! where their transforms differ.

mod affine;
mod clahe;
mod colour;

use rand_core::RngCore;
use serde::{Deserialize, Serialize};
use smirk::error::{Result, SmirkError};

pub use affine::{ShiftScaleRotate, warp_image, warp_mask};
pub use clahe::clahe;
pub use colour::{
    ColorJitter, box_blur, brightness_contrast, color_jitter, gamma, gauss_noise, rgb_shift,
};

/// Probabilities and ranges of each augmentation; the defaults are the official ones
/// (albumentations' defaults for the transforms listed in `base_dataset.py`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AugmentConfig {
    /// RandomBrightnessContrast: `v · (1 + c) + b`, `b ~ U(±brightness_limit)`,
    /// `c ~ U(±contrast_limit)`.
    pub brightness_contrast_p: f32,
    pub brightness_limit: f32,
    pub contrast_limit: f32,
    /// RandomGamma: `v^γ`, `γ ~ U(gamma_limit) / 100`.
    pub gamma_p: f32,
    pub gamma_limit: [f32; 2],
    /// ColorJitter: brightness, contrast, saturation factors `~ U(1 ± color_jitter)` and hue
    /// shift `~ U(±color_jitter)` turns.
    pub color_jitter_p: f32,
    pub color_jitter: f32,
    /// CLAHE: clip limit `~ U(clahe_clip_limit)` on a `clahe_tiles x clahe_tiles` grid.
    pub clahe_p: f32,
    pub clahe_clip_limit: [f32; 2],
    pub clahe_tiles: usize,
    /// RGBShift: per-channel offsets `~ U(±rgb_shift_limit)` in 0–255 units.
    pub rgb_shift_p: f32,
    pub rgb_shift_limit: f32,
    /// Blur: box filter of odd side drawn from `blur_limit` (inclusive).
    pub blur_p: f32,
    pub blur_limit: [usize; 2],
    /// GaussNoise: per-pixel, per-channel N(0, σ²), `σ² ~ U(noise_var_limit)` in 0–255 units.
    pub noise_p: f32,
    pub noise_var_limit: [f32; 2],
    /// ShiftScaleRotate: shift `~ U(±shift_limit)` of the side, scale `~ U(1 ± scale_limit)`,
    /// angle `~ U(±rotate_limit)` degrees; border 0 (the mask's border is "outside the face").
    pub affine_p: f32,
    pub shift_limit: f64,
    pub scale_limit: f64,
    pub rotate_limit: f64,
}

impl Default for AugmentConfig {
    fn default() -> Self {
        AugmentConfig {
            brightness_contrast_p: 0.5,
            brightness_limit: 0.2,
            contrast_limit: 0.2,
            gamma_p: 0.5,
            gamma_limit: [80.0, 120.0],
            color_jitter_p: 0.25,
            color_jitter: 0.05,
            clahe_p: 0.255,
            clahe_clip_limit: [1.0, 4.0],
            clahe_tiles: 8,
            rgb_shift_p: 0.25,
            rgb_shift_limit: 20.0,
            blur_p: 0.1,
            blur_limit: [3, 7],
            noise_p: 0.5,
            noise_var_limit: [10.0, 50.0],
            affine_p: 0.9,
            shift_limit: 0.05,
            scale_limit: 0.1,
            rotate_limit: 10.0,
        }
    }
}

impl AugmentConfig {
    /// No augmentation at all (every probability 0; the RNG is not drawn from).
    pub fn none() -> Self {
        AugmentConfig {
            brightness_contrast_p: 0.0,
            gamma_p: 0.0,
            color_jitter_p: 0.0,
            clahe_p: 0.0,
            rgb_shift_p: 0.0,
            blur_p: 0.0,
            noise_p: 0.0,
            affine_p: 0.0,
            ..Self::default()
        }
    }

    /// Checks probabilities in [0, 1] and ranges that are ordered and usable.
    pub fn validate(&self) -> Result<()> {
        let probs = [
            ("brightness_contrast_p", self.brightness_contrast_p),
            ("gamma_p", self.gamma_p),
            ("color_jitter_p", self.color_jitter_p),
            ("clahe_p", self.clahe_p),
            ("rgb_shift_p", self.rgb_shift_p),
            ("blur_p", self.blur_p),
            ("noise_p", self.noise_p),
            ("affine_p", self.affine_p),
        ];
        for (name, p) in probs {
            if !(0.0..=1.0).contains(&p) {
                return Err(SmirkError::Invalid(format!(
                    "augment.{name} = {p} is not a probability"
                )));
            }
        }
        let ordered = |name: &str, [a, b]: [f32; 2], min: f32| {
            if a.is_finite() && b.is_finite() && min <= a && a <= b {
                Ok(())
            } else {
                Err(SmirkError::Invalid(format!(
                    "augment.{name} = [{a}, {b}] must be ordered and ≥ {min}"
                )))
            }
        };
        ordered("gamma_limit", self.gamma_limit, f32::MIN_POSITIVE)?;
        ordered("clahe_clip_limit", self.clahe_clip_limit, 0.0)?;
        ordered("noise_var_limit", self.noise_var_limit, 0.0)?;
        let [b0, b1] = self.blur_limit;
        if b0 < 1 || b0 > b1 || (b0.is_multiple_of(2) && b0 == b1) {
            return Err(SmirkError::Invalid(format!(
                "augment.blur_limit = [{b0}, {b1}] must be ordered and contain an odd side"
            )));
        }
        if self.clahe_tiles == 0 {
            return Err(SmirkError::Invalid(
                "augment.clahe_tiles must be ≥ 1".into(),
            ));
        }
        let limits = [
            ("brightness_limit", self.brightness_limit as f64),
            ("contrast_limit", self.contrast_limit as f64),
            ("color_jitter", self.color_jitter as f64),
            ("rgb_shift_limit", self.rgb_shift_limit as f64),
            ("shift_limit", self.shift_limit),
            ("rotate_limit", self.rotate_limit),
        ];
        for (name, v) in limits {
            if !(v.is_finite() && v >= 0.0) {
                return Err(SmirkError::Invalid(format!(
                    "augment.{name} = {v} must be ≥ 0"
                )));
            }
        }
        if !(self.scale_limit.is_finite() && (0.0..1.0).contains(&self.scale_limit)) {
            return Err(SmirkError::Invalid(format!(
                "augment.scale_limit = {} must be in [0, 1)",
                self.scale_limit
            )));
        }
        Ok(())
    }
}

/// Applies the whole official pipeline in its order (brightness/contrast, gamma, colour jitter,
/// CLAHE, RGB shift, blur, noise, then shift-scale-rotate) to one crop.
///
/// `image`: 3 x size x size; `mask`: size x size (1 outside the face); `point_sets`: every set of
/// crop-pixel points that must follow the image (MediaPipe, FAN). Returns the affine transform
/// that was applied ([`ShiftScaleRotate::IDENTITY`] when it did not fire).
pub fn augment<R: RngCore>(
    cfg: &AugmentConfig,
    size: usize,
    image: &mut Vec<f32>,
    mask: &mut Vec<f32>,
    point_sets: &mut [&mut [[f32; 2]]],
    rng: &mut R,
) -> Result<ShiftScaleRotate> {
    check(image, mask, size)?;
    if fires(rng, cfg.brightness_contrast_p) {
        let beta = symmetric(rng, cfg.brightness_limit);
        let alpha = 1.0 + symmetric(rng, cfg.contrast_limit);
        brightness_contrast(image, alpha, beta);
    }
    if fires(rng, cfg.gamma_p) {
        let [a, b] = cfg.gamma_limit;
        gamma(image, between(rng, a, b) / 100.0);
    }
    if fires(rng, cfg.color_jitter_p) {
        let j = ColorJitter::sample(rng, cfg.color_jitter);
        color_jitter(image, size, &j)?;
    }
    if fires(rng, cfg.clahe_p) {
        let [a, b] = cfg.clahe_clip_limit;
        clahe(image, size, between(rng, a, b), cfg.clahe_tiles)?;
    }
    if fires(rng, cfg.rgb_shift_p) {
        let l = cfg.rgb_shift_limit;
        let shift = [0; 3].map(|_| symmetric(rng, l) / 255.0);
        rgb_shift(image, size, shift)?;
    }
    if fires(rng, cfg.blur_p) {
        // albumentations draws the side from the odd values of the range.
        let odd: Vec<usize> = (cfg.blur_limit[0]..=cfg.blur_limit[1])
            .filter(|k| !k.is_multiple_of(2))
            .collect();
        let k = odd[(uniform(rng) * odd.len() as f64) as usize % odd.len()];
        box_blur(image, size, k)?;
    }
    if fires(rng, cfg.noise_p) {
        let [a, b] = cfg.noise_var_limit;
        let sigma = between(rng, a, b).sqrt() / 255.0;
        gauss_noise(image, sigma, rng);
    }
    let mut affine = ShiftScaleRotate::IDENTITY;
    if fires(rng, cfg.affine_p) {
        affine = ShiftScaleRotate::sample(rng, cfg);
        affine.apply(size, image, mask, point_sets)?;
    }
    Ok(affine)
}

fn check(image: &[f32], mask: &[f32], size: usize) -> Result<()> {
    check_image(image, size)?;
    if mask.len() != size * size {
        return Err(SmirkError::shape(
            "mask",
            format!("{size}x{size}"),
            format!("{} values", mask.len()),
        ));
    }
    Ok(())
}

fn check_image(image: &[f32], size: usize) -> Result<()> {
    if size == 0 || image.len() != 3 * size * size {
        return Err(SmirkError::shape(
            "image",
            format!("3x{size}x{size}"),
            format!("{} values", image.len()),
        ));
    }
    Ok(())
}

/// Uniform in [0, 1) with 53 random bits.
pub(crate) fn uniform<R: RngCore>(rng: &mut R) -> f64 {
    (rng.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// Whether a transform of probability `p` fires (no draw when `p` is 0).
fn fires<R: RngCore>(rng: &mut R, p: f32) -> bool {
    p > 0.0 && uniform(rng) < p as f64
}

fn between<R: RngCore>(rng: &mut R, a: f32, b: f32) -> f32 {
    a + (b - a) * uniform(rng) as f32
}

fn symmetric<R: RngCore>(rng: &mut R, limit: f32) -> f32 {
    between(rng, -limit, limit)
}

/// Two independent standard normals (Box–Muller in f32, from one 64-bit draw: plenty for
/// pixel noise, and twice as fast as f64).
fn normal_pair<R: RngCore>(rng: &mut R) -> (f32, f32) {
    let bits = rng.next_u64();
    let unit = 1.0 / (1u32 << 24) as f32;
    let u1 = ((bits >> 40) as f32 + 1.0) * unit; // (0, 1]
    let u2 = ((bits >> 8) & 0xFF_FFFF) as f32 * unit;
    let r = (-2.0 * u1.ln()).sqrt();
    let (s, c) = (std::f32::consts::TAU * u2).sin_cos();
    (r * c, r * s)
}

/// A 3 x s x s image whose value at (c, y, x) is a distinct function of all three.
#[cfg(test)]
fn pattern(s: usize) -> Vec<f32> {
    (0..3 * s * s)
        .map(|i| ((i * 37) % 101) as f32 / 100.0)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_chacha::ChaCha8Rng;
    use rand_core::SeedableRng;

    #[test]
    fn disabled_pipeline_is_the_identity_and_draws_nothing() {
        let s = 16;
        let img = pattern(s);
        let mut out = img.clone();
        let mut mask = vec![1.0f32; s * s];
        let mut pts = vec![[3.0f32, 4.0]];
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let t = augment(
            &AugmentConfig::none(),
            s,
            &mut out,
            &mut mask,
            &mut [&mut pts],
            &mut rng,
        )
        .unwrap();
        assert_eq!(t, ShiftScaleRotate::IDENTITY);
        assert_eq!(out, img);
        assert_eq!(rng.next_u64(), ChaCha8Rng::seed_from_u64(9).next_u64());
        // The full pipeline stays in range and is reproducible from the seed.
        let run = |seed| {
            let mut out = img.clone();
            let mut mask = vec![0.0f32; s * s];
            let mut pts = vec![[3.0f32, 4.0]];
            let cfg = AugmentConfig {
                clahe_p: 1.0,
                blur_p: 1.0,
                color_jitter_p: 1.0,
                ..AugmentConfig::default()
            };
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            augment(&cfg, s, &mut out, &mut mask, &mut [&mut pts], &mut rng).unwrap();
            (out, mask, pts)
        };
        let (a, b) = (run(1), run(1));
        assert_eq!(a, b);
        assert!(a.0.iter().all(|v| (0.0..=1.0).contains(v)));
        assert_ne!(run(1).0, run(2).0);
    }

    #[test]
    fn config_checks() {
        AugmentConfig::default().validate().unwrap();
        AugmentConfig::none().validate().unwrap();
        let bad = AugmentConfig {
            gamma_p: 1.5,
            ..AugmentConfig::default()
        };
        assert!(bad.validate().unwrap_err().to_string().contains("gamma_p"));
        let bad = AugmentConfig {
            blur_limit: [4, 4],
            ..AugmentConfig::default()
        };
        assert!(bad.validate().is_err());
    }
}

//! The pointwise and filtering transforms: RandomBrightnessContrast, RandomGamma,
//! ColorJitter, RGBShift, Blur and GaussNoise.
//!
//! ColorJitter's hue shift is a rotation of the chroma plane of YIQ (by `−hue · 2π`, so that a
//! positive shift turns red towards green as HSV's hue does) instead of albumentations' HSV
//! round trip; brightness, contrast and saturation follow torchvision's formulas, in a random
//! order.

use rand_core::RngCore;
use smirk::error::{Result, SmirkError};

use super::{check_image, normal_pair, symmetric, uniform};

/// RandomBrightnessContrast with `brightness_by_max`: `clamp(v · alpha + beta)`.
pub fn brightness_contrast(image: &mut [f32], alpha: f32, beta: f32) {
    for v in image.iter_mut() {
        *v = (*v * alpha + beta).clamp(0.0, 1.0);
    }
}

/// RandomGamma: `v^gamma`.
pub fn gamma(image: &mut [f32], gamma: f32) {
    for v in image.iter_mut() {
        *v = v.max(0.0).powf(gamma);
    }
}

/// Parameters of one ColorJitter: multiplicative factors (1 = unchanged), a hue shift in turns,
/// and the order in which the four are applied (0 brightness, 1 contrast, 2 saturation, 3 hue).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ColorJitter {
    pub brightness: f32,
    pub contrast: f32,
    pub saturation: f32,
    pub hue: f32,
    pub order: [usize; 4],
}

impl ColorJitter {
    /// No change.
    pub const IDENTITY: Self = ColorJitter {
        brightness: 1.0,
        contrast: 1.0,
        saturation: 1.0,
        hue: 0.0,
        order: [0, 1, 2, 3],
    };

    /// Factors `~ U(1 ± limit)`, hue `~ U(±limit)`, a uniformly random order.
    pub fn sample<R: RngCore>(rng: &mut R, limit: f32) -> Self {
        let brightness = 1.0 + symmetric(rng, limit);
        let contrast = 1.0 + symmetric(rng, limit);
        let saturation = 1.0 + symmetric(rng, limit);
        let hue = symmetric(rng, limit);
        let mut order = [0, 1, 2, 3];
        for i in (1..4).rev() {
            let j = (uniform(rng) * (i + 1) as f64) as usize % (i + 1);
            order.swap(i, j);
        }
        ColorJitter {
            brightness,
            contrast,
            saturation,
            hue,
            order,
        }
    }
}

/// Luma weights (ITU-R 601, OpenCV's `RGB2GRAY`).
const LUMA: [f32; 3] = [0.299, 0.587, 0.114];

/// ColorJitter as torchvision defines it: brightness `v · b`; contrast blends with the mean
/// luma, `v · c + mean · (1 − c)`; saturation blends with each pixel's luma; hue rotates the YIQ
/// chroma (see the module notes). Clamped to [0, 1] after each step.
pub fn color_jitter(image: &mut [f32], size: usize, j: &ColorJitter) -> Result<()> {
    check_image(image, size)?;
    let n = size * size;
    let clamp = |image: &mut [f32]| image.iter_mut().for_each(|v| *v = v.clamp(0.0, 1.0));
    for &step in &j.order {
        match step {
            0 => {
                image.iter_mut().for_each(|v| *v *= j.brightness);
            }
            1 => {
                let mean = (0..n).map(|k| luma(image, n, k) as f64).sum::<f64>() / n as f64;
                let m = mean as f32 * (1.0 - j.contrast);
                image.iter_mut().for_each(|v| *v = *v * j.contrast + m);
            }
            2 => {
                for k in 0..n {
                    let y = luma(image, n, k) * (1.0 - j.saturation);
                    for c in 0..3 {
                        image[c * n + k] = image[c * n + k] * j.saturation + y;
                    }
                }
            }
            _ => hue_rotate(image, n, j.hue),
        }
        clamp(image);
    }
    Ok(())
}

pub(super) fn luma(image: &[f32], n: usize, k: usize) -> f32 {
    LUMA[0] * image[k] + LUMA[1] * image[n + k] + LUMA[2] * image[2 * n + k]
}

/// Hue shift by `turns` of a full circle, as a rotation of YIQ's (I, Q) plane by `−turns · 2π`.
fn hue_rotate(image: &mut [f32], n: usize, turns: f32) {
    if turns == 0.0 {
        return;
    }
    let (s, c) = (-turns * std::f32::consts::TAU).sin_cos();
    for k in 0..n {
        let (r, g, b) = (image[k], image[n + k], image[2 * n + k]);
        let y = LUMA[0] * r + LUMA[1] * g + LUMA[2] * b;
        // FCC YIQ and its exact inverse (grey has I = Q = 0, so it stays grey).
        let i = 0.595716 * r - 0.274453 * g - 0.321263 * b;
        let q = 0.211456 * r - 0.522591 * g + 0.311135 * b;
        let (i, q) = (c * i - s * q, s * i + c * q);
        image[k] = y + 0.9562957 * i + 0.6210244 * q;
        image[n + k] = y - 0.2721221 * i - 0.6473806 * q;
        image[2 * n + k] = y - 1.106989 * i + 1.704615 * q;
    }
}

/// RGBShift: adds `shift[c]` (in [0, 1] units) to channel `c`, clamped.
pub fn rgb_shift(image: &mut [f32], size: usize, shift: [f32; 3]) -> Result<()> {
    check_image(image, size)?;
    let n = size * size;
    for (c, s) in shift.iter().enumerate() {
        for v in image[c * n..(c + 1) * n].iter_mut() {
            *v = (*v + s).clamp(0.0, 1.0);
        }
    }
    Ok(())
}

/// Blur: OpenCV's `cv2.blur`, a normalised `k x k` box filter with `BORDER_REFLECT_101`.
pub fn box_blur(image: &mut [f32], size: usize, k: usize) -> Result<()> {
    check_image(image, size)?;
    if k.is_multiple_of(2) {
        return Err(SmirkError::Invalid(format!("blur side {k} is not odd")));
    }
    if k == 1 || size == 1 {
        return Ok(());
    }
    let r = (k / 2) as isize;
    let s = size as isize;
    // Reflect-101: −1 → 1, size → size − 2 (repeated for kernels wider than the image).
    let reflect = |mut i: isize| {
        while i < 0 || i >= s {
            i = if i < 0 { -i } else { 2 * (s - 1) - i };
        }
        i as usize
    };
    let n = size * size;
    let mut tmp = vec![0.0f32; n];
    let norm = 1.0 / k as f32;
    for plane in image.chunks_exact_mut(n) {
        for y in 0..size {
            for x in 0..s {
                let sum: f32 = (-r..=r).map(|d| plane[y * size + reflect(x + d)]).sum();
                tmp[y * size + x as usize] = sum * norm;
            }
        }
        for y in 0..s {
            for x in 0..size {
                let sum: f32 = (-r..=r).map(|d| tmp[reflect(y + d) * size + x]).sum();
                plane[y as usize * size + x] = sum * norm;
            }
        }
    }
    Ok(())
}

/// GaussNoise: adds N(0, sigma²) to every value independently (sigma in [0, 1] units), clamped.
pub fn gauss_noise<R: RngCore>(image: &mut [f32], sigma: f32, rng: &mut R) {
    for pair in image.chunks_mut(2) {
        let (z0, z1) = normal_pair(rng);
        for (v, z) in pair.iter_mut().zip([z0, z1]) {
            *v = (*v + z * sigma).clamp(0.0, 1.0);
        }
    }
}
#[cfg(test)]
mod tests {
    use super::*;
    use crate::augment::pattern;
    use rand_chacha::ChaCha8Rng;
    use rand_core::SeedableRng;

    #[test]
    fn pointwise_transforms_by_hand() {
        let mut img = vec![0.25f32, 0.5, 1.0];
        brightness_contrast(&mut img, 1.2, -0.1);
        assert!(
            img.iter()
                .zip([0.2, 0.5, 1.0])
                .all(|(a, b)| (a - b).abs() < 1e-6)
        );
        let mut img = vec![0.25f32, 0.0, 1.0];
        gamma(&mut img, 2.0);
        assert_eq!(img, [0.0625, 0.0, 1.0]);
        let mut img = vec![0.5f32; 3 * 4];
        rgb_shift(&mut img, 2, [0.1, -0.6, 0.7]).unwrap();
        assert!(img[..4].iter().all(|&v| (v - 0.6).abs() < 1e-6));
        assert!(img[4..8].iter().all(|&v| v == 0.0));
        assert!(img[8..].iter().all(|&v| v == 1.0));
        // Identity parameters change nothing.
        let orig = pattern(8);
        let mut img = orig.clone();
        brightness_contrast(&mut img, 1.0, 0.0);
        gamma(&mut img, 1.0);
        rgb_shift(&mut img, 8, [0.0; 3]).unwrap();
        box_blur(&mut img, 8, 1).unwrap();
        color_jitter(&mut img, 8, &ColorJitter::IDENTITY).unwrap();
        assert_eq!(img, orig);
    }

    #[test]
    fn blur_of_an_impulse_and_at_the_border() {
        let s = 9;
        let mut img = vec![0.0f32; 3 * s * s];
        img[4 * s + 4] = 1.0;
        box_blur(&mut img, s, 3).unwrap();
        for y in 0..s {
            for x in 0..s {
                let want = if y.abs_diff(4) <= 1 && x.abs_diff(4) <= 1 {
                    1.0 / 9.0
                } else {
                    0.0
                };
                assert!((img[y * s + x] - want).abs() < 1e-6, "({x}, {y})");
            }
        }
        // Reflect-101 at the corner: pixel (0, 0) sees rows/cols {1, 0, 1}.
        let mut img = vec![0.0f32; 3 * s * s];
        img[s + 1] = 1.0;
        box_blur(&mut img, s, 3).unwrap();
        assert!((img[0] - 4.0 / 9.0).abs() < 1e-6);
        assert!(box_blur(&mut img, s, 4).is_err());
    }

    #[test]
    fn colour_jitter_formulas() {
        // Saturation 0 turns every pixel into its luma; contrast 0 into the mean luma.
        // Pixels red, red, green, blue (planes R, G, B).
        let mut img = vec![
            1.0f32, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
        ];
        let grey = ColorJitter {
            saturation: 0.0,
            ..ColorJitter::IDENTITY
        };
        color_jitter(&mut img, 2, &grey).unwrap();
        for (k, want) in [0.299f32, 0.299, 0.587, 0.114].iter().enumerate() {
            for c in 0..3 {
                assert!((img[c * 4 + k] - want).abs() < 1e-6, "{img:?}");
            }
        }
        let flat = ColorJitter {
            contrast: 0.0,
            ..ColorJitter::IDENTITY
        };
        color_jitter(&mut img, 2, &flat).unwrap();
        let mean = (0.299 * 2.0 + 0.587 + 0.114) / 4.0;
        assert!(img.iter().all(|&v| (v - mean).abs() < 1e-6));
        // A third of a turn of hue takes red towards green; a full turn is the identity.
        let mut red = vec![
            0.8f32, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1, 0.1,
        ];
        let third = ColorJitter {
            hue: 1.0 / 3.0,
            ..ColorJitter::IDENTITY
        };
        let orig = red.clone();
        color_jitter(&mut red, 2, &third).unwrap();
        assert!(red[4] > red[0] && red[4] > red[8], "{red:?}");
        let mut back = orig.clone();
        hue_rotate(&mut back, 4, 1.0);
        assert!(back.iter().zip(&orig).all(|(a, b)| (a - b).abs() < 1e-4));
    }

    #[test]
    fn noise_has_the_requested_spread() {
        let mut img = vec![0.5f32; 3 * 64 * 64];
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        gauss_noise(&mut img, 0.02, &mut rng);
        let n = img.len() as f32;
        let mean = img.iter().sum::<f32>() / n;
        let var = img.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / n;
        assert!((mean - 0.5).abs() < 1e-3, "{mean}");
        assert!((var.sqrt() - 0.02).abs() < 1e-3, "{}", var.sqrt());
    }
}

//! ShiftScaleRotate: one similarity transform applied to the crop (bilinear), its hull mask
//! (nearest) and its landmarks.

use rand_core::RngCore;
use smirk::error::{Result, SmirkError};
use smirk::image::crop::{CropTransform, warp_to_crop};

use super::{AugmentConfig, check, check_image, uniform};

/// One ShiftScaleRotate: `angle_deg` counter-clockwise on screen (OpenCV's
/// `getRotationMatrix2D` about the crop centre `((size − 1)/2, (size − 1)/2)`), uniform `scale`,
/// then a shift of `(dx, dy)` times the side.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShiftScaleRotate {
    pub angle_deg: f64,
    pub scale: f64,
    pub dx: f64,
    pub dy: f64,
}

impl ShiftScaleRotate {
    /// No movement.
    pub const IDENTITY: Self = ShiftScaleRotate {
        angle_deg: 0.0,
        scale: 1.0,
        dx: 0.0,
        dy: 0.0,
    };

    /// albumentations' draw: angle `~ U(±rotate_limit)`, scale `~ U(1 ± scale_limit)`,
    /// dx, dy `~ U(±shift_limit)`.
    pub fn sample<R: RngCore>(rng: &mut R, cfg: &AugmentConfig) -> Self {
        let angle_deg = (2.0 * uniform(rng) - 1.0) * cfg.rotate_limit;
        let scale = 1.0 + (2.0 * uniform(rng) - 1.0) * cfg.scale_limit;
        let dx = (2.0 * uniform(rng) - 1.0) * cfg.shift_limit;
        let dy = (2.0 * uniform(rng) - 1.0) * cfg.shift_limit;
        ShiftScaleRotate {
            angle_deg,
            scale,
            dx,
            dy,
        }
    }

    /// The forward map from source to destination crop pixels, `p' = M · [p, 1]`:
    /// `[[α, β, (1 − α)·c − β·c + dx·size], [−β, α, β·c + (1 − α)·c + dy·size]]` with
    /// `α = scale·cos θ`, `β = scale·sin θ`, `c = (size − 1)/2`.
    pub fn transform(&self, size: usize) -> CropTransform {
        let t = self.angle_deg.to_radians();
        let (a, b) = (self.scale * t.cos(), self.scale * t.sin());
        let c = (size as f64 - 1.0) / 2.0;
        let s = size as f64;
        CropTransform {
            matrix: [
                [a, b, (1.0 - a) * c - b * c + self.dx * s],
                [-b, a, b * c + (1.0 - a) * c + self.dy * s],
                [0.0, 0.0, 1.0],
            ],
        }
    }

    /// Moves the image (bilinear, 0 outside), the mask (nearest, 1 outside) and every point set.
    pub fn apply(
        &self,
        size: usize,
        image: &mut Vec<f32>,
        mask: &mut Vec<f32>,
        point_sets: &mut [&mut [[f32; 2]]],
    ) -> Result<()> {
        check(image, mask, size)?;
        let t = self.transform(size);
        *image = warp_image(image, size, &t)?;
        *mask = warp_mask(mask, size, &t)?;
        for points in point_sets.iter_mut() {
            let moved = t.points_to_crop(points);
            points.copy_from_slice(&moved);
        }
        Ok(())
    }
}

/// `image` (3 x size x size) resampled so that source pixel `p` lands on `t(p)`: bilinear, zero
/// outside (the core's crop warp, which takes any such transform).
pub fn warp_image(image: &[f32], size: usize, t: &CropTransform) -> Result<Vec<f32>> {
    check_image(image, size)?;
    let n = size * size;
    let hwc: Vec<f32> = (0..3 * n).map(|i| image[(i % 3) * n + i / 3]).collect();
    warp_to_crop(&hwc, size, size, 3, t, size)
}

/// `mask` (size x size) resampled like [`warp_image`] with nearest-neighbour sampling (OpenCV's
/// `INTER_NEAREST` rounds the source coordinate); pixels from outside the crop become 1, i.e.
/// outside the face.
pub fn warp_mask(mask: &[f32], size: usize, t: &CropTransform) -> Result<Vec<f32>> {
    if mask.len() != size * size {
        return Err(SmirkError::shape(
            "mask",
            format!("{size}x{size}"),
            format!("{} values", mask.len()),
        ));
    }
    let mut out = vec![1.0f32; size * size];
    for r in 0..size {
        for c in 0..size {
            let q = t.to_image([c as f64, r as f64]);
            let (x, y) = ((q[0] + 0.5).floor(), (q[1] + 0.5).floor());
            if x >= 0.0 && y >= 0.0 && x < size as f64 && y < size as f64 {
                out[r * size + c] = mask[y as usize * size + x as usize];
            }
        }
    }
    Ok(out)
}
#[cfg(test)]
mod tests {
    use super::*;
    use crate::augment::pattern;

    #[test]
    fn rotation_by_90_degrees() {
        // Counter-clockwise on screen about c = 4: (x, y) → (y, 8 − x).
        let s = 9;
        let n = s * s;
        let img = pattern(s);
        let mut mask = vec![1.0f32; n];
        mask[2 * s + 6] = 0.0; // (x 6, y 2)
        let mut pts = vec![[6.0f32, 2.0], [4.0, 4.0], [0.0, 8.0]];
        let mut out = img.clone();
        let r = ShiftScaleRotate {
            angle_deg: 90.0,
            ..ShiftScaleRotate::IDENTITY
        };
        r.apply(s, &mut out, &mut mask, &mut [&mut pts]).unwrap();
        for (p, want) in pts.iter().zip([[2.0, 2.0], [4.0, 4.0], [8.0, 8.0]]) {
            assert!((p[0] - want[0]).abs() < 1e-5 && (p[1] - want[1]).abs() < 1e-5);
        }
        for c in 0..3 {
            for y in 0..s {
                for x in 0..s {
                    // dst(x', y') = src(x = 8 − y', y = x').
                    let want = img[c * n + x * s + (8 - y)];
                    assert!((out[c * n + y * s + x] - want).abs() < 1e-5);
                }
            }
        }
        let holes: Vec<usize> = (0..n).filter(|&k| mask[k] == 0.0).collect();
        assert_eq!(holes, [2 * s + 2]);
    }

    #[test]
    fn pure_shift_and_identity() {
        let s = 8;
        let n = s * s;
        let img = pattern(s);
        let mut mask = vec![0.0f32; n];
        let mut pts = vec![[1.0f32, 1.5]];
        let mut out = img.clone();
        // dx = 0.25 of 8 pixels: everything moves 2 pixels right.
        let shift = ShiftScaleRotate {
            dx: 0.25,
            ..ShiftScaleRotate::IDENTITY
        };
        shift
            .apply(s, &mut out, &mut mask, &mut [&mut pts])
            .unwrap();
        assert_eq!(pts, [[3.0, 1.5]]);
        for c in 0..3 {
            for y in 0..s {
                for x in 0..s {
                    let (want, want_mask) = if x < 2 {
                        (0.0, 1.0)
                    } else {
                        (img[c * n + y * s + x - 2], 0.0)
                    };
                    assert!((out[c * n + y * s + x] - want).abs() < 1e-6);
                    assert_eq!(mask[y * s + x], want_mask);
                }
            }
        }
        // The identity leaves all three exactly as they were.
        let mut out = img.clone();
        let orig_mask: Vec<f32> = (0..n).map(|k| (k % 3 == 0) as u8 as f32).collect();
        let mut mask = orig_mask.clone();
        let mut pts = vec![[1.25f32, 7.0], [-3.0, 100.0]];
        ShiftScaleRotate::IDENTITY
            .apply(s, &mut out, &mut mask, &mut [&mut pts])
            .unwrap();
        assert_eq!(out, img);
        assert_eq!(mask, orig_mask);
        assert_eq!(pts, [[1.25, 7.0], [-3.0, 100.0]]);
    }

    #[test]
    fn scale_about_the_centre() {
        // Scale 2 about c = 3.5 (size 8): (x, y) → (2x − 3.5, 2y − 3.5).
        let t = ShiftScaleRotate {
            scale: 2.0,
            ..ShiftScaleRotate::IDENTITY
        }
        .transform(8);
        let p = t.to_crop([5.0, 1.0]);
        assert!((p[0] - 6.5).abs() < 1e-12 && (p[1] + 1.5).abs() < 1e-12);
    }
}

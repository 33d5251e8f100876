//! Face cropping (the official `demo.py`'s `crop_face`): the similarity transform from a photo to
//! SMIRK's 224 crop, the warp that makes the crop, and the inverse warp that pastes a render back
//! onto the photo.
//!
//! Matches the official `crop_face` (box from landmark min/max, `size = int(mean side · scale)`,
//! corners → (0, 0), (0, 223), (223, 0), skimage `estimate_transform('similarity')`) and
//! skimage `warp(order=1, mode='constant', cval=0)`: pixel `(row r, col c)` has its centre at
//! the integer coordinate `(x = c, y = r)`, bilinear interpolation, zero outside the image.
//! Computed in f64 like skimage, so that the uint8 truncation of the official crop agrees.

mod paste;
#[cfg(test)]
mod tests;
mod warp;

pub use paste::*;
pub use warp::*;

use crate::error::{Result, SmirkError};
use crate::io::image::{Photo, byte_value, to_byte};
#[cfg(doc)]
use crate::io::image::{Pixels, RgbImage};

/// Box scale used at inference (`scale=1.4`).
pub const INFERENCE_SCALE: f64 = 1.4;

/// A similarity transform from photo pixels to crop pixels: `to_crop(p) = matrix · [p, 1]`
/// (skimage's `tform.params`; the last row is `[0, 0, 1]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CropTransform {
    pub matrix: [[f64; 3]; 3],
}

impl CropTransform {
    /// SMIRK's crop of the box around `landmarks` (photo pixels, `N x 2`): a square of side
    /// `int(((right − left) + (bottom − top))/2 · scale)` centred on the box, mapped onto a
    /// `size x size` crop. `scale` is f64 like Python's float, so that the truncation agrees
    /// (200 · 1.4 is 280 in f64 but 279.99998 with an f32 1.4).
    ///
    /// Errors: no landmarks, non-finite landmarks or scale, or a degenerate (zero-size) box.
    pub fn from_landmarks(landmarks: &[[f32; 2]], scale: f64, size: usize) -> Result<Self> {
        if landmarks.is_empty() {
            return Err(SmirkError::Invalid("no landmarks to crop around".into()));
        }
        if let Some(k) = landmarks
            .iter()
            .position(|p| !(p[0].is_finite() && p[1].is_finite()))
        {
            return Err(SmirkError::Invalid(format!(
                "landmark {k} is {:?}",
                landmarks[k]
            )));
        }
        if !(scale.is_finite() && scale > 0.0) || size < 2 {
            return Err(SmirkError::Invalid(format!(
                "crop scale {scale} / size {size}"
            )));
        }
        let fold = |f: fn(f32, f32) -> f32, c: usize, init: f32| {
            landmarks.iter().map(|p| p[c]).fold(init, f) as f64
        };
        let (left, right) = (
            fold(f32::min, 0, f32::INFINITY),
            fold(f32::max, 0, f32::NEG_INFINITY),
        );
        let (top, bottom) = (
            fold(f32::min, 1, f32::INFINITY),
            fold(f32::max, 1, f32::NEG_INFINITY),
        );
        let old_size = (right - left + bottom - top) / 2.0;
        let centre = [right - (right - left) / 2.0, bottom - (bottom - top) / 2.0];
        let side = (old_size * scale).trunc();
        if side < 1.0 {
            return Err(SmirkError::Invalid(format!(
                "landmark box of side {side} px is too small to crop"
            )));
        }
        let h = side / 2.0;
        let src = [
            [centre[0] - h, centre[1] - h],
            [centre[0] - h, centre[1] + h],
            [centre[0] + h, centre[1] - h],
        ];
        let e = (size - 1) as f64;
        Self::estimate_similarity(&src, &[[0.0, 0.0], [0.0, e], [e, 0.0]])
    }

    /// Least-squares similarity (rotation, uniform scale, translation; no reflection) taking
    /// `src` to `dst`, as skimage's Umeyama estimate; exact for SMIRK's three box corners.
    ///
    /// Errors: fewer than 2 or unequal numbers of points, non-finite points, or coincident `src`.
    pub fn estimate_similarity(src: &[[f64; 2]], dst: &[[f64; 2]]) -> Result<Self> {
        if src.len() != dst.len() || src.len() < 2 {
            return Err(SmirkError::shape(
                "similarity points",
                format!("{} x 2 (≥ 2)", src.len()),
                format!("{} x 2", dst.len()),
            ));
        }
        if src.iter().chain(dst).flatten().any(|v| !v.is_finite()) {
            return Err(SmirkError::Invalid(
                "similarity points are not finite".into(),
            ));
        }
        let n = src.len() as f64;
        let mean = |p: &[[f64; 2]]| {
            let s = p.iter().fold([0.0, 0.0], |a, q| [a[0] + q[0], a[1] + q[1]]);
            [s[0] / n, s[1] / n]
        };
        let (ms, md) = (mean(src), mean(dst));
        // For 2D, the optimal scaled rotation is [[a, −b], [b, a]] with these sums (the complex
        // least-squares solution, equal to Umeyama's with det > 0).
        let (mut num_a, mut num_b, mut den) = (0.0, 0.0, 0.0);
        for (p, q) in src.iter().zip(dst) {
            let (px, py) = (p[0] - ms[0], p[1] - ms[1]);
            let (qx, qy) = (q[0] - md[0], q[1] - md[1]);
            num_a += px * qx + py * qy;
            num_b += px * qy - py * qx;
            den += px * px + py * py;
        }
        if den <= 0.0 {
            return Err(SmirkError::Invalid(
                "similarity source points coincide".into(),
            ));
        }
        let (a, b) = (num_a / den, num_b / den);
        let tx = md[0] - (a * ms[0] - b * ms[1]);
        let ty = md[1] - (b * ms[0] + a * ms[1]);
        Ok(Self {
            matrix: [[a, -b, tx], [b, a, ty], [0.0, 0.0, 1.0]],
        })
    }

    /// The inverse transform (crop pixels → photo pixels).
    pub fn inverse(&self) -> Self {
        let m = &self.matrix;
        let det = m[0][0] * m[1][1] - m[0][1] * m[1][0];
        let (a, b, c, d) = (m[1][1] / det, -m[0][1] / det, -m[1][0] / det, m[0][0] / det);
        let tx = -(a * m[0][2] + b * m[1][2]);
        let ty = -(c * m[0][2] + d * m[1][2]);
        Self {
            matrix: [[a, b, tx], [c, d, ty], [0.0, 0.0, 1.0]],
        }
    }

    /// A photo pixel `(x, y)` in crop pixels.
    pub fn to_crop(&self, p: [f64; 2]) -> [f64; 2] {
        apply(&self.matrix, p)
    }

    /// A crop pixel `(x, y)` in photo pixels.
    pub fn to_image(&self, p: [f64; 2]) -> [f64; 2] {
        apply(&self.inverse().matrix, p)
    }

    /// Photo-pixel points (`N x 2`) in crop pixels (the official `tform.params · [p, 1]`).
    pub fn points_to_crop(&self, points: &[[f32; 2]]) -> Vec<[f32; 2]> {
        map_points(&self.matrix, points)
    }

    /// Crop pixels per photo pixel (the similarity's scale; SMIRK's crops do not rotate).
    pub fn scale(&self) -> f64 {
        self.matrix[0][0].hypot(self.matrix[1][0])
    }

    /// Crop-pixel points (`N x 2`) in photo pixels.
    pub fn points_to_image(&self, points: &[[f32; 2]]) -> Vec<[f32; 2]> {
        map_points(&self.inverse().matrix, points)
    }
}

fn apply(m: &[[f64; 3]; 3], p: [f64; 2]) -> [f64; 2] {
    [
        m[0][0] * p[0] + m[0][1] * p[1] + m[0][2],
        m[1][0] * p[0] + m[1][1] * p[1] + m[1][2],
    ]
}

fn map_points(m: &[[f64; 3]; 3], points: &[[f32; 2]]) -> Vec<[f32; 2]> {
    points
        .iter()
        .map(|p| apply(m, [p[0] as f64, p[1] as f64]))
        .map(|q| [q[0] as f32, q[1] as f32])
        .collect()
}

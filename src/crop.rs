//! Face cropping (SPEC §7): the similarity transform from a photo to SMIRK's 224 crop, the warp
//! that makes the crop, and the inverse warp that pastes a render back onto the photo.
//!
//! Matches the official `crop_face` (box from landmark min/max, `size = int(mean side · scale)`,
//! corners → (0, 0), (0, 223), (223, 0), skimage `estimate_transform('similarity')`) and
//! skimage `warp(order=1, mode='constant', cval=0)`: pixel `(row r, col c)` has its centre at
//! the integer coordinate `(x = c, y = r)`, bilinear interpolation, zero outside the image.
//! Computed in f64 like skimage, so that the uint8 truncation of the official crop agrees.

use crate::error::{Result, SmirkError};
use crate::image_io::{Photo, byte_value, to_byte};
#[cfg(doc)]
use crate::image_io::{Pixels, RgbImage};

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

/// Crops an HWC image (`height x width x channels`, any range) to `size x size`, returning
/// CHW f32 in the input's range: skimage `warp(image, tform.inverse, order=1)`.
pub fn warp_to_crop(
    image: &[f32],
    width: usize,
    height: usize,
    channels: usize,
    tform: &CropTransform,
    size: usize,
) -> Result<Vec<f32>> {
    check_hwc(image.len(), width, height, channels)?;
    Ok(warp(
        |i| image[i] as f64,
        width,
        height,
        channels,
        channels,
        tform,
        size,
    ))
}

/// SMIRK's crop of an 8-bit RGB photo (HWC): the bilinear warp truncated to uint8 like the
/// official `warp(...).astype(np.uint8)`, then scaled to [0, 1]; CHW f32, 3 x size x size.
/// The photo is read as bytes where it is sampled (widening a whole 12-megapixel photo to f32
/// first cost 144 MB and more time than the crop).
pub fn crop_rgb8(
    image: &[u8],
    width: usize,
    height: usize,
    tform: &CropTransform,
    size: usize,
) -> Result<Vec<f32>> {
    check_hwc(image.len(), width, height, 3)?;
    Ok(crop_bytes(|i| image[i], width, height, 3, tform, size))
}

/// [`crop_rgb8`] of a photo: of `image.to_u8()` for an [`RgbImage`], each tap's byte made where
/// it is read instead of the whole photo's first (a crop reads ~600 k of a 2048² photo's
/// 12.6 M values); of the bytes themselves for [`Pixels`] (RGB or RGBA).
pub fn crop_photo<'a>(
    photo: impl Into<Photo<'a>>,
    tform: &CropTransform,
    size: usize,
) -> Result<Vec<f32>> {
    Ok(match photo.into() {
        Photo::Float(image) => {
            check_hwc(image.data.len(), image.width, image.height, 3)?;
            let (w, h) = (image.width, image.height);
            crop_bytes(|i| to_byte(image.data[i]), w, h, 3, tform, size)
        }
        Photo::Bytes(p) => {
            let data = p.data();
            let (w, h, stride) = (p.width(), p.height(), p.channels());
            crop_bytes(|i| data[i], w, h, stride, tform, size)
        }
    })
}

/// The crop of an HWC photo of bytes read through `at`, `stride` bytes a pixel (its first three
/// RGB).
fn crop_bytes(
    at: impl Fn(usize) -> u8,
    width: usize,
    height: usize,
    stride: usize,
    tform: &CropTransform,
    size: usize,
) -> Vec<f32> {
    let mut out = warp(|i| at(i) as f64, width, height, stride, 3, tform, size);
    for v in out.iter_mut() {
        // `v.trunc().clamp(0, 255)` for every v but NaN, which a warp of bytes never gives.
        *v = (*v as i32).clamp(0, 255) as f32 / 255.0;
    }
    out
}

/// [`warp_to_crop`] reading the image through `at` (an HWC index → its value), `stride` values
/// a pixel of which the first `channels` are warped.
fn warp(
    at: impl Fn(usize) -> f64,
    width: usize,
    height: usize,
    stride: usize,
    channels: usize,
    tform: &CropTransform,
    size: usize,
) -> Vec<f32> {
    let inv = tform.inverse().matrix;
    let n = size * size;
    let mut out = vec![0.0f32; channels * n];
    let mut put = |k: usize, taps: Taps| {
        for ch in 0..channels {
            out[ch * n + k] = taps.sample(&at, ch) as f32;
        }
    };
    if inv[0][1] == 0.0 && inv[1][0] == 0.0 {
        // Unrotated (every crop of landmarks, a box or the test-time views): a column's taps
        // are the same on every row and a row's on every column (see `paste_each`).
        let cols: Vec<_> = (0..size)
            .map(|c| axis(inv[0][0] * c as f64 + inv[0][1] + inv[0][2], width))
            .collect();
        for r in 0..size {
            let (rows, dr) = axis(inv[1][1] * r as f64 + inv[1][0] + inv[1][2], height);
            for (c, &(cols, dc)) in cols.iter().enumerate() {
                put(
                    r * size + c,
                    Taps::of_axes(rows, cols, dr, dc, width, stride),
                );
            }
        }
        return out;
    }
    for r in 0..size {
        for c in 0..size {
            let [x, y] = apply(&inv, [c as f64, r as f64]);
            put(r * size + c, Taps::new(width, height, stride, x, y));
        }
    }
    out
}

/// skimage's bilinear sample at `(x, y)`: the four neighbours `floor/ceil` (top left, top
/// right, bottom left, bottom right; the HWC index of their first channel, `None` outside the
/// image, which reads 0) and the fractions `dr`, `dc`.
struct Taps {
    at: [Option<usize>; 4],
    dr: f64,
    dc: f64,
}

impl Taps {
    fn new(width: usize, height: usize, channels: usize, x: f64, y: f64) -> Taps {
        let ((minr, maxr), (minc, maxc)) = (floor_ceil(y), floor_ceil(x));
        let idx = |rr: f64, cc: f64| {
            (rr >= 0.0 && cc >= 0.0 && rr < height as f64 && cc < width as f64)
                .then(|| (rr as usize * width + cc as usize) * channels)
        };
        Taps {
            at: [
                idx(minr, minc),
                idx(minr, maxc),
                idx(maxr, minc),
                idx(maxr, maxc),
            ],
            dr: y - minr,
            dc: x - minc,
        }
    }

    /// [`Taps::new`] from its two axes ([`axis`]) of an image `width` wide, `stride` values a
    /// pixel.
    fn of_axes(
        [r0, r1]: [Option<usize>; 2],
        [c0, c1]: [Option<usize>; 2],
        dr: f64,
        dc: f64,
        width: usize,
        stride: usize,
    ) -> Taps {
        let at = |r: Option<usize>, c: Option<usize>| Some((r? * width + c?) * stride);
        Taps {
            at: [at(r0, c0), at(r0, c1), at(r1, c0), at(r1, c1)],
            dr,
            dc,
        }
    }

    /// Channel `ch` of the sample, the image read through `at` (an HWC index → its value).
    fn sample(&self, at: impl Fn(usize) -> f64, ch: usize) -> f64 {
        let v = |k: usize| self.at[k].map_or(0.0, |i| at(i + ch));
        let top = (1.0 - self.dc) * v(0) + self.dc * v(1);
        let bottom = (1.0 - self.dc) * v(2) + self.dc * v(3);
        (1.0 - self.dr) * top + self.dr * bottom
    }

    /// [`Taps::sample`] of all four channels of the taps' values `px` (0 outside the image),
    /// fetched once.
    fn sample4(&self, px: &[[f32; 4]; 4]) -> [f32; 4] {
        let (dr, dc) = (self.dr, self.dc);
        // A plain loop: `array::map`'s closure was not inlined (wasm), a call a photo pixel.
        let mut out = [0.0; 4];
        for (c, o) in out.iter_mut().enumerate() {
            let v = |k: usize| px[k][c] as f64;
            let top = (1.0 - dc) * v(0) + dc * v(1);
            let bottom = (1.0 - dc) * v(2) + dc * v(3);
            *o = ((1.0 - dr) * top + dr * bottom) as f32;
        }
        out
    }
}

/// `(x.floor(), x.ceil())` without libm's calls (x86_64's baseline has no rounding
/// instruction; four calls a crop pixel were most of the crop), the same values for every x
/// (bit for bit but the ceiling of x in (−1, 0): +0.0 where libm gives −0.0, which
/// [`Taps::new`] only compares and casts).
fn floor_ceil(x: f64) -> (f64, f64) {
    if x.is_nan() || x.abs() >= 4.0e15 {
        // Whole already, infinite or NaN.
        return (x.floor(), x.ceil());
    }
    let t = x as i64 as f64;
    match t.partial_cmp(&x) {
        Some(std::cmp::Ordering::Equal) => (x, x),
        Some(std::cmp::Ordering::Greater) => (t - 1.0, t),
        _ => (t, t + 1.0),
    }
}

/// Pastes a crop back onto its photo: for every photo pixel the crop's `rgb · alpha` and `alpha`
/// are sampled bilinearly at `to_crop(pixel)` (zero outside the crop), and the photo is blended
/// as `photo · (1 − α) + (rgb · α)` (premultiplied, so silhouettes don't darken).
///
/// `photo`: HWC f32 (`height x width x 3`); `crop_rgb`: CHW `3 x size x size` in the same range;
/// `alpha`: `size x size` in [0, 1] (e.g. the render mask). Returns HWC like `photo`.
pub fn paste_to_image(
    photo: &[f32],
    width: usize,
    height: usize,
    crop_rgb: &[f32],
    alpha: &[f32],
    size: usize,
    tform: &CropTransform,
) -> Result<Vec<f32>> {
    check_hwc(photo.len(), width, height, 3)?;
    check_paste(crop_rgb, alpha, size)?;
    let mut out = photo.to_vec();
    paste_each(width, height, crop_rgb, alpha, size, tform, |k, x| {
        let o = &mut out[3 * k..3 * k + 3];
        for c in 0..3 {
            o[c] = o[c] * (1.0 - x[3]) + x[c];
        }
    });
    Ok(out)
}

/// [`paste_to_image`] of a photo as interleaved opaque RGBA bytes: what `paste_to_image(...)`
/// then [`RgbImage::to_rgba8`] give for its floats, without the photo-sized float copy (and
/// for [`Pixels`], without the photo as floats at all).
pub fn paste_to_rgba8<'a>(
    photo: impl Into<Photo<'a>>,
    crop_rgb: &[f32],
    alpha: &[f32],
    size: usize,
    tform: &CropTransform,
) -> Result<Vec<u8>> {
    let photo = photo.into();
    let (width, height) = (photo.width(), photo.height());
    check_paste(crop_rgb, alpha, size)?;
    // The pasted byte of channel `c` of pixel `k`, whose value is `v`.
    let blend = |v: f32, x: [f32; 4], c: usize| to_byte(v * (1.0 - x[3]) + x[c]);
    Ok(match photo {
        Photo::Float(image) => {
            check_hwc(image.data.len(), width, height, 3)?;
            let mut out = image.to_rgba8();
            paste_each(width, height, crop_rgb, alpha, size, tform, |k, x| {
                for c in 0..3 {
                    out[4 * k + c] = blend(image.data[3 * k + c], x, c);
                }
            });
            out
        }
        Photo::Bytes(p) => {
            let (data, stride) = (p.data(), p.channels());
            let mut out;
            if stride == 4 {
                out = data.to_vec();
                out.chunks_exact_mut(4).for_each(|o| o[3] = 255);
            } else {
                out = vec![255u8; width * height * 4];
                for (o, px) in out.chunks_exact_mut(4).zip(data.chunks_exact(3)) {
                    (o[0], o[1], o[2]) = (px[0], px[1], px[2]);
                }
            }
            paste_each(width, height, crop_rgb, alpha, size, tform, |k, x| {
                for c in 0..3 {
                    out[4 * k + c] = blend(byte_value(data[stride * k + c]), x, c);
                }
            });
            out
        }
    })
}

fn check_paste(crop_rgb: &[f32], alpha: &[f32], size: usize) -> Result<()> {
    let n = size * size;
    if crop_rgb.len() != 3 * n || alpha.len() != n {
        return Err(SmirkError::shape(
            "crop to paste",
            format!("3x{size}x{size} + {size}x{size}"),
            format!("{} + {} values", crop_rgb.len(), alpha.len()),
        ));
    }
    Ok(())
}

/// The paste's per-pixel work: for each photo pixel whose crop position lies in the open square
/// (−1, size)², `put(pixel index, [r·α, g·α, b·α, α])` sampled bilinearly from the
/// premultiplied crop (as f32) — except where every tap has α = 0, whose sample is 0 (for a
/// finite crop) and which `put` would leave as it is (a −0.0 photo value aside, which adding
/// that 0 made +0.0): only crop positions within a pixel of the box of nonzero α are visited,
/// only the photo pixels that can map there ([`footprint`]), and those whose taps all have
/// α = 0 are skipped.
fn paste_each(
    width: usize,
    height: usize,
    crop_rgb: &[f32],
    alpha: &[f32],
    size: usize,
    tform: &CropTransform,
    mut put: impl FnMut(usize, [f32; 4]),
) {
    let n = size * size;
    // Premultiplied crop, a pixel's channels together with alpha as a fourth.
    let rgba: Vec<[f32; 4]> = (0..n)
        .map(|k| {
            let a = alpha[k];
            [
                crop_rgb[k] * a,
                crop_rgb[n + k] * a,
                crop_rgb[2 * n + k] * a,
                a,
            ]
        })
        .collect();
    // Columns and rows of nonzero α (NaN counts), as the open range of positions whose taps
    // reach them.
    let (mut lo, mut hi) = ([size; 2], [0usize; 2]);
    for (k, _) in alpha.iter().enumerate().filter(|(_, a)| **a != 0.0) {
        let (c, r) = (k % size, k / size);
        (lo, hi) = ([lo[0].min(c), lo[1].min(r)], [hi[0].max(c), hi[1].max(r)]);
    }
    if lo[0] > hi[0] {
        return;
    }
    let (qlo, qhi) = (lo.map(|v| v as f64 - 1.0), hi.map(|v| v as f64 + 1.0));
    let (xs, ys) = footprint(tform, [qlo, qhi], width, height);
    let mut visit = |k: usize, taps: Taps| {
        let tap = |t: Option<usize>| t.map_or([0.0; 4], |i| rgba[i]);
        let px = [
            tap(taps.at[0]),
            tap(taps.at[1]),
            tap(taps.at[2]),
            tap(taps.at[3]),
        ];
        // Inside the box too, many of the photo pixels are not the face's.
        if px.iter().any(|p| p[3] != 0.0) {
            put(k, taps.sample4(&px));
        }
    };
    let m = tform.matrix;
    if m[0][1] == 0.0 && m[1][0] == 0.0 {
        // Unrotated (every crop of landmarks or a box): `to_crop`'s x is `(m00·x + m01·y) +
        // m02`, and `m01·y` is the same ±0 for every row y ≥ 0 (so `m01` itself), likewise for
        // y — so a column's taps are found once for all rows, and a row's once.
        let cols: Vec<_> = xs
            .clone()
            .map(|x| axis_taps(m[0][0] * x as f64 + m[0][1] + m[0][2], qlo[0], qhi[0], size))
            .collect();
        for y in ys {
            let qy = m[1][1] * y as f64 + m[1][0] + m[1][2];
            let Some((rows, dr)) = axis_taps(qy, qlo[1], qhi[1], size) else {
                continue;
            };
            for (x, col) in xs.clone().zip(&cols) {
                let Some((cols, dc)) = *col else {
                    continue;
                };
                visit(y * width + x, Taps::of_axes(rows, cols, dr, dc, size, 1));
            }
        }
        return;
    }
    for y in ys {
        for x in xs.clone() {
            let q = tform.to_crop([x as f64, y as f64]);
            if q[0] <= qlo[0] || q[1] <= qlo[1] || q[0] >= qhi[0] || q[1] >= qhi[1] {
                continue;
            }
            visit(y * width + x, Taps::new(size, size, 1, q[0], q[1]));
        }
    }
}

/// One axis of a [`Taps`] of a `size`-long axis at `q`: the two taps (`None` outside) and the
/// fraction; `None` where `q` is not in the open range `(lo, hi)`.
fn axis_taps(q: f64, lo: f64, hi: f64, size: usize) -> Option<([Option<usize>; 2], f64)> {
    // Not `lo < q < hi`: a NaN position is not outside (as `paste_each`'s test of it).
    (!(q <= lo || q >= hi)).then(|| axis(q, size))
}

/// One axis of [`Taps::new`] at `q` on a `len`-long axis: the two taps (`None` outside) and
/// the fraction.
fn axis(q: f64, len: usize) -> ([Option<usize>; 2], f64) {
    let (a, b) = floor_ceil(q);
    let idx = |v: f64| (v >= 0.0 && v < len as f64).then_some(v as usize);
    ([idx(a), idx(b)], q - a)
}

/// The photo pixels (columns, rows) that can map into the crop positions of the box
/// `[lo, hi]`: the bounding box of its corners in the photo, a pixel wider each side than
/// rounding could move them, clipped to the photo. The paste tests each of them; every other
/// pixel would fail that test (a face is a small part of a large photo: 2048² has 4.2 M pixels).
fn footprint(
    tform: &CropTransform,
    [lo, hi]: [[f64; 2]; 2],
    width: usize,
    height: usize,
) -> (std::ops::Range<usize>, std::ops::Range<usize>) {
    let corners = [
        [lo[0], lo[1]],
        [hi[0], lo[1]],
        [lo[0], hi[1]],
        [hi[0], hi[1]],
    ]
    .map(|c| tform.to_image(c));
    let span = |axis: usize, len: usize| {
        let (lo, hi) = corners
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), c| {
                (lo.min(c[axis]), hi.max(c[axis]))
            });
        if !(lo.is_finite() && hi.is_finite()) {
            return 0..len;
        }
        let lo = (lo.floor() - 1.0).clamp(0.0, len as f64) as usize;
        let hi = (hi.ceil() + 2.0).clamp(0.0, len as f64) as usize;
        lo..hi.max(lo)
    };
    (span(0, width), span(1, height))
}

fn check_hwc(len: usize, width: usize, height: usize, channels: usize) -> Result<()> {
    if width == 0 || height == 0 || len != width * height * channels {
        return Err(SmirkError::shape(
            "image",
            format!("{height}x{width}x{channels} (HWC)"),
            format!("{len} values"),
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::CROP_SIZE;
    use crate::image_io::{Pixels, RgbImage};

    #[test]
    fn box_corners_map_to_crop_corners() {
        let lm = [[100.0f32, 50.0], [300.0, 250.0], [200.0, 120.0]];
        let t = CropTransform::from_landmarks(&lm, 1.0, CROP_SIZE).unwrap();
        // Box 100..300 x 50..250: side 200, centre (200, 150).
        let c = t.to_crop([100.0, 50.0]);
        assert!(c[0].abs() < 1e-9 && c[1].abs() < 1e-9);
        let c = t.to_crop([300.0, 250.0]);
        assert!((c[0] - 223.0).abs() < 1e-9 && (c[1] - 223.0).abs() < 1e-9);
        // Scale truncates the side like the official int(old_size · scale).
        let t = CropTransform::from_landmarks(&lm, 1.4, CROP_SIZE).unwrap();
        assert!((t.matrix[0][0] - 223.0 / 280.0).abs() < 1e-12);
        assert!(t.matrix[0][1].abs() < 1e-12);
    }

    #[test]
    fn round_trip() {
        let t = CropTransform::estimate_similarity(
            &[[10.0, 20.0], [40.0, 25.0], [12.0, 70.0]],
            &[[0.0, 0.0], [30.0, 0.0], [0.0, 50.0]],
        )
        .unwrap();
        for p in [[0.0, 0.0], [123.5, -7.25], [1e3, 4e2]] {
            let q = t.to_image(t.to_crop(p));
            assert!((q[0] - p[0]).abs() < 1e-9 && (q[1] - p[1]).abs() < 1e-9);
        }
        // A pure rotation + scale + shift is recovered exactly.
        let (a, b) = (0.8f64, 0.6f64);
        let src = [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [3.0, 2.0]];
        let dst: Vec<[f64; 2]> = src
            .iter()
            .map(|p| {
                [
                    2.0 * (a * p[0] - b * p[1]) + 5.0,
                    2.0 * (b * p[0] + a * p[1]) - 1.0,
                ]
            })
            .collect();
        let t = CropTransform::estimate_similarity(&src, &dst).unwrap();
        assert!((t.matrix[0][0] - 1.6).abs() < 1e-12 && (t.matrix[1][0] - 1.2).abs() < 1e-12);
        assert!((t.matrix[0][2] - 5.0).abs() < 1e-12 && (t.matrix[1][2] + 1.0).abs() < 1e-12);
    }

    #[test]
    fn crop_of_a_known_pattern() {
        // Photo 64 x 48 whose pixel (x, y) holds (x, y, 7); a crop of the box 8..40 x 4..36.
        let (w, h) = (64usize, 48usize);
        let mut img = vec![0.0f32; w * h * 3];
        for y in 0..h {
            for x in 0..w {
                img[(y * w + x) * 3..(y * w + x) * 3 + 3]
                    .copy_from_slice(&[x as f32, y as f32, 7.0]);
            }
        }
        let lm = [[8.0f32, 4.0], [40.0, 36.0]];
        let t = CropTransform::from_landmarks(&lm, 1.0, 33).unwrap();
        let crop = warp_to_crop(&img, w, h, 3, &t, 33).unwrap();
        let n = 33 * 33;
        for r in 0..33 {
            for c in 0..33 {
                assert!((crop[r * 33 + c] - (8 + c) as f32).abs() < 1e-4);
                assert!((crop[n + r * 33 + c] - (4 + r) as f32).abs() < 1e-4);
                assert_eq!(crop[2 * n + r * 33 + c], 7.0);
            }
        }
        // Outside the photo the crop is zero; half a pixel out, half the value.
        let t = CropTransform::estimate_similarity(
            &[[-0.5, 0.0], [0.5, 0.0]],
            &[[0.0, 0.0], [1.0, 0.0]],
        )
        .unwrap();
        let crop = warp_to_crop(&img, w, h, 3, &t, 4).unwrap();
        assert!((crop[2 * 16] - 3.5).abs() < 1e-6);
        let t = CropTransform::estimate_similarity(
            &[[-10.0, 0.0], [-9.0, 0.0]],
            &[[0.0, 0.0], [1.0, 0.0]],
        )
        .unwrap();
        assert!(
            warp_to_crop(&img, w, h, 3, &t, 4)
                .unwrap()
                .iter()
                .all(|&v| v == 0.0)
        );
    }

    /// skimage's bilinear warp as first written here: libm's floor and ceil, every tap's bounds
    /// checked per channel, the photo widened to f32 first.
    fn warp_by_definition(
        image: &[f32],
        w: usize,
        h: usize,
        ch: usize,
        t: &CropTransform,
        size: usize,
    ) -> Vec<f32> {
        let inv = t.inverse().matrix;
        let n = size * size;
        let mut out = vec![0.0f32; ch * n];
        for r in 0..size {
            for c in 0..size {
                let [x, y] = apply(&inv, [c as f64, r as f64]);
                let (minr, minc, maxr, maxc) = (y.floor(), x.floor(), y.ceil(), x.ceil());
                let (dr, dc) = (y - minr, x - minc);
                let get = |rr: f64, cc: f64, k: usize| {
                    if rr < 0.0 || cc < 0.0 || rr >= h as f64 || cc >= w as f64 {
                        0.0
                    } else {
                        image[(rr as usize * w + cc as usize) * ch + k] as f64
                    }
                };
                for k in 0..ch {
                    let top = (1.0 - dc) * get(minr, minc, k) + dc * get(minr, maxc, k);
                    let bottom = (1.0 - dc) * get(maxr, minc, k) + dc * get(maxr, maxc, k);
                    out[k * n + r * size + c] = ((1.0 - dr) * top + dr * bottom) as f32;
                }
            }
        }
        out
    }

    #[test]
    fn warps_match_their_definition_bit_for_bit() {
        let (w, h) = (37usize, 29usize);
        let bytes: Vec<u8> = (0..w * h * 3).map(|i| (i * 7919 % 256) as u8).collect();
        let floats: Vec<f32> = bytes.iter().map(|&b| b as f32 - 100.0).collect();
        // Boxes inside, across the border, outside; on whole-pixel and fractional grids
        // (unrotated, as every crop of landmarks); and turned ones.
        let boxes = [
            [[3.0f32, 2.0], [30.0, 25.0]],
            [[-6.5, -4.25], [20.0, 14.0]],
            [[10.0, 8.0], [50.0, 40.0]],
            [[0.0, 0.0], [36.0, 28.0]],
            [[-40.0, -30.0], [-10.0, -5.0]],
            [[5.3, 7.9], [11.1, 14.2]],
        ]
        .iter()
        .enumerate()
        .map(|(i, lm)| CropTransform::from_landmarks(lm, 1.0 + 0.1 * i as f64, 24).unwrap());
        let turned = [
            ([[4.0, 3.0], [30.0, 20.0]], [[0.0, 0.0], [23.0, 0.0]]),
            ([[30.0, 2.0], [2.0, 27.0]], [[0.0, 0.0], [23.0, 0.0]]),
            ([[-5.0, 10.0], [12.0, -3.0]], [[0.0, 0.0], [23.0, 0.0]]),
        ]
        .map(|(src, dst)| CropTransform::estimate_similarity(&src, &dst).unwrap());
        for (i, t) in boxes.chain(turned).enumerate() {
            let as_f32: Vec<f32> = bytes.iter().map(|&b| b as f32).collect();
            let want: Vec<f32> = warp_by_definition(&as_f32, w, h, 3, &t, 24)
                .iter()
                .map(|v| v.trunc().clamp(0.0, 255.0) / 255.0)
                .collect();
            let got = crop_rgb8(&bytes, w, h, &t, 24).unwrap();
            assert!(
                got.iter()
                    .zip(&want)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "box {i}"
            );
            let want = warp_by_definition(&floats, w, h, 3, &t, 24);
            let got = warp_to_crop(&floats, w, h, 3, &t, 24).unwrap();
            assert!(
                got.iter()
                    .zip(&want)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "box {i}"
            );
        }
        for x in [
            -2.5,
            -1.0,
            -0.5,
            -0.0,
            0.0,
            0.25,
            1.0,
            7.75,
            1e16,
            -1e16,
            f64::INFINITY,
        ] {
            let (f, c) = floor_ceil(x);
            assert_eq!((f.to_bits(), c), (x.floor().to_bits(), x.ceil()), "{x}");
        }
        let (f, c) = floor_ceil(f64::NAN);
        assert!(f.is_nan() && c.is_nan());
    }

    #[test]
    fn rgb8_crop_truncates() {
        let img = [10u8, 20, 30, 11, 21, 31];
        let t = CropTransform::estimate_similarity(
            &[[0.0, 0.0], [1.0, 0.0]],
            &[[0.0, 0.0], [2.0, 0.0]],
        )
        .unwrap();
        let crop = crop_rgb8(&img, 2, 1, &t, 2).unwrap();
        // Crop column 1 samples x = 0.5: 10.5 → 10.
        assert_eq!(crop[1], 10.0 / 255.0);
    }

    #[test]
    fn paste_puts_the_crop_back() {
        let (w, h) = (40usize, 30usize);
        let photo = vec![0.25f32; w * h * 3];
        let lm = [[10.0f32, 5.0], [30.0, 25.0]];
        let size = 21;
        let t = CropTransform::from_landmarks(&lm, 1.0, size).unwrap();
        let rgb = vec![1.0f32; 3 * size * size];
        let mut alpha = vec![0.0f32; size * size];
        for r in 5..15 {
            for c in 5..15 {
                alpha[r * size + c] = 1.0;
            }
        }
        let out = paste_to_image(&photo, w, h, &rgb, &alpha, size, &t).unwrap();
        // Crop (c, r) = photo (10 + c, 5 + r): inside the alpha square is 1, far outside 0.25.
        assert_eq!(out[3 * (12 * w + 20)], 1.0);
        assert_eq!(out[3 * (2 * w + 2)], 0.25);
        assert_eq!(out[3 * (5 * w + 10)], 0.25);
    }

    #[test]
    fn paste_tests_only_the_footprint_and_changes_nothing_else() {
        // Every photo pixel tested, as first written.
        fn paste_everywhere(
            photo: &[f32],
            w: usize,
            h: usize,
            rgb: &[f32],
            alpha: &[f32],
            size: usize,
            t: &CropTransform,
        ) -> Vec<f32> {
            let n = size * size;
            let mut rgba = vec![0.0f32; 4 * n];
            for k in 0..n {
                for c in 0..3 {
                    rgba[4 * k + c] = rgb[c * n + k] * alpha[k];
                }
                rgba[4 * k + 3] = alpha[k];
            }
            let mut out = photo.to_vec();
            for y in 0..h {
                for x in 0..w {
                    let q = t.to_crop([x as f64, y as f64]);
                    if q[0] <= -1.0 || q[1] <= -1.0 || q[0] >= size as f64 || q[1] >= size as f64 {
                        continue;
                    }
                    let taps = Taps::new(size, size, 4, q[0], q[1]);
                    let px: Vec<f64> = (0..4).map(|c| taps.sample(|i| rgba[i] as f64, c)).collect();
                    let a = px[3] as f32;
                    for c in 0..3 {
                        let o = &mut out[3 * (y * w + x) + c];
                        *o = *o * (1.0 - a) + px[c] as f32;
                    }
                }
            }
            out
        }
        let (w, h, size) = (61usize, 47usize, 16usize);
        let photo: Vec<f32> = (0..w * h * 3)
            .map(|i| (i * 37 % 101) as f32 / 100.0)
            .collect();
        let rgb: Vec<f32> = (0..3 * size * size)
            .map(|i| (i * 13 % 17) as f32 / 16.0)
            .collect();
        // α scattered over the crop; in a box (as a render's mask), zeros inside it; nowhere.
        let scattered: Vec<f32> = (0..size * size).map(|i| (i * 7 % 5) as f32 / 4.0).collect();
        let boxed: Vec<f32> = (0..size * size)
            .map(|i| {
                let (r, c) = (i / size, i % size);
                let inside = (4..10).contains(&r) && (5..13).contains(&c) && i % 3 != 0;
                if inside {
                    (i % 4 + 1) as f32 / 4.0
                } else {
                    0.0
                }
            })
            .collect();
        let none = vec![0.0f32; size * size];
        // Upright, turned, scaled up and down, partly and wholly outside the photo.
        let transforms = [
            ([[10.0, 8.0], [30.0, 8.0]], [[0.0, 0.0], [15.0, 0.0]]),
            ([[20.0, 10.0], [34.0, 24.0]], [[0.0, 0.0], [15.0, 0.0]]),
            ([[50.0, 40.0], [40.0, 46.0]], [[0.0, 0.0], [15.0, 0.0]]),
            ([[-8.0, -6.0], [2.0, -6.0]], [[0.0, 0.0], [15.0, 0.0]]),
            ([[5.0, 5.0], [7.0, 5.5]], [[0.0, 0.0], [15.0, 0.0]]),
            ([[0.0, 0.0], [200.0, 0.0]], [[0.0, 0.0], [15.0, 0.0]]),
            ([[-90.0, -90.0], [-80.0, -90.0]], [[0.0, 0.0], [15.0, 0.0]]),
        ];
        for (alpha, (src, dst)) in [&scattered, &boxed, &none]
            .into_iter()
            .flat_map(|a| transforms.map(|t| (a, t)))
        {
            let alpha = &alpha[..];
            let t = CropTransform::estimate_similarity(&src, &dst).unwrap();
            let got = paste_to_image(&photo, w, h, &rgb, alpha, size, &t).unwrap();
            let want = paste_everywhere(&photo, w, h, &rgb, alpha, size, &t);
            assert!(
                got.iter()
                    .zip(&want)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{src:?}"
            );
            // As bytes: what the float paste then to_rgba8 give.
            let image = RgbImage {
                width: w,
                height: h,
                data: photo.clone(),
            };
            let want = RgbImage {
                width: w,
                height: h,
                data: want,
            }
            .to_rgba8();
            assert_eq!(
                paste_to_rgba8(&image, &rgb, alpha, size, &t).unwrap(),
                want,
                "{src:?}"
            );
            // And the crop of a float photo, its bytes made per tap: as of its to_u8().
            let mut odd = photo.clone();
            odd[..6].copy_from_slice(&[-0.5, 1.5, f32::NAN, 0.5, 1.0 / 255.0, 0.999]);
            let image = RgbImage {
                width: w,
                height: h,
                data: odd,
            };
            let want = crop_rgb8(&image.to_u8(), w, h, &t, size).unwrap();
            let got = crop_photo(&image, &t, size).unwrap();
            assert!(
                got.iter()
                    .zip(&want)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{src:?}"
            );
            // A photo of bytes, RGBA (alpha not read) and RGB, every byte value in it: its
            // crop and paste read in place are those of its floats.
            let rgba: Vec<u8> = (0..w * h * 4).map(|i| (i * 37 % 256) as u8).collect();
            let rgb8: Vec<u8> = rgba
                .chunks_exact(4)
                .flat_map(|p| [p[0], p[1], p[2]])
                .collect();
            let floats = RgbImage::from_u8(&rgba, w, h, 4).unwrap();
            let crop = crop_photo(&floats, &t, size).unwrap();
            let pasted = paste_to_rgba8(&floats, &rgb, alpha, size, &t).unwrap();
            for (bytes, channels) in [(&rgba, 4), (&rgb8, 3)] {
                let px = Pixels::with_channels(bytes, w, h, channels).unwrap();
                let got = crop_photo(px, &t, size).unwrap();
                assert!(
                    got.iter()
                        .zip(&crop)
                        .all(|(a, b)| a.to_bits() == b.to_bits()),
                    "{src:?} x{channels}"
                );
                let got = paste_to_rgba8(px, &rgb, alpha, size, &t).unwrap();
                assert_eq!(got, pasted, "{src:?} x{channels}");
            }
        }
    }

    #[test]
    fn bytes_read_back_as_themselves() {
        for c in 0..=255u8 {
            assert_eq!(to_byte(byte_value(c)), c);
        }
    }

    #[test]
    fn bad_input() {
        assert!(matches!(
            CropTransform::from_landmarks(&[[f32::NAN, 1.0]], 1.4, 224),
            Err(SmirkError::Invalid(_))
        ));
        assert!(matches!(
            CropTransform::from_landmarks(&[], 1.4, 224),
            Err(SmirkError::Invalid(_))
        ));
        assert!(matches!(
            CropTransform::from_landmarks(&[[1.0, 1.0], [1.0, 1.0]], 1.4, 224),
            Err(SmirkError::Invalid(_))
        ));
        let t = CropTransform::from_landmarks(&[[0.0, 0.0], [10.0, 10.0]], 1.0, 224).unwrap();
        assert!(matches!(
            warp_to_crop(&[0.0; 5], 2, 1, 3, &t, 4),
            Err(SmirkError::Shape { .. })
        ));
        assert!(matches!(
            crop_rgb8(&[0; 5], 2, 1, &t, 4),
            Err(SmirkError::Shape { .. })
        ));
    }
}

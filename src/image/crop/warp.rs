//! The crop cut out of a photo: skimage's `warp(order=1, mode='constant', cval=0)` through the
//! inverse similarity, on float RGB or on RGBA / RGB bytes.

use super::*;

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
pub(crate) fn crop_bytes(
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
pub(crate) fn warp(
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
pub(crate) struct Taps {
    pub(crate) at: [Option<usize>; 4],
    pub(crate) dr: f64,
    pub(crate) dc: f64,
}

impl Taps {
    pub(crate) fn new(width: usize, height: usize, channels: usize, x: f64, y: f64) -> Taps {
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
    pub(crate) fn of_axes(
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
    pub(crate) fn sample(&self, at: impl Fn(usize) -> f64, ch: usize) -> f64 {
        let v = |k: usize| self.at[k].map_or(0.0, |i| at(i + ch));
        let top = (1.0 - self.dc) * v(0) + self.dc * v(1);
        let bottom = (1.0 - self.dc) * v(2) + self.dc * v(3);
        (1.0 - self.dr) * top + self.dr * bottom
    }

    /// [`Taps::sample`] of all four channels of the taps' values `px` (0 outside the image),
    /// fetched once.
    pub(crate) fn sample4(&self, px: &[[f32; 4]; 4]) -> [f32; 4] {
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
pub(crate) fn floor_ceil(x: f64) -> (f64, f64) {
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

//! A crop-sized render pasted back onto the photo through the forward similarity.

use super::*;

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

pub(crate) fn check_paste(crop_rgb: &[f32], alpha: &[f32], size: usize) -> Result<()> {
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
pub(crate) fn paste_each(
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
pub(crate) fn axis_taps(
    q: f64,
    lo: f64,
    hi: f64,
    size: usize,
) -> Option<([Option<usize>; 2], f64)> {
    // Not `lo < q < hi`: a NaN position is not outside (as `paste_each`'s test of it).
    (!(q <= lo || q >= hi)).then(|| axis(q, size))
}

/// One axis of [`Taps::new`] at `q` on a `len`-long axis: the two taps (`None` outside) and
/// the fraction.
pub(crate) fn axis(q: f64, len: usize) -> ([Option<usize>; 2], f64) {
    let (a, b) = floor_ceil(q);
    let idx = |v: f64| (v >= 0.0 && v < len as f64).then_some(v as usize);
    ([idx(a), idx(b)], q - a)
}

/// The photo pixels (columns, rows) that can map into the crop positions of the box
/// `[lo, hi]`: the bounding box of its corners in the photo, a pixel wider each side than
/// rounding could move them, clipped to the photo. The paste tests each of them; every other
/// pixel would fail that test (a face is a small part of a large photo: 2048² has 4.2 M pixels).
pub(crate) fn footprint(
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

pub(crate) fn check_hwc(len: usize, width: usize, height: usize, channels: usize) -> Result<()> {
    if width == 0 || height == 0 || len != width * height * channels {
        return Err(SmirkError::shape(
            "image",
            format!("{height}x{width}x{channels} (HWC)"),
            format!("{len} values"),
        ));
    }
    Ok(())
}

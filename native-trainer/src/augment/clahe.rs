//! CLAHE as OpenCV computes it, on the luma.
//!
//! It equalises the luma `Y = 0.299 R + 0.587 G + 0.114 B` (albumentations uses LAB's L) and
//! adds the luma change to all three channels; tiles are an 8 x 8 grid of `size/8`-pixel cells
//! without OpenCV's border padding; histogram clipping, redistribution and the bilinear blend of
//! the tile mappings follow OpenCV.

use smirk::error::Result;

use super::check_image;
use super::colour::luma;

/// CLAHE on the luma (see the module notes): per-tile 256-bin histograms clipped at
/// `max(clip_limit · tile_area / 256, 1)`, the excess spread over all bins, mappings
/// `cdf · 255 / area` blended bilinearly between tile centres; the luma change is added to R, G
/// and B.
pub fn clahe(image: &mut [f32], size: usize, clip_limit: f32, tiles: usize) -> Result<()> {
    check_image(image, size)?;
    let n = size * size;
    let tiles = tiles.clamp(1, size);
    let bins: Vec<usize> = (0..n)
        .map(|k| (luma(image, n, k) * 255.0).round().clamp(0.0, 255.0) as usize)
        .collect();
    // Tile t covers [edge(t), edge(t + 1)).
    let edge = |t: usize| t * size / tiles;
    let mut luts = vec![[0.0f32; 256]; tiles * tiles];
    for ty in 0..tiles {
        for tx in 0..tiles {
            let mut hist = [0usize; 256];
            for y in edge(ty)..edge(ty + 1) {
                for x in edge(tx)..edge(tx + 1) {
                    hist[bins[y * size + x]] += 1;
                }
            }
            let area = (edge(ty + 1) - edge(ty)) * (edge(tx + 1) - edge(tx));
            luts[ty * tiles + tx] = tile_lut(&mut hist, area, clip_limit);
        }
    }
    // Continuous tile coordinate of a pixel: tile centres at integers.
    let tile_pos = |p: usize| -> (usize, usize, f32) {
        let cell = size as f32 / tiles as f32;
        let f = (p as f32 + 0.5) / cell - 0.5;
        let t0 = f.floor();
        let w = f - t0;
        let lo = (t0.max(0.0) as usize).min(tiles - 1);
        let hi = ((t0 + 1.0).max(0.0) as usize).min(tiles - 1);
        (lo, hi, w)
    };
    for y in 0..size {
        let (y0, y1, wy) = tile_pos(y);
        for x in 0..size {
            let (x0, x1, wx) = tile_pos(x);
            let k = y * size + x;
            let b = bins[k];
            let top = luts[y0 * tiles + x0][b] * (1.0 - wx) + luts[y0 * tiles + x1][b] * wx;
            let bottom = luts[y1 * tiles + x0][b] * (1.0 - wx) + luts[y1 * tiles + x1][b] * wx;
            let new_y = (top * (1.0 - wy) + bottom * wy) / 255.0;
            let delta = new_y - luma(image, n, k);
            for c in 0..3 {
                image[c * n + k] = (image[c * n + k] + delta).clamp(0.0, 1.0);
            }
        }
    }
    Ok(())
}

/// One tile's mapping (OpenCV's `CLAHE_CalcLut_Body`): clip, redistribute, cumulate, scale.
fn tile_lut(hist: &mut [usize; 256], area: usize, clip_limit: f32) -> [f32; 256] {
    let mut lut = [0.0f32; 256];
    if area == 0 {
        return lut;
    }
    let limit = ((clip_limit * area as f32 / 256.0) as usize).max(1);
    let mut clipped = 0;
    for h in hist.iter_mut() {
        if *h > limit {
            clipped += *h - limit;
            *h = limit;
        }
    }
    let (batch, residual) = (clipped / 256, clipped % 256);
    for h in hist.iter_mut() {
        *h += batch;
    }
    if let Some(step) = 256usize.checked_div(residual) {
        for k in (0..256).step_by(step.max(1)).take(residual) {
            hist[k] += 1;
        }
    }
    let scale = 255.0 / area as f32;
    let mut sum = 0usize;
    for (l, &h) in lut.iter_mut().zip(hist.iter()) {
        sum += h;
        *l = (sum as f32 * scale).round().min(255.0);
    }
    lut
}
#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clahe_stretches_a_low_contrast_gradient() {
        let s = 32;
        let n = s * s;
        // Grey ramp from 0.4 to 0.5 across x.
        let mut img: Vec<f32> = (0..3 * n)
            .map(|i| 0.4 + 0.1 * ((i % n) % s) as f32 / (s - 1) as f32)
            .collect();
        let before = img.clone();
        clahe(&mut img, s, 4.0, 8).unwrap();
        let spread = |v: &[f32]| {
            let r = &v[..n];
            r.iter().cloned().fold(f32::MIN, f32::max) - r.iter().cloned().fold(f32::MAX, f32::min)
        };
        assert!(spread(&img) > 1.5 * spread(&before), "{}", spread(&img));
        // Grey stays grey, values stay in range, rows stay alike.
        assert!(img[..s] == img[(s - 1) * s..s * s] || s < 16);
        for k in 0..n {
            assert!((img[k] - img[n + k]).abs() < 1e-6 && (img[k] - img[2 * n + k]).abs() < 1e-6);
        }
        assert!(img.iter().all(|v| (0.0..=1.0).contains(v)));
        // With a single tile it is a (clipped) global equalisation: monotone in the input.
        let mut one = before.clone();
        clahe(&mut one, s, 4.0, 1).unwrap();
        assert!(spread(&one) > 1.5 * spread(&before));
        for x in 1..s {
            assert!(one[x] >= one[x - 1] - 1e-6);
        }
    }
}

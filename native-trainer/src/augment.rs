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
//! Simplifications, against albumentations on uint8 images:
//! - everything is computed in f32 on [0, 1], clamped after each step but not rounded to 8 bits
//!   between steps;
//! - ColorJitter's hue shift is a rotation of the chroma plane of YIQ (by `−hue · 2π`, so that a
//!   positive shift turns red towards green as HSV's hue does) instead of an HSV round trip;
//!   brightness, contrast and saturation follow torchvision's formulas, in a random order;
//! - CLAHE equalises the luma `Y = 0.299 R + 0.587 G + 0.114 B` (albumentations uses LAB's L) and
//!   adds the luma change to all three channels; tiles are an 8 x 8 grid of `size/8`-pixel
//!   cells without OpenCV's border padding; histogram clipping, redistribution and the bilinear
//!   blend of the tile mappings follow OpenCV.

use rand_core::RngCore;
use serde::{Deserialize, Serialize};
use smirk::error::{Result, SmirkError};
use smirk::image::crop::{CropTransform, warp_to_crop};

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

fn luma(image: &[f32], n: usize, k: usize) -> f32 {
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

#[cfg(test)]
mod tests {
    use super::*;
    use rand_chacha::ChaCha8Rng;
    use rand_core::SeedableRng;

    /// A 3 x s x s image whose value at (c, y, x) is a distinct function of all three.
    fn pattern(s: usize) -> Vec<f32> {
        (0..3 * s * s)
            .map(|i| ((i * 37) % 101) as f32 / 100.0)
            .collect()
    }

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

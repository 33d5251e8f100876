//! The translator's second input (SPEC §5): the photo with the face hidden, plus a sparse set of
//! face pixels sampled on the mesh; and the cycle path's pixel transfer between two meshes.
//!
//! Follows the official `masking_utils` / `create_mask`: convex-hull mask filled as OpenCV's
//! `fillConvexPoly` does, dilation by max-pooling, triangle sampling weighted by region × screen
//! area × facing, uniform barycentrics, and truncation of sampled points to integer pixels.
//! Randomness comes from a caller-supplied [`RngCore`] (use `rand_chacha::ChaCha8Rng::
//! seed_from_u64` for reproducible runs; the masking noise takes that one, whose stream it can
//! skip ahead); nothing here touches OS randomness.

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
    /// No noise: the deterministic part of SPEC §5 (`extra_noise=False, random_mask=0`).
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

/// Hull mask of 2D points in crop pixels (`N x 2`): 1 outside their convex hull, 0 inside and on
/// it, size x size. Points are truncated to integers first, as the official `create_mask` does.
pub fn hull_mask(points: &[[f32; 2]], size: usize) -> Result<Vec<f32>> {
    let mut pts = Vec::with_capacity(points.len());
    for (k, p) in points.iter().enumerate() {
        if !p.iter().all(|c| c.is_finite() && c.abs() < 1e6) {
            return Err(SmirkError::Invalid(format!("hull point {k} is {p:?}")));
        }
        pts.push([p[0] as i64, p[1] as i64]);
    }
    let mut mask = vec![1.0f32; size * size];
    let hull = convex_hull(&pts);
    fill_convex_poly(&mut mask, size, &hull, 0.0);
    Ok(mask)
}

/// Convex hull of integer points (Andrew's monotone chain), counter-clockwise in a y-up frame,
/// without collinear points; fewer than 3 distinct points are returned as they are.
pub fn convex_hull(points: &[[i64; 2]]) -> Vec<[i64; 2]> {
    let mut p = points.to_vec();
    p.sort_unstable();
    p.dedup();
    if p.len() < 3 {
        return p;
    }
    let cross = |o: [i64; 2], a: [i64; 2], b: [i64; 2]| {
        (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
    };
    // Lower chain left to right, then upper chain right to left; each drops its last point
    // (the other chain's first).
    let mut hull: Vec<[i64; 2]> = Vec::with_capacity(2 * p.len());
    for chain in [p.clone(), p.iter().rev().copied().collect()] {
        let start = hull.len();
        for q in chain {
            while hull.len() >= start + 2
                && cross(hull[hull.len() - 2], hull[hull.len() - 1], q) <= 0
            {
                hull.pop();
            }
            hull.push(q);
        }
        hull.pop();
    }
    hull
}

/// Fills a convex polygon with integer vertices into a size x size mask, including its outline,
/// with the pixel coverage of OpenCV's `fillConvexPoly` (8-connected outline, 16-bit fixed-point
/// scanline edges rounded to the nearest pixel).
pub fn fill_convex_poly(mask: &mut [f32], size: usize, poly: &[[i64; 2]], value: f32) {
    const SHIFT: i64 = 16;
    const HALF: i64 = 1 << (SHIFT - 1);
    let n = poly.len();
    if n == 0 {
        return;
    }
    let mut put = |x: i64, y: i64| {
        if (0..size as i64).contains(&x) && (0..size as i64).contains(&y) {
            mask[y as usize * size + x as usize] = value;
        }
    };
    for k in 0..n {
        let (a, b) = (poly[(k + n - 1) % n], poly[k]);
        bresenham(a, b, &mut put);
    }
    if n < 3 {
        return;
    }
    let imin = (0..n).min_by_key(|&k| (poly[k][1], k)).unwrap_or(0);
    let ymin = poly[imin][1];
    let ymax_poly = poly.iter().map(|p| p[1]).max().unwrap_or(ymin);
    let (xmin, xmax) = (
        poly.iter().map(|p| p[0]).min().unwrap_or(0),
        poly.iter().map(|p| p[0]).max().unwrap_or(0),
    );
    if xmax < 0 || ymax_poly < 0 || xmin >= size as i64 || ymin >= size as i64 {
        return;
    }
    let ymax = ymax_poly.min(size as i64 - 1);
    // Two edge walkers from the top vertex, one each way round the polygon.
    struct Walker {
        idx: usize,
        step: usize,
        x: i64,
        dx: i64,
        ye: i64,
    }
    let mut w = [
        Walker {
            idx: imin,
            step: 1,
            x: -(1 << SHIFT),
            dx: 0,
            ye: ymin,
        },
        Walker {
            idx: imin,
            step: n - 1,
            x: -(1 << SHIFT),
            dx: 0,
            ye: ymin,
        },
    ];
    let mut edges_left = n as i64;
    let mut y = ymin;
    loop {
        for wk in w.iter_mut() {
            if y < wk.ye {
                continue;
            }
            let mut idx0 = wk.idx;
            let mut idx = (idx0 + wk.step) % n;
            loop {
                edges_left -= 1;
                if edges_left < 0 {
                    break;
                }
                let ty = poly[idx][1];
                if ty > y {
                    let (xs, xe) = (poly[idx0][0] << SHIFT, poly[idx][0] << SHIFT);
                    wk.ye = ty;
                    wk.dx = ((xe - xs) * 2 + (ty - y)) / (2 * (ty - y));
                    wk.x = xs;
                    wk.idx = idx;
                    break;
                }
                idx0 = idx;
                idx = (idx + wk.step) % n;
            }
        }
        if edges_left < 0 {
            break;
        }
        if y >= 0 {
            let (l, r) = if w[0].x > w[1].x { (1, 0) } else { (0, 1) };
            let x1 = (w[l].x + HALF) >> SHIFT;
            let x2 = (w[r].x + HALF) >> SHIFT;
            if x2 >= 0 && x1 < size as i64 {
                for x in x1.max(0)..=x2.min(size as i64 - 1) {
                    mask[y as usize * size + x as usize] = value;
                }
            }
        }
        w[0].x += w[0].dx;
        w[1].x += w[1].dx;
        y += 1;
        if y > ymax {
            break;
        }
    }
}

/// 8-connected Bresenham line from `a` to `b` inclusive, traversed left to right (OpenCV's
/// `LineIterator` stepping).
fn bresenham(a: [i64; 2], b: [i64; 2], put: &mut impl FnMut(i64, i64)) {
    let (p, q) = if b[0] < a[0] { (b, a) } else { (a, b) };
    let (dx, dy) = (q[0] - p[0], (q[1] - p[1]).abs());
    let sy = if q[1] < p[1] { -1 } else { 1 };
    // Major axis steps every time; the minor axis steps when the error goes negative.
    let (major, minor, x_major) = if dy > dx {
        (dy, dx, false)
    } else {
        (dx, dy, true)
    };
    let mut err = major - 2 * minor;
    let (mut x, mut y) = (p[0], p[1]);
    for _ in 0..=major {
        put(x, y);
        let step_minor = err < 0;
        err += -2 * minor + if step_minor { 2 * major } else { 0 };
        if x_major {
            x += 1;
            if step_minor {
                y += sy;
            }
        } else {
            y += sy;
            if step_minor {
                x += 1;
            }
        }
    }
}

/// Grows the 0-valued hole of a mask by a (2r + 1)² max-pool of `1 − mask` (window clipped at the
/// borders): `1 − maxpool(1 − mask)`, the official `masking` dilation.
pub fn dilate_hole(mask: &[f32], size: usize, radius: usize) -> Result<Vec<f32>> {
    check_image("mask", mask, 1, size)?;
    let inv: Vec<f32> = mask.iter().map(|m| 1.0 - m).collect();
    let pooled = max_pool(&inv, size, radius);
    Ok(pooled.iter().map(|p| 1.0 - p).collect())
}

/// The translator's mask: the hull mask with its hole dilated by `radius`, times
/// `1 − rendered_mask` (pixels the render covers are hidden too).
pub fn face_hole_mask(
    hull_mask: &[f32],
    rendered_mask: &[f32],
    size: usize,
    radius: usize,
) -> Result<Vec<f32>> {
    check_image("rendered mask", rendered_mask, 1, size)?;
    let mut m = dilate_hole(hull_mask, size, radius)?;
    hide_rendered(&mut m, rendered_mask);
    Ok(m)
}

/// The last step of [`face_hole_mask`]: `hole · (1 − rendered_mask)`, in place (what the GPU
/// path does on the device with the render it keeps there).
pub fn hide_rendered(hole: &mut [f32], rendered_mask: &[f32]) {
    for (a, r) in hole.iter_mut().zip(rendered_mask) {
        *a *= 1.0 - r;
    }
}

/// Separable square max-pool of radius r (stride 1, window clipped at the borders): each axis
/// by van Herk / Gil-Werman running maxima, a few operations a pixel whatever `r`, where
/// reading every window cost 2r + 1 (the dilation's r = 10: ~1.4 ms a call at 224 natively).
/// NaNs are skipped as `f32::max` skips them.
///
/// Along an axis of `n` values padded by `r` values of −∞ each end and cut into blocks of
/// `w = 2r + 1`, the window from `i` spans two neighbouring blocks: its maximum is the larger
/// of the running maximum from `i` to its block's end and the one from the next block's start
/// to `i + 2r`.
fn max_pool(img: &[f32], size: usize, r: usize) -> Vec<f32> {
    let (w, len) = (2 * r + 1, (size + 2 * r).div_ceil(2 * r + 1) * (2 * r + 1));
    // Along rows, a value at a time.
    let (mut padded, mut from_start, mut to_end) = (
        vec![f32::NEG_INFINITY; len],
        vec![0.0f32; len],
        vec![0.0f32; len],
    );
    let mut rows = vec![0.0f32; img.len()];
    for (row, out) in img.chunks_exact(size).zip(rows.chunks_exact_mut(size)) {
        padded[r..r + size].copy_from_slice(row);
        for b in (0..len).step_by(w) {
            let mut m = f32::NEG_INFINITY;
            for i in b..b + w {
                m = m.max(padded[i]);
                from_start[i] = m;
            }
            let mut m = f32::NEG_INFINITY;
            for i in (b..b + w).rev() {
                m = m.max(padded[i]);
                to_end[i] = m;
            }
        }
        for (j, o) in out.iter_mut().enumerate() {
            *o = to_end[j].max(from_start[j + 2 * r]);
        }
    }
    // Along columns, a row of them at a time.
    let line = |i: usize| match i.checked_sub(r) {
        Some(k) if k < size => &rows[k * size..(k + 1) * size],
        _ => &[][..],
    };
    let (mut from_start, mut to_end) = (vec![0.0f32; len * size], vec![0.0f32; len * size]);
    for b in (0..len).step_by(w) {
        for i in b..b + w {
            let (done, rest) = from_start.split_at_mut(i * size);
            let prev = (i > b).then(|| &done[(i - 1) * size..]);
            running_max(&mut rest[..size], prev, line(i));
        }
        for i in (b..b + w).rev() {
            let (head, next) = to_end.split_at_mut((i + 1) * size);
            let next = (i + 1 < b + w).then(|| &next[..size]);
            running_max(&mut head[i * size..], next, line(i));
        }
    }
    let mut out = vec![0.0f32; img.len()];
    for (i, o) in out.chunks_exact_mut(size).enumerate() {
        let (a, b) = (
            &to_end[i * size..][..size],
            &from_start[(i + 2 * r) * size..][..size],
        );
        o.iter_mut()
            .zip(a.iter().zip(b))
            .for_each(|(o, (a, b))| *o = a.max(*b));
    }
    out
}

/// `this = max(prev, line)` elementwise, −∞ standing for a missing `prev` or an empty
/// (padding) `line`.
fn running_max(this: &mut [f32], prev: Option<&[f32]>, line: &[f32]) {
    match prev {
        Some(p) => this.copy_from_slice(p),
        None => this.fill(f32::NEG_INFINITY),
    }
    this.iter_mut().zip(line).for_each(|(t, v)| *t = t.max(*v));
}

/// Per-triangle region weight (length `num_faces`) from SMIRK's triangle masks, applying
/// [`REGION_WEIGHTS`] in order so that later regions overwrite earlier ones.
///
/// Errors: a listed region missing from `triangle_masks`, or a triangle index ≥ `num_faces`.
pub fn region_weights(
    triangle_masks: &BTreeMap<String, Vec<u32>>,
    num_faces: usize,
) -> Result<Vec<f32>> {
    let missing: Vec<String> = REGION_WEIGHTS
        .iter()
        .filter(|(name, _)| !triangle_masks.contains_key(*name))
        .map(|(name, _)| name.to_string())
        .collect();
    if !missing.is_empty() {
        return Err(SmirkError::missing("FLAME triangle masks", missing));
    }
    let mut w = vec![0.0f32; num_faces];
    for (name, weight) in REGION_WEIGHTS {
        for &t in &triangle_masks[name] {
            let slot = w.get_mut(t as usize).ok_or_else(|| {
                SmirkError::Invalid(format!(
                    "triangle mask {name}: index {t} ≥ {num_faces} faces"
                ))
            })?;
            *slot = weight;
        }
    }
    Ok(w)
}

/// Unnormalised sampling weight of every triangle: region weight × screen-space (x, y) area ×
/// [mean z of its screen-space vertex normals < 0.05], the official
/// `mesh_based_mask_uniform_faces` before `multinomial`.
///
/// Normals are computed on the screen-space vertices from all `faces`, where a camera-facing
/// surface has negative z.
pub fn sampling_weights(
    screen_vertices: &[f32],
    faces: &[[u32; 3]],
    region_weights: &[f32],
) -> Result<Vec<f32>> {
    if region_weights.len() != faces.len() {
        return Err(SmirkError::shape(
            "region weights",
            format!("{} (one per face)", faces.len()),
            region_weights.len().to_string(),
        ));
    }
    let all: Vec<u32> = (0..faces.len() as u32).collect();
    let normals = crate::render::vertex_normals(screen_vertices, faces, &all)?;
    let v = |i: u32| &screen_vertices[3 * i as usize..3 * i as usize + 3];
    let mut out = Vec::with_capacity(faces.len());
    for (f, &rw) in faces.iter().zip(region_weights) {
        let nz = (normals[3 * f[0] as usize + 2]
            + normals[3 * f[1] as usize + 2]
            + normals[3 * f[2] as usize + 2])
            / 3.0;
        let facing = if nz < 0.05 { rw } else { 0.0 };
        let (a, b, c) = (v(f[0]), v(f[1]), v(f[2]));
        let (x1, y1, x2, y2, x3, y3) = (a[0], a[1], b[0], b[1], c[0], c[1]);
        let area = 0.5 * (x1 * y2 + x2 * y3 + x3 * y1 - x2 * y1 - x3 * y2 - x1 * y3).abs();
        out.push(facing * area);
    }
    Ok(out)
}

/// Draws `count` triangles with probability proportional to `weights` (with replacement) and a
/// uniform barycentric point in each (`u, v ~ U(0,1)`, reflected when `u + v > 1`;
/// bary = `(1 − u − v, u, v)`).
///
/// Errors: negative or non-finite weights, or weights that sum to zero.
pub fn sample_mesh_points<R: RngCore>(
    weights: &[f32],
    count: usize,
    rng: &mut R,
) -> Result<MeshSamples> {
    if let Some(k) = weights.iter().position(|w| !w.is_finite() || *w < 0.0) {
        return Err(SmirkError::Invalid(format!(
            "sampling weight {k} is {}",
            weights[k]
        )));
    }
    let mut cdf = Vec::with_capacity(weights.len());
    let mut total = 0.0f64;
    for &w in weights {
        total += w as f64;
        cdf.push(total);
    }
    let Some(last_positive) = weights.iter().rposition(|&w| w > 0.0) else {
        return Err(SmirkError::Invalid(
            "sampling weights are all zero (no visible face region)".into(),
        ));
    };
    let mut out = MeshSamples {
        faces: Vec::with_capacity(count),
        bary: Vec::with_capacity(count),
    };
    for _ in 0..count {
        let r = uniform_f64(rng) * total;
        // First index whose cumulative weight exceeds r: its weight is > 0. (`min` only guards
        // r rounding up to the total.)
        let k = cdf.partition_point(|&c| c <= r).min(last_positive);
        out.faces.push(k as u32);
    }
    for _ in 0..count {
        let (mut u, mut v) = (uniform_f32(rng), uniform_f32(rng));
        if u + v > 1.0 {
            u = 1.0 - u;
            v = 1.0 - v;
        }
        out.bary.push([1.0 - (u + v), u, v]);
    }
    Ok(out)
}

/// Integer crop pixels of mesh samples located on screen-space vertices (the official
/// `vertices2landmarks` + `0.5·(1 + p)·size` + `.long()` + clamp of x, y).
pub fn locate_points(
    screen_vertices: &[f32],
    faces: &[[u32; 3]],
    samples: &MeshSamples,
    size: usize,
) -> Result<Vec<PixelPoint>> {
    let nv = check_points3("screen vertices", screen_vertices)?;
    if samples.faces.len() != samples.bary.len() {
        return Err(SmirkError::shape(
            "sample barycentrics",
            format!("{} (one per sampled face)", samples.faces.len()),
            samples.bary.len().to_string(),
        ));
    }
    check_mesh(nv, faces, &samples.faces)?;
    let mut out = Vec::with_capacity(samples.faces.len());
    for (&t, b) in samples.faces.iter().zip(&samples.bary) {
        let f = faces[t as usize];
        let mut p = [0.0f32; 3];
        for (c, &bc) in b.iter().enumerate() {
            let v = &screen_vertices[3 * f[c] as usize..3 * f[c] as usize + 3];
            for d in 0..3 {
                p[d] += v[d] * bc;
            }
        }
        out.push(PixelPoint {
            x: clamp_pixel(ndc_to_pixel_index(p[0], size), size),
            y: clamp_pixel(ndc_to_pixel_index(p[1], size), size),
            z: ndc_to_pixel_index(p[2], size),
        });
    }
    Ok(out)
}

/// Pixel transfer: a zero image (3 x size x size) receiving, at each `to[k]`, the colour of
/// `image` at `from[k]` (later points overwrite earlier ones). With `from == to` this is the
/// "extra points" image of the reconstruction path.
pub fn transfer_pixels(
    image: &[f32],
    size: usize,
    from: &[PixelPoint],
    to: &[PixelPoint],
) -> Result<Vec<f32>> {
    check_image("image", image, 3, size)?;
    if from.len() != to.len() {
        return Err(SmirkError::shape(
            "target points",
            from.len().to_string(),
            to.len().to_string(),
        ));
    }
    if let Some(p) = from.iter().chain(to).find(|p| p.x >= size || p.y >= size) {
        return Err(SmirkError::Invalid(format!(
            "pixel point {p:?} is outside the {size}x{size} image"
        )));
    }
    let n = size * size;
    let mut out = vec![0.0f32; 3 * n];
    for (s, d) in from.iter().zip(to) {
        for c in 0..3 {
            out[c * n + d.y * size + d.x] = image[c * n + s.y * size + s.x];
        }
    }
    Ok(out)
}

/// The masked image: `image · mask`, then every element of `extra_points` that is > 0 (after the
/// optional noise) replaces the masked value (the official `masking` after its dilation):
/// [`perturb_extra_points`] then [`combine_masked`].
///
/// `image` and `extra_points` are 3 x size x size, `mask` size x size. `rng` is only drawn from
/// when `noise` is not [`MaskingNoise::NONE`].
pub fn masked_image(
    image: &[f32],
    mask: &[f32],
    extra_points: &[f32],
    size: usize,
    noise: MaskingNoise,
    rng: &mut ChaCha8Rng,
) -> Result<Vec<f32>> {
    check_image("image", image, 3, size)?;
    check_image("mask", mask, 1, size)?;
    let extra = perturb_extra_points(extra_points, size, noise, rng)?;
    combine_masked(image, mask, &extra, size)
}

/// The training-time perturbations of the extra points (3 x size x size): the multiplicative
/// N(1, σ) noise, then the random 11 x 11 patches removed. `rng` is only drawn from when
/// `noise` is not [`MaskingNoise::NONE`].
///
/// All but the few thousand sampled points are 0, which the noise leaves 0: the stream is
/// skipped past the normals those would have drawn (Box–Muller's log and cosine on all
/// 3·size² values, and the ChaCha blocks behind them, were an eighth of a native `reconstruct`),
/// and the patches are drawn round the few centres instead of max-pooling an image of them —
/// the same stream, the same values as noising and pooling everything.
pub fn perturb_extra_points(
    extra_points: &[f32],
    size: usize,
    noise: MaskingNoise,
    rng: &mut ChaCha8Rng,
) -> Result<Vec<f32>> {
    check_image("extra points", extra_points, 3, size)?;
    let n = size * size;
    let mut extra = extra_points.to_vec();
    if noise.extra_noise_std > 0.0 {
        // 0 · (1 + σ·z) is 0 (its sign aside, for σ past 0.11; nothing reads it).
        let mut zeros = 0u128;
        for e in extra.iter_mut() {
            if *e == 0.0 {
                zeros += 1;
                continue;
            }
            if zeros > 0 {
                rng.set_word_pos(rng.get_word_pos() + NORMAL_WORDS * zeros);
                zeros = 0;
            }
            *e *= normal(rng) * noise.extra_noise_std + 1.0;
        }
        rng.set_word_pos(rng.get_word_pos() + NORMAL_WORDS * zeros);
    }
    if noise.random_mask > 0.0 {
        const R: usize = 5;
        let mut removed = vec![false; n];
        for y in 0..size {
            for x in 0..size {
                if uniform_f32(rng) < noise.random_mask {
                    for yy in y.saturating_sub(R)..(y + R + 1).min(size) {
                        removed[yy * size + x.saturating_sub(R)..yy * size + (x + R + 1).min(size)]
                            .fill(true);
                    }
                }
            }
        }
        for plane in extra.chunks_exact_mut(n) {
            for (e, _) in plane.iter_mut().zip(&removed).filter(|(_, r)| **r) {
                *e *= 0.0;
            }
        }
    }
    Ok(extra)
}

/// `extra` where it is > 0, else `image · mask` (3 x size x size images, a size x size mask).
pub fn combine_masked(image: &[f32], mask: &[f32], extra: &[f32], size: usize) -> Result<Vec<f32>> {
    check_image("image", image, 3, size)?;
    check_image("mask", mask, 1, size)?;
    check_image("extra points", extra, 3, size)?;
    let n = size * size;
    let mut out = vec![0.0f32; 3 * n];
    for ((o, img), e) in out
        .chunks_exact_mut(n)
        .zip(image.chunks_exact(n))
        .zip(extra.chunks_exact(n))
    {
        for (((o, &i), &m), &e) in o.iter_mut().zip(img).zip(mask).zip(e) {
            *o = if e > 0.0 { e } else { i * m };
        }
    }
    Ok(out)
}

/// Checks a `channels x size x size` buffer.
fn check_image(what: &str, data: &[f32], channels: usize, size: usize) -> Result<()> {
    if data.len() != channels * size * size {
        return Err(SmirkError::shape(
            what,
            format!("{channels}x{size}x{size}"),
            format!("{} values", data.len()),
        ));
    }
    Ok(())
}

/// Uniform in [0, 1) with 24 random bits.
fn uniform_f32<R: RngCore>(rng: &mut R) -> f32 {
    (rng.next_u32() >> 8) as f32 * (1.0 / (1u32 << 24) as f32)
}

/// Uniform in [0, 1) with 53 random bits.
fn uniform_f64<R: RngCore>(rng: &mut R) -> f64 {
    (rng.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// Standard normal by Box–Muller.
fn normal<R: RngCore>(rng: &mut R) -> f32 {
    let u1 = 1.0 - uniform_f64(rng);
    let u2 = uniform_f64(rng);
    ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
}

/// The 32-bit words of ChaCha's stream one [`normal`] takes (two `next_u64`).
const NORMAL_WORDS: u128 = 4;

#[cfg(test)]
mod tests {
    use super::*;
    use rand_core::SeedableRng;

    #[test]
    fn hull_of_a_square() {
        let pts = [[2.0, 2.0], [6.9, 2.0], [6.0, 6.0], [2.0, 6.0], [4.0, 4.0]];
        let m = hull_mask(&pts, 10).unwrap();
        for y in 0..10 {
            for x in 0..10 {
                let inside = (2..=6).contains(&x) && (2..=6).contains(&y);
                assert_eq!(m[y * 10 + x], if inside { 0.0 } else { 1.0 }, "({x}, {y})");
            }
        }
        assert_eq!(
            convex_hull(&[[0, 0], [2, 0], [1, 0], [2, 2], [0, 2], [1, 1]]).len(),
            4
        );
        assert!(hull_mask(&[[f32::NAN, 0.0]], 10).is_err());
    }

    #[test]
    fn hull_of_a_triangle_contains_its_interior() {
        let m = hull_mask(&[[1.0, 1.0], [18.0, 3.0], [5.0, 17.0]], 20).unwrap();
        assert_eq!(m[5 * 20 + 6], 0.0);
        assert_eq!(m[19 * 20 + 19], 1.0);
        assert_eq!(m[20 + 1], 0.0);
    }

    #[test]
    fn dilation_grows_a_single_hole_pixel() {
        let mut m = vec![1.0f32; 25 * 25];
        m[12 * 25 + 12] = 0.0;
        let d = dilate_hole(&m, 25, 3).unwrap();
        for y in 0..25usize {
            for x in 0..25usize {
                let inside = y.abs_diff(12) <= 3 && x.abs_diff(12) <= 3;
                assert_eq!(d[y * 25 + x], if inside { 0.0 } else { 1.0 });
            }
        }
        // At a corner the window is clipped.
        let mut m = vec![1.0f32; 25 * 25];
        m[0] = 0.0;
        let d = dilate_hole(&m, 25, 3).unwrap();
        assert_eq!(d.iter().filter(|&&v| v == 0.0).count(), 16);
    }

    /// The max-pool by its definition: every window read.
    fn max_pool_by_windows(img: &[f32], size: usize, r: usize) -> Vec<f32> {
        let mut out = vec![0.0f32; img.len()];
        for y in 0..size {
            for x in 0..size {
                let mut m = f32::NEG_INFINITY;
                for yy in y.saturating_sub(r)..(y + r + 1).min(size) {
                    for xx in x.saturating_sub(r)..(x + r + 1).min(size) {
                        m = m.max(img[yy * size + xx]);
                    }
                }
                out[y * size + x] = m;
            }
        }
        out
    }

    #[test]
    fn max_pool_matches_its_definition() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for (size, r) in [
            (1, 0),
            (1, 3),
            (7, 0),
            (7, 1),
            (9, 4),
            (10, 10),
            (23, 5),
            (40, 10),
        ] {
            let mut img: Vec<f32> = (0..size * size).map(|_| normal(&mut rng)).collect();
            if size > 5 {
                img[5] = f32::NAN;
            }
            assert_eq!(
                max_pool(&img, size, r),
                max_pool_by_windows(&img, size, r),
                "{size} px, radius {r}"
            );
        }
    }

    /// [`perturb_extra_points`] as first written: every value noised, the centres max-pooled.
    fn perturb_everything(
        extra: &[f32],
        size: usize,
        noise: MaskingNoise,
        rng: &mut ChaCha8Rng,
    ) -> Vec<f32> {
        let n = size * size;
        let mut extra = extra.to_vec();
        if noise.extra_noise_std > 0.0 {
            for e in extra.iter_mut() {
                *e *= normal(rng) * noise.extra_noise_std + 1.0;
            }
        }
        if noise.random_mask > 0.0 {
            let centres: Vec<f32> = (0..n)
                .map(|_| f32::from(uniform_f32(rng) < noise.random_mask))
                .collect();
            let removed = max_pool_by_windows(&centres, size, 5);
            for plane in extra.chunks_exact_mut(n) {
                for (e, r) in plane.iter_mut().zip(&removed) {
                    *e *= 1.0 - r;
                }
            }
        }
        extra
    }

    #[test]
    fn perturbing_the_sampled_points_only_gives_the_same_values_and_stream() {
        let size = 48;
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        // A few sampled points, the rest 0, as transfer_pixels leaves them; none; all.
        let sparse: Vec<f32> = (0..3 * size * size)
            .map(|_| {
                if uniform_f32(&mut rng) < 0.05 {
                    uniform_f32(&mut rng)
                } else {
                    0.0
                }
            })
            .collect();
        let (none, all) = (vec![0.0; 3 * size * size], vec![0.5; 3 * size * size]);
        for (extra, noise) in [&sparse, &none, &all].into_iter().flat_map(|e| {
            [
                MaskingNoise::TRAINING,
                MaskingNoise::CYCLE,
                MaskingNoise {
                    extra_noise_std: 0.05,
                    random_mask: 0.0,
                },
                MaskingNoise {
                    extra_noise_std: 0.0,
                    random_mask: 0.02,
                },
            ]
            .map(|n| (e, n))
        }) {
            for seed in 0..4 {
                let (mut a, mut b) = (
                    ChaCha8Rng::seed_from_u64(seed),
                    ChaCha8Rng::seed_from_u64(seed),
                );
                let got = perturb_extra_points(extra, size, noise, &mut a).unwrap();
                let want = perturb_everything(extra, size, noise, &mut b);
                assert_eq!(got, want, "{noise:?}, seed {seed}");
                assert!(
                    got.iter()
                        .zip(&want)
                        .all(|(g, w)| g.to_bits() == w.to_bits())
                );
                assert_eq!(a.next_u64(), b.next_u64(), "the stream after it");
            }
        }
    }

    #[test]
    fn region_overlaps_take_the_later_weight() {
        let mut masks: BTreeMap<String, Vec<u32>> = REGION_WEIGHTS
            .iter()
            .map(|(n, _)| (n.to_string(), vec![]))
            .collect();
        masks.insert("lips".into(), vec![0, 1]);
        masks.insert("cleaner_lips".into(), vec![1]);
        masks.insert("neck".into(), vec![2]);
        masks.insert("nose".into(), vec![2]);
        assert_eq!(region_weights(&masks, 4).unwrap(), vec![0.5, 1.0, 0.5, 0.0]);
        masks.remove("forehead");
        assert!(matches!(
            region_weights(&masks, 4),
            Err(SmirkError::Missing { .. })
        ));
    }

    #[test]
    fn sampling_follows_the_weights() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let s = sample_mesh_points(&[0.0, 3.0, 0.0, 1.0], 4000, &mut rng).unwrap();
        assert!(s.faces.iter().all(|&f| f == 1 || f == 3));
        let ones = s.faces.iter().filter(|&&f| f == 1).count() as f32 / 4000.0;
        assert!((ones - 0.75).abs() < 0.03, "{ones}");
        for b in &s.bary {
            assert!(b.iter().all(|&x| (0.0..=1.0).contains(&x)));
            assert!((b.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        }
        let again = sample_mesh_points(
            &[0.0, 3.0, 0.0, 1.0],
            4000,
            &mut ChaCha8Rng::seed_from_u64(7),
        )
        .unwrap();
        assert_eq!(s, again);
        assert!(sample_mesh_points(&[0.0, 0.0], 5, &mut rng).is_err());
        assert!(sample_mesh_points(&[f32::NAN], 5, &mut rng).is_err());
        assert_eq!(num_sample_points(MASK_RATIO, 224), 501);
    }

    #[test]
    fn noise_and_patches() {
        let size = 16;
        let image = vec![0.5f32; 3 * size * size];
        let mask = vec![0.0f32; size * size];
        let extra = vec![1.0f32; 3 * size * size];
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let plain =
            masked_image(&image, &mask, &extra, size, MaskingNoise::NONE, &mut rng).unwrap();
        assert!(plain.iter().all(|&v| v == 1.0));
        let noisy = masked_image(
            &image,
            &mask,
            &extra,
            size,
            MaskingNoise {
                extra_noise_std: 0.05,
                random_mask: 0.0,
            },
            &mut rng,
        )
        .unwrap();
        let mean = noisy.iter().sum::<f32>() / noisy.len() as f32;
        assert!((mean - 1.0).abs() < 0.01 && noisy.iter().any(|&v| v != 1.0));
        let holes = masked_image(
            &image,
            &mask,
            &extra,
            size,
            MaskingNoise {
                extra_noise_std: 0.0,
                random_mask: 0.02,
            },
            &mut rng,
        )
        .unwrap();
        // Removed extra points fall back to image · mask = 0, in whole 11 x 11 patches.
        assert!(holes.contains(&0.0));
    }
}

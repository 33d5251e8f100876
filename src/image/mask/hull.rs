//! The face hole: the convex hull of the landmarks filled as OpenCV's `fillConvexPoly` does,
//! dilated by max-pooling, with the rendered face cut out.

use super::*;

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
    pub(crate) const SHIFT: i64 = 16;
    pub(crate) const HALF: i64 = 1 << (SHIFT - 1);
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
pub(crate) fn bresenham(a: [i64; 2], b: [i64; 2], put: &mut impl FnMut(i64, i64)) {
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
pub(crate) fn max_pool(img: &[f32], size: usize, r: usize) -> Vec<f32> {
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
pub(crate) fn running_max(this: &mut [f32], prev: Option<&[f32]>, line: &[f32]) {
    match prev {
        Some(p) => this.copy_from_slice(p),
        None => this.fill(f32::NEG_INFINITY),
    }
    this.iter_mut().zip(line).for_each(|(t, v)| *t = t.max(*v));
}

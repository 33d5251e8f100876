//! Points sampled on the mesh (triangles weighted by region, screen area and facing) and the
//! cycle path's pixel transfer between two meshes.

use super::*;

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

//! CPU rasteriser reproducing SMIRK's monochrome face render (the official
//! `src/renderer/renderer.py`): PyTorch3D `rasterize_meshes` with one face per pixel, no blur and
//! affine barycentrics, shaded by five directional lights. This render is what the released
//! translator was trained to read.
//!
//! Frames and pixel centres come from [`crate::camera`]. The rasteriser works in SMIRK's screen
//! frame `(X, −Y, −Z)`: column `j` and row `i` sample `(pixel_center_ndc(j), pixel_center_ndc(i))`
//! and depth is `raster_depth(−Z)`, smaller = nearer. (SMIRK hands PyTorch3D `(−X, Y, ·)`, and
//! PyTorch3D's pixel grid is itself flipped in x and y, so the two flips cancel.)

use crate::camera::{check_points3, pixel_center_ndc, pixel_span, raster_depth};
use crate::error::{Result, SmirkError};

/// PyTorch3D's `kEpsilon`: added to the triangle area in barycentrics, and the degenerate-area cut.
pub(crate) const K_EPSILON: f32 = 1e-8;

/// Albedo of SMIRK's render, the same for all three channels.
pub const ALBEDO: f32 = 180.0 / 255.0;

/// Intensity of each of the five directional lights.
pub const LIGHT_INTENSITY: f32 = 1.7;

/// Directions (towards the lights, model space, before normalisation) of SMIRK's five lights.
pub const LIGHT_DIRECTIONS: [[f32; 3]; 5] = [
    [-1.0, 1.0, 1.0],
    [1.0, 1.0, 1.0],
    [-1.0, -1.0, 1.0],
    [1.0, -1.0, 1.0],
    [0.0, 0.0, 1.0],
];

/// A rendered crop. Pixel `(i, j)` (row, column) is at `i·size + j`.
#[derive(Debug, Clone, PartialEq)]
pub struct Render {
    /// Side of the square image in pixels.
    pub size: usize,
    /// Shaded image, 3 x size x size (CHW), background 0.
    pub image: Vec<f32>,
    /// 1 where any channel of `image` is non-zero (SMIRK's `rendered_mask`), else 0; size x size.
    pub mask: Vec<f32>,
    /// Index into `faces` of the triangle seen at each pixel, −1 for background; size x size.
    pub pix_to_face: Vec<i32>,
    /// Barycentric coordinates of each pixel centre in its triangle (PyTorch3D's, not renormalised;
    /// `[-1; 3]` for background); size x size.
    pub bary: Vec<[f32; 3]>,
}

/// Per-pixel coverage of a rasterisation, before shading.
#[derive(Debug, Clone, PartialEq)]
pub struct Fragments {
    /// Side of the square image in pixels.
    pub size: usize,
    /// Index into `faces` of the nearest triangle at each pixel, −1 for background.
    pub pix_to_face: Vec<i32>,
    /// Barycentric coordinates at each pixel (`[-1; 3]` for background).
    pub bary: Vec<[f32; 3]>,
    /// Rasteriser depth (screen z + 10) of the nearest surface, −1 for background.
    pub zbuf: Vec<f32>,
}

/// Triangles of the FLAME `face` region: those whose three vertices are all in the vertex mask
/// (SMIRK's `keep_vertices_and_update_faces`), as indices into `faces`, in order.
pub fn face_region_triangles(faces: &[[u32; 3]], face_vertex_mask: &[u32]) -> Vec<u32> {
    let max = faces
        .iter()
        .flatten()
        .chain(face_vertex_mask)
        .copied()
        .max()
        .unwrap_or(0);
    let mut keep = vec![false; max as usize + 1];
    for &v in face_vertex_mask {
        keep[v as usize] = true;
    }
    (0..faces.len() as u32)
        .filter(|&f| faces[f as usize].iter().all(|&v| keep[v as usize]))
        .collect()
}

/// Unit vertex normals (V x 3) from the triangles `faces[t]`, `t` in `triangles`.
///
/// Each vertex sums the unnormalised corner normals of its triangles and is then divided by
/// `max(|n|, 1e-6)` (torch's `F.normalize(eps=1e-6)`). Corner products and summation order follow
/// the official `vertex_normals` (corner 1, then 2, then 0, triangles in order) so that results
/// agree to float rounding. Vertices touched by no triangle get a zero normal.
pub fn vertex_normals(vertices: &[f32], faces: &[[u32; 3]], triangles: &[u32]) -> Result<Vec<f32>> {
    let nv = check_points3("vertices", vertices)?;
    check_mesh(nv, faces, triangles)?;
    let v = |i: u32| -> [f32; 3] {
        let k = 3 * i as usize;
        [vertices[k], vertices[k + 1], vertices[k + 2]]
    };
    let mut acc = vec![[0.0f32; 3]; nv];
    for corner in [1usize, 2, 0] {
        for &t in triangles {
            let f = faces[t as usize];
            let (a, b, c) = (v(f[corner]), v(f[(corner + 1) % 3]), v(f[(corner + 2) % 3]));
            let n = cross(sub(b, a), sub(c, a));
            let dst = &mut acc[f[corner] as usize];
            for k in 0..3 {
                dst[k] += n[k];
            }
        }
    }
    let mut out = Vec::with_capacity(3 * nv);
    for n in acc {
        let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2])
            .sqrt()
            .max(NORMAL_EPS);
        out.extend_from_slice(&[n[0] / len, n[1] / len, n[2] / len]);
    }
    Ok(out)
}

/// Rasterises `faces[t]`, `t` in `triangles`, of screen-space vertices (V x 3) at `size x size`.
///
/// PyTorch3D semantics: a pixel is covered when all three barycentrics of its centre are > 0,
/// triangles of |area| ≤ 1e-8 are skipped, depths below 0 are ignored, and the smallest depth
/// wins (ties: the earlier triangle). Bounding-box traversal with a z-buffer.
pub fn rasterize(
    screen_vertices: &[f32],
    faces: &[[u32; 3]],
    triangles: &[u32],
    size: usize,
) -> Result<Fragments> {
    let nv = check_points3("screen vertices", screen_vertices)?;
    check_mesh(nv, faces, triangles)?;
    check_size(size)?;
    let n = size * size;
    let mut frags = Fragments {
        size,
        pix_to_face: vec![-1; n],
        bary: vec![[-1.0; 3]; n],
        zbuf: vec![-1.0; n],
    };
    let centres: Vec<f32> = (0..size).map(|k| pixel_center_ndc(k, size)).collect();
    let vert = |i: u32| -> [f32; 3] {
        let k = 3 * i as usize;
        [
            screen_vertices[k],
            screen_vertices[k + 1],
            raster_depth(screen_vertices[k + 2]),
        ]
    };
    for &t in triangles {
        let f = faces[t as usize];
        let (v0, v1, v2) = (vert(f[0]), vert(f[1]), vert(f[2]));
        let face_area = edge_function([v0[0], v0[1]], v1, v2);
        if face_area.abs() <= K_EPSILON {
            continue;
        }
        let x_min = v0[0].min(v1[0].min(v2[0]));
        let x_max = v0[0].max(v1[0].max(v2[0]));
        let y_min = v0[1].min(v1[1].min(v2[1]));
        let y_max = v0[1].max(v1[1].max(v2[1]));
        let (Some((j0, j1)), Some((i0, i1))) = (
            pixel_span(x_min, x_max, size),
            pixel_span(y_min, y_max, size),
        ) else {
            continue;
        };
        let area = edge_function([v2[0], v2[1]], v0, v1) + K_EPSILON;
        for i in i0..=i1 {
            let py = centres[i];
            if py < y_min || py > y_max {
                continue;
            }
            for (j, &px) in centres.iter().enumerate().take(j1 + 1).skip(j0) {
                if px < x_min || px > x_max {
                    continue;
                }
                let p = [px, py];
                let b = [
                    edge_function(p, v1, v2) / area,
                    edge_function(p, v2, v0) / area,
                    edge_function(p, v0, v1) / area,
                ];
                let pz = b[0] * v0[2] + b[1] * v1[2] + b[2] * v2[2];
                if pz < 0.0 || !(b[0] > 0.0 && b[1] > 0.0 && b[2] > 0.0) {
                    continue;
                }
                let k = i * size + j;
                if frags.pix_to_face[k] < 0 || pz < frags.zbuf[k] {
                    frags.pix_to_face[k] = t as i32;
                    frags.zbuf[k] = pz;
                    frags.bary[k] = b;
                }
            }
        }
    }
    Ok(frags)
}

/// Renders SMIRK's shaded, monochrome image of `faces[t]`, `t` in `triangles`.
///
/// `screen_vertices` (V x 3) place the mesh (see [`crate::camera::project_vertices`]);
/// `model_vertices` (V x 3, before the camera) give the normals, computed from the drawn
/// triangles only, as the official renderer does on its cropped mesh. Each covered pixel gets
/// `Σ b·albedo × shading(Σ b·n)` in all three channels (see [`shade`]).
pub fn render(
    screen_vertices: &[f32],
    model_vertices: &[f32],
    faces: &[[u32; 3]],
    triangles: &[u32],
    size: usize,
) -> Result<Render> {
    if screen_vertices.len() != model_vertices.len() {
        return Err(SmirkError::shape(
            "model vertices",
            format!("{} values, as the screen vertices", screen_vertices.len()),
            format!("{} values", model_vertices.len()),
        ));
    }
    let frags = rasterize(screen_vertices, faces, triangles, size)?;
    let normals = vertex_normals(model_vertices, faces, triangles)?;
    let n = size * size;
    let mut image = vec![0.0f32; 3 * n];
    let mut mask = vec![0.0f32; n];
    for k in 0..n {
        let t = frags.pix_to_face[k];
        if t < 0 {
            continue;
        }
        let f = faces[t as usize];
        let b = frags.bary[k];
        let mut nrm = [0.0f32; 3];
        let mut albedo = 0.0f32;
        for c in 0..3 {
            let vn = &normals[3 * f[c] as usize..3 * f[c] as usize + 3];
            albedo += b[c] * ALBEDO;
            for d in 0..3 {
                nrm[d] += b[c] * vn[d];
            }
        }
        let value = albedo * shade(nrm);
        for ch in 0..3 {
            image[ch * n + k] = value;
        }
        mask[k] = if value != 0.0 { 1.0 } else { 0.0 };
    }
    Ok(Render {
        size,
        image,
        mask,
        pix_to_face: frags.pix_to_face,
        bary: frags.bary,
    })
}

/// `F.normalize`'s eps for vertex normals.
pub(crate) const NORMAL_EPS: f32 = 1e-6;

/// The light directions of [`LIGHT_DIRECTIONS`], normalised.
pub(crate) fn unit_lights() -> [[f32; 3]; 5] {
    LIGHT_DIRECTIONS.map(|l| {
        let len = (l[0] * l[0] + l[1] * l[1] + l[2] * l[2]).sqrt().max(1e-12);
        [l[0] / len, l[1] / len, l[2] / len]
    })
}

/// Shading of a (not necessarily unit) normal: mean over the five lights of
/// `clamp(n · l̂, 0, 1) · 1.7` (the official `add_directionlight`).
pub fn shade(normal: [f32; 3]) -> f32 {
    let mut sum = 0.0f32;
    for d in unit_lights() {
        let dot = normal[0] * d[0] + normal[1] * d[1] + normal[2] * d[2];
        sum += dot.clamp(0.0, 1.0) * LIGHT_INTENSITY;
    }
    sum / LIGHT_DIRECTIONS.len() as f32
}

/// PyTorch3D's edge function `(p − a) × (b − a)` in 2D (x, y of `a` and `b`).
#[inline]
fn edge_function(p: [f32; 2], a: [f32; 3], b: [f32; 3]) -> f32 {
    (p[0] - a[0]) * (b[1] - a[1]) - (p[1] - a[1]) * (b[0] - a[0])
}

#[inline]
fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

/// torch.cross order of operations.
#[inline]
fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// Checks that every listed triangle exists and references existing vertices.
pub(crate) fn check_mesh(num_vertices: usize, faces: &[[u32; 3]], triangles: &[u32]) -> Result<()> {
    for &t in triangles {
        let Some(f) = faces.get(t as usize) else {
            return Err(SmirkError::Invalid(format!(
                "triangle index {t} out of range ({} faces)",
                faces.len()
            )));
        };
        if let Some(&v) = f.iter().find(|&&v| v as usize >= num_vertices) {
            return Err(SmirkError::Invalid(format!(
                "face {t} references vertex {v}, but there are {num_vertices} vertices"
            )));
        }
    }
    Ok(())
}

/// Image sizes the rasteriser accepts (1 to 8192 pixels a side).
pub(crate) fn check_size(size: usize) -> Result<()> {
    if size == 0 || size > 8192 {
        return Err(SmirkError::Invalid(format!(
            "image size {size} must be in 1..=8192"
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::CROP_SIZE;

    fn px(j: usize) -> f32 {
        pixel_center_ndc(j, CROP_SIZE)
    }

    #[test]
    fn single_triangle_coverage_and_barycentrics() {
        let v = [-0.5, -0.5, 0.0, 0.5, -0.5, 0.0, -0.5, 0.5, 0.0];
        let faces = [[0u32, 1, 2]];
        let fr = rasterize(&v, &faces, &[0], CROP_SIZE).unwrap();
        let mut covered = 0;
        for i in 0..CROP_SIZE {
            for j in 0..CROP_SIZE {
                let (x, y) = (px(j), px(i));
                let inside = x > -0.5 && y > -0.5 && x + y < 0.0;
                let k = i * CROP_SIZE + j;
                if (x + y).abs() > 1e-5 {
                    assert_eq!(fr.pix_to_face[k] == 0, inside, "pixel ({i}, {j})");
                }
                if fr.pix_to_face[k] == 0 {
                    covered += 1;
                    let b = fr.bary[k];
                    assert!((b.iter().sum::<f32>() - 1.0).abs() < 1e-5);
                    // Barycentric reconstruction of the pixel centre.
                    let rx = b[0] * -0.5 + b[1] * 0.5 + b[2] * -0.5;
                    let ry = b[0] * -0.5 + b[1] * -0.5 + b[2] * 0.5;
                    assert!((rx - x).abs() < 1e-5 && (ry - y).abs() < 1e-5);
                    assert!((fr.zbuf[k] - 10.0).abs() < 1e-6);
                }
            }
        }
        // Half of a 112 x 112 square.
        assert!(
            (covered as f32 - 112.0 * 112.0 / 2.0).abs() < 120.0,
            "{covered}"
        );
    }

    #[test]
    fn plane_at_known_depth() {
        // Screen z = 0.3 everywhere: rasteriser depth 10.3.
        let v = [
            -1.0, -1.0, 0.3, 1.0, -1.0, 0.3, 1.0, 1.0, 0.3, -1.0, 1.0, 0.3,
        ];
        let faces = [[0u32, 1, 2], [0, 2, 3]];
        let fr = rasterize(&v, &faces, &[0, 1], CROP_SIZE).unwrap();
        for i in 0..CROP_SIZE {
            for j in 0..CROP_SIZE {
                let k = i * CROP_SIZE + j;
                // Centres exactly on the shared diagonal have a zero barycentric in both
                // triangles and stay empty, as in PyTorch3D (strict inside test).
                assert_eq!(fr.pix_to_face[k] >= 0, i != j, "pixel ({i}, {j})");
                if i != j {
                    assert!((fr.zbuf[k] - 10.3).abs() < 1e-5);
                }
            }
        }
    }

    #[test]
    fn nearer_triangle_wins_regardless_of_order() {
        let near = [-0.8f32, -0.8, -0.5, 0.8, -0.8, -0.5, 0.0, 0.8, -0.5];
        let far = [-0.8f32, -0.8, 0.5, 0.8, -0.8, 0.5, 0.0, 0.8, 0.5];
        let v: Vec<f32> = near.iter().chain(far.iter()).copied().collect();
        let faces = [[0u32, 1, 2], [3, 4, 5]];
        for order in [[0u32, 1], [1, 0]] {
            let fr = rasterize(&v, &faces, &order, 32).unwrap();
            let centre = 16 * 32 + 16;
            assert_eq!(fr.pix_to_face[centre], 0);
            assert!((fr.zbuf[centre] - 9.5).abs() < 1e-5);
        }
    }

    #[test]
    fn normals_of_a_tetrahedron() {
        // Corner of the unit cube: faces on the three axis planes, outward normals, plus the slope.
        let v = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0];
        let faces = [[0u32, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]];
        let n = vertex_normals(&v, &faces, &[0, 1, 2, 3]).unwrap();
        let s = 1.0 / 3f32.sqrt();
        for k in 0..3 {
            assert!((n[k] + s).abs() < 1e-6, "{:?}", &n[0..3]);
        }
        // Vertex 3 = (0,0,1): faces (0,1,3) → (0,−1,0), (0,3,2) → (−1,0,0), (1,2,3) → (1,1,1);
        // their unnormalised sum is (0,0,1).
        let got = &n[9..12];
        assert!(got[0].abs() < 1e-6 && got[1].abs() < 1e-6 && (got[2] - 1.0).abs() < 1e-6);
        // A flat plane facing +z.
        let p = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0];
        let n = vertex_normals(&p, &[[0, 1, 2]], &[0]).unwrap();
        assert_eq!(&n[0..3], &[0.0, 0.0, 1.0]);
        // Untouched vertices are zero, not NaN.
        let n = vertex_normals(&p, &[[0, 1, 2]], &[]).unwrap();
        assert!(n.iter().all(|&x| x == 0.0));
    }

    #[test]
    fn shading_of_a_frontal_normal() {
        // n = +z: four lights at 1/√3, one at 1.
        let want = (4.0 / 3f32.sqrt() + 1.0) * 1.7 / 5.0;
        assert!((shade([0.0, 0.0, 1.0]) - want).abs() < 1e-6);
        assert_eq!(shade([0.0, 0.0, -1.0]), 0.0);
    }

    #[test]
    fn face_region_keeps_triangles_inside_the_mask() {
        let faces = [[0u32, 1, 2], [1, 2, 3], [2, 3, 4]];
        assert_eq!(face_region_triangles(&faces, &[0, 1, 2, 3]), vec![0, 1]);
        assert!(face_region_triangles(&faces, &[]).is_empty());
    }

    #[test]
    fn bad_input_is_an_error() {
        let v = [0.0f32, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0];
        let faces = [[0u32, 1, 2]];
        let mut nan = v;
        nan[4] = f32::NAN;
        assert!(matches!(
            rasterize(&nan, &faces, &[0], 8),
            Err(SmirkError::Invalid(_))
        ));
        assert!(matches!(
            rasterize(&v[..8], &faces, &[0], 8),
            Err(SmirkError::Shape { .. })
        ));
        assert!(matches!(
            rasterize(&v, &faces, &[1], 8),
            Err(SmirkError::Invalid(_))
        ));
        assert!(matches!(
            rasterize(&v, &[[0, 1, 3]], &[0], 8),
            Err(SmirkError::Invalid(_))
        ));
        assert!(matches!(
            rasterize(&v, &faces, &[0], 0),
            Err(SmirkError::Invalid(_))
        ));
        assert!(matches!(
            render(&v, &v[..6], &faces, &[0], 8),
            Err(SmirkError::Shape { .. })
        ));
    }
}

//! SMIRK's face render (`super::raster`) as a differentiable function of the mesh, for the
//! trainer.
//!
//! The translator's image loss has to reach the expression encoder through the render, so the
//! trainer needs `d image / d vertices`. This module follows PyTorch3D's `rasterize_meshes` with
//! `blur_radius = 0` and `faces_per_pixel = 1`, which is what SMIRK trains with:
//!
//! - **Visibility is not differentiated.** Which triangle a pixel sees (`pix_to_face`) comes from
//!   the exact hard rasteriser [`crate::render::rasterize`], run on a host copy of each batch
//!   item's screen-space vertices. Coverage and occlusion are piecewise constant in the vertices,
//!   so, as in PyTorch3D, silhouettes carry no gradient.
//! - **Everything after visibility is.** With the pixel's triangle fixed, its barycentric
//!   coordinates are recomputed as tensor ops from the screen-space `(x, y)` of the triangle's
//!   corners — PyTorch3D's edge functions at the pixel centre, divided by the signed area plus
//!   `kEpsilon`, the same formula and float order as `render::rasterize` (affine, not perspective
//!   corrected, not clipped) — so gradients reach the screen positions. The vertex normals are
//!   computed with tensor ops from the model-space vertices over the drawn triangles as
//!   [`crate::render::vertex_normals`] does, interpolated with those barycentrics and shaded by
//!   the five lights of [`crate::render::shade`]; so gradients reach the model-space vertices.
//!
//! The forward values equal [`crate::render::render`] to float rounding. Pixel centres come from
//! [`crate::camera::pixel_center_ndc`], the projection from [`crate::camera::project_tensor`].

use burn::tensor::{Device, IndexingUpdateOp, Int, Tensor, TensorData};

use crate::camera::pixel_center_ndc;
use crate::error::{Result, SmirkError};
use crate::render::{self, ALBEDO, K_EPSILON, LIGHT_DIRECTIONS, LIGHT_INTENSITY, NORMAL_EPS};

/// A differentiable render of a batch.
#[derive(Debug, Clone)]
pub struct DiffRender {
    /// Shaded image `[N, 3, S, S]`, background 0; differentiable in both vertex sets.
    pub image: Tensor<4>,
    /// `[N, 1, S, S]`: 1 where the image is non-zero (SMIRK's `rendered_mask`), else 0; no
    /// gradient.
    pub mask: Tensor<4>,
    /// Index into `faces` of the triangle seen at each pixel, −1 for background; `N·S·S`, item
    /// by item, pixel `(i, j)` of item `b` at `b·S·S + i·S + j`.
    pub pix_to_face: Vec<i32>,
}

/// A mesh topology prepared for differentiable rendering: the index tensors that do not depend on
/// the vertices, built once and reused for every batch.
#[derive(Debug, Clone)]
pub struct DiffRenderer {
    faces: Vec<[u32; 3]>,
    triangles: Vec<u32>,
    num_vertices: usize,
    /// `[3T]`: the corners `f[0], f[1], f[2]` of each drawn triangle `f`.
    corners: Tensor<1, Int>,
    /// `[3T]`: the vertex each corner normal is added to, in `vertex_normals`' order (all
    /// triangles' corner 1, then corner 2, then corner 0).
    normal_targets: Tensor<1, Int>,
    /// `[3, 5]`: the unit light directions as columns.
    lights: Tensor<2>,
    device: Device,
}

impl DiffRenderer {
    /// Prepares `faces[t]`, `t` in `triangles`, of a mesh with `num_vertices` vertices, on
    /// `device` (where the vertices will live).
    pub fn new(
        faces: &[[u32; 3]],
        triangles: &[u32],
        num_vertices: usize,
        device: &Device,
    ) -> Result<Self> {
        render::check_mesh(num_vertices, faces, triangles)?;
        let nt = triangles.len();
        let drawn = || triangles.iter().map(|&t| faces[t as usize]);
        let corners: Vec<i64> = drawn().flatten().map(i64::from).collect();
        let targets: Vec<i64> = [1usize, 2, 0]
            .iter()
            .flat_map(|&c| drawn().map(move |f| i64::from(f[c])))
            .collect();
        let int = |v: Vec<i64>| Tensor::<1, Int>::from_data(TensorData::new(v, [3 * nt]), device);
        // Normalised exactly as `render::shade` does.
        let mut lights = vec![0f32; 3 * LIGHT_DIRECTIONS.len()];
        for (k, l) in render::unit_lights().iter().enumerate() {
            for d in 0..3 {
                lights[d * LIGHT_DIRECTIONS.len() + k] = l[d];
            }
        }
        Ok(DiffRenderer {
            faces: faces.to_vec(),
            triangles: triangles.to_vec(),
            num_vertices,
            corners: int(corners),
            normal_targets: int(targets),
            lights: Tensor::from_data(TensorData::new(lights, [3, LIGHT_DIRECTIONS.len()]), device),
            device: device.clone(),
        })
    }

    /// The faces this renderer indexes (`pix_to_face` refers to them).
    pub fn faces(&self) -> &[[u32; 3]] {
        &self.faces
    }

    /// Unit vertex normals `[N, V, 3]` of model-space vertices `[N, V, 3]` over the drawn
    /// triangles, as [`render::vertex_normals`]: each vertex sums the corner normals
    /// `(b − a) × (c − a)` of its triangles, then is divided by `max(|n|, 1e-6)`.
    pub fn vertex_normals(&self, model: Tensor<3>) -> Tensor<3> {
        let [n, v, _] = model.dims();
        let nt = self.triangles.len();
        if nt == 0 {
            return Tensor::zeros([n, v, 3], &model.device());
        }
        let tri = model.select(1, self.corners.clone()).reshape([n, nt, 3, 3]);
        let corner = |c: usize| {
            tri.clone()
                .slice([0..n, 0..nt, c..c + 1])
                .reshape([n, nt, 3])
        };
        let (v0, v1, v2) = (corner(0), corner(1), corner(2));
        // Corner c of (v0, v1, v2) is (a, b, c) = (v_c, v_c+1, v_c+2); sum order 1, 2, 0.
        let corner_normal = |a: &Tensor<3>, b: &Tensor<3>, c: &Tensor<3>| {
            (b.clone() - a.clone()).cross(c.clone() - a.clone(), 2)
        };
        let normals = Tensor::cat(
            vec![
                corner_normal(&v1, &v2, &v0),
                corner_normal(&v2, &v0, &v1),
                corner_normal(&v0, &v1, &v2),
            ],
            1,
        );
        let sum = Tensor::<3>::zeros([n, v, 3], &normals.device()).select_assign(
            1,
            self.normal_targets.clone(),
            normals,
            IndexingUpdateOp::Add,
        );
        // max(|n|, eps) as sqrt(max(|n|², eps²)): the same value, and no 0/0 in the backward
        // pass at vertices no triangle touches.
        let len = sum
            .clone()
            .square()
            .sum_dim(2)
            .clamp_min(NORMAL_EPS * NORMAL_EPS)
            .sqrt();
        sum / len
    }

    /// Renders screen-space vertices `[N, V, 3]` (see [`crate::camera::project_tensor`]) shaded
    /// with the normals of the model-space vertices `[N, V, 3]` at `size x size`.
    ///
    /// When no item covers any pixel the image is a constant zero, outside the autodiff graph.
    pub fn render(&self, screen: Tensor<3>, model: Tensor<3>, size: usize) -> Result<DiffRender> {
        let [n, v, d] = screen.dims();
        if d != 3 || v != self.num_vertices {
            return Err(SmirkError::shape(
                "screen vertices",
                format!("[N, {}, 3]", self.num_vertices),
                format!("{:?}", screen.dims()),
            ));
        }
        if model.dims() != [n, v, 3] {
            return Err(SmirkError::shape(
                "model vertices",
                format!("{:?}, as the screen vertices", [n, v, 3]),
                format!("{:?}", model.dims()),
            ));
        }
        render::check_size(size)?;
        let device = screen.device();
        let npix = size * size;

        // 1. Visibility: the exact rasteriser on the host copy, no gradient.
        let host: Vec<f32> = screen
            .clone()
            .into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .map_err(|e| SmirkError::Backend(format!("{e:?}")))?;
        let centres: Vec<f32> = (0..size).map(|k| pixel_center_ndc(k, size)).collect();
        let mut pix_to_face = Vec::with_capacity(n * npix);
        let (mut pixels, mut corner_rows) = (Vec::new(), Vec::new());
        let (mut px, mut py) = (Vec::new(), Vec::new());
        for b in 0..n {
            let frags = render::rasterize(
                &host[b * v * 3..(b + 1) * v * 3],
                &self.faces,
                &self.triangles,
                size,
            )?;
            for (k, &t) in frags.pix_to_face.iter().enumerate() {
                if t < 0 {
                    continue;
                }
                pixels.push((b * npix + k) as i64);
                corner_rows.extend(
                    self.faces[t as usize]
                        .iter()
                        .map(|&c| (b * v) as i64 + i64::from(c)),
                );
                px.push(centres[k % size]);
                py.push(centres[k / size]);
            }
            pix_to_face.extend_from_slice(&frags.pix_to_face);
        }
        let p = pixels.len();
        if p == 0 {
            let zeros = Tensor::<4>::zeros([n, 3, size, size], &device);
            return Ok(DiffRender {
                mask: Tensor::zeros([n, 1, size, size], &device),
                image: zeros,
                pix_to_face,
            });
        }
        let corner_rows =
            Tensor::<1, Int>::from_data(TensorData::new(corner_rows, [3 * p]), &device);
        let col = |x: Vec<f32>| Tensor::<2>::from_data(TensorData::new(x, [p, 1]), &device);
        let (px, py) = (col(px), col(py));

        // 2. Barycentrics of each pixel centre in its triangle, as tensors of the corners.
        let tri = screen
            .reshape([n * v, 3])
            .select(0, corner_rows.clone())
            .reshape([p, 3, 3]);
        let coord = |d: usize| tri.clone().slice([0..p, 0..3, d..d + 1]).reshape([p, 3]);
        let (x, y) = (coord(0), coord(1));
        // Rolled corners: (a, b) = (v1, v2), (v2, v0), (v0, v1) for b0, b1, b2.
        let roll = |t: &Tensor<2>, k: usize| {
            Tensor::cat(
                vec![t.clone().slice([0..p, k..3]), t.clone().slice([0..p, 0..k])],
                1,
            )
        };
        let (xa, ya, xb, yb) = (roll(&x, 1), roll(&y, 1), roll(&x, 2), roll(&y, 2));
        // PyTorch3D's edge function (p − a) × (b − a).
        let edge = (px - xa.clone()) * (yb.clone() - ya.clone()) - (py - ya) * (xb.clone() - xa);
        // Signed area = edge(v2; v0, v1), the third column of (xb, yb) against (v0, v1).
        let c = |t: &Tensor<2>, k: usize| t.clone().slice([0..p, k..k + 1]);
        let area = (c(&x, 2) - c(&x, 0)) * (c(&y, 1) - c(&y, 0))
            - (c(&y, 2) - c(&y, 0)) * (c(&x, 1) - c(&x, 0))
            + K_EPSILON;
        let bary = edge / area; // [P, 3]

        // 3. Interpolated normals and shading.
        let normals = self
            .vertex_normals(model)
            .reshape([n * v, 3])
            .select(0, corner_rows)
            .reshape([p, 3, 3]);
        let normal = (bary.clone().reshape([p, 3, 1]) * normals)
            .sum_dim(1)
            .reshape([p, 3]);
        let albedo = (bary * ALBEDO).sum_dim(1);
        let shading = (normal.matmul(self.lights.clone()).clamp(0.0, 1.0) * LIGHT_INTENSITY)
            .sum_dim(1)
            / LIGHT_DIRECTIONS.len() as f32;
        let value = (albedo * shading).reshape([p]);

        // 4. Into the image.
        let pixels = Tensor::<1, Int>::from_data(TensorData::new(pixels, [p]), &device);
        let flat = Tensor::<1>::zeros([n * npix], &device).select_assign(
            0,
            pixels,
            value,
            IndexingUpdateOp::Add,
        );
        let plane = flat.reshape([n, 1, size, size]);
        let mask = plane.clone().detach().not_equal_elem(0.0).float().detach();
        Ok(DiffRender {
            image: plane.repeat_dim(1, 3),
            mask,
            pix_to_face,
        })
    }

    /// The device the index tensors live on.
    pub fn device(&self) -> &Device {
        &self.device
    }
}

/// One-off differentiable render of `faces[t]`, `t` in `triangles`: see [`DiffRenderer::render`].
/// Build a [`DiffRenderer`] once instead when rendering the same topology repeatedly.
pub fn render(
    screen: Tensor<3>,
    model: Tensor<3>,
    faces: &[[u32; 3]],
    triangles: &[u32],
    size: usize,
) -> Result<DiffRender> {
    let [_, v, _] = screen.dims();
    DiffRenderer::new(faces, triangles, v, &screen.device())?.render(screen, model, size)
}

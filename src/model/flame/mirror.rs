//! Mirror averaging, a test-time augmentation: the encoder also reads the crop mirrored left
//! to right, and those parameters, mirrored back, are averaged with the direct ones — the two
//! reads' errors partly cancel (open-model/README.md: the open model's landmark error).
//!
//! Mirroring the crop (column `j → size − 1 − j`) mirrors the landmark frame the networks
//! learn about screen `X = axis` ([`crate::camera::crop_mirror_axis`]: half a crop pixel off
//! the centre). The face model is mirror-symmetric about its own plane `H` (found from the
//! template: `x = 0` for FLAME, tilted for the open model, whose template keeps the frame of
//! the photo it was aligned to). The mirrored parameters are exact for the rotations (global
//! `S·R·H` with `S` the screen mirror, jaw `H·J·H`), the camera (`tx`, `ty` moved by the
//! plane's offset at the root joint and by the axis) and the eyelids (left ↔ right); identity
//! and expression are mirrored by least squares, the mirrored blendshape displacements
//! projected on the bases (close to closed under mirroring, not exactly: [`Mirror::residual`]).
//! The small symmetric solve is written here (Cholesky, `n ≤ 400`): no linear-algebra crate
//! is among the dependencies, and one would be far larger than the 30 lines it replaces.

use glam::{Mat3, Quat, Vec3};

use crate::error::{Result, SmirkError};
use crate::params::FaceParams;

/// The crop (CHW, `c x size x size`) mirrored left to right.
pub fn flip_chw(x: &[f32], size: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(x.len());
    for row in x.chunks_exact(size.max(1)) {
        out.extend(row.iter().rev());
    }
    out
}

/// A mesh's plane of mirror symmetry and the left ↔ right vertex correspondence.
#[derive(Debug, Clone, PartialEq)]
pub struct Symmetry {
    /// For every vertex, the vertex nearest its mirror image.
    pub map: Vec<usize>,
    /// Unit normal and a point of the plane.
    pub normal: Vec3,
    pub origin: Vec3,
    /// The largest distance from a vertex's mirror image to its partner, over the mesh's
    /// extent along the normal.
    pub worst: f32,
}

impl Symmetry {
    /// The plane and correspondence of `template` (`V x 3`): from `x = 0` through the
    /// centroid, a few rounds of matching every vertex's mirror image to its nearest vertex
    /// and refitting the plane to the pairs (midpoints on it, differences along its normal).
    pub fn of(template: &[f32]) -> Self {
        let v: Vec<Vec3> = template
            .chunks_exact(3)
            .map(|p| Vec3::new(p[0], p[1], p[2]))
            .collect();
        let n = v.len().max(1) as f32;
        let mut normal = Vec3::X;
        let mut origin = v.iter().copied().sum::<Vec3>() / n;
        let mut map = vec![0; v.len()];
        let mut worst = 0.0f32;
        // Vertices by height: a query only visits those whose height is within the best
        // distance so far (a sweep outwards from its own height).
        let mut by_y: Vec<usize> = (0..v.len()).collect();
        by_y.sort_by(|&a, &b| v[a].y.total_cmp(&v[b].y));
        let nearest = |q: Vec3| -> (usize, f32) {
            let start = by_y.partition_point(|&i| v[i].y < q.y);
            let mut best = (usize::MAX, f32::INFINITY);
            let (mut lo, mut hi) = (start, start);
            loop {
                let up = hi < by_y.len() && (v[by_y[hi]].y - q.y).powi(2) < best.1;
                let down = lo > 0 && (q.y - v[by_y[lo - 1]].y).powi(2) < best.1;
                if !up && !down {
                    break;
                }
                for (go, i) in [(up, hi), (down, lo.wrapping_sub(1))] {
                    if go {
                        let d = v[by_y[i]].distance_squared(q);
                        if d < best.1 {
                            best = (by_y[i], d);
                        }
                    }
                }
                hi += up as usize;
                lo -= down as usize;
            }
            best
        };
        for round in 0..6 {
            worst = 0.0;
            for (i, p) in v.iter().enumerate() {
                let (best, d) = nearest(reflect(*p, normal, origin));
                map[i] = if best == usize::MAX { i } else { best };
                worst = worst.max(d.sqrt());
            }
            if round == 5 {
                break;
            }
            // The pairs' differences point along the normal (either way), their midpoints
            // lie on the plane.
            let dir: Vec3 = v
                .iter()
                .zip(&map)
                .map(|(p, &j)| {
                    let d = *p - v[j];
                    if d.dot(normal) < 0.0 { -d } else { d }
                })
                .sum();
            if dir.length_squared() > 0.0 {
                normal = dir.normalize();
            }
            origin = v
                .iter()
                .zip(&map)
                .map(|(p, &j)| 0.5 * (*p + v[j]))
                .sum::<Vec3>()
                / n;
        }
        let along = v.iter().map(|p| p.dot(normal));
        let (lo, hi) = along.fold((f32::MAX, f32::MIN), |(l, h), x| (l.min(x), h.max(x)));
        Symmetry {
            map,
            normal,
            origin,
            worst: worst / (hi - lo).max(f32::MIN_POSITIVE),
        }
    }

    /// The mirror image of a point.
    pub fn reflect(&self, p: Vec3) -> Vec3 {
        reflect(p, self.normal, self.origin)
    }

    /// The mirror image of a displacement (the reflection's linear part).
    pub fn reflect_dir(&self, d: Vec3) -> Vec3 {
        d - 2.0 * d.dot(self.normal) * self.normal
    }

    /// The mirror image of a `V x 3` mesh (`true`) or displacement field (`false`):
    /// vertex `i` takes its partner's reflected position.
    pub fn mirror_mesh(&self, v: &[f32], points: bool) -> Vec<f32> {
        let mut out = Vec::with_capacity(v.len());
        for &j in &self.map {
            let p = Vec3::new(v[j * 3], v[j * 3 + 1], v[j * 3 + 2]);
            let r = if points {
                self.reflect(p)
            } else {
                self.reflect_dir(p)
            };
            out.extend([r.x, r.y, r.z]);
        }
        out
    }
}

fn reflect(p: Vec3, normal: Vec3, origin: Vec3) -> Vec3 {
    p - 2.0 * (p - origin).dot(normal) * normal
}

/// How a parameter set of one face model changes when the face is mirrored.
#[derive(Debug, Clone)]
pub struct Mirror {
    n_shape: usize,
    n_exp: usize,
    /// `β' = shape·β + shape_offset` (row-major `n_shape x n_shape`): the offset takes up the
    /// template's own asymmetry.
    shape: Vec<f32>,
    shape_offset: Vec<f32>,
    /// `ψ' = exp·ψ`.
    exp: Vec<f32>,
    pub symmetry: Symmetry,
    /// The template's root joint (the global rotation's centre).
    root: Vec3,
    /// What the least-squares fits leave: `‖B·M − mirrored B‖ / ‖mirrored B‖` for identity
    /// and expression (0 for bases closed under mirroring).
    pub residual: [f32; 2],
}

impl Mirror {
    /// The mirror of a face model with `template` (`V x 3`), root joint `root` and
    /// blendshapes `dirs`, one row of `V·3` per parameter: `n_shape` identity rows, then
    /// `n_exp` expression rows (the FLAME layer's own layout; [`crate::model::flame::Flame::mirror`]
    /// passes them).
    pub fn new(
        template: &[f32],
        root: [f32; 3],
        dirs: &[f32],
        n_shape: usize,
        n_exp: usize,
    ) -> Result<Self> {
        let n3 = template.len();
        if n3 == 0 || !n3.is_multiple_of(3) || dirs.len() != (n_shape + n_exp) * n3 {
            return Err(SmirkError::shape(
                "mirror: blendshapes",
                format!("{} rows of {n3} values", n_shape + n_exp),
                format!("{} values", dirs.len()),
            ));
        }
        let symmetry = Symmetry::of(template);
        let mirrored: Vec<f32> = dirs
            .chunks_exact(n3)
            .flat_map(|row| symmetry.mirror_mesh(row, false))
            .collect();
        let asym: Vec<f32> = symmetry
            .mirror_mesh(template, true)
            .iter()
            .zip(template)
            .map(|(m, t)| m - t)
            .collect();
        let (id, ex) = (n_shape * n3, (n_shape + n_exp) * n3);
        let (shape, shape_offset, rs) = fit(&dirs[..id], &mirrored[..id], &asym, n3);
        let (exp, _, re) = fit(&dirs[id..ex], &mirrored[id..ex], &[], n3);
        Ok(Mirror {
            n_shape,
            n_exp,
            shape,
            shape_offset,
            exp,
            symmetry,
            root: Vec3::from(root),
            residual: [rs, re],
        })
    }

    /// `p` for the face mirrored left to right about screen `X = axis` (`X → 2·axis − X`;
    /// a flipped crop's is [`crate::camera::crop_mirror_axis`]).
    pub fn apply(&self, p: &FaceParams, axis: f32) -> Result<FaceParams> {
        let check = |name: &str, v: &[f32], n: usize| {
            if v.len() == n {
                Ok(())
            } else {
                Err(SmirkError::shape(
                    format!("mirror: {name}"),
                    format!("{n} values"),
                    format!("{} values", v.len()),
                ))
            }
        };
        check("shape", &p.shape, self.n_shape)?;
        check("expression", &p.expression, self.n_exp)?;
        check("pose", &p.pose, 3)?;
        check("jaw", &p.jaw, 3)?;
        check("eyelid", &p.eyelid, 2)?;
        check("cam", &p.cam, 3)?;
        let mat = |m: &[f32], x: &[f32], offset: &[f32]| -> Vec<f32> {
            m.chunks_exact(x.len().max(1))
                .enumerate()
                .map(|(r, row)| {
                    row.iter().zip(x).map(|(a, b)| a * b).sum::<f32>()
                        + offset.get(r).copied().unwrap_or(0.0)
                })
                .collect()
        };
        let n = self.symmetry.normal;
        let h = Mat3::IDENTITY - 2.0 * Mat3::from_cols(n * n.x, n * n.y, n * n.z);
        let s = Mat3::from_diagonal(Vec3::new(-1.0, 1.0, 1.0));
        let rotation = |m: Mat3| {
            let r = Quat::from_mat3(&m).normalize().to_scaled_axis();
            vec![r.x, r.y, r.z]
        };
        let axis_angle =
            |r: &[f32]| Mat3::from_quat(Quat::from_scaled_axis(Vec3::new(r[0], r[1], r[2])));
        // The screen image `S·(P + t)` of the posed mesh `P = R·(v − J0) + J0` is the
        // mirrored parameters' `R'·(v' − J0) + J0 + t'` (the same root joint: the mirrored
        // mesh has the same proportions) with `v = H(v')` at the partner vertices:
        // `R' = S·R·H` and `t' = S·t + S·J0 − J0 + S·R·(H(J0) − J0)` (the last term 0 for a
        // root on the plane; depth is unused by the orthographic camera).
        let r = axis_angle(&p.pose);
        let t = Vec3::new(p.cam[1], p.cam[2], 0.0);
        let j0 = self.root;
        let t2 = s * t + s * j0 - j0 + s * r * (self.symmetry.reflect(j0) - j0);
        Ok(FaceParams {
            shape: mat(&self.shape, &p.shape, &self.shape_offset),
            expression: mat(&self.exp, &p.expression, &[]),
            pose: rotation(s * r * h),
            jaw: rotation(h * axis_angle(&p.jaw) * h),
            eyelid: vec![p.eyelid[1], p.eyelid[0]],
            // X = s·(x + tx): the axis moves X by 2·axis, tx by 2·axis / s.
            cam: vec![p.cam[0], t2.x + 2.0 * axis / p.cam[0], t2.y],
        })
    }
}

/// Least squares `B·M ≈ mirror(B)` and `B·c ≈ offset` for the rows `b` of `Bᵀ` (`n` rows of
/// `len`, their mirror images `t` alike): `M` row-major (`M[r][c]`: coefficient `r` of row
/// `c`'s mirror), `c`, and the relative residual of `M`. The products run on gemm in f32
/// (FLAME's 350 rows of 15,069 in tens of milliseconds); the solve in f64.
fn fit(b: &[f32], t: &[f32], offset: &[f32], len: usize) -> (Vec<f32>, Vec<f32>, f32) {
    let n = b.len() / len.max(1);
    if n == 0 {
        return (vec![], vec![], 0.0);
    }
    let f64s = |v: Vec<f32>| -> Vec<f64> { v.into_iter().map(|x| x as f64).collect() };
    let gram = f64s(crate::kernels::rows_dot_rows(n, n, len, b, b));
    // btt[i·n + c] = b_i · t_c; tt[c] = t_c · t_c.
    let btt = f64s(crate::kernels::rows_dot_rows(n, n, len, b, t));
    let tt: Vec<f64> = t
        .chunks_exact(len)
        .map(|r| r.iter().map(|&x| x as f64 * x as f64).sum())
        .collect();
    let mut rhs: Vec<Vec<f64>> = (0..n)
        .map(|c| (0..n).map(|i| btt[i * n + c]).collect())
        .collect();
    let with_offset = !offset.is_empty();
    if with_offset {
        rhs.push(f64s(crate::kernels::rows_dot_rows(n, 1, len, b, offset)));
    }
    let mut g = gram.clone();
    cholesky_solve(&mut g, n, &mut rhs);
    let mut m = vec![0.0f32; n * n];
    // ‖B·m − t‖² = ‖t‖² − 2·mᵀ(Bᵀt) + mᵀ·G·m per column, from the products alone.
    let (mut err, mut norm) = (0.0, 0.0);
    for (c, sol) in rhs.iter().take(n).enumerate() {
        for r in 0..n {
            m[r * n + c] = sol[r] as f32;
        }
        let bt: Vec<f64> = (0..n).map(|i| btt[i * n + c]).collect();
        let gm: Vec<f64> = gram.chunks_exact(n).map(|row| dot(row, sol)).collect();
        err += (tt[c] - 2.0 * dot(sol, &bt) + dot(sol, &gm)).max(0.0);
        norm += tt[c];
    }
    let offset = if with_offset {
        rhs[n].iter().map(|&x| x as f32).collect()
    } else {
        vec![]
    };
    (m, offset, (err / norm.max(f64::MIN_POSITIVE)).sqrt() as f32)
}

/// `x·y` (the fit's `n`-long vectors).
fn dot(x: &[f64], y: &[f64]) -> f64 {
    x.iter().zip(y).map(|(p, q)| p * q).sum()
}

/// Solves `G·x = r` in place for each `r` (`G` symmetric positive definite, `n x n`,
/// overwritten by its Cholesky factor). A singular `G` (a zero column) leaves those
/// coefficients 0.
fn cholesky_solve(g: &mut [f64], n: usize, rhs: &mut [Vec<f64>]) {
    for j in 0..n {
        let mut d = g[j * n + j];
        for k in 0..j {
            d -= g[j * n + k] * g[j * n + k];
        }
        let d = if d > 1e-12 * g[j * n + j].abs().max(1e-300) {
            d.sqrt()
        } else {
            0.0
        };
        g[j * n + j] = d;
        for i in j + 1..n {
            let mut s = g[i * n + j];
            for k in 0..j {
                s -= g[i * n + k] * g[j * n + k];
            }
            g[i * n + j] = if d > 0.0 { s / d } else { 0.0 };
        }
    }
    for r in rhs.iter_mut() {
        for i in 0..n {
            let mut s = r[i];
            for k in 0..i {
                s -= g[i * n + k] * r[k];
            }
            r[i] = if g[i * n + i] > 0.0 {
                s / g[i * n + i]
            } else {
                0.0
            };
        }
        for i in (0..n).rev() {
            let mut s = r[i];
            for k in i + 1..n {
                s -= g[k * n + i] * r[k];
            }
            r[i] = if g[i * n + i] > 0.0 {
                s / g[i * n + i]
            } else {
                0.0
            };
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A toy model closed under mirroring: vertex pairs `(±x, y, z)` and one on the axis; the
    /// identity rows are a random displacement and its mirror image, the expression rows a
    /// symmetric and an antisymmetric one.
    fn toy() -> (Vec<f32>, Vec<f32>, Vec<usize>) {
        let template = vec![
            0.3, 0.1, 0.2, -0.3, 0.1, 0.2, 0.5, -0.4, 0.1, -0.5, -0.4, 0.1, 0.0, 0.2, 0.4,
        ];
        let map = vec![1, 0, 3, 2, 4];
        let d: Vec<f32> = (0..15)
            .map(|i| ((i * 37 % 11) as f32 - 5.0) * 0.01)
            .collect();
        let mirror = |b: &[f32]| -> Vec<f32> {
            (0..15)
                .map(|i| {
                    let (v, k) = (i / 3, i % 3);
                    let s = if k == 0 { -1.0 } else { 1.0 };
                    s * b[map[v] * 3 + k]
                })
                .collect()
        };
        let md = mirror(&d);
        let sym: Vec<f32> = d.iter().zip(&md).map(|(a, b)| a + b).collect();
        let anti: Vec<f32> = d.iter().zip(&md).map(|(a, b)| a - b).collect();
        let dirs = [d.clone(), md, sym, anti].concat();
        (template, dirs, map)
    }

    fn params(shape: Vec<f32>, expression: Vec<f32>) -> FaceParams {
        FaceParams {
            shape,
            expression,
            pose: vec![0.1, 0.2, 0.3],
            jaw: vec![0.15, 0.05, -0.02],
            eyelid: vec![0.2, 0.9],
            cam: vec![7.0, 0.03, -0.01],
        }
    }

    #[test]
    fn flipping_a_crop_reverses_its_rows_and_twice_is_the_identity() {
        let x: Vec<f32> = (0..2 * 3 * 3).map(|v| v as f32).collect();
        let f = flip_chw(&x, 3);
        assert_eq!(&f[..6], &[2.0, 1.0, 0.0, 5.0, 4.0, 3.0]);
        assert_eq!(flip_chw(&f, 3), x);
    }

    #[test]
    fn a_closed_basis_mirrors_exactly() {
        let (template, dirs, map) = toy();
        let sym = Symmetry::of(&template);
        assert_eq!(sym.map, map);
        assert!(
            sym.worst < 1e-6 && (sym.normal - Vec3::X).length() < 1e-6,
            "{sym:?}"
        );
        let m = Mirror::new(&template, [0.0, 0.1, 0.2], &dirs, 2, 2).unwrap();
        assert!(m.residual.iter().all(|&r| r < 1e-3), "{:?}", m.residual);
        // The mesh's linear part, T + B·β + B·ψ, of the mirrored parameters is the mirror
        // image of the original mesh.
        let p = params(vec![0.7, -1.3], vec![0.4, 2.0]);
        let q = m.apply(&p, 0.0).unwrap();
        let mesh = |p: &FaceParams| -> Vec<f32> {
            let c: Vec<f32> = p.shape.iter().chain(&p.expression).copied().collect();
            (0..15)
                .map(|i| template[i] + (0..4).map(|r| c[r] * dirs[r * 15 + i]).sum::<f32>())
                .collect()
        };
        let (a, b) = (mesh(&p), mesh(&q));
        for (i, bi) in b.iter().enumerate() {
            let (v, k) = (i / 3, i % 3);
            let s = if k == 0 { -1.0 } else { 1.0 };
            assert!((bi - s * a[map[v] * 3 + k]).abs() < 1e-5, "coordinate {i}");
        }
        // Swapped identity rows, the symmetric row kept and the antisymmetric one negated.
        assert!((q.shape[0] + 1.3).abs() < 1e-5 && (q.shape[1] - 0.7).abs() < 1e-5);
        assert!((q.expression[0] - 0.4).abs() < 1e-5 && (q.expression[1] + 2.0).abs() < 1e-5);
        let near = |a: &[f32], b: &[f32]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5);
        assert!(near(&q.pose, &[0.1, -0.2, -0.3]), "{:?}", q.pose);
        assert!(near(&q.jaw, &[0.15, -0.05, 0.02]), "{:?}", q.jaw);
        assert_eq!(q.eyelid, [0.9, 0.2]);
        assert!(near(&q.cam, &[7.0, -0.03, -0.01]), "{:?}", q.cam);
        let back = m.apply(&q, 0.0).unwrap();
        assert!(
            near(&back.shape, &p.shape) && near(&back.pose, &p.pose) && near(&back.cam, &p.cam)
        );
        let avg = FaceParams::mean(&[p.clone(), q.clone()]).unwrap();
        assert!(near(&avg.pose, &[0.1, 0.0, 0.0]));
        assert_eq!(avg.eyelid, [0.55, 0.55]);
    }

    #[test]
    fn an_asymmetric_template_goes_into_the_identity_offset() {
        // T + d/2 for the first identity row d: the offset is the least-squares fit of what
        // the template's own plane leaves of the asymmetry, so it leaves less of it.
        let (mut template, dirs, _) = toy();
        for i in 0..15 {
            template[i] += 0.5 * dirs[i];
        }
        let m = Mirror::new(&template, [0.0; 3], &dirs[..2 * 15], 2, 0).unwrap();
        let asym: Vec<f32> = m
            .symmetry
            .mirror_mesh(&template, true)
            .iter()
            .zip(&template)
            .map(|(a, t)| a - t)
            .collect();
        let c = &m.shape_offset;
        let norm = |f: &dyn Fn(usize) -> f32| (0..15).map(|i| f(i).powi(2)).sum::<f32>().sqrt();
        let left = norm(&|i| asym[i] - c[0] * dirs[i] - c[1] * dirs[15 + i]);
        let size = norm(&|i| asym[i]);
        assert!(size > 0.01 && left < 0.9 * size, "{c:?}: {left} of {size}");
    }

    #[test]
    fn mismatched_sizes_are_named_errors() {
        let (template, dirs, _) = toy();
        let e = Mirror::new(&template, [0.0; 3], &dirs[..14], 2, 2).unwrap_err();
        assert!(e.to_string().contains("mirror: blendshapes"), "{e}");
        let m = Mirror::new(&template, [0.0; 3], &dirs, 2, 2).unwrap();
        let e = m
            .apply(&params(vec![0.0; 3], vec![0.0; 2]), 0.0)
            .unwrap_err();
        assert!(e.to_string().contains("mirror: shape"), "{e}");
    }

    #[test]
    fn cholesky_solves_a_worked_system() {
        // [[4, 2], [2, 3]] · [1, -2] = [0, -4]
        let mut g = vec![4.0, 2.0, 2.0, 3.0];
        let mut r = vec![vec![0.0, -4.0]];
        cholesky_solve(&mut g, 2, &mut r);
        assert!((r[0][0] - 1.0).abs() < 1e-12 && (r[0][1] + 2.0).abs() < 1e-12);
    }

    #[test]
    fn a_tilted_model_mirrors_about_its_own_plane() {
        // The toy turned 0.3 rad about y and shifted: the plane follows, and the mirrored
        // parameters still describe the screen-mirrored posed mesh (rigid part, root at J0).
        let (template, _, map) = toy();
        let turn = Mat3::from_rotation_y(0.3);
        let shift = Vec3::new(0.05, -0.02, 0.01);
        let moved: Vec<f32> = template
            .chunks_exact(3)
            .flat_map(|p| (turn * Vec3::new(p[0], p[1], p[2]) + shift).to_array())
            .collect();
        let sym = Symmetry::of(&moved);
        assert_eq!(sym.map, map);
        assert!(
            (sym.normal.abs() - (turn * Vec3::X).abs()).length() < 1e-5,
            "{sym:?}"
        );
        let root = Vec3::new(0.01, 0.1, 0.2);
        let m = Mirror::new(&moved, root.to_array(), &vec![0.0; 4 * 15], 2, 2).unwrap();
        let p = params(vec![0.0; 2], vec![0.0; 2]);
        let q = m.apply(&p, 0.0).unwrap();
        let screen = |p: &FaceParams| -> Vec<Vec3> {
            let r = Mat3::from_quat(Quat::from_scaled_axis(Vec3::from_slice(&p.pose)));
            let t = Vec3::new(p.cam[1], p.cam[2], 0.0);
            moved
                .chunks_exact(3)
                .map(|v| {
                    let s = r * (Vec3::from_slice(v) - root) + root + t;
                    Vec3::new(s.x, s.y, 0.0) * p.cam[0]
                })
                .collect()
        };
        let (a, b) = (screen(&p), screen(&q));
        for (i, &j) in map.iter().enumerate() {
            let want = Vec3::new(-a[j].x, a[j].y, 0.0);
            assert!(
                (b[i] - want).length() < 1e-4,
                "vertex {i}: {:?} vs {want:?}",
                b[i]
            );
        }
    }
}

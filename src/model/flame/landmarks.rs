//! FLAME's MediaPipe landmarks on the host, in f64: the layer of [`super::Flame::forward`]
//! restricted to the few hundred vertices those landmarks lie on, for test-time fitting.
//!
//! A fit evaluates the landmarks hundreds of times per photo; on the whole mesh with tensor ops
//! that is milliseconds each, here it is microseconds. Shape, expression and eyelid components
//! act linearly once the rotations are fixed, so their exact derivatives are one skinning each
//! ([`HostLandmarks::component_column`]).

use crate::error::{Result, SmirkError};
use crate::io::model_data::{FlameData, SmirkAssets};

use super::FlameConfig;

/// The landmark part of a FLAME model, on the host.
#[derive(Debug, Clone)]
pub struct HostLandmarks {
    n_shape: usize,
    n_exp: usize,
    num_joints: usize,
    parents: Vec<usize>,
    /// Per landmark: its triangle's corners (indices into the used vertices) and weights.
    corners: Vec<[(usize, f64); 3]>,
    /// `[U·3]`: template of the used vertices.
    template: Vec<f64>,
    /// `[(n_shape + n_exp), U·3]`: the kept blendshapes at the used vertices.
    dirs: Vec<f64>,
    /// `[9·(J − 1), U·3]`
    posedirs: Vec<f64>,
    /// `[U, J]`
    weights: Vec<f64>,
    /// `[J·3]` and `[(n_shape + n_exp), J·3]`: the joints' rest positions and how each
    /// component moves them (the regressor applied to the template and to each blendshape).
    joint_template: Vec<f64>,
    joint_dirs: Vec<f64>,
    /// `[L, 3]` each: the eyelid fields at the landmarks (added after skinning).
    l_eyelid: Vec<[f64; 3]>,
    r_eyelid: Vec<[f64; 3]>,
}

/// A face before its pose: the used vertices and the joints that shape and expression give.
#[derive(Debug, Clone, PartialEq)]
pub struct Rest {
    vertices: Vec<f64>,
    joints: Vec<[f64; 3]>,
}

/// What a pose does to every vertex: the blended rigid transforms and the pose-corrective
/// offsets (the parts of [`HostLandmarks::landmarks`] that depend only on the rotations).
#[derive(Debug, Clone)]
pub struct Skinning {
    /// Per joint: world rotation and translation (`R_i`, `t_i − R_i·J_i`).
    transforms: Vec<([[f64; 3]; 3], [f64; 3])>,
    /// `[U·3]`
    pose_offsets: Vec<f64>,
}

/// Axis-angle to a rotation matrix, as smplx's `batch_rodrigues` (the 1e-8 is added to each
/// component before the norm).
pub fn rodrigues(r: [f64; 3]) -> [[f64; 3]; 3] {
    let angle = r
        .iter()
        .map(|x| (x + 1e-8) * (x + 1e-8))
        .sum::<f64>()
        .sqrt();
    let [x, y, z] = r.map(|v| v / angle);
    let k = [[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]];
    let (s, c) = angle.sin_cos();
    let k2 = matmul(k, k);
    std::array::from_fn(|i| {
        std::array::from_fn(|j| (i == j) as u8 as f64 + s * k[i][j] + (1.0 - c) * k2[i][j])
    })
}

/// The product of two 3x3 matrices.
pub fn matmul(a: [[f64; 3]; 3], b: [[f64; 3]; 3]) -> [[f64; 3]; 3] {
    std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|k| a[i][k] * b[k][j]).sum()))
}

fn apply(r: &[[f64; 3]; 3], v: [f64; 3]) -> [f64; 3] {
    std::array::from_fn(|i| r[i][0] * v[0] + r[i][1] * v[1] + r[i][2] * v[2])
}

impl HostLandmarks {
    /// The landmark part of `data` with SMIRK's MediaPipe embedding, keeping `config`'s
    /// components; `parents` as [`super::Flame`] checked them.
    pub(super) fn new(
        data: &FlameData,
        assets: &SmirkAssets,
        config: FlameConfig,
        parents: &[usize],
        dirs_all: &[f32],
        posedirs_all: &[f32],
    ) -> Result<Self> {
        let (v, j) = (data.num_vertices, data.num_joints);
        let e = &assets.mediapipe;
        // The used vertices, in first-seen order, and each landmark's corners among them.
        let mut local = vec![usize::MAX; v];
        let mut used = Vec::new();
        let mut corners = Vec::with_capacity(e.faces.len());
        for (&f, b) in e.faces.iter().zip(&e.bary) {
            let tri = data.faces.get(f as usize).ok_or_else(|| {
                SmirkError::Invalid(format!("mediapipe embedding: triangle {f} out of range"))
            })?;
            corners.push(std::array::from_fn(|c| {
                let vi = tri[c] as usize;
                if local[vi] == usize::MAX {
                    local[vi] = used.len();
                    used.push(vi);
                }
                (local[vi], b[c] as f64)
            }));
        }
        let u = used.len();
        let n = config.n_shape + config.n_exp;
        let p = 9 * (j - 1);
        // Rows of a `[rows, V·3]` table at the used vertices.
        let gather = |table: &[f32], rows: usize| -> Vec<f64> {
            let mut out = Vec::with_capacity(rows * u * 3);
            for r in 0..rows {
                for &vi in &used {
                    for c in 0..3 {
                        out.push(table[r * v * 3 + vi * 3 + c] as f64);
                    }
                }
            }
            out
        };
        // The regressor applied to a `[V·3]` row, skipping its zeros (it is sparse).
        let regress = |row: &[f32]| -> Vec<f64> {
            let mut out = vec![0f64; j * 3];
            for ji in 0..j {
                for vi in 0..v {
                    let w = data.j_regressor[ji * v + vi] as f64;
                    if w != 0.0 {
                        for c in 0..3 {
                            out[ji * 3 + c] += w * row[vi * 3 + c] as f64;
                        }
                    }
                }
            }
            out
        };
        let mut joint_dirs = Vec::with_capacity(n * j * 3);
        for r in 0..n {
            joint_dirs.extend(regress(&dirs_all[r * v * 3..(r + 1) * v * 3]));
        }
        let field = |f: &[f32]| -> Vec<[f64; 3]> {
            corners
                .iter()
                .map(|cs: &[(usize, f64); 3]| {
                    std::array::from_fn(|c| {
                        cs.iter().map(|&(l, w)| w * f[used[l] * 3 + c] as f64).sum()
                    })
                })
                .collect()
        };
        Ok(HostLandmarks {
            n_shape: config.n_shape,
            n_exp: config.n_exp,
            num_joints: j,
            parents: parents.to_vec(),
            template: gather(&data.v_template, 1),
            dirs: gather(dirs_all, n),
            posedirs: gather(posedirs_all, p),
            weights: used
                .iter()
                .flat_map(|&vi| data.weights[vi * j..(vi + 1) * j].iter().map(|&w| w as f64))
                .collect(),
            joint_template: regress(&data.v_template),
            joint_dirs,
            l_eyelid: field(&assets.l_eyelid),
            r_eyelid: field(&assets.r_eyelid),
            corners,
        })
    }

    /// How many landmarks (105 in SMIRK).
    pub fn len(&self) -> usize {
        self.corners.len()
    }

    pub fn is_empty(&self) -> bool {
        self.corners.is_empty()
    }

    /// How many shape and expression components the layer takes.
    pub fn config(&self) -> FlameConfig {
        FlameConfig {
            n_shape: self.n_shape,
            n_exp: self.n_exp,
        }
    }

    fn used(&self) -> usize {
        self.template.len() / 3
    }

    /// The rest shape of `shape` and `expression` (zero-padded to the layer's sizes).
    pub fn rest(&self, shape: &[f32], expression: &[f32]) -> Result<Rest> {
        if shape.len() > self.n_shape || expression.len() > self.n_exp {
            return Err(SmirkError::shape(
                "shape / expression",
                format!("at most {} / {} values", self.n_shape, self.n_exp),
                format!("{} / {}", shape.len(), expression.len()),
            ));
        }
        let coeffs = shape.iter().enumerate().chain(
            expression
                .iter()
                .enumerate()
                .map(|(k, x)| (self.n_shape + k, x)),
        );
        let mut vertices = self.template.clone();
        let mut joints = self.joint_template.clone();
        let (u3, j3) = (vertices.len(), joints.len());
        for (k, &x) in coeffs {
            let x = x as f64;
            if x == 0.0 {
                continue;
            }
            for (o, d) in vertices.iter_mut().zip(&self.dirs[k * u3..(k + 1) * u3]) {
                *o += x * d;
            }
            for (o, d) in joints
                .iter_mut()
                .zip(&self.joint_dirs[k * j3..(k + 1) * j3])
            {
                *o += x * d;
            }
        }
        Ok(Rest {
            vertices,
            joints: joints.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
        })
    }

    /// The rotations' part of the layer for a global `pose` and `jaw` (neck and eyes at rest).
    pub fn skinning(&self, rest: &Rest, pose: [f64; 3], jaw: [f64; 3]) -> Skinning {
        let j = self.num_joints;
        let rots: Vec<[[f64; 3]; 3]> = (0..j)
            .map(|i| match i {
                0 => rodrigues(pose),
                2 => rodrigues(jaw),
                _ => rodrigues([0.0; 3]),
            })
            .collect();
        let u3 = self.used() * 3;
        let mut pose_offsets = vec![0f64; u3];
        for (i, r) in rots.iter().enumerate().skip(1) {
            // The pose feature: each rotation minus the identity, row by row.
            for (e, &rab) in r.iter().flatten().enumerate() {
                let f = rab - (e % 4 == 0) as u8 as f64;
                if f == 0.0 {
                    continue;
                }
                let q = (i - 1) * 9 + e;
                for (o, d) in pose_offsets
                    .iter_mut()
                    .zip(&self.posedirs[q * u3..(q + 1) * u3])
                {
                    *o += f * d;
                }
            }
        }
        let mut chain: Vec<([[f64; 3]; 3], [f64; 3])> = Vec::with_capacity(j);
        for i in 0..j {
            chain.push(if i == 0 {
                (rots[0], rest.joints[0])
            } else {
                let (pr, pt) = chain[self.parents[i]];
                let jp = rest.joints[self.parents[i]];
                let rel = std::array::from_fn(|c| rest.joints[i][c] - jp[c]);
                let t = apply(&pr, rel);
                (matmul(pr, rots[i]), std::array::from_fn(|c| t[c] + pt[c]))
            });
        }
        let transforms = chain
            .iter()
            .zip(&rest.joints)
            .map(|((r, t), jt)| {
                let rj = apply(r, *jt);
                (*r, std::array::from_fn(|c| t[c] - rj[c]))
            })
            .collect();
        Skinning {
            transforms,
            pose_offsets,
        }
    }

    /// The landmarks (model space, metres) of `rest` under `skin`, with `eyelid` closure
    /// `[left, right]`.
    pub fn landmarks(&self, rest: &Rest, skin: &Skinning, eyelid: [f64; 2]) -> Vec<[f64; 3]> {
        self.corners
            .iter()
            .enumerate()
            .map(|(l, cs)| {
                let mut p = [0f64; 3];
                for &(u, w) in cs {
                    let x = self.skin_vertex(rest, skin, u);
                    p.iter_mut().zip(x).for_each(|(o, x)| *o += w * x);
                }
                let (r, l) = (self.r_eyelid[l], self.l_eyelid[l]);
                std::array::from_fn(|c| p[c] + eyelid[1] * r[c] + eyelid[0] * l[c])
            })
            .collect()
    }

    /// Vertex `u` skinned: `Σ_j w_j (R_j v + t_j)` with `v` the rest vertex plus its pose offset.
    fn skin_vertex(&self, rest: &Rest, skin: &Skinning, u: usize) -> [f64; 3] {
        let j = self.num_joints;
        let v: [f64; 3] =
            std::array::from_fn(|c| rest.vertices[u * 3 + c] + skin.pose_offsets[u * 3 + c]);
        let mut out = [0f64; 3];
        for (ji, (r, t)) in skin.transforms.iter().enumerate() {
            let w = self.weights[u * j + ji];
            if w == 0.0 {
                continue;
            }
            let x = apply(r, v);
            for c in 0..3 {
                out[c] += w * (x[c] + t[c]);
            }
        }
        out
    }

    /// How the landmarks move per unit of shape (`k < n_shape`) or expression component
    /// (`n_shape + i`), at `rest` under `skin`: exact, since a component moves the rest
    /// vertices and joints linearly and the rotations stay as they are. `base` is
    /// [`Self::landmarks`] of `rest`, `skin` and `eyelid`.
    pub fn component_column(
        &self,
        rest: &Rest,
        skin: &Skinning,
        eyelid: [f64; 2],
        k: usize,
        base: &[[f64; 3]],
    ) -> Vec<[f64; 3]> {
        let (u3, j3) = (rest.vertices.len(), rest.joints.len() * 3);
        let mut moved = rest.clone();
        for (o, d) in moved
            .vertices
            .iter_mut()
            .zip(&self.dirs[k * u3..(k + 1) * u3])
        {
            *o += d;
        }
        let joint_dirs = &self.joint_dirs[k * j3..(k + 1) * j3];
        for (jt, d) in moved.joints.iter_mut().zip(joint_dirs.chunks_exact(3)) {
            jt.iter_mut().zip(d).for_each(|(o, d)| *o += d);
        }
        // The translations depend on the joints: re-chain them with the same rotations.
        let mut skin2 = skin.clone();
        self.rechain(&moved, &mut skin2);
        self.landmarks(&moved, &skin2, eyelid)
            .iter()
            .zip(base)
            .map(|(a, b)| std::array::from_fn(|c| a[c] - b[c]))
            .collect()
    }

    /// `skin`'s translations for `rest`'s joints, its rotations kept.
    fn rechain(&self, rest: &Rest, skin: &mut Skinning) {
        let j = self.num_joints;
        let mut t_world: Vec<[f64; 3]> = Vec::with_capacity(j);
        for i in 0..j {
            let t = if i == 0 {
                rest.joints[0]
            } else {
                let p = self.parents[i];
                let rel = std::array::from_fn(|c| rest.joints[i][c] - rest.joints[p][c]);
                let x = apply(&skin.transforms[p].0, rel);
                std::array::from_fn(|c| x[c] + t_world[p][c])
            };
            t_world.push(t);
        }
        for (i, (r, t)) in skin.transforms.iter_mut().enumerate() {
            let rj = apply(r, rest.joints[i]);
            *t = std::array::from_fn(|c| t_world[i][c] - rj[c]);
        }
    }

    /// How the landmarks move per unit of eyelid closure `[left, right][side]` (a field added
    /// after skinning, so the same in every pose).
    pub fn eyelid_column(&self, side: usize) -> Vec<[f64; 3]> {
        match side {
            0 => self.l_eyelid.clone(),
            _ => self.r_eyelid.clone(),
        }
    }
}

//! A FLAME face as a glTF rig ([`crate::io::gltf`]): what three.js, Babylon or Blender need to
//! show and animate a reconstruction.
//!
//! - Base mesh: the neutral shaped face, `template + shapedirs · shape` (no expression, no
//!   pose), with smooth vertex normals.
//! - Morph targets: the expression blendshapes as offsets (all, or the strongest N by
//!   `|expression_i| · ‖basis_i‖`), then SMIRK's two eyelid fields; the mesh's default weights
//!   are the face's expression and eyelid values, the names in `mesh.extras.targetNames`.
//! - Skin: FLAME's joints (root, neck, jaw, eyes for FLAME's five) in its kinematic tree, at the
//!   joints the regressor gives on the base mesh; the four largest skinning weights per vertex,
//!   renormalised; inverse bind matrices that undo each joint's rest position. The root
//!   carries the global rotation (as the OBJ export's vertices do; optional) and the jaw its
//!   rotation, as quaternions from the axis-angle parameters. SMIRK has no neck or eye
//!   parameters: those joints stay at rest.
//!
//! What glTF cannot say, so the file leaves it out: FLAME's pose-corrective blendshapes
//! (offsets that depend on the joint rotations), the joints' movement with the expression
//! (the regressor is applied to the neutral shape only), and SMIRK's adding the eyelids after
//! skinning (here they are morph targets, skinned with the rest). At zero rotation the file's
//! mesh is FLAME's exactly; with a jaw rotation θ a vertex moves from FLAME's by at most its
//! pose-corrective offset plus `w_jaw · 2 sin(θ/2)` times the expression's jaw-joint shift and
//! eyelid offset (tests/gltf.rs checks this bound).

use crate::error::{Result, SmirkError};
use crate::io::gltf::{self as g, Animation, Joint, MorphTarget, Scene, Skin};
use crate::params::FaceParams;

use super::Flame;

/// What goes into an export.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GltfOptions {
    /// Keep only the N strongest expression blendshapes (`None`: all of them).
    pub targets: Option<usize>,
    /// Put the global rotation on the root joint (the head as in the photo) or leave it at rest.
    pub global_pose: bool,
}

impl Default for GltfOptions {
    fn default() -> Self {
        GltfOptions {
            targets: None,
            global_pose: true,
        }
    }
}

/// A FLAME layer's arrays on the host, ready to write a face as glTF.
#[derive(Debug, Clone)]
pub struct Rig {
    n_shape: usize,
    n_exp: usize,
    num_vertices: usize,
    parents: Vec<usize>,
    faces: Vec<[u32; 3]>,
    /// `[V·3]`, `[n_shape, V·3]`, `[n_exp, V·3]`
    template: Vec<f32>,
    shape_dirs: Vec<f32>,
    exp_dirs: Vec<f32>,
    /// `‖exp_dirs[i]‖`
    exp_norms: Vec<f32>,
    /// `[J, V]`
    regressor: Vec<f32>,
    influences: Vec<[u16; 4]>,
    influence_weights: Vec<[f32; 4]>,
    /// `[V·3]` each.
    l_eyelid: Vec<f32>,
    r_eyelid: Vec<f32>,
}

/// Axis-angle (3 values) → unit quaternion `[x, y, z, w]`.
pub fn quaternion(r: &[f32]) -> [f32; 4] {
    let q = glam::DQuat::from_scaled_axis(glam::DVec3::new(r[0] as f64, r[1] as f64, r[2] as f64));
    [q.x as f32, q.y as f32, q.z as f32, q.w as f32]
}

/// Per vertex: four joint indices and their weights (`JOINTS_0`, `WEIGHTS_0`).
type Influences = (Vec<[u16; 4]>, Vec<[f32; 4]>);

/// The four largest of each vertex's `J` weights (`[V, J]`), renormalised to sum to one.
fn top_four(weights: &[f32], j: usize) -> Result<Influences> {
    let mut idx = Vec::with_capacity(weights.len() / j);
    let mut w = Vec::with_capacity(weights.len() / j);
    for (v, row) in weights.chunks_exact(j).enumerate() {
        let mut order: Vec<usize> = (0..j).collect();
        order.sort_by(|&a, &b| row[b].total_cmp(&row[a]));
        let kept = &order[..j.min(4)];
        let sum: f32 = kept.iter().map(|&k| row[k].max(0.0)).sum();
        if sum <= 0.0 || !sum.is_finite() {
            return Err(SmirkError::Invalid(format!(
                "skinning weights: vertex {v} has no positive weight"
            )));
        }
        let mut ji = [0u16; 4];
        let mut wi = [0f32; 4];
        // Unused slots point at joint 0, as glTF asks of zero weights.
        for (s, &k) in kept.iter().enumerate().filter(|(_, k)| row[**k] > 0.0) {
            ji[s] = k as u16;
            wi[s] = row[k] / sum;
        }
        idx.push(ji);
        w.push(wi);
    }
    Ok((idx, w))
}

/// Area-weighted vertex normals of `pos` (`[V·3]`) on `faces`; +z where a vertex has none.
fn normals(pos: &[f32], faces: &[[u32; 3]]) -> Vec<f32> {
    let mut n = vec![0f64; pos.len()];
    let p = |i: u32| -> [f64; 3] { std::array::from_fn(|k| pos[i as usize * 3 + k] as f64) };
    for f in faces {
        let (a, b, c) = (p(f[0]), p(f[1]), p(f[2]));
        let (u, w) = (
            [b[0] - a[0], b[1] - a[1], b[2] - a[2]],
            [c[0] - a[0], c[1] - a[1], c[2] - a[2]],
        );
        let cross = [
            u[1] * w[2] - u[2] * w[1],
            u[2] * w[0] - u[0] * w[2],
            u[0] * w[1] - u[1] * w[0],
        ];
        for &vi in f {
            for k in 0..3 {
                n[vi as usize * 3 + k] += cross[k];
            }
        }
    }
    n.chunks_exact(3)
        .flat_map(|c| {
            let l = (c[0] * c[0] + c[1] * c[1] + c[2] * c[2]).sqrt();
            if l > 0.0 {
                [(c[0] / l) as f32, (c[1] / l) as f32, (c[2] / l) as f32]
            } else {
                [0.0, 0.0, 1.0]
            }
        })
        .collect()
}

impl Rig {
    /// Read a FLAME layer's template, blendshapes, regressor, weights and eyelids back to the
    /// host (once; each export then only does the shape blend).
    pub fn new(flame: &Flame) -> Result<Self> {
        let host = |t: &burn::tensor::Tensor<2>| crate::device::to_host(t.clone());
        let (v, j) = (flame.num_vertices, flame.num_joints);
        let (n_shape, n_exp) = (flame.config.n_shape, flame.config.n_exp);
        let mut shape_dirs = host(&flame.dirs)?;
        let exp_dirs = shape_dirs.split_off(n_shape * v * 3);
        let exp_norms = exp_dirs
            .chunks_exact(v * 3)
            .map(|d| d.iter().map(|x| x * x).sum::<f32>().sqrt())
            .collect();
        let (influences, influence_weights) = top_four(&host(&flame.weights)?, j)?;
        Ok(Rig {
            n_shape,
            n_exp,
            num_vertices: v,
            parents: flame.parents.clone(),
            faces: flame.faces.clone(),
            template: host(&flame.v_template)?,
            shape_dirs,
            exp_dirs,
            exp_norms,
            regressor: host(&flame.j_regressor)?,
            influences,
            influence_weights,
            l_eyelid: host(&flame.l_eyelid)?,
            r_eyelid: host(&flame.r_eyelid)?,
        })
    }

    /// How many expression blendshapes the model has (the most targets an export can keep).
    pub fn num_expressions(&self) -> usize {
        self.n_exp
    }

    /// The parameters have the model's sizes (shape and expression at most the model's, as
    /// the FLAME layer zero-pads them) and finite values.
    fn check(&self, p: &FaceParams) -> Result<()> {
        p.validate()?;
        for (what, got, most) in [
            ("shape", p.shape.len(), self.n_shape),
            ("expression", p.expression.len(), self.n_exp),
        ] {
            if got > most {
                return Err(SmirkError::shape(
                    what,
                    format!("at most {most} values"),
                    got.to_string(),
                ));
            }
        }
        Ok(())
    }

    /// `template + shapedirs · shape`, `[V·3]`.
    fn base(&self, shape: &[f32]) -> Vec<f32> {
        let mut out = self.template.clone();
        let n = out.len();
        for (b, dir) in shape.iter().zip(self.shape_dirs.chunks_exact(n)) {
            if *b != 0.0 {
                out.iter_mut().zip(dir).for_each(|(o, d)| *o += b * d);
            }
        }
        out
    }

    /// The joints the regressor gives on `base`, and the skin with `rotations` (one axis-angle
    /// per joint) on them.
    fn skin(&self, base: &[f32], rotations: &[[f32; 3]]) -> Skin {
        let v = self.num_vertices;
        let joints: Vec<[f64; 3]> = self
            .regressor
            .chunks_exact(v)
            .map(|row| {
                std::array::from_fn(|k| {
                    row.iter()
                        .enumerate()
                        .map(|(i, r)| *r as f64 * base[i * 3 + k] as f64)
                        .sum()
                })
            })
            .collect();
        let names = ["root", "neck", "jaw", "left_eye", "right_eye"];
        let joint_nodes = joints
            .iter()
            .enumerate()
            .map(|(i, at)| {
                let (parent, from) = match i {
                    0 => (None, [0.0; 3]),
                    _ => (Some(self.parents[i]), joints[self.parents[i]]),
                };
                Joint {
                    name: names
                        .get(i)
                        .filter(|_| joints.len() == names.len())
                        .map_or_else(|| format!("joint_{i}"), |n| n.to_string()),
                    parent,
                    translation: std::array::from_fn(|k| (at[k] - from[k]) as f32),
                    rotation: quaternion(&rotations[i]),
                }
            })
            .collect();
        // Column-major translation by −J_i.
        let inverse_bind = joints
            .iter()
            .map(|at| {
                let mut m = [0f32; 16];
                (0..4).for_each(|d| m[d * 5] = 1.0);
                (0..3).for_each(|k| m[12 + k] = -at[k] as f32);
                m
            })
            .collect();
        Skin {
            joints: joint_nodes,
            inverse_bind,
            influences: self.influences.clone(),
            influence_weights: self.influence_weights.clone(),
        }
    }

    /// Per joint, the axis-angle rotation a face gives it: the root the global pose (if
    /// asked), the jaw (joint 2) the jaw's; the rest none.
    fn rotations(&self, p: &FaceParams, opts: &GltfOptions) -> Vec<[f32; 3]> {
        let mut r = vec![[0f32; 3]; self.parents.len()];
        if opts.global_pose {
            r[0] = [p.pose[0], p.pose[1], p.pose[2]];
        }
        if let Some(jaw) = r.get_mut(2) {
            *jaw = [p.jaw[0], p.jaw[1], p.jaw[2]];
        }
        r
    }

    /// The expression blendshapes to keep, strongest first by `score(i)`, or all in order.
    fn chosen(&self, score: impl Fn(usize) -> f32, opts: &GltfOptions) -> Vec<usize> {
        let mut all: Vec<usize> = (0..self.n_exp).collect();
        if let Some(n) = opts.targets.filter(|&n| n < self.n_exp) {
            all.sort_by(|&a, &b| score(b).total_cmp(&score(a)).then(a.cmp(&b)));
            all.truncate(n);
        }
        all
    }

    /// The kept expression blendshapes and the two eyelids as morph targets.
    fn targets(&self, kept: &[usize]) -> Vec<MorphTarget> {
        let n = self.num_vertices * 3;
        kept.iter()
            .map(|&i| MorphTarget {
                name: format!("expression.{i}"),
                positions: self.exp_dirs[i * n..(i + 1) * n].to_vec(),
            })
            .chain([
                MorphTarget {
                    name: "eyelid.0".into(),
                    positions: self.l_eyelid.clone(),
                },
                MorphTarget {
                    name: "eyelid.1".into(),
                    positions: self.r_eyelid.clone(),
                },
            ])
            .collect()
    }

    /// A face's morph weights for the kept targets: its expression values, then its eyelids.
    fn weights(p: &FaceParams, kept: &[usize]) -> Vec<f32> {
        kept.iter()
            .map(|&i| p.expression.get(i).copied().unwrap_or(0.0))
            .chain([p.eyelid[0], p.eyelid[1]])
            .collect()
    }

    /// One face as a `.glb`: its neutral shape, its expression as the default morph weights, its
    /// jaw (and global) rotation on the joints.
    pub fn glb(&self, p: &FaceParams, opts: &GltfOptions) -> Result<Vec<u8>> {
        self.check(p)?;
        let kept = self.chosen(
            |i| p.expression.get(i).map_or(0.0, |e| e.abs()) * self.exp_norms[i],
            opts,
        );
        let base = self.base(&p.shape);
        let skin = self.skin(&base, &self.rotations(p, opts));
        self.write(&base, &kept, &Self::weights(p, &kept), &skin, None)
    }

    /// A sequence of faces (`(time in seconds, parameters)`, times increasing) as one animated
    /// `.glb`: the base shape is the frames' mean identity, the rest pose and default weights
    /// the first frame's; the morph weights and the jaw (and root) rotations are LINEAR
    /// channels. Targets are ranked by their largest `|expression_i| · ‖basis_i‖` over frames.
    pub fn animated_glb(
        &self,
        frames: &[(f32, FaceParams)],
        opts: &GltfOptions,
    ) -> Result<Vec<u8>> {
        let Some((_, first)) = frames.first() else {
            return Err(SmirkError::Invalid("animation: no frames".into()));
        };
        for (t, p) in frames {
            self.check(p)?;
            if p.shape.len() != first.shape.len() {
                return Err(SmirkError::Invalid(
                    "animation: every frame's shape must have the same length".into(),
                ));
            }
            if !t.is_finite() {
                return Err(SmirkError::Invalid(format!(
                    "animation: time {t} is not finite"
                )));
            }
        }
        let n = frames.len() as f32;
        let mean_shape: Vec<f32> = (0..first.shape.len())
            .map(|k| frames.iter().map(|(_, p)| p.shape[k]).sum::<f32>() / n)
            .collect();
        let kept = self.chosen(
            |i| {
                frames.iter().fold(0f32, |m, (_, p)| {
                    m.max(p.expression.get(i).map_or(0.0, |e| e.abs()))
                }) * self.exp_norms[i]
            },
            opts,
        );
        let base = self.base(&mean_shape);
        let skin = self.skin(&base, &self.rotations(first, opts));
        let rots: Vec<Vec<[f32; 3]>> = frames
            .iter()
            .map(|(_, p)| self.rotations(p, opts))
            .collect();
        let animated_joints = std::iter::once(0)
            .filter(|_| opts.global_pose)
            .chain((self.parents.len() > 2).then_some(2));
        let animation = Animation {
            name: "face".into(),
            times: frames.iter().map(|(t, _)| *t).collect(),
            morph_weights: Some(
                frames
                    .iter()
                    .flat_map(|(_, p)| Self::weights(p, &kept))
                    .collect(),
            ),
            rotations: animated_joints
                .map(|j| (j, rots.iter().map(|r| quaternion(&r[j])).collect()))
                .collect(),
        };
        self.write(
            &base,
            &kept,
            &Self::weights(first, &kept),
            &skin,
            Some(&animation),
        )
    }

    fn write(
        &self,
        base: &[f32],
        kept: &[usize],
        weights: &[f32],
        skin: &Skin,
        animation: Option<&Animation>,
    ) -> Result<Vec<u8>> {
        let normals = normals(base, &self.faces);
        let targets = self.targets(kept);
        g::to_glb(&Scene {
            name: "face",
            mesh: g::Mesh {
                positions: base,
                normals: Some(&normals),
                triangles: &self.faces,
                targets: &targets,
                weights,
            },
            skin: Some(skin),
            animation,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quaternion_of_a_quarter_turn_about_z() {
        let q = quaternion(&[0.0, 0.0, std::f32::consts::FRAC_PI_2]);
        let h = std::f32::consts::FRAC_1_SQRT_2;
        for (a, b) in q.iter().zip([0.0, 0.0, h, h]) {
            assert!((a - b).abs() < 1e-6, "{q:?}");
        }
        assert_eq!(quaternion(&[0.0; 3]), [0.0, 0.0, 0.0, 1.0]);
    }

    #[test]
    fn top_four_drops_the_smallest_and_renormalises() {
        let (j, w) = top_four(&[0.1, 0.4, 0.05, 0.25, 0.2], 5).unwrap();
        assert_eq!(j[0], [1, 3, 4, 0]);
        let (j, _) = top_four(&[0.0, 0.0, 1.0, 0.0, 0.0], 5).unwrap();
        assert_eq!(j[0], [2, 0, 0, 0]);
        let s: f32 = w[0].iter().sum();
        assert!((s - 1.0).abs() < 1e-6);
        assert!((w[0][0] - 0.4 / 0.95).abs() < 1e-6);
        assert!(top_four(&[0.0; 5], 5).is_err());
    }

    #[test]
    fn normals_of_a_triangle_in_the_xy_plane_point_up() {
        let n = normals(&[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0], &[[0, 1, 2]]);
        assert_eq!(n, [0.0, 0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0]);
    }
}

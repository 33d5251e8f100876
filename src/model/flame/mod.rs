//! The FLAME layer as SMIRK uses it (the official `src/FLAME/FLAME.py`): linear blend skinning
//! (smplx `lbs.py`), SMIRK's eyelid blendshapes, and barycentric landmarks — the 105 MediaPipe
//! points, the 68 FAN points with the dynamic contour, and the 68 static 3D points. Written with
//! burn tensor ops, so the same code runs on every device and differentiates for the trainer.

pub mod landmarks;
pub mod mirror;
pub mod rig;

use burn::tensor::{Device, Int, Tensor, TensorData};

use crate::error::{Result, SmirkError};
use crate::io::model_data::{FlameData, LandmarkEmbedding, SmirkAssets};
use crate::params::FlameParams;

/// How many identity and expression coefficients the layer takes (300 / 50 for SMIRK).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct FlameConfig {
    pub n_shape: usize,
    pub n_exp: usize,
}

impl Default for FlameConfig {
    fn default() -> Self {
        FlameConfig {
            n_shape: 300,
            n_exp: 50,
        }
    }
}

/// Rows of the dynamic contour table (yaw −39°..39°, folded as the official `FLAME.py` does).
const CONTOUR_ROWS: usize = 79;
const CONTOUR_POINTS: usize = 17;

/// FLAME outputs for N faces (model space, metres).
#[derive(Debug, Clone)]
pub struct FlameOutput {
    /// `[N, V, 3]`
    pub vertices: Tensor<3>,
    /// `[N, 68, 3]`: 17 dynamic contour points then 51 static.
    pub landmarks_fan: Tensor<3>,
    /// `[N, 68, 3]`: the full 3D landmark set.
    pub landmarks_fan_3d: Tensor<3>,
    /// `[N, 105, 3]`: the MediaPipe subset SMIRK's landmark loss uses.
    pub landmarks_mp: Tensor<3>,
}

/// Landmark embedding on the device: flat vertex indices (3 per point) and barycentrics.
#[derive(Debug, Clone)]
struct Embedding {
    /// `[3L]`: the corners of each landmark's triangle, uploaded once.
    vertex_idx: Tensor<1, Int>,
    bary: Tensor<2>,
}

/// The FLAME layer with its model and assets on a device.
#[derive(Debug, Clone)]
pub struct Flame {
    config: FlameConfig,
    num_vertices: usize,
    num_joints: usize,
    faces: Vec<[u32; 3]>,
    /// `[V, 3]`
    v_template: Tensor<2>,
    /// `[n_shape + n_exp, V·3]`: the used columns of shapedirs, transposed for one matmul.
    dirs: Tensor<2>,
    /// `[9·(J−1), V·3]`
    posedirs: Tensor<2>,
    /// `[J, V]`
    j_regressor: Tensor<2>,
    /// `[V, J]`
    weights: Tensor<2>,
    parents: Vec<usize>,
    /// `[V, 3]` each.
    l_eyelid: Tensor<2>,
    r_eyelid: Tensor<2>,
    mediapipe: Embedding,
    fan_static: Embedding,
    fan_full: Embedding,
    /// Host copy of the 79 x 17 contour table (per-sample selection happens on the host).
    fan_dynamic: LandmarkEmbedding,
    /// The MediaPipe landmarks on the host, for test-time fitting.
    host_mp: landmarks::HostLandmarks,
    device: Device,
}

fn tensor2(data: Vec<f32>, shape: [usize; 2], device: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(data, shape), device)
}

fn embedding(
    e: &LandmarkEmbedding,
    faces: &[[u32; 3]],
    what: &str,
    device: &Device,
) -> Result<Embedding> {
    let mut vertex_idx = Vec::with_capacity(e.faces.len() * 3);
    for &f in &e.faces {
        let tri = faces.get(f as usize).ok_or_else(|| {
            SmirkError::Invalid(format!(
                "{what}: triangle {f} out of range ({} triangles)",
                faces.len()
            ))
        })?;
        vertex_idx.extend(tri.iter().map(|&v| v as i64));
    }
    if e.bary.len() != e.faces.len() {
        return Err(SmirkError::shape(
            what,
            format!("{} barycentric rows", e.faces.len()),
            e.bary.len().to_string(),
        ));
    }
    let bary = e.bary.iter().flatten().copied().collect();
    Ok(Embedding {
        vertex_idx: Tensor::from_data(TensorData::new(vertex_idx, [3 * e.faces.len()]), device),
        bary: tensor2(bary, [e.faces.len(), 3], device),
    })
}

/// Axis-angle `[M, 3]` → rotation matrices `[M, 3, 3]`, exactly as smplx's `batch_rodrigues`
/// (the 1e-8 is added to each component before the norm).
pub fn rodrigues(r: Tensor<2>) -> Tensor<3> {
    let [m, _] = r.dims();
    let device = r.device();
    let angle = (r.clone() + 1e-8).powi_scalar(2).sum_dim(1).sqrt();
    let dir = r / angle.clone();
    let (cos, sin) = (
        angle.clone().cos().reshape([m, 1, 1]),
        angle.sin().reshape([m, 1, 1]),
    );
    let c = |i: usize| dir.clone().slice([0..m, i..i + 1]);
    let (rx, ry, rz) = (c(0), c(1), c(2));
    let zero = Tensor::<2>::zeros([m, 1], &device);
    let k = Tensor::cat(
        vec![
            zero.clone(),
            -rz.clone(),
            ry.clone(),
            rz,
            zero.clone(),
            -rx.clone(),
            -ry,
            rx,
            zero,
        ],
        1,
    )
    .reshape([m, 3, 3]);
    let eye = Tensor::<2>::eye(3, &device).reshape([1, 3, 3]);
    eye + k.clone() * sin + k.clone().matmul(k) * (-cos + 1.0)
}

/// The model's arrays and SMIRK's assets have the sizes the model says, the components asked
/// for exist, and the joint tree and faces are valid; returns each joint's parent.
fn check_model(data: &FlameData, assets: &SmirkAssets, config: FlameConfig) -> Result<Vec<usize>> {
    let (v, j) = (data.num_vertices, data.num_joints);
    let k_total = data.shape_total + data.exp_total;
    if config.n_shape > data.shape_total || config.n_exp > data.exp_total {
        return Err(SmirkError::Invalid(format!(
            "FLAME model has {} shape and {} expression components, {} and {} were asked for",
            data.shape_total, data.exp_total, config.n_shape, config.n_exp
        )));
    }
    let p = 9 * (j - 1);
    let checks = [
        ("v_template", data.v_template.len(), v * 3),
        ("shapedirs", data.shapedirs.len(), v * 3 * k_total),
        ("posedirs", data.posedirs.len(), v * 3 * p),
        ("J_regressor", data.j_regressor.len(), j * v),
        ("weights", data.weights.len(), v * j),
        ("parents", data.parents.len(), j),
        ("l_eyelid", assets.l_eyelid.len(), v * 3),
        ("r_eyelid", assets.r_eyelid.len(), v * 3),
        (
            "dynamic contour",
            assets.fan_dynamic.faces.len(),
            CONTOUR_ROWS * CONTOUR_POINTS,
        ),
    ];
    for (what, got, want) in checks {
        if got != want {
            return Err(SmirkError::shape(
                what,
                format!("{want} values"),
                format!("{got}"),
            ));
        }
    }
    let mut parents = Vec::with_capacity(j);
    for (i, &par) in data.parents.iter().enumerate() {
        match (i, par) {
            (0, _) => parents.push(0),
            (_, q) if q >= 0 && (q as usize) < i => parents.push(q as usize),
            _ => {
                return Err(SmirkError::Invalid(format!(
                    "kintree: joint {i} has parent {par}; parents must precede children"
                )));
            }
        }
    }
    if let Some(bad) = data.faces.iter().flatten().find(|&&x| x as usize >= v) {
        return Err(SmirkError::Invalid(format!(
            "faces: vertex index {bad} out of range ({v} vertices)"
        )));
    }
    Ok(parents)
}

/// Rows of the kept shape and expression blendshapes: `shapedirs[:, :, 0:n_shape]` and
/// `[:, :, shape_total:shape_total + n_exp]`, each `[V·3]`.
fn kept_blendshapes(data: &FlameData, config: FlameConfig) -> Vec<f32> {
    let v = data.num_vertices;
    let k_total = data.shape_total + data.exp_total;
    let n = config.n_shape + config.n_exp;
    let mut dirs = vec![0f32; n * v * 3];
    let cols: Vec<usize> = (0..config.n_shape)
        .chain(data.shape_total..data.shape_total + config.n_exp)
        .collect();
    for (row, &col) in cols.iter().enumerate() {
        for e in 0..v * 3 {
            dirs[row * v * 3 + e] = data.shapedirs[e * k_total + col];
        }
    }
    dirs
}

/// The pose blendshapes as rows `[9·(J − 1), V·3]`.
fn pose_blendshapes(data: &FlameData) -> Vec<f32> {
    let (v, p) = (data.num_vertices, 9 * (data.num_joints - 1));
    let mut posedirs = vec![0f32; p * v * 3];
    for e in 0..v * 3 {
        for q in 0..p {
            posedirs[q * v * 3 + e] = data.posedirs[e * p + q];
        }
    }
    posedirs
}

impl Flame {
    /// Put a model and SMIRK's assets on `device`, keeping `config.n_shape` identity and
    /// `config.n_exp` expression components.
    pub fn new(
        data: &FlameData,
        assets: &SmirkAssets,
        config: FlameConfig,
        device: &Device,
    ) -> Result<Self> {
        let (v, j) = (data.num_vertices, data.num_joints);
        let parents = check_model(data, assets, config)?;
        let p = 9 * (j - 1);
        let n = config.n_shape + config.n_exp;
        let (dirs, posedirs) = (kept_blendshapes(data, config), pose_blendshapes(data));
        let host_mp =
            landmarks::HostLandmarks::new(data, assets, config, &parents, &dirs, &posedirs)?;
        Ok(Flame {
            config,
            num_vertices: v,
            num_joints: j,
            faces: data.faces.clone(),
            v_template: tensor2(data.v_template.clone(), [v, 3], device),
            dirs: tensor2(dirs, [n, v * 3], device),
            posedirs: tensor2(posedirs, [p, v * 3], device),
            j_regressor: tensor2(data.j_regressor.clone(), [j, v], device),
            weights: tensor2(data.weights.clone(), [v, j], device),
            parents,
            l_eyelid: tensor2(assets.l_eyelid.clone(), [v, 3], device),
            r_eyelid: tensor2(assets.r_eyelid.clone(), [v, 3], device),
            mediapipe: embedding(
                &assets.mediapipe,
                &data.faces,
                "mediapipe embedding",
                device,
            )?,
            fan_static: embedding(
                &assets.fan_static,
                &data.faces,
                "static landmark embedding",
                device,
            )?,
            fan_full: embedding(
                &assets.fan_full,
                &data.faces,
                "full landmark embedding",
                device,
            )?,
            fan_dynamic: {
                embedding(
                    &assets.fan_dynamic,
                    &data.faces,
                    "dynamic landmark embedding",
                    device,
                )?;
                assets.fan_dynamic.clone()
            },
            host_mp,
            device: device.clone(),
        })
    }

    pub fn config(&self) -> FlameConfig {
        self.config
    }

    pub fn faces(&self) -> &[[u32; 3]] {
        &self.faces
    }

    pub fn num_vertices(&self) -> usize {
        self.num_vertices
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The MediaPipe landmarks on the host (what test-time fitting evaluates).
    pub fn host_landmarks(&self) -> &landmarks::HostLandmarks {
        &self.host_mp
    }

    /// Zero-pad `[N, k]` to `[N, want]`, or refuse more than `want` columns.
    fn pad_cols(x: Tensor<2>, want: usize, what: &str) -> Result<Tensor<2>> {
        let [n, k] = x.dims();
        if k > want {
            return Err(SmirkError::shape(
                what,
                format!("[N, <= {want}]"),
                format!("[{n}, {k}]"),
            ));
        }
        if k == want {
            return Ok(x);
        }
        let device = x.device();
        Ok(Tensor::cat(
            vec![x, Tensor::zeros([n, want - k], &device)],
            1,
        ))
    }

    fn check(x: &Tensor<2>, n: usize, k: usize, what: &str) -> Result<()> {
        if x.dims() != [n, k] {
            return Err(SmirkError::shape(
                what,
                format!("[{n}, {k}]"),
                format!("{:?}", x.dims()),
            ));
        }
        Ok(())
    }

    /// Run the layer.
    ///
    /// # Shapes
    /// Each of `p`'s tensors `[N, k]` (shape and expression zero-padded to the layer's sizes)
    /// → vertices `[N, V, 3]` and the landmark sets of [`FlameOutput`], model space, metres.
    pub fn forward(&self, p: &FlameParams) -> Result<FlameOutput> {
        let [n, _] = p.shape.dims();
        let (v, j) = (self.num_vertices, self.num_joints);
        let device = &self.device;
        Self::check(&p.pose, n, 3, "pose_params")?;
        Self::check(&p.jaw, n, 3, "jaw_params")?;
        Self::check(&p.eyelid, n, 2, "eyelid_params")?;
        if p.expression.dims()[0] != n {
            return Err(SmirkError::shape(
                "expression_params",
                format!("[{n}, k]"),
                format!("{:?}", p.expression.dims()),
            ));
        }
        let zeros = |k| Tensor::<2>::zeros([n, k], device);
        let neck = p.neck.clone().unwrap_or_else(|| zeros(3));
        let eyes = p.eyes.clone().unwrap_or_else(|| zeros(3 * (j - 3)));
        Self::check(&neck, n, 3, "neck_pose")?;
        Self::check(&eyes, n, 3 * (j - 3), "eye_pose")?;

        let betas = Tensor::cat(
            vec![
                Self::pad_cols(p.shape.clone(), self.config.n_shape, "shape_params")?,
                Self::pad_cols(p.expression.clone(), self.config.n_exp, "expression_params")?,
            ],
            1,
        );
        // v_shaped = template + shapedirs · betas; J = J_regressor · v_shaped.
        let v_shaped = betas.matmul(self.dirs.clone()).reshape([n, v, 3])
            + self.v_template.clone().reshape([1, v, 3]);
        let joints = self
            .j_regressor
            .clone()
            .reshape([1, j, v])
            .repeat_dim(0, n)
            .matmul(v_shaped.clone());

        // full pose = [global, neck, jaw, eyes] → one rotation per joint.
        let full_pose = Tensor::cat(vec![p.pose.clone(), neck, p.jaw.clone(), eyes], 1);
        let rot = rodrigues(full_pose.reshape([n * j, 3])).reshape([n, j, 3, 3]);
        let eye3 = Tensor::<2>::eye(3, device).reshape([1, 1, 3, 3]);
        let pose_feature = (rot.clone().slice([0..n, 1..j]) - eye3).reshape([n, 9 * (j - 1)]);
        let v_posed = v_shaped
            + pose_feature
                .matmul(self.posedirs.clone())
                .reshape([n, v, 3]);

        // Rigid chain: world transform of each joint, then remove the rest-pose joint position.
        let joint = |i: usize| joints.clone().slice([0..n, i..i + 1]).reshape([n, 3, 1]);
        let rot_i = |i: usize| rot.clone().slice([0..n, i..i + 1]).reshape([n, 3, 3]);
        let mut chain: Vec<(Tensor<3>, Tensor<3>)> = Vec::with_capacity(j);
        for i in 0..j {
            let (r, t) = if i == 0 {
                (rot_i(0), joint(0))
            } else {
                let (pr, pt) = chain[self.parents[i]].clone();
                let rel = joint(i) - joint(self.parents[i]);
                (pr.clone().matmul(rot_i(i)), pr.matmul(rel) + pt)
            };
            chain.push((r, t));
        }
        // A_i = [R_i | t_i − R_i·J_i], flattened to 12 numbers, then blended per vertex.
        let a: Vec<Tensor<3>> = chain
            .iter()
            .enumerate()
            .map(|(i, (r, t))| {
                let t_rel = t.clone() - r.clone().matmul(joint(i));
                Tensor::cat(vec![r.clone(), t_rel], 2).reshape([n, 1, 12])
            })
            .collect();
        let a = Tensor::cat(a, 1); // [N, J, 12]
        let blended = self
            .weights
            .clone()
            .reshape([1, v, j])
            .repeat_dim(0, n)
            .matmul(a)
            .reshape([n, v, 3, 4]);
        let rot_part = blended.clone().slice([0..n, 0..v, 0..3, 0..3]);
        let trans_part = blended.slice([0..n, 0..v, 0..3, 3..4]).reshape([n, v, 3]);
        let vertices = rot_part
            .matmul(v_posed.reshape([n, v, 3, 1]))
            .reshape([n, v, 3])
            + trans_part;

        // SMIRK's eyelids, after skinning.
        let lid = |field: &Tensor<2>, c: usize| {
            field.clone().reshape([1, v, 3])
                * p.eyelid.clone().slice([0..n, c..c + 1]).reshape([n, 1, 1])
        };
        let vertices = vertices + lid(&self.r_eyelid, 1) + lid(&self.l_eyelid, 0);

        let contour = self.contour_landmarks(&vertices, &rot)?;
        let landmarks_fan = Tensor::cat(
            vec![contour, self.landmarks(&vertices, &self.fan_static)],
            1,
        );
        Ok(FlameOutput {
            landmarks_fan_3d: self.landmarks(&vertices, &self.fan_full),
            landmarks_mp: self.landmarks(&vertices, &self.mediapipe),
            landmarks_fan,
            vertices,
        })
    }

    /// Barycentric interpolation of a fixed embedding: `[N, V, 3]` → `[N, L, 3]`.
    fn landmarks(&self, vertices: &Tensor<3>, e: &Embedding) -> Tensor<3> {
        let [n, _, _] = vertices.dims();
        let l = e.vertex_idx.dims()[0] / 3;
        let idx = e.vertex_idx.clone();
        let corners = vertices.clone().select(1, idx).reshape([n, l, 3, 3]);
        (corners * e.bary.clone().reshape([1, l, 3, 1]))
            .sum_dim(2)
            .reshape([n, l, 3])
    }

    /// How this model's parameters change when the face is mirrored left to right (for mirror
    /// averaging): from the template and the blendshapes in use, read back once.
    pub fn mirror(&self) -> Result<crate::model::flame::mirror::Mirror> {
        let template = crate::device::to_host(self.v_template.clone())?;
        let dirs = crate::device::to_host(self.dirs.clone())?;
        let regressor = crate::device::to_host(self.j_regressor.clone())?;
        let root = std::array::from_fn(|k| {
            let v = self.num_vertices;
            (0..v).map(|i| regressor[i] * template[i * 3 + k]).sum()
        });
        crate::model::flame::mirror::Mirror::new(
            &template,
            root,
            &dirs,
            self.config.n_shape,
            self.config.n_exp,
        )
    }

    /// The 17 contour points, whose triangles depend on the head's yaw (global · neck rotation).
    fn contour_landmarks(&self, vertices: &Tensor<3>, rot: &Tensor<4>) -> Result<Tensor<3>> {
        let [n, v, _] = vertices.dims();
        let r = |i: usize| rot.clone().slice([0..n, i..i + 1]).reshape([n, 3, 3]);
        let rel: Vec<f32> = r(0)
            .matmul(r(1))
            .into_data()
            .try_into_vec::<f32>()
            .map_err(|e| SmirkError::Backend(format!("{e:?}")))?;
        let mut idx = Vec::with_capacity(n * CONTOUR_POINTS * 3);
        let mut bary = Vec::with_capacity(n * CONTOUR_POINTS * 3);
        for b in 0..n {
            let m = &rel[b * 9..b * 9 + 9];
            let row = contour_row(m);
            for k in 0..CONTOUR_POINTS {
                let at = row * CONTOUR_POINTS + k;
                let tri = self.faces[self.fan_dynamic.faces[at] as usize];
                idx.extend(tri.iter().map(|&x| (b * v) as i64 + x as i64));
                bary.extend_from_slice(&self.fan_dynamic.bary[at]);
            }
        }
        let idx = Tensor::<1, Int>::from_data(
            TensorData::new(idx, [n * CONTOUR_POINTS * 3]),
            &self.device,
        );
        let corners = vertices
            .clone()
            .reshape([n * v, 3])
            .select(0, idx)
            .reshape([n, CONTOUR_POINTS, 3, 3]);
        let bary = Tensor::<4>::from_data(
            TensorData::new(bary, [n, CONTOUR_POINTS, 3, 1]),
            &self.device,
        );
        Ok((corners * bary).sum_dim(2).reshape([n, CONTOUR_POINTS, 3]))
    }
}

/// Row of the dynamic contour table for a head rotation (row-major 3x3), as DECA/SMIRK's
/// `_find_dynamic_lmk_idx_and_bcoords`: yaw in degrees, clamped to ≤ 39 and rounded; negative
/// angles map to 39 − angle, below −39 to 78.
pub fn contour_row(m: &[f32]) -> usize {
    let yaw = (-m[6]).atan2((m[0] * m[0] + m[3] * m[3]).sqrt());
    let deg = (yaw * 180.0 / std::f32::consts::PI)
        .min(39.0)
        .round_ties_even() as i64;
    let row = if deg < -39 {
        78
    } else if deg < 0 {
        39 - deg
    } else {
        deg
    };
    row as usize
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rodrigues_matches_a_quarter_turn() {
        let device = Device::default();
        let r = Tensor::<2>::from_data(
            TensorData::new(vec![0.0f32, 0.0, std::f32::consts::FRAC_PI_2], [1, 3]),
            &device,
        );
        let m: Vec<f32> = rodrigues(r).into_data().try_into_vec::<f32>().unwrap();
        let want = [0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0];
        for (a, b) in m.iter().zip(want) {
            assert!((a - b).abs() < 1e-6, "{m:?}");
        }
    }

    #[test]
    fn contour_row_folds_negative_yaw() {
        let yaw = |deg: f32| {
            let t = deg.to_radians();
            // Rotation about y: [[c,0,s],[0,1,0],[-s,0,c]].
            [t.cos(), 0.0, t.sin(), 0.0, 1.0, 0.0, -t.sin(), 0.0, t.cos()]
        };
        assert_eq!(contour_row(&yaw(0.0)), 0);
        assert_eq!(contour_row(&yaw(20.2)), 20);
        assert_eq!(contour_row(&yaw(60.0)), 39);
        assert_eq!(contour_row(&yaw(-10.0)), 49);
        assert_eq!(contour_row(&yaw(-60.0)), 78);
    }
}

//! Plain arrays of a FLAME-structured face model and SMIRK's assets, as loaded from the files
//! users have (see `io`). Everything is row-major `f32`/`u32`; the tensor code builds on these.

use std::collections::BTreeMap;

/// A FLAME-structured morphable model (FLAME 2020 `generic_model.pkl` or its `.npz` form).
#[derive(Debug, Clone, PartialEq)]
pub struct FlameData {
    /// Number of vertices V (5023 for FLAME).
    pub num_vertices: usize,
    /// Number of joints J (5 for FLAME: global, neck, jaw, left eye, right eye).
    pub num_joints: usize,
    /// Template mesh, V x 3.
    pub v_template: Vec<f32>,
    /// Shape and expression blendshapes, V x 3 x (shape_total + exp_total), as in the pickle.
    pub shapedirs: Vec<f32>,
    /// How many of the blendshapes are identity (300 in FLAME 2020); the rest are expression.
    pub shape_total: usize,
    /// How many expression blendshapes follow (100 in FLAME 2020).
    pub exp_total: usize,
    /// Pose-corrective blendshapes, V x 3 x 9·(J−1), as stored in the pickle.
    pub posedirs: Vec<f32>,
    /// Joint regressor, dense J x V.
    pub j_regressor: Vec<f32>,
    /// Skinning weights, V x J.
    pub weights: Vec<f32>,
    /// Parent of each joint (`kintree_table[0]`); the root has −1.
    pub parents: Vec<i64>,
    /// Triangles, F x 3 vertex indices.
    pub faces: Vec<[u32; 3]>,
}

/// Barycentric landmark embedding: landmark k lies on triangle `faces[k]` at `bary[k]`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct LandmarkEmbedding {
    pub faces: Vec<u32>,
    pub bary: Vec<[f32; 3]>,
}

/// SMIRK's FLAME-derived assets (`../shared/assets/smirk/` layout).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SmirkAssets {
    /// Left / right eyelid displacement fields, V x 3 each (`l_eyelid.npy`, `r_eyelid.npy`).
    pub l_eyelid: Vec<f32>,
    pub r_eyelid: Vec<f32>,
    /// The MediaPipe landmarks of the loss (`mediapipe_landmark_embedding.npz`; 105 in SMIRK).
    pub mediapipe: LandmarkEmbedding,
    /// Which of MediaPipe's 478 points each of them is (`landmark_indices`).
    pub mediapipe_indices: Vec<u32>,
    /// The 51 static FAN landmarks (`landmark_embedding.npy`: static_lmk_*).
    pub fan_static: LandmarkEmbedding,
    /// The dynamic contour: 79 rows x 17 points, row-major (dynamic_lmk_*).
    pub fan_dynamic: LandmarkEmbedding,
    /// The 68 full 3D FAN landmarks (full_lmk_*).
    pub fan_full: LandmarkEmbedding,
    /// Vertex index sets per region (`FLAME_masks.pkl`: face, eye_region, ...).
    pub vertex_masks: BTreeMap<String, Vec<u32>>,
    /// Triangle index sets per region (`FLAME_masks_triangles.npy`).
    pub triangle_masks: BTreeMap<String, Vec<u32>>,
}

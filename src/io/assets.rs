//! SMIRK's FLAME-derived assets (`assets/` of the official repository): eyelid blendshapes,
//! landmark embeddings and region masks, validated for shape, range and finiteness.

use std::collections::BTreeMap;

use super::npy::{read_npy, read_npz};
use super::pickle::{arrays_in_dict, loads};
use super::{ArrayData, NdArray, in_key};
use crate::error::{Result, SmirkError};
use crate::io::model_data::{FlameData, LandmarkEmbedding, SmirkAssets};

/// The bytes of each asset file.
#[derive(Debug, Clone, Copy)]
pub struct AssetFiles<'a> {
    /// `l_eyelid.npy`: V x 3 float.
    pub l_eyelid: &'a [u8],
    /// `r_eyelid.npy`: V x 3 float.
    pub r_eyelid: &'a [u8],
    /// `landmark_embedding.npy`: a 0-d object array holding a dict (numpy arrays and torch
    /// tensors) of static (51), dynamic (79 x 17) and full (68) FAN landmark embeddings.
    pub landmark_embedding: &'a [u8],
    /// `mediapipe_landmark_embedding.npz`: lmk_face_idx, lmk_b_coords, landmark_indices.
    pub mediapipe_embedding: &'a [u8],
    /// `FLAME_masks.pkl`: a protocol-0 pickle of vertex index arrays per region.
    pub flame_masks: &'a [u8],
    /// `FLAME_masks_triangles.npy`: a 0-d object array of triangle index arrays per region.
    pub flame_masks_triangles: &'a [u8],
}

/// The asset files' names in the official repository's `assets/`, in [`AssetFiles`] order.
pub const ASSET_FILE_NAMES: [&str; 6] = [
    "l_eyelid.npy",
    "r_eyelid.npy",
    "landmark_embedding.npy",
    "mediapipe_landmark_embedding.npz",
    "FLAME_masks.pkl",
    "FLAME_masks_triangles.npy",
];

impl<'a> AssetFiles<'a> {
    /// The files by name ([`ASSET_FILE_NAMES`]) from `get`; an error names every one missing
    /// (`what` says where they were looked for).
    pub fn from_named(what: &str, get: impl Fn(&str) -> Option<&'a [u8]>) -> Result<Self> {
        let missing: Vec<String> = ASSET_FILE_NAMES
            .iter()
            .filter(|n| get(n).is_none())
            .map(|n| n.to_string())
            .collect();
        if !missing.is_empty() {
            return Err(SmirkError::missing(what, missing));
        }
        let f = |i: usize| get(ASSET_FILE_NAMES[i]).expect("checked above");
        Ok(AssetFiles {
            l_eyelid: f(0),
            r_eyelid: f(1),
            landmark_embedding: f(2),
            mediapipe_embedding: f(3),
            flame_masks: f(4),
            flame_masks_triangles: f(5),
        })
    }
}

/// Number of MediaPipe face-mesh points (with irises).
const MEDIAPIPE_POINTS: u32 = 478;

/// Loads and validates the assets for a model of `num_vertices` vertices. Triangle indices
/// can only be checked against a mesh: see [`check_assets`].
pub fn load_assets(files: &AssetFiles, num_vertices: usize) -> Result<SmirkAssets> {
    let (mediapipe, mediapipe_indices) = mediapipe_embedding(files.mediapipe_embedding)?;

    let what = "landmark_embedding.npy";
    let lmk = object_dict(read_npy(files.landmark_embedding)?, what)?;
    let keys = ["static", "dynamic", "full"]
        .map(|p| [format!("{p}_lmk_faces_idx"), format!("{p}_lmk_bary_coords")]);
    require(
        &lmk,
        &keys
            .iter()
            .flatten()
            .map(String::as_str)
            .collect::<Vec<_>>(),
        what,
    )?;
    let emb = |p: &str, dims: &[usize]| {
        embedding(
            &lmk,
            &format!("{p}_lmk_faces_idx"),
            &format!("{p}_lmk_bary_coords"),
            dims,
            what,
        )
    };

    let vertex_masks = masks(
        arrays_in_dict(&loads(files.flame_masks)?)?,
        Some(num_vertices),
        "FLAME_masks.pkl",
    )?;
    let what = "FLAME_masks_triangles.npy";
    let triangle_masks = masks(
        object_dict(read_npy(files.flame_masks_triangles)?, what)?,
        None,
        what,
    )?;

    Ok(SmirkAssets {
        l_eyelid: eyelid(files.l_eyelid, "l_eyelid.npy", num_vertices)?,
        r_eyelid: eyelid(files.r_eyelid, "r_eyelid.npy", num_vertices)?,
        mediapipe,
        mediapipe_indices,
        fan_static: emb("static", &[51])?,
        fan_dynamic: emb("dynamic", &[79, 17])?,
        fan_full: emb("full", &[68])?,
        vertex_masks,
        triangle_masks,
    })
}

/// An eyelid closure field: `[num_vertices, 3]` finite offsets.
fn eyelid(bytes: &[u8], what: &str, num_vertices: usize) -> Result<Vec<f32>> {
    let a = read_npy(bytes).map_err(in_key(what))?;
    if a.shape != [num_vertices, 3] {
        return Err(SmirkError::shape(
            what,
            format!("[{num_vertices}, 3]"),
            format!("{:?}", a.shape),
        ));
    }
    finite(a.to_f32().map_err(in_key(what))?, what)
}

/// The MediaPipe landmark embedding and which of MediaPipe's points its landmarks are.
fn mediapipe_embedding(bytes: &[u8]) -> Result<(LandmarkEmbedding, Vec<u32>)> {
    let what = "mediapipe_landmark_embedding.npz";
    let mp = read_npz(bytes)?;
    require(
        &mp,
        &["lmk_face_idx", "lmk_b_coords", "landmark_indices"],
        what,
    )?;
    // SMIRK's FLAME assets have 105 points; other FLAME-structured models may have more.
    let count = match squeeze(&mp["landmark_indices"].shape, 1) {
        &[n] if n > 0 => n,
        other => {
            return Err(SmirkError::shape(
                format!("{what} landmark_indices"),
                "[L] with L ≥ 1 (105 for SMIRK)",
                format!("{other:?}"),
            ));
        }
    };
    let mediapipe = embedding(&mp, "lmk_face_idx", "lmk_b_coords", &[count], what)?;
    let mediapipe_indices = indices(
        &mp["landmark_indices"],
        &[count],
        MEDIAPIPE_POINTS,
        &format!("{what} landmark_indices"),
    )?;
    Ok((mediapipe, mediapipe_indices))
}

/// Named index masks, each index below `limit` when there is one (vertex masks).
fn masks(
    map: BTreeMap<String, NdArray>,
    limit: Option<usize>,
    what: &str,
) -> Result<BTreeMap<String, Vec<u32>>> {
    map.iter()
        .map(|(k, a)| {
            let what = format!("{what} {k}");
            let v = a.to_u32().map_err(in_key(&what))?;
            if let (Some(n), Some(bad)) =
                (limit, v.iter().find(|&&i| i as usize >= limit.unwrap_or(0)))
            {
                return Err(SmirkError::Invalid(format!(
                    "{what}: index {bad} out of range for {n} vertices"
                )));
            }
            Ok((k.clone(), v))
        })
        .collect()
}

/// Checks the assets against a loaded model: sizes of the eyelid fields, vertex masks within
/// its vertices, landmark triangles and triangle masks within its faces.
pub fn check_assets(assets: &SmirkAssets, flame: &FlameData) -> Result<()> {
    let (v, f) = (flame.num_vertices, flame.faces.len());
    for (what, e) in [
        ("l_eyelid", &assets.l_eyelid),
        ("r_eyelid", &assets.r_eyelid),
    ] {
        if e.len() != v * 3 {
            return Err(SmirkError::shape(
                what,
                format!("[{v}, 3]"),
                format!("{} values", e.len()),
            ));
        }
    }
    let within = |what: &str, idx: &[u32], n: usize, of: &str| match idx
        .iter()
        .find(|&&i| i as usize >= n)
    {
        Some(bad) => Err(SmirkError::Invalid(format!(
            "{what}: index {bad} out of range for {n} {of}"
        ))),
        None => Ok(()),
    };
    for (what, e) in [
        ("mediapipe embedding", &assets.mediapipe),
        ("static FAN embedding", &assets.fan_static),
        ("dynamic FAN embedding", &assets.fan_dynamic),
        ("full FAN embedding", &assets.fan_full),
    ] {
        within(what, &e.faces, f, "faces")?;
    }
    for (k, m) in &assets.vertex_masks {
        within(&format!("vertex mask {k}"), m, v, "vertices")?;
    }
    for (k, m) in &assets.triangle_masks {
        within(&format!("triangle mask {k}"), m, f, "faces")?;
    }
    Ok(())
}

fn require(map: &BTreeMap<String, NdArray>, keys: &[&str], what: &str) -> Result<()> {
    let missing: Vec<String> = keys
        .iter()
        .filter(|k| !map.contains_key(**k))
        .map(|k| k.to_string())
        .collect();
    if missing.is_empty() {
        Ok(())
    } else {
        Err(SmirkError::missing(what, missing))
    }
}

fn finite(v: Vec<f32>, what: &str) -> Result<Vec<f32>> {
    if v.iter().all(|x| x.is_finite()) {
        Ok(v)
    } else {
        Err(SmirkError::Invalid(format!("{what}: non-finite values")))
    }
}

/// The arrays of the dict inside a 0-d object array (`np.save` of a dict).
fn object_dict(a: NdArray, what: &str) -> Result<BTreeMap<String, NdArray>> {
    match a.data {
        ArrayData::Object(v) if v.len() == 1 => arrays_in_dict(&v[0]).map_err(in_key(what)),
        _ => Err(SmirkError::format(
            what,
            "expected an object array holding a dict",
        )),
    }
}

/// The shape without leading 1s beyond `rank` dimensions (`(1, 68)` reads as `(68,)`).
fn squeeze(shape: &[usize], rank: usize) -> &[usize] {
    let mut s = shape;
    while s.len() > rank && s[0] == 1 {
        s = &s[1..];
    }
    s
}

fn indices(a: &NdArray, dims: &[usize], limit: u32, what: &str) -> Result<Vec<u32>> {
    if squeeze(&a.shape, dims.len()) != dims {
        return Err(SmirkError::shape(
            what,
            format!("{dims:?}"),
            format!("{:?}", a.shape),
        ));
    }
    let v = a.to_u32().map_err(in_key(what))?;
    match v.iter().find(|&&i| i >= limit) {
        Some(bad) => Err(SmirkError::Invalid(format!(
            "{what}: index {bad} out of range for {limit}"
        ))),
        None => Ok(v),
    }
}

/// Triangle indices of shape `dims` and barycentric coordinates of shape `dims` x 3.
fn embedding(
    map: &BTreeMap<String, NdArray>,
    faces: &str,
    bary: &str,
    dims: &[usize],
    what: &str,
) -> Result<LandmarkEmbedding> {
    let faces = indices(&map[faces], dims, u32::MAX, &format!("{what} {faces}"))?;
    let b = &map[bary];
    let mut want = dims.to_vec();
    want.push(3);
    let name = format!("{what} {bary}");
    if squeeze(&b.shape, want.len()) != want {
        return Err(SmirkError::shape(
            name,
            format!("{want:?}"),
            format!("{:?}", b.shape),
        ));
    }
    let v = finite(b.to_f32().map_err(in_key(&name))?, &name)?;
    Ok(LandmarkEmbedding {
        faces,
        bary: v.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
    })
}

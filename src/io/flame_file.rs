//! FLAME model files: the official `generic_model.pkl` (a Python 2 pickle with numpy arrays,
//! chumpy `shapedirs` and a scipy CSC `J_regressor`), plain-ndarray pickles, or an `.npz` of
//! the same arrays. Shapes are checked against each other; V comes from `v_template`.

use std::collections::BTreeMap;

use super::npy::{is_zip, read_npz};
use super::pickle::{arrays_in_dict, loads};
use super::{NdArray, in_key};
use crate::error::{Result, SmirkError};
use crate::io::model_data::FlameData;

/// How many leading `shapedirs` components are identity. FLAME (2017–2023 releases) stores
/// 300 shape then 100 expression blendshapes (K = 400) and SMIRK indexes expression from 300;
/// a file with K ≤ 300 is read as shape only (no expression), one with K > 300 as 300 + rest.
/// Other FLAME-structured models (the project's open model) say their split in an optional
/// scalar `shape_components` array.
pub const FLAME_SHAPE_COMPONENTS: usize = 300;

const KEYS: [&str; 7] = [
    "v_template",
    "shapedirs",
    "posedirs",
    "J_regressor",
    "weights",
    "kintree_table",
    "f",
];

/// Loads a FLAME model from the bytes of a `.pkl` or `.npz` (told apart by the zip magic).
pub fn load_flame(bytes: &[u8]) -> Result<FlameData> {
    let arrays = if is_zip(bytes) {
        read_npz(bytes)?
    } else if bytes.starts_with(b"\x93NUMPY") {
        return Err(SmirkError::format(
            "FLAME model",
            "a single .npy; expected a .pkl or .npz",
        ));
    } else {
        arrays_in_dict(&loads(bytes)?)?
    };
    flame_from_arrays(&arrays)
}

/// Builds [`FlameData`] from named arrays (`v_template`, `shapedirs`, `posedirs`,
/// `J_regressor`, `weights`, `kintree_table`, `f`), validating every shape.
pub fn flame_from_arrays(a: &BTreeMap<String, NdArray>) -> Result<FlameData> {
    let missing: Vec<String> = KEYS
        .iter()
        .filter(|k| !a.contains_key(**k))
        .map(|k| k.to_string())
        .collect();
    if !missing.is_empty() {
        return Err(SmirkError::missing("FLAME model", missing));
    }
    let floats = |k: &str| -> Result<Vec<f32>> {
        let v = a[k].to_f32().map_err(in_key(k))?;
        if v.iter().all(|x| x.is_finite()) {
            Ok(v)
        } else {
            Err(SmirkError::Invalid(format!("FLAME {k}: non-finite values")))
        }
    };
    let (v, j, k) = check_shapes(a)?;
    let parents = parents(a, j)?;
    let faces = faces(a, v)?;
    let shape_total = shape_components(a, k)?;
    Ok(FlameData {
        num_vertices: v,
        num_joints: j,
        v_template: floats("v_template")?,
        shapedirs: floats("shapedirs")?,
        shape_total,
        exp_total: k - shape_total,
        posedirs: floats("posedirs")?,
        j_regressor: floats("J_regressor")?,
        weights: floats("weights")?,
        parents,
        faces,
    })
}

/// Every array has the shape of a FLAME model: returns its vertex, joint and blendshape counts.
fn check_shapes(a: &BTreeMap<String, NdArray>) -> Result<(usize, usize, usize)> {
    let shape_of = |k: &str| a[k].shape.clone();
    let check = |k: &str, ok: bool, expected: String| -> Result<()> {
        if ok {
            Ok(())
        } else {
            Err(SmirkError::shape(
                format!("FLAME {k}"),
                expected,
                format!("{:?}", a[k].shape),
            ))
        }
    };

    let vt = shape_of("v_template");
    check(
        "v_template",
        vt.len() == 2 && vt[1] == 3 && vt[0] > 0,
        "[V, 3]".into(),
    )?;
    let v = vt[0];
    let jr = shape_of("J_regressor");
    check(
        "J_regressor",
        jr.len() == 2 && jr[1] == v && jr[0] > 0,
        format!("[J, {v}]"),
    )?;
    let j = jr[0];
    let sd = shape_of("shapedirs");
    check(
        "shapedirs",
        sd.len() == 3 && sd[..2] == [v, 3] && sd[2] > 0,
        format!("[{v}, 3, K]"),
    )?;
    let k = sd[2];
    let p = 9 * (j - 1);
    let pd = shape_of("posedirs");
    check(
        "posedirs",
        pd == [v, 3, p] || pd == [v * 3, p],
        format!("[{v}, 3, {p}]"),
    )?;
    check(
        "weights",
        shape_of("weights") == [v, j],
        format!("[{v}, {j}]"),
    )?;
    check(
        "kintree_table",
        shape_of("kintree_table") == [2, j],
        format!("[2, {j}]"),
    )?;
    let fs = shape_of("f");
    check(
        "f",
        fs.len() == 2 && fs[1] == 3 && fs[0] > 0,
        "[F, 3]".into(),
    )?;
    Ok((v, j, k))
}

/// Each joint's parent from `kintree_table` (-1 for the root), checked to be a tree with joint
/// 0 as the only root and every parent before its child.
fn parents(a: &BTreeMap<String, NdArray>, j: usize) -> Result<Vec<i64>> {
    // Root parent is stored as uint32 max (4294967295) in FLAME; anything not a joint is "none".
    let table = a["kintree_table"]
        .to_i64()
        .map_err(in_key("kintree_table"))?;
    let parents: Vec<i64> = table[..j]
        .iter()
        .map(|&p| if (0..j as i64).contains(&p) { p } else { -1 })
        .collect();
    let topological = parents.iter().enumerate().all(|(i, &p)| {
        if i == 0 {
            p == -1
        } else {
            (0..i as i64).contains(&p)
        }
    });
    if !topological {
        return Err(SmirkError::Invalid(format!(
            "FLAME kintree_table: parents {parents:?} must have joint 0 as the only root and each parent before its child"
        )));
    }
    Ok(parents)
}

/// The triangles of `f`, every index below `v`.
fn faces(a: &BTreeMap<String, NdArray>, v: usize) -> Result<Vec<[u32; 3]>> {
    let flat = a["f"].to_u32().map_err(in_key("f"))?;
    if let Some(bad) = flat.iter().find(|&&i| i as usize >= v) {
        return Err(SmirkError::Invalid(format!(
            "FLAME f: vertex index {bad} out of range for {v} vertices"
        )));
    }
    Ok(flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
}

/// How many of the `k` blendshapes are identity (the rest are expression): the file's
/// `shape_components` when it has one, else FLAME's 300.
fn shape_components(a: &BTreeMap<String, NdArray>, k: usize) -> Result<usize> {
    Ok(match a.get("shape_components") {
        None => k.min(FLAME_SHAPE_COMPONENTS),
        Some(n) => {
            let n = n.to_i64().map_err(in_key("shape_components"))?;
            match n[..] {
                [n] if (0..=k as i64).contains(&n) => n as usize,
                _ => {
                    return Err(SmirkError::Invalid(format!(
                        "FLAME shape_components: expected one count in 0..={k}, got {n:?}"
                    )));
                }
            }
        }
    })
}

/// Checks that the model has at least the requested numbers of shape and expression components.
pub fn check_components(flame: &FlameData, n_shape: usize, n_exp: usize) -> Result<()> {
    if n_shape > flame.shape_total || n_exp > flame.exp_total {
        return Err(SmirkError::Invalid(format!(
            "FLAME model has {} shape and {} expression components; {n_shape} shape and {n_exp} expression requested",
            flame.shape_total, flame.exp_total
        )));
    }
    Ok(())
}

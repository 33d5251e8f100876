//! File loaders against the shared fixtures (`../shared`, or `$SMIRK_SHARED`) and the small
//! pickles in `tests/data` (written by `tests/data/make.py` with numpy 2).

#![cfg(not(target_arch = "wasm32"))]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use smirk::error::SmirkError;
use smirk::io::model_data::FlameData;
use smirk::io::pickle::{Value, arrays_in_dict, loads};
use smirk::io::{
    ArrayData, AssetFiles, NdArray, check_assets, check_components, load_assets, load_flame,
    read_npy, read_npz, write_npz,
};

fn shared(p: &str) -> PathBuf {
    let root = std::env::var_os("SMIRK_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared"));
    root.join(p)
}

fn read(p: PathBuf) -> Vec<u8> {
    std::fs::read(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

fn data(name: &str) -> Vec<u8> {
    read(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("tests/data")
            .join(name),
    )
}

fn asset(name: &str) -> Vec<u8> {
    read(shared(&format!("assets/smirk/{name}")))
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn arr(shape: &[usize], data: ArrayData) -> NdArray {
    NdArray::new(shape.to_vec(), data).unwrap()
}

#[test]
fn sample_pickles_all_protocols() {
    for proto in [0, 2, 4, 5] {
        let v = loads(&data(&format!("sample_p{proto}.pkl"))).unwrap();
        let a = arrays_in_dict(&v).unwrap();
        let ctx = format!("protocol {proto}");
        assert_eq!(
            a["f32"],
            arr(&[2, 3], ArrayData::F32((0..6).map(|i| i as f32).collect())),
            "{ctx}"
        );
        let halves = (0..12).map(|i| i as f64 * 0.5).collect();
        assert_eq!(
            a["f64_fortran"],
            arr(&[3, 4], ArrayData::F64(halves)),
            "{ctx}"
        );
        assert_eq!(
            a["i64"],
            arr(&[6], ArrayData::I64((-3..3).collect())),
            "{ctx}"
        );
        assert_eq!(
            a["i32"],
            arr(&[2, 2], ArrayData::I32(vec![-1, 2, 3, -4])),
            "{ctx}"
        );
        assert_eq!(
            a["u32"],
            arr(&[2], ArrayData::U32(vec![0, u32::MAX])),
            "{ctx}"
        );
        assert_eq!(a["u8"], arr(&[3], ArrayData::U8(vec![0, 255, 7])), "{ctx}");
        assert_eq!(
            a["bool"],
            arr(&[3], ArrayData::Bool(vec![true, false, true])),
            "{ctx}"
        );
        assert_eq!(a["scalar"], arr(&[], ArrayData::F64(vec![3.5])), "{ctx}");
        assert_eq!(a["int_scalar"], arr(&[], ArrayData::I64(vec![-7])), "{ctx}");

        assert_eq!(
            v.get("text"),
            Some(&Value::Str("h\u{e9}llo \u{2713}".into())),
            "{ctx}"
        );
        // 2**70: minimal little-endian two's complement, whatever the protocol's encoding.
        assert_eq!(
            v.get("big"),
            Some(&Value::BigInt(vec![0, 0, 0, 0, 0, 0, 0, 0, 0x40])),
            "{ctx}"
        );
        assert_eq!(v.get("neg"), Some(&Value::Int(-123456789012)), "{ctx}");
        let nested = Value::Tuple(vec![
            Value::Int(1),
            Value::List(vec![Value::Float(2.5), Value::None, Value::Bool(true)]),
            Value::Dict(vec![(Value::Str("a".into()), Value::Bytes(vec![0, 255]))]),
        ]);
        assert_eq!(v.get("nested"), Some(&nested), "{ctx}");
        assert_eq!(
            v.get("set"),
            Some(&Value::Set(vec![Value::Int(3)])),
            "{ctx}"
        );
        let pair = Value::List(vec![Value::Int(1), Value::Int(2)]);
        assert_eq!(
            v.get("shared"),
            Some(&Value::List(vec![pair.clone(), pair])),
            "{ctx}"
        );
    }
}

#[test]
fn cyclic_pickle_is_an_error() {
    assert!(matches!(
        loads(&data("cyclic.pkl")),
        Err(SmirkError::Format { .. })
    ));
}

#[test]
fn torch_tensor_in_zip_storage() {
    let a = arrays_in_dict(&loads(&data("torch_zip_tensor.pkl")).unwrap()).unwrap();
    // A (3, 2) view with strides (1, 3) of storage 0..6: t[i, j] = i + 3 j.
    assert_eq!(
        a["t"],
        arr(&[3, 2], ArrayData::F32(vec![0.0, 3.0, 1.0, 4.0, 2.0, 5.0]))
    );
}

#[test]
fn landmark_embedding_with_legacy_torch_tensors() {
    let a = read_npy(&asset("landmark_embedding.npy")).unwrap();
    assert_eq!(a.shape, Vec::<usize>::new());
    let ArrayData::Object(items) = &a.data else {
        panic!("object array expected")
    };
    let d = arrays_in_dict(&items[0]).unwrap();
    let shapes: BTreeMap<&str, Vec<usize>> = d
        .iter()
        .map(|(k, v)| (k.as_str(), v.shape.clone()))
        .collect();
    let expect: BTreeMap<&str, Vec<usize>> = [
        ("dynamic_lmk_bary_coords", vec![79, 17, 3]),
        ("dynamic_lmk_faces_idx", vec![79, 17]),
        ("full_lmk_bary_coords", vec![1, 68, 3]),
        ("full_lmk_faces_idx", vec![1, 68]),
        ("static_lmk_bary_coords", vec![51, 3]),
        ("static_lmk_faces_idx", vec![51]),
    ]
    .into();
    assert_eq!(shapes, expect);
    // The two torch tensors (legacy torch.save storages) come out as int64 / float32.
    assert!(matches!(d["dynamic_lmk_faces_idx"].data, ArrayData::I64(_)));
    assert!(matches!(
        d["dynamic_lmk_bary_coords"].data,
        ArrayData::F32(_)
    ));
}

fn flame_from(name: &str) -> FlameData {
    load_flame(&read(shared(&format!("reference/{name}")))).unwrap()
}

#[test]
fn flame_pickle_and_npz_agree() {
    let p = flame_from("flame_synthetic_py2.pkl");
    let z = flame_from("flame_synthetic.npz");
    assert_eq!(
        (p.num_vertices, p.num_joints, p.shape_total, p.exp_total),
        (5023, 5, 300, 100)
    );
    assert_eq!(p.parents, vec![-1, 0, 1, 1, 1]);
    assert_eq!(p.faces.len(), 9976);
    assert_eq!(p.faces, z.faces);
    assert_eq!(p.parents, z.parents);
    assert_eq!(
        (z.num_vertices, z.num_joints, z.shape_total, z.exp_total),
        (5023, 5, 300, 100)
    );
    for (name, a, b) in [
        ("v_template", &p.v_template, &z.v_template),
        ("shapedirs", &p.shapedirs, &z.shapedirs),
        ("posedirs", &p.posedirs, &z.posedirs),
        ("J_regressor", &p.j_regressor, &z.j_regressor),
        ("weights", &p.weights, &z.weights),
    ] {
        let d = max_diff(a, b);
        assert!(d < 1e-6, "{name}: max |pkl - npz| = {d}");
    }
    // J_regressor rows are convex combinations, so each sums to 1 (checks CSC densifying and
    // the Fortran-order npz against each other and against the math).
    for row in p.j_regressor.chunks(5023) {
        assert!((row.iter().sum::<f32>() - 1.0).abs() < 1e-4);
    }
    check_components(&p, 300, 100).unwrap();
    check_components(&p, 50, 50).unwrap();
    assert!(matches!(
        check_components(&p, 300, 101),
        Err(SmirkError::Invalid(_))
    ));
    assert!(matches!(
        check_components(&p, 301, 0),
        Err(SmirkError::Invalid(_))
    ));
}

fn asset_files() -> [Vec<u8>; 6] {
    smirk::io::ASSET_FILE_NAMES.map(asset)
}

fn files(b: &[Vec<u8>; 6]) -> AssetFiles<'_> {
    AssetFiles {
        l_eyelid: &b[0],
        r_eyelid: &b[1],
        landmark_embedding: &b[2],
        mediapipe_embedding: &b[3],
        flame_masks: &b[4],
        flame_masks_triangles: &b[5],
    }
}

#[test]
fn assets_load_and_match_numpy() {
    let b = asset_files();
    let a = load_assets(&files(&b), 5023).unwrap();
    assert_eq!((a.l_eyelid.len(), a.r_eyelid.len()), (5023 * 3, 5023 * 3));
    assert_eq!(
        (a.mediapipe.faces.len(), a.mediapipe_indices.len()),
        (105, 105)
    );
    assert_eq!(a.fan_static.faces.len(), 51);
    assert_eq!(a.fan_dynamic.faces.len(), 79 * 17);
    assert_eq!(a.fan_full.faces.len(), 68);
    for e in [&a.mediapipe, &a.fan_static, &a.fan_dynamic, &a.fan_full] {
        assert_eq!(e.faces.len(), e.bary.len());
        // Barycentric coordinates sum to 1: catches wrong strides, dtypes and Fortran order.
        for w in &e.bary {
            assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-4, "{w:?}");
        }
    }
    // Reference values computed with numpy (pickle.load(..., encoding='latin1'), np.load).
    let sum = |v: &[u32]| v.iter().map(|&i| i as u64).sum::<u64>();
    assert_eq!(a.vertex_masks.len(), 14);
    assert_eq!(
        (a.vertex_masks["face"].len(), sum(&a.vertex_masks["face"])),
        (1787, 4307953)
    );
    assert_eq!(a.triangle_masks.len(), 16);
    assert_eq!(
        (
            a.triangle_masks["face"].len(),
            sum(&a.triangle_masks["face"])
        ),
        (3760, 17587326)
    );
    assert!(
        a.triangle_masks.contains_key("face_clean")
            && a.triangle_masks.contains_key("cleaner_lips")
    );
    assert_eq!(sum(&a.mediapipe.faces), 425567);
    assert_eq!(sum(&a.mediapipe_indices), 21629);
    let l: f64 = a.l_eyelid.iter().map(|&x| x as f64).sum();
    let r: f64 = a.r_eyelid.iter().map(|&x| x.abs() as f64).sum();
    assert!((l - -0.13763089473439705).abs() < 1e-5 && (r - 1.0470702706793826).abs() < 1e-5);

    check_assets(&a, &flame_from("flame_synthetic.npz")).unwrap();
    assert!(
        load_assets(&files(&b), 5000).is_err(),
        "eyelids and masks are checked against V"
    );
}

#[test]
fn npz_round_trip() {
    let arrays = [
        (
            "f32",
            arr(
                &[2, 3],
                ArrayData::F32(vec![0.5, -1.0, 2.0, f32::MAX, f32::MIN_POSITIVE, 0.0]),
            ),
        ),
        (
            "f64",
            arr(
                &[3],
                ArrayData::F64(vec![std::f64::consts::PI, -0.0, 1e300]),
            ),
        ),
        (
            "i64",
            arr(&[2, 1, 2], ArrayData::I64(vec![i64::MIN, -1, 0, i64::MAX])),
        ),
        ("u8", arr(&[4], ArrayData::U8(vec![0, 1, 128, 255]))),
        ("u32", arr(&[1], ArrayData::U32(vec![u32::MAX]))),
        ("bool", arr(&[2], ArrayData::Bool(vec![false, true]))),
        ("scalar", arr(&[], ArrayData::F32(vec![7.0]))),
        ("empty", arr(&[0, 3], ArrayData::F32(vec![]))),
        (
            "names",
            arr(
                &[3],
                ArrayData::Str(vec!["a.jpg".into(), "".into(), "ünï_çødé.png".into()]),
            ),
        ),
    ];
    let refs: Vec<(&str, &NdArray)> = arrays.iter().map(|(k, v)| (*k, v)).collect();
    let bytes = write_npz(&refs).unwrap();
    let back = read_npz(&bytes).unwrap();
    assert_eq!(back.len(), arrays.len());
    for (k, v) in &arrays {
        assert_eq!(&back[*k], v, "{k}");
    }
}

/// A version-1 `.npy` with this header dict and raw data.
fn npy_v1(header: &str, data: &[u8]) -> Vec<u8> {
    let mut h = header.to_string();
    h.push_str(&" ".repeat((64 - (10 + h.len() + 1) % 64) % 64));
    h.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend((h.len() as u16).to_le_bytes());
    out.extend(h.as_bytes());
    out.extend(data);
    out
}

#[test]
fn string_arrays() {
    // numpy's own `<U24` names of a dataset.
    let npz = read(shared("data/london/landmarks.npz"));
    let names = read_npz(&npz).unwrap()["names"].to_strings().unwrap();
    assert_eq!(names.len(), 244);
    assert_eq!(names[0], "canada_003f.jpg");
    // Byte strings, and big-endian unicode, with trailing NULs stripped.
    let s = read_npy(&npy_v1(
        "{'descr': '|S3', 'fortran_order': False, 'shape': (2,), }",
        b"ab\0xyz",
    ))
    .unwrap();
    assert_eq!(s.to_strings().unwrap(), ["ab", "xyz"]);
    let u = read_npy(&npy_v1(
        "{'descr': '>U2', 'fortran_order': False, 'shape': (1,), }",
        &[0, 0, 0, b'h', 0, 0, 0, 0],
    ))
    .unwrap();
    assert_eq!(u.to_strings().unwrap(), ["h"]);
    // Strings are not numbers, numbers are not strings.
    assert!(u.to_f32().unwrap_err().to_string().contains("str array"));
    assert!(arr(&[1], ArrayData::F32(vec![1.0])).to_strings().is_err());
    let bad = npy_v1(
        "{'descr': '<U1', 'fortran_order': False, 'shape': (1,), }",
        &0xD800u32.to_le_bytes(),
    );
    assert!(
        read_npy(&bad).is_err(),
        "a lone surrogate is not a character"
    );
}

/// The tiny FLAME-structured model of tests/data, as named arrays.
fn tiny_arrays() -> BTreeMap<String, NdArray> {
    arrays_in_dict(&loads(&data("flame_tiny.pkl")).unwrap()).unwrap()
}

fn flame_npz(a: &BTreeMap<String, NdArray>) -> Vec<u8> {
    let refs: Vec<(&str, &NdArray)> = a.iter().map(|(k, v)| (k.as_str(), v)).collect();
    write_npz(&refs).unwrap()
}

#[test]
fn tiny_flame_and_its_errors() {
    let f = load_flame(&data("flame_tiny.pkl")).unwrap();
    assert_eq!(
        (f.num_vertices, f.num_joints, f.shape_total, f.exp_total),
        (4, 2, 3, 0)
    );
    assert_eq!(f.parents, vec![-1, 0]);
    assert_eq!(f.faces, vec![[0, 1, 2], [1, 2, 3]]);
    assert_eq!(load_flame(&flame_npz(&tiny_arrays())).unwrap(), f);
    check_components(&f, 3, 0).unwrap();
    assert!(check_components(&f, 2, 1).is_err());

    match load_flame(&data("flame_tiny_no_shapedirs.pkl")) {
        Err(SmirkError::Missing { keys, .. }) => assert_eq!(keys, vec!["shapedirs"]),
        other => panic!("{other:?}"),
    }
    let mut a = tiny_arrays();
    a.remove("f");
    a.remove("weights");
    match load_flame(&flame_npz(&a)) {
        Err(SmirkError::Missing { keys, .. }) => assert_eq!(keys, vec!["weights", "f"]),
        other => panic!("{other:?}"),
    }

    let replaced = |key: &str, shape: &[usize], d: ArrayData| {
        let mut a = tiny_arrays();
        a.insert(key.into(), arr(shape, d));
        load_flame(&flame_npz(&a))
    };
    for (key, shape, n) in [
        ("weights", vec![4, 3], 12),
        ("posedirs", vec![4, 3, 8], 96),
        ("shapedirs", vec![4, 2, 3], 24),
        ("J_regressor", vec![2, 5], 10),
    ] {
        match replaced(key, &shape, ArrayData::F32(vec![0.0; n])) {
            Err(SmirkError::Shape { what, .. }) => assert!(what.contains(key), "{what}"),
            other => panic!("{key}: {other:?}"),
        }
    }
    match replaced("f", &[2, 3], ArrayData::U32(vec![0, 1, 2, 1, 2, 4])) {
        Err(SmirkError::Invalid(m)) => assert!(m.contains("f:") && m.contains('4'), "{m}"),
        other => panic!("{other:?}"),
    }
    assert!(replaced("f", &[2, 3], ArrayData::I64(vec![0, 1, 2, 1, 2, -1])).is_err());
    assert!(
        replaced("f", &[2, 3], ArrayData::F32(vec![0.0; 6])).is_err(),
        "float faces"
    );
    assert!(replaced("v_template", &[4, 3], ArrayData::F32(vec![f32::NAN; 12])).is_err());
    assert!(
        replaced("kintree_table", &[2, 2], ArrayData::I64(vec![0, 0, 0, 1])).is_err(),
        "no root"
    );
}

/// Cuts `bytes` at `n` evenly spread points (and just before the end): all must be errors.
fn cut_everywhere<T: std::fmt::Debug>(
    name: &str,
    bytes: &[u8],
    n: usize,
    f: impl Fn(&[u8]) -> smirk::error::Result<T>,
) {
    let step = (bytes.len() / n).max(1);
    for end in (0..bytes.len()).step_by(step).chain([bytes.len() - 1]) {
        assert!(
            f(&bytes[..end]).is_err(),
            "{name} cut at {end} of {} loaded",
            bytes.len()
        );
    }
}

#[test]
fn truncated_files_are_errors() {
    for name in [
        "sample_p0.pkl",
        "sample_p2.pkl",
        "sample_p4.pkl",
        "sample_p5.pkl",
        "torch_zip_tensor.pkl",
        "flame_tiny.pkl",
    ] {
        cut_everywhere(name, &data(name), 10_000, loads);
    }
    cut_everywhere("FLAME_masks.pkl", &asset("FLAME_masks.pkl"), 500, loads);
    for name in [
        "landmark_embedding.npy",
        "FLAME_masks_triangles.npy",
        "l_eyelid.npy",
    ] {
        cut_everywhere(name, &asset(name), 500, read_npy);
    }
    cut_everywhere(
        "mediapipe npz",
        &asset("mediapipe_landmark_embedding.npz"),
        1000,
        read_npz,
    );
    cut_everywhere("tiny npz", &flame_npz(&tiny_arrays()), 1000, load_flame);
    for name in ["flame_synthetic_py2.pkl", "flame_synthetic.npz"] {
        cut_everywhere(
            name,
            &read(shared(&format!("reference/{name}"))),
            4,
            load_flame,
        );
    }
}

#[test]
fn garbage_and_corruption_never_panic() {
    let mut seed = 0x2545_f491_4f6c_dd1du64;
    let mut next = move || {
        seed ^= seed << 13;
        seed ^= seed >> 7;
        seed ^= seed << 17;
        seed
    };
    for len in [0, 1, 2, 10, 100, 1000, 10_000] {
        let junk: Vec<u8> = (0..len).map(|_| next() as u8).collect();
        assert!(loads(&junk).is_err());
        assert!(read_npy(&junk).is_err());
        assert!(read_npz(&junk).is_err());
        assert!(load_flame(&junk).is_err());
    }
    // Every byte of small valid files replaced by a few values: Ok or Err, never a panic.
    let inputs = [
        data("sample_p2.pkl"),
        data("sample_p0.pkl"),
        data("torch_zip_tensor.pkl"),
        data("flame_tiny.pkl"),
    ];
    for bytes in &inputs {
        for i in 0..bytes.len() {
            for v in [0xff, next() as u8] {
                let mut b = bytes.clone();
                b[i] = v;
                if let Ok(v) = loads(&b) {
                    let _ = arrays_in_dict(&v);
                }
            }
        }
    }
    let tiny = data("flame_tiny.pkl");
    for i in 0..tiny.len() {
        let mut b = tiny.clone();
        b[i] = next() as u8;
        let _ = load_flame(&b);
    }
    let npy = asset("landmark_embedding.npy");
    for i in (0..npy.len()).step_by(7) {
        let mut b = npy.clone();
        b[i] ^= 0x5a;
        let _ = read_npy(&b);
    }
}

/// Python 3's protocol 2 writes an empty `bytes` as `__builtin__.bytes()`: an empty array
/// (the open model's empty mask regions) must load, beside a non-empty one.
#[test]
fn protocol2_pickle_with_an_empty_array() {
    // pickle.dumps({'a': np.array([1, 2]), 'e': np.array([], dtype=np.int64)}, protocol=2)
    let hex = "80027d7100285801000000617101636e756d70792e636f72652e6d756c746961727261790a5f7265636f6e7374727563740a7102636e756d70790a6e6461727261790a71034b00857104635f636f646563730a656e636f64650a7105580100000062710658060000006c6174696e31710786710852710987710a52710b284b014b0285710c636e756d70790a64747970650a710d58020000006938710e898887710f527110284b0358010000003c71114e4e4e4affffffff4affffffff4b007471126289680558100000000100000000000000020000000000000071136807867114527115747116625801000000657117680268034b00857118680987711952711a284b014b0085711b681089635f5f6275696c74696e5f5f0a62797465730a711c2952711d74711e62752e";
    let bytes: Vec<u8> = (0..hex.len())
        .step_by(2)
        .map(|i| u8::from_str_radix(&hex[i..i + 2], 16).unwrap())
        .collect();
    let a = arrays_in_dict(&loads(&bytes).unwrap()).unwrap();
    assert_eq!(a["a"].to_i64().unwrap(), vec![1, 2]);
    assert_eq!(a["e"].shape, vec![0]);
    assert!(a["e"].to_i64().unwrap().is_empty());
}

//! Seeds the project makes itself, small and valid, for every target: they need no
//! `../shared` and keep the fuzzer's inputs fast.

use std::collections::BTreeMap;
use std::io::Write;

use smirk::io::model_data::{FlameData, LandmarkEmbedding, SmirkAssets};
use smirk::io::{ArrayData, NdArray, write_npy, write_npz};
use smirk::model::bundle::{Bundle, Provenance, Storage};
use smirk::model::flame::FlameConfig;

use super::Seed;
use super::pickler::Pickler;

fn arr(shape: &[usize], data: ArrayData) -> NdArray {
    NdArray::new(shape.to_vec(), data).expect("a seed array's shape fits its data")
}

/// One small array of every element type the readers decode.
pub fn arrays() -> Vec<(String, NdArray)> {
    let f = |n: usize| (0..n).map(|i| i as f32 * 0.5 - 1.0);
    vec![
        ("f32".into(), arr(&[2, 3], ArrayData::F32(f(6).collect()))),
        (
            "f64".into(),
            arr(&[3], ArrayData::F64(f(3).map(f64::from).collect())),
        ),
        ("i8".into(), arr(&[2], ArrayData::I8(vec![-1, 7]))),
        ("i16".into(), arr(&[1, 2], ArrayData::I16(vec![-300, 300]))),
        ("i32".into(), arr(&[2, 1], ArrayData::I32(vec![0, -5]))),
        (
            "i64".into(),
            arr(&[2, 2], ArrayData::I64(vec![-1, 0, 1, 2])),
        ),
        ("u8".into(), arr(&[4], ArrayData::U8(vec![0, 1, 254, 255]))),
        ("u16".into(), arr(&[1], ArrayData::U16(vec![65535]))),
        ("u32".into(), arr(&[3], ArrayData::U32(vec![0, 1, 2]))),
        ("u64".into(), arr(&[1], ArrayData::U64(vec![u64::MAX]))),
        ("bool".into(), arr(&[2], ArrayData::Bool(vec![true, false]))),
        (
            "str".into(),
            arr(&[2], ArrayData::Str(vec!["left".into(), "é".into()])),
        ),
        ("empty".into(), arr(&[0, 3], ArrayData::F32(vec![]))),
        ("scalar".into(), arr(&[], ArrayData::F64(vec![2.5]))),
    ]
}

/// A `.npy` with a header of our own (Fortran order, big-endian, byte strings).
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

pub fn npy() -> Vec<Seed> {
    let mut out: Vec<Seed> = arrays()
        .iter()
        .map(|(n, a)| Seed::new(format!("made {n}.npy"), write_npy(a).unwrap()))
        .collect();
    let f64s: Vec<u8> = (0..6).flat_map(|i| (i as f64).to_le_bytes()).collect();
    out.push(Seed::new(
        "made fortran.npy",
        npy_v1(
            "{'descr': '<f8', 'fortran_order': True, 'shape': (2, 3), }",
            &f64s,
        ),
    ));
    let be: Vec<u8> = (0..4i32).flat_map(|i| i.to_be_bytes()).collect();
    out.push(Seed::new(
        "made big-endian.npy",
        npy_v1(
            "{'descr': '>i4', 'fortran_order': False, 'shape': (4,), }",
            &be,
        ),
    ));
    out.push(Seed::new(
        "made bytes.npy",
        npy_v1(
            "{'descr': '|S3', 'fortran_order': False, 'shape': (2,), }",
            b"ab\0xyz",
        ),
    ));
    // An object array: its data is a pickled ndarray.
    let inner = arr(&[2], ArrayData::I64(vec![3, 4]));
    let mut p = Pickler::new();
    p.ndarray(&inner).op(b".");
    out.push(Seed::new(
        "made object.npy",
        npy_v1(
            "{'descr': '|O', 'fortran_order': False, 'shape': (2,), }",
            &p.0,
        ),
    ));
    out
}

/// A zip of `(name, bytes)` members, stored or deflated.
pub fn zip(members: &[(String, Vec<u8>)], deflate: bool) -> Vec<u8> {
    let mut z = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let method = if deflate {
        zip::CompressionMethod::Deflated
    } else {
        zip::CompressionMethod::Stored
    };
    let opts = zip::write::SimpleFileOptions::default().compression_method(method);
    for (name, bytes) in members {
        z.start_file(name.as_str(), opts).unwrap();
        z.write_all(bytes).unwrap();
    }
    z.finish().unwrap().into_inner()
}

pub fn npz() -> Vec<Seed> {
    let all = arrays();
    let refs: Vec<(&str, &NdArray)> = all.iter().map(|(k, v)| (k.as_str(), v)).collect();
    let members: Vec<(String, Vec<u8>)> = npy()
        .into_iter()
        .map(|s| (s.name.trim_start_matches("made ").to_string(), s.bytes))
        .collect();
    vec![
        Seed::new("made all.npz", write_npz(&refs).unwrap()),
        Seed::new("made two.npz", write_npz(&refs[..2]).unwrap()),
        Seed::new("made deflated.npz", zip(&members[..6], true)),
        Seed::new("made stored.npz", zip(&members[6..], false)),
    ]
}

/// A zip torch checkpoint of `data.pkl` and raw storages, as `torch.save` lays it out.
pub fn checkpoint(pkl: Vec<u8>, storages: Vec<Vec<u8>>, deflate: bool) -> Vec<u8> {
    let mut m = vec![
        ("archive/data.pkl".to_string(), pkl),
        ("archive/byteorder".to_string(), b"little".to_vec()),
    ];
    for (i, s) in storages.into_iter().enumerate() {
        m.push((format!("archive/data/{i}"), s));
    }
    m.push(("archive/version".to_string(), b"3\n".to_vec()));
    zip(&m, deflate)
}

pub fn torch() -> Vec<Seed> {
    let f32s = |n: usize| {
        (0..n)
            .flat_map(|i| (i as f32).to_le_bytes())
            .collect::<Vec<u8>>()
    };
    let one = Pickler::state_dict(&[("w", "FloatStorage", 6, 0, &[2, 3], &[3, 1])]);
    let views = Pickler::state_dict(&[
        ("t", "FloatStorage", 6, 0, &[3, 2], &[1, 3]),
        ("slice", "DoubleStorage", 4, 1, &[2], &[1]),
        ("broadcast", "LongStorage", 1, 0, &[2, 3], &[0, 0]),
        ("scalar", "IntStorage", 1, 0, &[], &[]),
        ("flags", "BoolStorage", 2, 0, &[2], &[1]),
    ]);
    let i64s: Vec<u8> = [7i64].iter().flat_map(|x| x.to_le_bytes()).collect();
    let views_data = vec![
        f32s(6),
        (0..4).flat_map(|i| (i as f64).to_le_bytes()).collect(),
        i64s,
        5i32.to_le_bytes().to_vec(),
        vec![1, 0],
    ];
    vec![
        Seed::new("made one.pt", checkpoint(one.clone(), vec![f32s(6)], false)),
        Seed::new("made views.pt", checkpoint(views, views_data, false)),
        Seed::new("made deflated.pt", checkpoint(one, vec![f32s(6)], true)),
    ]
}

/// A FLAME-structured model of 4 vertices, 3 joints, 2 shape and 1 expression components.
pub fn tiny_flame() -> FlameData {
    let (v, j, k) = (4, 3, 3);
    let ramp = |n: usize, s: f32| (0..n).map(|i| i as f32 * s).collect::<Vec<f32>>();
    FlameData {
        num_vertices: v,
        num_joints: j,
        v_template: ramp(v * 3, 0.01),
        shapedirs: ramp(v * 3 * k, 0.001),
        shape_total: 2,
        exp_total: 1,
        posedirs: ramp(v * 3 * 9 * (j - 1), 0.0001),
        j_regressor: vec![0.25; j * v],
        weights: (0..v * j)
            .map(|i| if i % j == 0 { 1.0 } else { 0.0 })
            .collect(),
        parents: vec![-1, 0, 0],
        faces: vec![[0, 1, 2], [1, 2, 3]],
    }
}

pub fn tiny_assets(v: usize) -> SmirkAssets {
    let emb = |n: usize| LandmarkEmbedding {
        faces: (0..n as u32).map(|i| i % 2).collect(),
        bary: vec![[0.2, 0.3, 0.5]; n],
    };
    SmirkAssets {
        l_eyelid: vec![0.001; v * 3],
        r_eyelid: vec![-0.001; v * 3],
        mediapipe: emb(3),
        mediapipe_indices: vec![0, 5, 9],
        fan_static: emb(2),
        fan_dynamic: emb(4),
        fan_full: emb(2),
        vertex_masks: BTreeMap::from([("face".into(), vec![0, 1]), ("empty".into(), vec![])]),
        triangle_masks: BTreeMap::from([("face".into(), vec![1])]),
    }
}

pub fn provenance() -> (Provenance, Provenance, Option<Provenance>) {
    let p = |n: &str| Provenance {
        name: n.into(),
        licence: "made by the fuzzer".into(),
        source: String::new(),
    };
    (p("tiny model"), p("tiny assets"), Some(p("no networks")))
}

pub fn bundle() -> Vec<Seed> {
    let make = |storage: Storage, weights: bool| {
        let config = FlameConfig {
            n_shape: 2,
            n_exp: 1,
        };
        let flame = tiny_flame();
        let assets = tiny_assets(flame.num_vertices);
        let mut b = Bundle::new(flame, assets, None, storage, provenance(), config).unwrap();
        if weights {
            b.weights = Some(vec![0u8; 16]);
            b.manifest.pose_shape_image_size = Some(112);
        }
        b.to_bytes().unwrap()
    };
    vec![
        Seed::new("made f32.bundle", make(Storage::F32, false)),
        Seed::new("made f16.bundle", make(Storage::F16, true)),
    ]
}

pub fn flame() -> Vec<Seed> {
    let f = tiny_flame();
    let a = |shape: &[usize], v: &[f32]| {
        arr(shape, ArrayData::F64(v.iter().map(|&x| x as f64).collect()))
    };
    let faces: Vec<u32> = f.faces.iter().flatten().copied().collect();
    let arrays = [
        ("v_template", a(&[4, 3], &f.v_template)),
        ("shapedirs", a(&[4, 3, 3], &f.shapedirs)),
        ("posedirs", a(&[4, 3, 18], &f.posedirs)),
        ("J_regressor", a(&[3, 4], &f.j_regressor)),
        ("weights", a(&[4, 3], &f.weights)),
        ("f", arr(&[2, 3], ArrayData::U32(faces))),
        (
            "kintree_table",
            arr(&[2, 3], ArrayData::I64(vec![-1, 0, 0, 0, 1, 2])),
        ),
    ];
    let refs: Vec<(&str, &NdArray)> = arrays.iter().map(|(k, v)| (*k, v)).collect();
    vec![
        Seed::new("made flame.npz", write_npz(&refs).unwrap()),
        Seed::new("made flame.pkl", Pickler::array_dict(&refs)),
    ]
}

pub fn pickle() -> Vec<Seed> {
    let all = arrays();
    let numeric: Vec<(&str, &NdArray)> = all
        .iter()
        .filter(|(k, _)| k != "str")
        .map(|(k, v)| (k.as_str(), v))
        .collect();
    let one = arr(&[2], ArrayData::I64(vec![1, 2]));
    let mut shared = Pickler::new();
    shared
        .op(b"}(")
        .str("a")
        .ndarray(&one)
        .op(b"q\x00")
        .str("b")
        .op(b"h\x00u.");
    vec![
        Seed::new("made arrays.pkl", Pickler::array_dict(&numeric)),
        // The shapes of the pickle bombs of tests/fuzz_regressions.rs, small: a dict BUILT
        // from itself, a long LONG, bytearray() of a memoised bytes, a memoised array shared.
        Seed::new("made build.pkl", b"}(K\x01K\x02u2b2b.".to_vec()),
        Seed::new(
            "made long.pkl",
            b"L123456789012345678901234567890L\n.".to_vec(),
        ),
        Seed::new(
            "made bytearray.pkl",
            b"\x80\x02c__builtin__\nbytearray\nq\x00C\x03abcq\x01h\x00h\x01\x85R.".to_vec(),
        ),
        Seed::new("made shared.pkl", shared.0),
    ]
}

pub fn image() -> Vec<Seed> {
    use image::{DynamicImage, ImageBuffer};
    let (w, h) = (5u32, 3u32);
    let rgb = ImageBuffer::from_fn(w, h, |x, y| image::Rgb([(x * 50) as u8, (y * 80) as u8, 7]));
    let base = DynamicImage::ImageRgb8(rgb);
    let variants = [
        ("rgb8", base.clone()),
        ("rgba8", DynamicImage::ImageRgba8(base.to_rgba8())),
        ("l8", DynamicImage::ImageLuma8(base.to_luma8())),
        ("la8", DynamicImage::ImageLumaA8(base.to_luma_alpha8())),
        ("rgb16", DynamicImage::ImageRgb16(base.to_rgb16())),
        ("rgba16", DynamicImage::ImageRgba16(base.to_rgba16())),
        ("l16", DynamicImage::ImageLuma16(base.to_luma16())),
    ];
    let mut out = vec![];
    for (name, img) in &variants {
        out.extend(encode_all(&format!("made {name}"), img));
    }
    let one = DynamicImage::ImageRgb8(ImageBuffer::from_pixel(1, 1, image::Rgb([1, 2, 3])));
    out.extend(encode_all("made 1x1", &one));
    out.retain(|s| !s.bytes.is_empty());
    out
}

/// `img` in every format the decoder reads that can hold it (empty where it cannot).
pub fn encode_all(name: &str, img: &image::DynamicImage) -> Vec<Seed> {
    use image::ImageFormat::*;
    [(Png, "png"), (Jpeg, "jpg"), (WebP, "webp"), (Bmp, "bmp")]
        .into_iter()
        .map(|(fmt, ext)| {
            let mut b = std::io::Cursor::new(Vec::new());
            let ok = img.write_to(&mut b, fmt).is_ok();
            Seed::new(
                format!("{name}.{ext}"),
                if ok { b.into_inner() } else { vec![] },
            )
        })
        .collect()
}

pub fn params() -> Vec<Seed> {
    let summary = serde_json::json!({
        "shape": [0.5, -1.25, 0.0],
        "expression": [1.5, 0.0],
        "pose": [0.1, -0.2, 0.0],
        "jaw": [0.3, 0.0, 0.0],
        "eyelid": [1.0, 0.0],
        "cam": [5.0, 0.01, -0.02],
        "crop_transform": [[1.0, 0.0, -10.0], [0.0, 1.0, -20.0], [0.0, 0.0, 1.0]],
        "image_size": [640, 480],
        "landmarks_mp_image": [[10.0, 20.5], [11.0, 21.0]],
        "landmarks_mp_indices": [1, 33],
        "hull_points": [[0.0, 0.0], [223.0, 0.0], [100.0, 200.0]],
    });
    let mut params = summary.clone();
    for k in [
        "crop_transform",
        "image_size",
        "landmarks_mp_image",
        "landmarks_mp_indices",
        "hull_points",
    ] {
        params.as_object_mut().unwrap().remove(k);
    }
    let text = |v: &serde_json::Value| serde_json::to_vec_pretty(v).unwrap();
    vec![
        Seed::new("made params.json", text(&summary)),
        Seed::new("made face params.json", text(&params)),
        Seed::new(
            "made changes.json",
            br#"{"jaw": 0.3, "expression.3": 1.5, "eyelid": [1, 0], "cam.0": 4.5}"#.to_vec(),
        ),
        Seed::new(
            "made edits",
            b"jaw=0.3,expression.3=1.5,eyelid.0=1".to_vec(),
        ),
    ]
}

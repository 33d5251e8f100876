//! The core compiled to wasm32, run in Node by wasm-bindgen-test (`scripts/test-wasm.sh`):
//! FLAME, encoder, translator and render parity on `../shared/reference/` with the native
//! tests' tolerances, the `.pt` read from bytes (the browser's convert path), and the JS API's
//! bad-input cases — each a JS `Error` with the core's message, the instance working after.

#![cfg(target_arch = "wasm32")]

mod common;

use std::sync::OnceLock;

use burn::tensor::{Device, Tensor, TensorData};
use common::*;
use smirk::camera::{self, CROP_SIZE};
use smirk::model::bundle::{self, ConvertInfo, Storage};
use smirk::model::weights::{Networks, checkpoint_from_bytes};
use smirk::render;
use smirk::wasm::SmirkCore;
use wasm_bindgen::{JsCast, JsError, JsValue};
use wasm_bindgen_test::{console_log, wasm_bindgen_test};

/// `assert_close`, with the error reported on Node's console (wasm has no stderr).
fn check(what: &str, ours: &[f32], reference: &[f32], tol: f32) {
    let e = rel_err(ours, reference);
    console_log!("{what}: {e:.3e} (tol {tol:.0e})");
    assert!(e <= tol, "{what}: relative error {e:.3e} > {tol:.1e}");
}

fn networks() -> &'static Networks {
    static N: OnceLock<Networks> = OnceLock::new();
    N.get_or_init(|| {
        let bytes = read(&shared("reference/smirk_random.pt"));
        checkpoint_from_bytes(&bytes, &Device::flex()).unwrap()
    })
}

#[wasm_bindgen_test]
fn flame_matches_official() {
    let device = Device::flex();
    let r = npz("flame_ref.npz");
    let out = flame(&device).forward(&params(&r, &device)).unwrap();
    let verts = to_vec(out.vertices);
    check("vertices", &verts, &f32s(&r, "vertices"), 2e-6);
    check(
        "landmarks_fan",
        &to_vec(out.landmarks_fan),
        &f32s(&r, "landmarks_fan"),
        2e-6,
    );
    let lmk = to_vec(out.landmarks_mp);
    check("landmarks_mp", &lmk, &f32s(&r, "landmarks_mp"), 2e-6);
    let cam = f32s(&r, "cam");
    let (v, l) = (5023 * 3, 105 * 3);
    let (mut tv, mut l2) = (Vec::new(), Vec::new());
    for b in 0..8 {
        let c = [cam[3 * b], cam[3 * b + 1], cam[3 * b + 2]];
        tv.extend(camera::project_vertices(&verts[b * v..(b + 1) * v], c).unwrap());
        let p = camera::project_vertices(&lmk[b * l..(b + 1) * l], c).unwrap();
        l2.extend(p.chunks(3).flat_map(|q| [q[0], q[1]]));
    }
    check(
        "transformed_vertices",
        &tv,
        &f32s(&r, "transformed_vertices"),
        1e-5,
    );
    check("landmarks_mp_2d", &l2, &f32s(&r, "landmarks_mp_2d"), 1e-5);
}

#[wasm_bindgen_test]
fn encoder_matches_official() {
    let r = npz("encoder_ref.npz");
    let x = Tensor::<4>::from_data(
        TensorData::new(f32s(&r, "images"), [4, 3, 224, 224]),
        &Device::flex(),
    );
    let o = networks()
        .smirk_encoder
        .as_ref()
        .unwrap()
        .forward(x)
        .unwrap();
    for (name, ours) in [
        ("pose_params", to_vec(o.pose_params)),
        ("cam", to_vec(o.cam)),
        ("shape_params", to_vec(o.shape_params)),
        ("expression_params", to_vec(o.expression_params)),
        ("eyelid_params", to_vec(o.eyelid_params)),
        ("jaw_params", to_vec(o.jaw_params)),
        ("features_pose", to_vec(o.features_pose)),
        ("features_shape", to_vec(o.features_shape)),
        ("features_expression", to_vec(o.features_expression)),
    ] {
        check(name, &ours, &f32s(&r, name), 2e-4);
    }
}

#[wasm_bindgen_test]
fn translator_matches_official() {
    let r = npz("generator_ref.npz");
    let x = Tensor::<4>::from_data(
        TensorData::new(f32s(&r, "input"), [2, 6, 224, 224]),
        &Device::flex(),
    );
    let y = to_vec(
        networks()
            .smirk_generator
            .as_ref()
            .unwrap()
            .forward(x)
            .unwrap(),
    );
    check("translator", &y, &f32s(&r, "output"), 2e-4);
}

/// `reference/render_ref.md`: coverage agrees on ≥ 99.5% of the union, interior shading within
/// 2e-3 on ≥ 99.5% of the pixels both cover.
#[wasm_bindgen_test]
fn render_matches_official() {
    let r = npz("render_ref.npz");
    let (verts, tv) = (f32s(&r, "vertices"), f32s(&r, "transformed_vertices"));
    let (img, mask) = (f32s(&r, "rendered_img"), f32s(&r, "rendered_mask"));
    let faces = &flame_data().faces;
    let tris = render::face_region_triangles(faces, &assets().vertex_masks["face"]);
    let (v, n) = (5023 * 3, CROP_SIZE * CROP_SIZE);
    for i in 0..8 {
        let out = render::render(
            &tv[i * v..(i + 1) * v],
            &verts[i * v..(i + 1) * v],
            faces,
            &tris,
            CROP_SIZE,
        )
        .unwrap();
        let (ref_img, ref_mask) = (&img[i * 3 * n..(i + 1) * 3 * n], &mask[i * n..(i + 1) * n]);
        let (mut union, mut agree, mut both, mut close) = (0usize, 0usize, 0usize, 0usize);
        for k in 0..n {
            let (a, b) = (out.mask[k] > 0.5, ref_mask[k] > 0.5);
            if a || b {
                union += 1;
                agree += (a == b) as usize;
            }
            if a && b {
                both += 1;
                let d = (0..3)
                    .map(|c| (out.image[c * n + k] - ref_img[c * n + k]).abs())
                    .fold(0.0, f32::max);
                close += (d <= 2e-3) as usize;
            }
        }
        let (cov, int) = (agree as f64 / union as f64, close as f64 / both as f64);
        console_log!("render row {i}: coverage {cov:.5} of {union} px, interior {int:.5}");
        assert!(union > 1000 && cov >= 0.995 && int >= 0.995, "row {i}");
    }
}

/// A bundle of the fixtures made the browser's way: every file from bytes.
fn bundle_bytes() -> &'static [u8] {
    static B: OnceLock<Vec<u8>> = OnceLock::new();
    B.get_or_init(|| {
        let files: Vec<Vec<u8>> = smirk::io::ASSET_FILE_NAMES
            .iter()
            .map(|n| read(&shared(&format!("assets/smirk/{n}"))))
            .collect();
        let assets = smirk::io::AssetFiles::from_named("assets", |n| {
            let i = smirk::io::ASSET_FILE_NAMES.iter().position(|m| *m == n)?;
            Some(files[i].as_slice())
        })
        .unwrap();
        bundle::convert(
            &read(&shared("reference/flame_synthetic_py2.pkl")),
            &assets,
            Some(networks()),
            Storage::F32,
            ConvertInfo::default(),
        )
        .unwrap()
        .to_bytes()
        .unwrap()
    })
}

/// The message of a JS `Error` (and that it is one).
fn message(e: JsError) -> String {
    let v = JsValue::from(e);
    v.dyn_into::<js_sys::Error>()
        .expect("a JS Error")
        .message()
        .into()
}

#[wasm_bindgen_test]
fn bad_input_is_a_js_error_and_the_instance_still_works() {
    let bytes = bundle_bytes();
    let e = message(
        SmirkCore::new(bytes[..bytes.len() / 2].to_vec())
            .err()
            .unwrap(),
    );
    console_log!("truncated bundle: {e}");
    assert!(e.contains("truncated or corrupt"), "{e}");

    let core = SmirkCore::new(bytes.to_vec()).unwrap();
    let photo =
        smirk::io::image::RgbImage::decode(&read(&shared("assets/smirk/samples/test_image2.png")))
            .unwrap();
    let (w, h) = (photo.width, photo.height);
    let rgba = photo.to_rgba8();

    let e = message(
        core.reconstruct(&[0; 99], 10, 10, None, None, 0)
            .err()
            .unwrap(),
    );
    console_log!("wrong image size: {e}");
    assert!(e.contains("10x10") && e.contains("99 bytes"), "{e}");

    let mut nan = vec![100.0f32; 478 * 2];
    nan[7] = f32::NAN;
    let e = message(
        core.reconstruct(&rgba, w, h, Some(nan), None, 0)
            .err()
            .unwrap(),
    );
    console_log!("NaN landmarks: {e}");
    assert!(e.contains("landmark 3"), "{e}");

    let mut rec = core.reconstruct(&rgba, w, h, None, None, 0).unwrap();
    assert_eq!(rec.vertices().len(), 5023 * 3);
    assert_eq!(rec.render().unwrap().len(), 224 * 224 * 4);
    assert_eq!(rec.take_overlay().len(), w * h * 4);
    assert!(rec.take_overlay().is_empty());
    let params = rec.params().unwrap();
    let (crop, hull, screen) = (rec.crop_image(), rec.hull_points(), rec.screen_vertices());
    let edit = |crop: &[f32], hull: &[f32], screen: &[f32], changes: &str| {
        core.edit(crop, hull, screen, &params, Some(changes.into()), 0)
    };
    let e = message(edit(&crop, &hull, &screen, r#"{"nose": 1}"#).err().unwrap());
    assert!(e.contains("unknown parameter"), "{e}");
    // The parts an edit needs come from the caller: wrong ones are named.
    let jaw = r#"{"jaw": 0.3}"#;
    let e = message(edit(&crop[1..], &hull, &screen, jaw).err().unwrap());
    assert!(
        e.contains("reconstruction crop") && e.contains("3x224x224"),
        "{e}"
    );
    let e = message(edit(&crop, &hull, &screen[..30], jaw).err().unwrap());
    assert!(e.contains("screen vertices") && e.contains("5023x3"), "{e}");
    let e = message(edit(&crop, &hull[..5], &screen, jaw).err().unwrap());
    assert!(e.contains("hull points") && e.contains("5 values"), "{e}");
    let e = message(edit(&crop, &hull[..4], &screen, jaw).err().unwrap());
    assert!(e.contains("hull points") && e.contains("2 points"), "{e}");
    let edit = edit(&crop, &hull, &screen, jaw).unwrap();
    assert_eq!(edit.synth().len(), 224 * 224 * 4);
    assert!(core.export_obj(&rec.vertices()).unwrap().starts_with('#'));
}

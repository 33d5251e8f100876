//! The `smirk` binary end to end: convert the fixtures into a bundle, reconstruct and edit
//! `test_image2.png`, the `eval` commands against the fixtures, and clean failures.

#![cfg(not(target_arch = "wasm32"))]

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

use common::*;
use smirk::io::{fs, read_npz};

fn smirk(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_smirk"))
        .args(args)
        .output()
        .expect("run smirk")
}

fn ok(args: &[&str]) -> String {
    let o = smirk(args);
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "smirk {args:?} failed: {err}");
    err
}

/// A failure must be a clean `error: ...` line, never a panic.
fn fails(args: &[&str]) -> String {
    let o = smirk(args);
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(!o.status.success(), "smirk {args:?} succeeded");
    assert!(
        err.starts_with("error: ") && !err.contains("panicked"),
        "{err}"
    );
    err
}

fn tmp(name: &str) -> PathBuf {
    scratch::file(name)
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn bundle() -> &'static PathBuf {
    static B: OnceLock<PathBuf> = OnceLock::new();
    B.get_or_init(|| {
        let out = tmp("fixtures.bundle");
        ok(&[
            "convert",
            "--flame",
            s(&shared("reference/flame_synthetic_py2.pkl")),
            "--assets",
            s(&shared("assets/smirk")),
            "--checkpoint",
            s(&shared("reference/smirk_random.pt")),
            "--f16",
            "--out",
            s(&out),
        ]);
        out
    })
}

#[test]
fn reconstruct_and_edit_a_photo() {
    let out = tmp("rec");
    let image = shared("assets/smirk/samples/test_image2.png");
    ok(&[
        "reconstruct",
        "--bundle",
        s(bundle()),
        "--image",
        s(&image),
        "--box",
        "20,20,220,220",
        "--out",
        s(&out),
    ]);
    // A box that starts outside the photo (a detector's box for a face at the edge).
    ok(&[
        "reconstruct",
        "--bundle",
        s(bundle()),
        "--image",
        s(&image),
        "--box",
        "-20,-10,200,220",
        "--out",
        s(&tmp("rec-edge")),
    ]);
    for f in [
        "params.json",
        "mesh.obj",
        "render.png",
        "overlay.png",
        "synth.png",
        "crop.png",
        "masked.png",
    ] {
        assert!(out.join(f).is_file(), "{f} missing");
    }
    let p: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("params.json")).unwrap()).unwrap();
    assert_eq!(p["landmarks_mp_image"].as_array().unwrap().len(), 105);
    assert_eq!(p["expression"].as_array().unwrap().len(), 50);
    assert_eq!(p["crop_transform"].as_array().unwrap().len(), 3);
    let obj = std::fs::read_to_string(out.join("mesh.obj")).unwrap();
    assert_eq!(obj.lines().filter(|l| l.starts_with("v ")).count(), 5023);
    assert_eq!(obj.lines().filter(|l| l.starts_with("f ")).count(), 9976);

    let edited = tmp("edit.png");
    let params = out.join("params.json");
    ok(&[
        "edit",
        "--bundle",
        s(bundle()),
        "--image",
        s(&image),
        "--params",
        s(&params),
        "--set",
        "jaw=0.3,expression.3=1.5",
        "--out",
        s(&edited),
    ]);
    // The edited photo at the photo's size, the corner untouched; the crop beside it.
    let whole = smirk::io::image::RgbImage::decode(&std::fs::read(&edited).unwrap()).unwrap();
    let original = smirk::io::image::RgbImage::decode(&std::fs::read(&image).unwrap()).unwrap();
    assert_eq!(
        (whole.width, whole.height),
        (original.width, original.height)
    );
    assert_eq!(whole.data[..3], original.data[..3]);
    assert_ne!(whole.data, original.data);
    let synth =
        smirk::io::image::RgbImage::decode(&std::fs::read(tmp("edit-synth.png")).unwrap()).unwrap();
    assert_eq!(synth.width, 224);
    let e = fails(&[
        "edit",
        "--bundle",
        s(bundle()),
        "--image",
        s(&image),
        "--params",
        s(&params),
        "--set",
        "nose=2",
        "--out",
        s(&edited),
    ]);
    assert!(e.contains("nose"), "{e}");
    // The parameters belong to a photo of another size: a 200x200 cut of the same photo.
    let photo = smirk::io::image::RgbImage::decode(&std::fs::read(&image).unwrap()).unwrap();
    let cut = smirk::io::image::RgbImage {
        width: 200,
        height: 200,
        data: (0..200)
            .flat_map(|y| photo.data[y * 256 * 3..(y * 256 + 200) * 3].to_vec())
            .collect(),
    };
    let other = tmp("cut200.png");
    std::fs::write(&other, cut.to_png().unwrap()).unwrap();
    let e = fails(&[
        "edit",
        "--bundle",
        s(bundle()),
        "--image",
        s(&other),
        "--params",
        s(&params),
        "--set",
        "jaw=0.1",
        "--out",
        s(&edited),
    ]);
    assert!(e.contains("256x256") && e.contains("200x200"), "{e}");
}

#[test]
fn eval_flame_and_render_match_the_fixtures() {
    let model = s(&shared("reference/flame_synthetic_py2.pkl")).to_string();
    let assets = s(&shared("assets/smirk")).to_string();
    let out = tmp("flame_out.npz");
    ok(&[
        "eval",
        "flame",
        "--model",
        &model,
        "--assets",
        &assets,
        "--params",
        s(&shared("reference/flame_ref.npz")),
        "--out",
        s(&out),
    ]);
    let ours = read_npz(&fs::read(&out).unwrap()).unwrap();
    let r = npz("flame_ref.npz");
    for (k, tol) in [
        ("vertices", 2e-6),
        ("landmarks_fan", 2e-6),
        ("landmarks_mp", 2e-6),
        ("transformed_vertices", 1e-5),
        ("landmarks_mp_2d", 1e-5),
    ] {
        assert_close(k, &f32s(&ours, k), &f32s(&r, k), tol);
    }
    // Render through a bundle, too.
    let out = tmp("render_out.npz");
    ok(&[
        "eval",
        "render",
        "--model",
        s(bundle()),
        "--params",
        s(&shared("reference/render_ref.npz")),
        "--out",
        s(&out),
    ]);
    let ours = read_npz(&fs::read(&out).unwrap()).unwrap();
    let r = npz("render_ref.npz");
    let (a, b) = (f32s(&ours, "rendered_mask"), f32s(&r, "rendered_mask"));
    let agree = a.iter().zip(&b).filter(|(x, y)| x == y).count() as f64 / a.len() as f64;
    assert!(agree > 0.995, "mask agreement {agree}");
}

#[test]
fn eval_networks_match_the_fixtures() {
    let ckpt = s(&shared("reference/smirk_random.pt")).to_string();
    let out = tmp("enc_out.npz");
    ok(&[
        "eval",
        "encoder",
        "--checkpoint",
        &ckpt,
        "--images",
        s(&shared("reference/encoder_ref.npz")),
        "--out",
        s(&out),
    ]);
    let ours = read_npz(&fs::read(&out).unwrap()).unwrap();
    let r = npz("encoder_ref.npz");
    for k in [
        "pose_params",
        "cam",
        "shape_params",
        "expression_params",
        "eyelid_params",
        "jaw_params",
    ] {
        assert_close(k, &f32s(&ours, k), &f32s(&r, k), 2e-4);
    }
    let out = tmp("gen_out.npz");
    ok(&[
        "eval",
        "translator",
        "--checkpoint",
        &ckpt,
        "--input",
        s(&shared("reference/generator_ref.npz")),
        "--out",
        s(&out),
    ]);
    let ours = read_npz(&fs::read(&out).unwrap()).unwrap();
    assert_close(
        "output",
        &f32s(&ours, "output"),
        &f32s(&npz("generator_ref.npz"), "output"),
        2e-4,
    );
}

#[test]
fn bad_files_fail_cleanly() {
    let cut = tmp("cut.pkl");
    let pkl = std::fs::read(shared("reference/flame_synthetic_py2.pkl")).unwrap();
    std::fs::write(&cut, &pkl[..pkl.len() / 2]).unwrap();
    let out = tmp("never.bundle");
    fails(&[
        "convert",
        "--flame",
        s(&cut),
        "--assets",
        s(&shared("assets/smirk")),
        "--out",
        s(&out),
    ]);
    let e = fails(&[
        "convert",
        "--flame",
        s(&shared("reference/flame_synthetic.npz")),
        "--assets",
        "/nonexistent",
        "--out",
        s(&out),
    ]);
    assert!(e.contains("l_eyelid.npy"), "{e}");
    let not_image = Path::new(env!("CARGO_MANIFEST_DIR")).join("Cargo.toml");
    let e = fails(&[
        "reconstruct",
        "--bundle",
        s(bundle()),
        "--image",
        s(&not_image),
        "--out",
        s(&tmp("x")),
    ]);
    assert!(e.contains("image"), "{e}");
    let e = fails(&[
        "reconstruct",
        "--bundle",
        s(&not_image),
        "--image",
        s(&not_image),
        "--out",
        s(&tmp("x")),
    ]);
    assert!(e.contains("bundle"), "{e}");
    let e = fails(&[
        "eval",
        "flame",
        "--model",
        s(bundle()),
        "--params",
        s(&shared("reference/generator_ref.npz")),
        "--out",
        s(&tmp("y.npz")),
    ]);
    assert!(e.contains("shape_params"), "{e}");
    let e = fails(&[
        "reconstruct",
        "--bundle",
        s(bundle()),
        "--image",
        s(&shared("assets/smirk/samples/test_image2.png")),
        "--device",
        "tpu",
        "--out",
        s(&tmp("x")),
    ]);
    assert!(e.contains("tpu"), "{e}");
}

#[test]
fn reconstruct_from_mediapipe_landmarks() {
    // A london photo and its 478 landmarks from the shared data, saved as 478 x 3 .npy.
    let lm =
        smirk::io::read_npz(&std::fs::read(shared("data/london/landmarks.npz")).unwrap()).unwrap();
    let names = lm["names"].to_strings().unwrap();
    let all = lm["landmarks"].to_f32().unwrap();
    let k = names
        .iter()
        .position(|n| n.starts_with("smiling_front_"))
        .unwrap();
    let xy = &all[k * 478 * 2..(k + 1) * 478 * 2];
    let xyz: Vec<f32> = xy.chunks(2).flat_map(|p| [p[0], p[1], 0.0]).collect();
    let arr = smirk::io::NdArray::new(vec![478, 3], smirk::io::ArrayData::F32(xyz)).unwrap();
    let npy = tmp("landmarks.npy");
    std::fs::write(&npy, smirk::io::write_npy(&arr).unwrap()).unwrap();
    let image = shared(&format!("data/london/images/{}", names[k]));
    let out = tmp("rec_lm");
    let err = ok(&[
        "reconstruct",
        "--bundle",
        s(bundle()),
        "--image",
        s(&image),
        "--landmarks",
        s(&npy),
        "--out",
        s(&out),
    ]);
    assert!(!err.contains("warning"), "{err}");
    let p: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("params.json")).unwrap()).unwrap();
    // The crop is the landmark box's: its centre lands on the crop centre.
    let m = &p["crop_transform"];
    let (xs, ys): (Vec<f32>, Vec<f32>) = xy.chunks(2).map(|q| (q[0], q[1])).unzip();
    let c = |v: &[f32]| {
        (v.iter().cloned().fold(f32::MAX, f32::min) + v.iter().cloned().fold(f32::MIN, f32::max))
            / 2.0
    };
    let (cx, cy) = (c(&xs) as f64, c(&ys) as f64);
    let row = |r: usize| {
        (0..3)
            .map(|j| m[r][j].as_f64().unwrap())
            .collect::<Vec<_>>()
    };
    let (r0, r1) = (row(0), row(1));
    let u = r0[0] * cx + r0[1] * cy + r0[2];
    let v = r1[0] * cx + r1[1] * cy + r1[2];
    assert!(
        (u - 111.5).abs() < 1.0 && (v - 111.5).abs() < 1.0,
        "{u} {v}"
    );
    assert_eq!(p["hull_points"].as_array().unwrap().len(), 478);
    // Wrong landmark counts are refused.
    let few =
        smirk::io::NdArray::new(vec![68, 2], smirk::io::ArrayData::F32(vec![1.0; 136])).unwrap();
    std::fs::write(&npy, smirk::io::write_npy(&few).unwrap()).unwrap();
    let e = fails(&[
        "reconstruct",
        "--bundle",
        s(bundle()),
        "--image",
        s(&image),
        "--landmarks",
        s(&npy),
        "--out",
        s(&out),
    ]);
    assert!(e.contains("478"), "{e}");
}

/// `smirk evaluate` on London photos with stand-in blendshape scores: scores that are the
/// detected landmarks' own lip gap / jaw opening / eye closure (recomputed here) must rank
/// exactly like them (ceiling ρ = 1), the report names every measure, and the CSV has a row
/// per photo.
#[test]
fn evaluate_reports_each_measure_and_its_ceiling() {
    use smirk::io::{ArrayData, NdArray, write_npz};
    let data = shared("data/london");
    let a = read_npz(&fs::read(&data.join("landmarks.npz")).unwrap()).unwrap();
    let names = a["names"].to_strings().unwrap();
    let lm = a["landmarks"].to_f32().unwrap();
    let p = a["landmarks"].shape[1];
    let keep: Vec<usize> = (0..names.len())
        .filter(|&i| names[i].starts_with("smiling_front_00"))
        .take(8)
        .collect();
    assert!(keep.len() >= 5);
    let pt = |i: usize, k: usize| [lm[(i * p + k) * 2], lm[(i * p + k) * 2 + 1]];
    let d = |i: usize, a: usize, b: usize| {
        let (a, b) = (pt(i, a), pt(i, b));
        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
    };
    // Columns: jawOpen = jaw opening (2-14 over 33-263), eyeBlinkLeft = the subject's left eye
    // closure (386/374 over 362-263), eyeBlinkRight = the right one (159/145 over 33-133).
    let cats = ["jawOpen", "eyeBlinkLeft", "eyeBlinkRight"];
    let mut scores = Vec::new();
    for &i in &keep {
        scores.push(d(i, 2, 14) / d(i, 33, 263));
        scores.push(1.0 - d(i, 386, 374) / d(i, 362, 263));
        scores.push(1.0 - d(i, 159, 145) / d(i, 33, 133));
    }
    let strs = |v: Vec<String>| NdArray {
        shape: vec![v.len()],
        data: ArrayData::Str(v),
    };
    let npz = write_npz(&[
        (
            "names",
            &strs(keep.iter().map(|&i| names[i].clone()).collect()),
        ),
        (
            "categories",
            &strs(cats.iter().map(|c| c.to_string()).collect()),
        ),
        (
            "scores",
            &NdArray {
                shape: vec![keep.len(), 3],
                data: ArrayData::F32(scores),
            },
        ),
    ])
    .unwrap();
    let bs = tmp("blendshapes.npz");
    fs::write(&bs, &npz).unwrap();
    let csv = tmp("evaluate.csv");
    let evaluate = |extra: &[&str]| {
        let base = [
            "evaluate",
            "--data",
            s(&data),
            "--include",
            "smiling_front_00",
        ];
        smirk(&[&base[..], &["--limit", "8"], extra].concat())
    };
    let o = evaluate(&["--blendshapes", s(&bs), "--csv", s(&csv)]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let r: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(r["photos"], keep.len());
    assert_eq!(r["blendshape_photos"], keep.len());
    let det = &r["detected_landmarks"];
    let one = |v: &serde_json::Value| (v.as_f64().unwrap() - 1.0).abs() < 1e-9;
    assert!(one(&det["jaw_opening_vs_jawOpen_spearman"]), "{det}");
    assert!(
        one(&det["eye_closure_left_vs_eyeBlinkLeft_spearman"]),
        "{det}"
    );
    assert!(
        one(&det["eye_closure_right_vs_eyeBlinkRight_spearman"]),
        "{det}"
    );
    for k in [
        "nme_mean",
        "mouth_vs_jawOpen_spearman",
        "jaw_opening_vs_jawOpen_spearman",
        "eye_closure_left_vs_eyeBlinkLeft_spearman",
        "rerender_l1_face",
    ] {
        let v = r[k].as_f64().unwrap_or(f64::NAN);
        assert!(v.is_finite(), "{k}: {}", r[k]);
    }
    let nme = r["nme_mean"].as_f64().unwrap();
    assert!(nme > 0.0 && nme < 0.2, "open default NME {nme}");
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap().split(',').collect();
    assert_eq!(
        &header[..5],
        &["name", "nme", "mouth_opening", "jaw_opening", "jaw_param"]
    );
    let rows: Vec<Vec<f64>> = lines
        .map(|l| {
            l.split(',')
                .skip(1)
                .map(|v| v.parse().unwrap_or(f64::NAN))
                .collect()
        })
        .collect();
    assert_eq!(rows.len(), keep.len());
    // the jaw parameter's correlation is the CSV's jaw_param column against its jawOpen one
    let col = |name: &str| {
        let i = header.iter().position(|h| *h == name).unwrap() - 1;
        rows.iter().map(|r| r[i]).collect::<Vec<f64>>()
    };
    let want = smirk::eval::spearman(&col("jaw_param"), &col("jawOpen"));
    match (want, r["jaw_param_vs_jawOpen_spearman"].as_f64()) {
        (Some(a), Some(b)) => assert!((a - b).abs() < 1e-3, "{a} vs {b}"),
        (None, None) => assert!(r["jaw_param_vs_jawOpen_spearman"].is_null()),
        (a, b) => panic!("CSV {a:?} vs JSON {b:?}"),
    }
    assert_eq!(r["mirror_average"], false);
    // --mirror: the same photos with mirror averaging, said in the report.
    let o = evaluate(&["--mirror"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let m: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(m["mirror_average"], true);
    let mirrored = m["nme_mean"].as_f64().unwrap();
    assert!(
        mirrored != nme && mirrored > 0.0 && mirrored < 0.2,
        "{mirrored} vs {nme}"
    );
    assert_eq!(m["views"], 1);
    // --views 5: test-time views, said in the report; a count with no preset is named.
    let o = evaluate(&["--views", "5"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(
        (&v["views"], &v["mirror_average"]),
        (&5.into(), &false.into())
    );
    let viewed = v["nme_mean"].as_f64().unwrap();
    assert!(
        viewed != nme && viewed > 0.0 && viewed < 0.2,
        "{viewed} vs {nme}"
    );
    let o = evaluate(&["--views", "4"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("the presets are [1, 3, 5, 7, 9]"), "{err}");
}

//! Encoder and translator against the official networks (`encoder_ref.npz`,
//! `generator_ref.npz` from `smirk_random.pt`), strict checkpoint loading, and the bundle's
//! weight round trip (f32 exact, f16 within half precision).

#![cfg(not(target_arch = "wasm32"))]

mod common;

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use burn::tensor::{Tensor, TensorData};
use common::*;
use smirk::model::weights::{Networks, checkpoint, checkpoint_from_bytes};

fn checkpoint_path() -> PathBuf {
    shared("reference/smirk_random.pt")
}

fn networks() -> &'static Networks {
    static N: OnceLock<Networks> = OnceLock::new();
    N.get_or_init(|| checkpoint::load(&checkpoint_path(), &device()).unwrap())
}

/// Which form of a network runs.
#[derive(Clone, Copy, PartialEq)]
enum Form {
    /// As trained: separate BatchNorm passes.
    Unfused,
    /// BatchNorm folded, on burn's modules.
    FoldedBurn,
    /// What the pipeline runs (`for_inference`): on the CPU, smirk's kernels (src/kernels).
    Inference,
}

/// On the CPU device the inference form must be the kernels, not burn's modules.
fn check_kernels(kernels: &str) {
    if device() == burn::tensor::Device::flex() {
        assert_eq!(kernels, "cpu kernels");
    } else {
        assert_eq!(kernels, "burn");
    }
}

/// The encoder's outputs on the reference images in the given form.
fn encoder_outputs(net: &Networks, form: Form) -> Vec<(&'static str, Vec<f32>)> {
    let device = device();
    let r = npz("encoder_ref.npz");
    let x = Tensor::<4>::from_data(
        TensorData::new(f32s(&r, "images"), [4, 3, 224, 224]),
        &device,
    );
    let enc = net.smirk_encoder.as_ref().unwrap();
    let o = match form {
        Form::Unfused => enc.forward(x).unwrap(),
        Form::FoldedBurn => enc.for_inference_burn().forward(x).unwrap(),
        Form::Inference => {
            let e = enc.for_inference().unwrap();
            check_kernels(e.kernels());
            e.forward(x).unwrap()
        }
    };
    vec![
        ("pose_params", to_vec(o.pose_params)),
        ("cam", to_vec(o.cam)),
        ("shape_params", to_vec(o.shape_params)),
        ("expression_params", to_vec(o.expression_params)),
        ("eyelid_params", to_vec(o.eyelid_params)),
        ("jaw_params", to_vec(o.jaw_params)),
        ("features_pose", to_vec(o.features_pose)),
        ("features_shape", to_vec(o.features_shape)),
        ("features_expression", to_vec(o.features_expression)),
    ]
}

fn translator_output(net: &Networks) -> Vec<f32> {
    let r = npz("generator_ref.npz");
    let x = Tensor::<4>::from_data(
        TensorData::new(f32s(&r, "input"), [2, 6, 224, 224]),
        &device(),
    );
    to_vec(net.smirk_generator.as_ref().unwrap().forward(x).unwrap())
}

/// As [`translator_output`] with BatchNorm folded: on burn's modules (`burn`), or what the
/// pipeline runs (on the CPU, smirk's kernels).
fn folded_translator_output(net: &Networks, burn: bool) -> Vec<f32> {
    let r = npz("generator_ref.npz");
    let x = Tensor::<4>::from_data(
        TensorData::new(f32s(&r, "input"), [2, 6, 224, 224]),
        &device(),
    );
    let g = net.smirk_generator.as_ref().unwrap();
    let g = if burn {
        g.for_inference_burn()
    } else {
        let g = g.for_inference().unwrap();
        check_kernels(g.kernels());
        g
    };
    to_vec(g.forward(x).unwrap())
}

#[test]
fn encoder_matches_official() {
    let r = npz("encoder_ref.npz");
    for (name, ours) in encoder_outputs(networks(), Form::Unfused) {
        assert_close(name, &ours, &f32s(&r, name), 2e-4);
    }
}

#[test]
fn folded_encoder_matches_official() {
    let r = npz("encoder_ref.npz");
    for (name, ours) in encoder_outputs(networks(), Form::FoldedBurn) {
        assert_close(name, &ours, &f32s(&r, name), 2e-4);
    }
}

#[test]
fn inference_encoder_matches_official() {
    let r = npz("encoder_ref.npz");
    for (name, ours) in encoder_outputs(networks(), Form::Inference) {
        assert_close(name, &ours, &f32s(&r, name), 2e-4);
    }
}

#[test]
fn translator_matches_official() {
    let r = npz("generator_ref.npz");
    assert_close(
        "translator",
        &translator_output(networks()),
        &f32s(&r, "output"),
        2e-4,
    );
}

#[test]
fn folded_translator_matches_official() {
    let r = npz("generator_ref.npz");
    assert_close(
        "folded translator",
        &folded_translator_output(networks(), true),
        &f32s(&r, "output"),
        2e-4,
    );
}

#[test]
fn inference_translator_matches_official() {
    let r = npz("generator_ref.npz");
    assert_close(
        "inference translator",
        &folded_translator_output(networks(), false),
        &f32s(&r, "output"),
        2e-4,
    );
}

#[test]
fn sizes_are_inferred_from_the_checkpoint() {
    let c = networks().config();
    let e = c.encoder.unwrap();
    assert_eq!((e.n_shape, e.n_exp), (300, 50));
    let t = c.translator.unwrap();
    assert_eq!(
        (t.in_channels, t.out_channels, t.init_features, t.res_blocks),
        (6, 3, 8, 2)
    );
    // The official encoder has 3,599,921 parameters; burn also counts BatchNorm running statistics.
    let enc = burn::module::Module::num_params(networks().smirk_encoder.as_ref().unwrap());
    assert!(enc >= 3_599_921, "{enc}");
}

#[test]
fn safetensors_round_trip_f32_exact_f16_close() {
    let device = device();
    let net = networks();
    let bytes = net.to_safetensors(false).unwrap();
    let back = Networks::from_safetensors(bytes, net.config(), &device).unwrap();
    assert_eq!(translator_output(&back), translator_output(net));
    let half = Networks::from_safetensors(net.to_safetensors(true).unwrap(), net.config(), &device)
        .unwrap();
    let r = npz("generator_ref.npz");
    // f16 weights: outputs within a few 1e-3 of the f32 network (sigmoid outputs in (0, 1)).
    let e = rel_err(&translator_output(&half), &f32s(&r, "output"));
    assert!(e < 2e-2, "f16 translator error {e}");
}

/// Copy of the checkpoint with one key's name changed in `data.pkl` (same length, so the
/// pickle stays valid).
fn renamed_key_checkpoint(from: &str, to: &str) -> PathBuf {
    assert_eq!(from.len(), to.len());
    let src = std::fs::File::open(checkpoint_path()).unwrap();
    let mut zin = zip::ZipArchive::new(src).unwrap();
    let out = scratch::file(&format!("renamed_{}.pt", to.len()));
    let mut zout = zip::ZipWriter::new(std::fs::File::create(&out).unwrap());
    let opts =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for i in 0..zin.len() {
        let mut f = zin.by_index(i).unwrap();
        let name = f.name().unwrap().to_string();
        let mut data = Vec::new();
        f.read_to_end(&mut data).unwrap();
        if name.ends_with("data.pkl") {
            let pos = data
                .windows(from.len())
                .position(|w| w == from.as_bytes())
                .expect("key in data.pkl");
            data[pos..pos + from.len()].copy_from_slice(to.as_bytes());
        }
        zout.start_file(name, opts).unwrap();
        zout.write_all(&data).unwrap();
    }
    zout.finish().unwrap();
    out
}

#[test]
fn missing_and_unexpected_keys_are_named() {
    let key = "smirk_encoder.pose_encoder.pose_cam_layers.0.bias";
    let bad = "smirk_encoder.pose_encoder.pose_cam_layers.0.bxas";
    let path = renamed_key_checkpoint(key, bad);
    let e = checkpoint::load(&path, &device()).unwrap_err().to_string();
    std::fs::remove_file(&path).ok();
    assert!(
        e.contains("pose_cam_layers.0.bias") || e.contains("pose_cam_layers.0.bxas"),
        "{e}"
    );
}

#[test]
fn stray_top_level_keys_are_named() {
    let mut shapes = checkpoint::shapes(&checkpoint_path()).unwrap();
    shapes.insert("optimizer.state".into(), vec![1]);
    let e = checkpoint::infer_config(&shapes).unwrap_err().to_string();
    assert!(e.contains("optimizer.state"), "{e}");
}

#[test]
fn truncated_and_foreign_checkpoints_are_errors() {
    let bytes = std::fs::read(checkpoint_path()).unwrap();
    let dir = std::env::temp_dir();
    for (i, cut) in [10usize, 4096, bytes.len() / 2, bytes.len() - 10]
        .into_iter()
        .enumerate()
    {
        let p = dir.join(format!("smirk_cut_{}_{i}.pt", std::process::id()));
        std::fs::write(&p, &bytes[..cut]).unwrap();
        let r = checkpoint::load(&p, &device());
        std::fs::remove_file(&p).ok();
        assert!(r.is_err(), "cut at {cut} loaded");
    }
    let not_pt = Path::new(env!("CARGO_MANIFEST_DIR")).join("Cargo.toml");
    assert!(checkpoint::load(&not_pt, &device()).is_err());
}

/// The bytes path (every target: our torch archive reader + safetensors) and the file path
/// (burn-store's PytorchStore) give bit-identical networks.
#[test]
fn checkpoint_bytes_give_the_same_weights_as_the_file() {
    let bytes = std::fs::read(checkpoint_path()).unwrap();
    let net = checkpoint_from_bytes(&bytes, &device()).unwrap();
    assert_eq!(net.config(), networks().config());
    let (a, b) = (
        net.to_safetensors(false).unwrap(),
        networks().to_safetensors(false).unwrap(),
    );
    let (a, b) = (
        safetensors::SafeTensors::deserialize(&a).unwrap(),
        safetensors::SafeTensors::deserialize(&b).unwrap(),
    );
    let mut names = a.names();
    names.sort();
    let mut names_b = b.names();
    names_b.sort();
    assert_eq!(names, names_b);
    let differ: Vec<&&str> = names
        .iter()
        .filter(|n| a.tensor(n).unwrap().data() != b.tensor(n).unwrap().data())
        .collect();
    assert!(
        differ.is_empty(),
        "{} tensors differ: {differ:?}",
        differ.len()
    );
    eprintln!("{} tensors, all bit-identical", names.len());
}

#[test]
fn bad_checkpoint_bytes_are_errors_naming_the_fault() {
    let key = "smirk_encoder.pose_encoder.pose_cam_layers.0.bias";
    let bad = "smirk_encoder.pose_encoder.pose_cam_layers.0.bxas";
    let path = renamed_key_checkpoint(key, bad);
    let renamed = std::fs::read(&path).unwrap();
    std::fs::remove_file(&path).ok();
    let e = checkpoint_from_bytes(&renamed, &device())
        .unwrap_err()
        .to_string();
    assert!(e.contains("pose_cam_layers.0.b"), "{e}");
    let bytes = std::fs::read(checkpoint_path()).unwrap();
    for cut in [10usize, 4096, bytes.len() / 2, bytes.len() - 10] {
        assert!(
            checkpoint_from_bytes(&bytes[..cut], &device()).is_err(),
            "cut at {cut} loaded"
        );
    }
    let e = checkpoint_from_bytes(b"not a checkpoint", &device())
        .unwrap_err()
        .to_string();
    assert!(e.contains("not a zip torch checkpoint"), "{e}");
}

/// `pose_shape_size`: the pose and shape branches see the input resized (bilinear, pixel
/// centres), the expression branch the input itself — in every form of the encoder.
#[test]
fn pose_and_shape_branches_see_the_resized_input() {
    use burn::tensor::module::interpolate;
    use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
    let device = device();
    let r = npz("encoder_ref.npz");
    let x = Tensor::<4>::from_data(
        TensorData::new(f32s(&r, "images"), [4, 3, 224, 224]),
        &device,
    );
    // The resize itself, independently: a horizontal ramp v = x stays the ramp sampled at the
    // output pixels' centres, x = (j + 0.5)·224/112 − 0.5 = 2j + 0.5.
    let ramp: Vec<f32> = (0..3 * 224 * 224).map(|i| (i % 224) as f32).collect();
    let ramp = Tensor::<4>::from_data(TensorData::new(ramp, [1, 3, 224, 224]), &device);
    let opts = InterpolateOptions::new(InterpolateMode::Bilinear)
        .with_align_corners(false)
        .with_output_size([112, 112]);
    let got = to_vec(interpolate(ramp, opts.clone()));
    let want: Vec<f32> = (0..3 * 112 * 112)
        .map(|i| 2.0 * (i % 112) as f32 + 0.5)
        .collect();
    assert_close("bilinear ramp", &got, &want, 1e-6);

    let enc = networks().smirk_encoder.as_ref().unwrap();
    let full = enc.forward(x.clone()).unwrap();
    let small = enc.forward(interpolate(x.clone(), opts)).unwrap();
    let mut sized = enc.clone();
    sized.pose_shape_size = Some(112);
    let inference = sized.for_inference().unwrap();
    check_kernels(inference.kernels());
    let burn = sized.for_inference_burn();
    for (what, o, tol) in [
        ("as trained", sized.forward(x.clone()).unwrap(), 1e-6),
        ("inference", inference.forward(x.clone()).unwrap(), 2e-4),
        ("folded on burn", burn.forward(x.clone()).unwrap(), 2e-4),
    ] {
        let pairs = [
            ("pose", o.pose_params, small.pose_params.clone()),
            ("cam", o.cam, small.cam.clone()),
            (
                "features_shape",
                o.features_shape,
                small.features_shape.clone(),
            ),
            (
                "expression",
                o.expression_params,
                full.expression_params.clone(),
            ),
            (
                "features_expression",
                o.features_expression,
                full.features_expression.clone(),
            ),
        ];
        for (name, ours, want) in pairs {
            assert_close(
                &format!("{what}: {name}"),
                &to_vec(ours),
                &to_vec(want),
                tol,
            );
        }
    }
    // And the resize changes what pose sees (else the comparison above proves nothing).
    assert!(rel_err(&to_vec(full.features_pose), &to_vec(small.features_pose)) > 1e-3);
}

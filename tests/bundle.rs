//! The bundle: round trips (f32 exact, f16 close), manifest contents, and bad bytes.

#![cfg(not(target_arch = "wasm32"))]

mod common;

use std::sync::OnceLock;

use common::*;
use smirk::model::bundle::{Bundle, Provenance, Storage};
use smirk::model::flame::FlameConfig;
use smirk::model::weights::checkpoint;

fn provenance() -> (Provenance, Provenance, Option<Provenance>) {
    let p = |n: &str| Provenance {
        name: n.into(),
        licence: format!("{n} licence"),
        source: "test".into(),
    };
    (
        p("synthetic FLAME"),
        p("SMIRK assets"),
        Some(p("random SMIRK")),
    )
}

fn bundle_bytes(storage: Storage) -> &'static [u8] {
    static F32: OnceLock<Vec<u8>> = OnceLock::new();
    static F16: OnceLock<Vec<u8>> = OnceLock::new();
    let cell = if storage == Storage::F32 { &F32 } else { &F16 };
    cell.get_or_init(|| {
        let net = checkpoint::load(&shared("reference/smirk_random.pt"), &device()).unwrap();
        let b = Bundle::new(
            flame_data().clone(),
            assets().clone(),
            Some(&net),
            storage,
            provenance(),
            FlameConfig::default(),
        )
        .unwrap();
        b.to_bytes().unwrap()
    })
}

#[test]
fn f32_round_trip_is_exact() {
    let b = Bundle::from_bytes(bundle_bytes(Storage::F32)).unwrap();
    assert_eq!(&b.flame, flame_data());
    assert_eq!(&b.assets, assets());
    let m = &b.manifest;
    assert_eq!(
        (m.version, m.storage, m.num_vertices, m.num_faces),
        (1, Storage::F32, 5023, 9976)
    );
    assert_eq!(m.model.name, "synthetic FLAME");
    assert_eq!(m.weights.as_ref().unwrap().licence, "random SMIRK licence");
    assert!(
        m.parameter_counts["encoder"] > 3_599_000 && m.parameter_counts.contains_key("translator")
    );
    let net = b.networks(&device()).unwrap().unwrap();
    assert_eq!(net.config().translator.unwrap().init_features, 8);
}

#[test]
fn f16_bundle_is_smaller_and_close() {
    let (full, half) = (bundle_bytes(Storage::F32), bundle_bytes(Storage::F16));
    assert!(
        half.len() * 10 < full.len() * 6,
        "{} vs {}",
        half.len(),
        full.len()
    );
    let b = Bundle::from_bytes(half).unwrap();
    assert_eq!(b.manifest.storage, Storage::F16);
    // Template, regressor and skinning weights stay f32; bases are f16.
    assert_eq!(b.flame.v_template, flame_data().v_template);
    let e = rel_err(&b.flame.shapedirs, &flame_data().shapedirs);
    assert!(e > 0.0 && e < 1e-3, "{e}");
    // The f16 model's vertices stay within 1e-4 m of the official layer.
    let device = device();
    let r = npz("flame_ref.npz");
    let f = smirk::model::flame::Flame::new(&b.flame, &b.assets, FlameConfig::default(), &device)
        .unwrap();
    let v = to_vec(f.forward(&params(&r, &device)).unwrap().vertices);
    let e = rel_err(&v, &f32s(&r, "vertices"));
    assert!(e < 1e-4, "f16 vertices off by {e}");
}

#[test]
fn from_vec_reads_what_from_bytes_reads_and_take_moves_the_weights() {
    for storage in [Storage::F32, Storage::F16] {
        let bytes = bundle_bytes(storage);
        let copied = Bundle::from_bytes(bytes).unwrap();
        let mut owned = Bundle::from_vec(bytes.to_vec()).unwrap();
        assert_eq!(owned.manifest, copied.manifest);
        assert_eq!(owned.flame, copied.flame);
        assert_eq!(owned.assets, copied.assets);
        // The blob moved to the front of the buffer is the one copied out of the bytes.
        let weights = copied.weights.as_ref().unwrap();
        assert_eq!(owned.weights.as_ref().unwrap(), weights);
        assert!(
            bytes
                .windows(weights.len())
                .any(|w| w == weights.as_slice())
        );
        let shared = copied.networks(&device()).unwrap().unwrap();
        let taken = owned.take_networks(&device()).unwrap().unwrap();
        assert!(owned.weights.is_none());
        assert!(owned.take_networks(&device()).unwrap().is_none());
        let w = |n: &smirk::model::weights::Networks| {
            to_vec(n.smirk_generator.as_ref().unwrap().conv.weight.val())
        };
        assert_eq!(w(&taken), w(&shared));
    }
    let bytes = bundle_bytes(Storage::F16);
    for cut in [0, 8, 5000, bytes.len() - 1] {
        let e = Bundle::from_vec(bytes[..cut].to_vec())
            .unwrap_err()
            .to_string();
        assert!(e.contains("bundle"), "cut {cut}: {e}");
    }
}

#[test]
fn bad_tensors_in_the_weights_are_named() {
    use safetensors::tensor::{Dtype, TensorView};
    use smirk::model::weights::Networks;
    let b = Bundle::from_bytes(bundle_bytes(Storage::F16)).unwrap();
    let blob = b.weights.as_ref().unwrap();
    let st = safetensors::SafeTensors::deserialize(blob).unwrap();
    let target = "smirk_generator.conv.weight";
    let original = st.tensor(target).unwrap();
    // The same tensors with `target` replaced by `replacement`.
    let rebuilt = |replacement: TensorView| {
        let mut views: Vec<(String, TensorView)> = st
            .tensors()
            .into_iter()
            .filter(|(n, _)| n != target)
            .collect();
        views.push((target.to_string(), replacement));
        safetensors::serialize(views, None).unwrap()
    };
    let load = |bytes: Vec<u8>| {
        Networks::from_safetensors(bytes, b.manifest.networks, &device())
            .expect_err("an error")
            .to_string()
    };
    // One row fewer than the generator's last 1x1 convolution has.
    let mut shape = original.shape().to_vec();
    shape[0] -= 1;
    let row = original.data().len() / original.shape()[0];
    let short = &original.data()[row..];
    let e = load(rebuilt(
        TensorView::new(original.dtype(), shape, short).unwrap(),
    ));
    assert!(e.contains(target) && e.contains("Shape mismatch"), "{e}");
    let bytes = vec![0u8; original.data().len()];
    let wrong = TensorView::new(Dtype::U8, vec![bytes.len()], &bytes).unwrap();
    let e = load(rebuilt(wrong));
    assert!(e.contains(target) && e.contains("U8"), "{e}");
    let e = load(blob[..blob.len() / 2].to_vec());
    assert!(e.contains("bundle weights"), "{e}");
}

#[test]
fn truncated_and_corrupt_bundles_are_errors() {
    let bytes = bundle_bytes(Storage::F16);
    for cut in [0, 7, 8, 100, 5000, bytes.len() / 3, bytes.len() - 1] {
        let e = Bundle::from_bytes(&bytes[..cut]).unwrap_err().to_string();
        assert!(e.contains("bundle"), "cut {cut}: {e}");
    }
    assert!(Bundle::from_bytes(b"definitely not a bundle").is_err());
    let mut flipped = bytes.to_vec();
    flipped[3] ^= 0x40; // header length
    assert!(Bundle::from_bytes(&flipped).is_err());
}

#[test]
fn foreign_safetensors_and_newer_versions_are_refused() {
    let plain = safetensors::serialize(
        Vec::<(String, safetensors::tensor::TensorView)>::new(),
        None,
    )
    .unwrap();
    let e = Bundle::from_bytes(&plain).unwrap_err().to_string();
    assert!(e.contains("not a smirk bundle"), "{e}");
    let mut b = Bundle::from_bytes(bundle_bytes(Storage::F16)).unwrap();
    b.manifest.version = 99;
    let e = Bundle::from_bytes(&b.to_bytes().unwrap())
        .unwrap_err()
        .to_string();
    assert!(e.contains("version 99"), "{e}");
}

#[test]
fn a_missing_array_is_named() {
    let mut b = Bundle::from_bytes(bundle_bytes(Storage::F16)).unwrap();
    b.assets.vertex_masks.clear();
    let back = Bundle::from_bytes(&b.to_bytes().unwrap()).unwrap();
    let e = smirk::pipeline::Smirk::from_bundle(&back, &device())
        .unwrap_err()
        .to_string();
    assert!(e.contains("face"), "{e}");
}

#[test]
fn pose_shape_image_size_reaches_the_encoder_and_is_checked() {
    let mut b = Bundle::from_bytes(bundle_bytes(Storage::F16)).unwrap();
    assert_eq!(b.manifest.pose_shape_image_size, None);
    let enc = |b: &Bundle| {
        b.networks(&device())
            .unwrap()
            .unwrap()
            .smirk_encoder
            .unwrap()
    };
    assert_eq!(enc(&b).pose_shape_size, None);
    b.manifest.pose_shape_image_size = Some(112);
    let back = Bundle::from_bytes(&b.to_bytes().unwrap()).unwrap();
    assert_eq!(back.manifest.pose_shape_image_size, Some(112));
    assert_eq!(enc(&back).pose_shape_size, Some(112));
    for bad in [100, 16, 240] {
        b.manifest.pose_shape_image_size = Some(bad);
        let e = Bundle::from_bytes(&b.to_bytes().unwrap())
            .unwrap_err()
            .to_string();
        assert!(e.contains(&format!("pose_shape_image_size {bad}")), "{e}");
    }
}

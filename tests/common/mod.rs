//! Shared test helpers: where `../shared` is, the fixtures as arrays, the synthetic FLAME model
//! and SMIRK assets through the library's own loaders, and the README's tolerance rule.
//! Native and wasm (`tests/wasm.rs`, in Node): only [`read`] differs.
#![allow(dead_code)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use burn::tensor::{Device, Tensor, TensorData};
use smirk::io::model_data::{FlameData, SmirkAssets};
use smirk::io::{ASSET_FILE_NAMES, AssetFiles, NdArray, load_assets, load_flame, read_npz};
use smirk::model::flame::{Flame, FlameConfig};
use smirk::params::FlameParams;

#[cfg(not(target_arch = "wasm32"))]
#[allow(unused_imports)] // not every suite uses it
pub use smirk_test_support as scratch;

/// The device the parity tests run on: `$SMIRK_TEST_DEVICE` (`cpu`, the default, or `wgpu` in
/// a build with the `wgpu` feature — `scripts/test-wgpu.sh` runs them on lavapipe).
pub fn device() -> Device {
    let name = std::env::var("SMIRK_TEST_DEVICE").unwrap_or_else(|_| "cpu".into());
    smirk::device::parse_device(&name).unwrap()
}

/// `$SMIRK_SHARED`, else `../shared` beside the checkout.
pub fn shared(p: &str) -> PathBuf {
    std::env::var_os("SMIRK_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared"))
        .join(p)
}

/// A file's bytes: `std::fs` natively, Node's `fs` under wasm-bindgen-test.
#[cfg(not(target_arch = "wasm32"))]
pub fn read(path: &Path) -> Vec<u8> {
    smirk::io::fs::read(path).unwrap()
}

/// A file's bytes: `std::fs` natively, Node's `fs` under wasm-bindgen-test.
#[cfg(target_arch = "wasm32")]
pub fn read(path: &Path) -> Vec<u8> {
    use wasm_bindgen::prelude::*;

    #[wasm_bindgen(module = "node:fs")]
    extern "C" {
        #[wasm_bindgen(js_name = readFileSync, catch)]
        fn read_file_sync(path: &str) -> Result<Vec<u8>, JsValue>;
    }
    read_file_sync(path.to_str().expect("UTF-8 path"))
        .unwrap_or_else(|e| panic!("{}: {e:?}", path.display()))
}

pub fn npz(name: &str) -> BTreeMap<String, NdArray> {
    read_npz(&read(&shared(&format!("reference/{name}")))).unwrap()
}

pub fn f32s(a: &BTreeMap<String, NdArray>, k: &str) -> Vec<f32> {
    a.get(k)
        .unwrap_or_else(|| panic!("fixture has no {k}"))
        .to_f32()
        .unwrap()
}

pub fn shape(a: &BTreeMap<String, NdArray>, k: &str) -> Vec<usize> {
    a[k].shape.clone()
}

/// The synthetic FLAME 2020-structured model, read from the Python 2 pickle.
pub fn flame_data() -> &'static FlameData {
    static F: OnceLock<FlameData> = OnceLock::new();
    F.get_or_init(|| load_flame(&read(&shared("reference/flame_synthetic_py2.pkl"))).unwrap())
}

pub fn assets() -> &'static SmirkAssets {
    static A: OnceLock<SmirkAssets> = OnceLock::new();
    A.get_or_init(|| {
        let files: Vec<Vec<u8>> = ASSET_FILE_NAMES
            .iter()
            .map(|n| read(&shared(&format!("assets/smirk/{n}"))))
            .collect();
        let named = AssetFiles::from_named("assets", |n| {
            let i = ASSET_FILE_NAMES.iter().position(|m| *m == n)?;
            Some(files[i].as_slice())
        })
        .unwrap();
        load_assets(&named, 5023).unwrap()
    })
}

pub fn flame(device: &Device) -> Flame {
    Flame::new(flame_data(), assets(), FlameConfig::default(), device).unwrap()
}

pub fn t2(a: &BTreeMap<String, NdArray>, k: &str, device: &Device) -> Tensor<2> {
    let s = shape(a, k);
    Tensor::from_data(TensorData::new(f32s(a, k), [s[0], s[1]]), device)
}

/// FLAME parameters of a fixture (`flame_ref.npz`, `render_ref.npz` layout).
pub fn params(a: &BTreeMap<String, NdArray>, device: &Device) -> FlameParams {
    FlameParams {
        shape: t2(a, "shape_params", device),
        expression: t2(a, "expression_params", device),
        pose: t2(a, "pose_params", device),
        jaw: t2(a, "jaw_params", device),
        eyelid: t2(a, "eyelid_params", device),
        neck: None,
        eyes: None,
    }
}

pub fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .unwrap()
}

/// `max |ours − ref| / max(1, max |ref|)` — the rule of `reference/README.md`.
pub fn rel_err(ours: &[f32], reference: &[f32]) -> f32 {
    assert_eq!(ours.len(), reference.len(), "lengths differ");
    let scale = reference.iter().fold(1f32, |m, v| m.max(v.abs()));
    let d = ours
        .iter()
        .zip(reference)
        .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
    if ours.iter().any(|v| !v.is_finite()) {
        return f32::INFINITY;
    }
    d / scale
}

pub fn assert_close(what: &str, ours: &[f32], reference: &[f32], tol: f32) {
    let e = rel_err(ours, reference);
    assert!(e <= tol, "{what}: relative error {e:.3e} > {tol:.1e}");
    eprintln!("{what}: {e:.3e} (tol {tol:.0e})");
}

//! Helpers the trainer's test binaries share: where `../shared` is, fresh scratch folders, and
//! a weightless model bundle (the synthetic FLAME model and SMIRK's assets).
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use smirk::io::{fs, load_flame};
use smirk::model::bundle::{Bundle, Provenance, Storage};

/// `$SMIRK_SHARED/p`, else `../shared/p` beside the checkout.
pub fn shared(p: &str) -> PathBuf {
    std::env::var_os("SMIRK_SHARED")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared"))
        .join(p)
}

pub use smirk_test_support as scratch;

/// An empty folder `{prefix}-{name}` in this test process's scratch root.
pub fn tmp(prefix: &str, name: &str) -> PathBuf {
    scratch::dir(&format!("{prefix}-{name}"))
}

/// Write a bundle of the synthetic FLAME model and SMIRK's assets, no weights, to `path`.
pub fn write_model_bundle(path: &Path) {
    let flame =
        load_flame(&fs::read(&shared("reference/flame_synthetic_py2.pkl")).unwrap()).unwrap();
    let assets = fs::assets_from_dir(&shared("assets/smirk"), flame.num_vertices).unwrap();
    let pr = Provenance::default();
    let b = Bundle::new(
        flame,
        assets,
        None,
        Storage::F32,
        (pr.clone(), pr, None),
        Default::default(),
    )
    .unwrap();
    fs::write(path, &b.to_bytes().unwrap()).unwrap();
}

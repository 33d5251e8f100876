//! Helpers the trainer's test binaries share: where `../shared` is, fresh scratch folders, a
//! weightless model bundle (the synthetic FLAME model and SMIRK's assets), and the data tests'
//! loader configs and batch checks.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use smirk::io::{fs, load_flame, read_npz};
use smirk::model::bundle::{Bundle, Provenance, Storage};
use smirk_trainer::augment::AugmentConfig;
use smirk_trainer::data::{Batch, DatasetConfig, LoaderConfig};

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

/// SMIRK's 105 MediaPipe indices (`landmark_indices` of the embedding).
pub fn mp_indices() -> Vec<u32> {
    let bytes = std::fs::read(shared("assets/smirk/mediapipe_landmark_embedding.npz")).unwrap();
    read_npz(&bytes).unwrap()["landmark_indices"]
        .to_u32()
        .unwrap()
}

/// The London set in `../shared/data/london`.
pub fn london() -> DatasetConfig {
    DatasetConfig::npz(shared("data/london"))
}

/// A loader config at `size` with the given augmentation.
pub fn config(size: usize, augment: AugmentConfig) -> LoaderConfig {
    LoaderConfig {
        size,
        augment,
        ..LoaderConfig::new(mp_indices())
    }
}

/// A batch of `n` crops at `size` has every field's length and range.
pub fn check_shapes(b: &Batch, n: usize, size: usize) {
    assert_eq!((b.len, b.size), (n, size));
    assert_eq!(b.images.len(), n * 3 * size * size);
    assert_eq!(b.landmarks_mp.len(), n * 105 * 2);
    assert_eq!(b.landmarks_fan.len(), n * 68 * 2);
    assert_eq!(b.hull_masks.len(), n * size * size);
    assert_eq!(
        (b.fan_valid.len(), b.names.len(), b.datasets.len()),
        (n, n, n)
    );
    assert!(b.images.iter().all(|v| (0.0..=1.0).contains(v)));
    assert!(b.hull_masks.iter().all(|&v| v == 0.0 || v == 1.0));
    assert!(
        b.landmarks_mp
            .iter()
            .all(|v| v.is_finite() && v.abs() < 2.0)
    );
}

/// The crop of the box around `lm` at `scale`, recomputed as the official
/// `datasets/base_dataset.py`'s `crop_face` computes it (not with the core's transform):
/// `(top-left corner, pixels of photo per crop pixel)`.
pub fn reference_crop(lm: &[[f32; 2]], scale: f64, size: usize) -> ([f64; 2], f64) {
    let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
    for p in lm {
        for c in 0..2 {
            lo[c] = lo[c].min(p[c] as f64);
            hi[c] = hi[c].max(p[c] as f64);
        }
    }
    let centre = [(lo[0] + hi[0]) / 2.0, (lo[1] + hi[1]) / 2.0];
    let side = (((hi[0] - lo[0]) + (hi[1] - lo[1])) / 2.0 * scale).trunc();
    let corner = [centre[0] - side / 2.0, centre[1] - side / 2.0];
    (corner, side / (size - 1) as f64)
}

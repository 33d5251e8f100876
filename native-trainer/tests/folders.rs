//! The data pipeline on small synthetic folders written to the temp directory: the per-image
//! layout with FAN landmarks, and bad folders (named in their errors).

use std::path::PathBuf;

use smirk::io::image::RgbImage;
use smirk::io::{ArrayData, NdArray, write_npy, write_npz};
use smirk_trainer::augment::AugmentConfig;
use smirk_trainer::data::{Dataset, DatasetConfig, Loader, LoaderConfig};

mod common;
use common::{check_shapes, config, london, reference_crop};

/// A fresh empty folder in this test process's scratch root.
fn temp_dir(tag: &str) -> PathBuf {
    common::tmp("data", tag)
}

/// A 64 x 64 test photo (a colour gradient) as PNG.
fn png() -> Vec<u8> {
    let (w, h) = (64, 64);
    let data = (0..w * h * 3)
        .map(|i| ((i / 3) % w) as f32 / w as f32 * [1.0, 0.5, 0.25][i % 3])
        .collect();
    RgbImage {
        width: w,
        height: h,
        data,
    }
    .to_png()
    .unwrap()
}

/// `n` points on a ring of radius `r` around (32, 30) with a little structure inside.
fn ring(n: usize, r: f32) -> Vec<[f32; 2]> {
    (0..n)
        .map(|k| {
            let a = k as f32 * 2.399;
            let rr = r * (0.3 + 0.7 * ((k * 7919) % 100) as f32 / 99.0);
            [32.0 + rr * a.cos(), 30.0 + rr * a.sin()]
        })
        .collect()
}

fn f32_array(shape: Vec<usize>, pts: &[[f32; 2]]) -> NdArray {
    NdArray::new(
        shape,
        ArrayData::F32(pts.iter().flatten().copied().collect()),
    )
    .unwrap()
}

/// An npz-layout folder with these names (their images are good PNGs unless listed in `bad`).
fn npz_folder(tag: &str, names: &[&str], bad: &[&str], nan: &[&str]) -> PathBuf {
    let d = temp_dir(tag);
    std::fs::create_dir_all(d.join("images")).unwrap();
    let mut all = Vec::new();
    for n in names {
        let img: Vec<u8> = if bad.contains(n) {
            b"not an image at all".to_vec()
        } else {
            png()
        };
        std::fs::write(d.join("images").join(n), img).unwrap();
        let mut pts = ring(478, 20.0);
        if nan.contains(n) {
            pts[3][1] = f32::NAN;
        }
        all.extend(pts);
    }
    let names = NdArray::new(
        vec![names.len()],
        ArrayData::Str(names.iter().map(|s| s.to_string()).collect()),
    )
    .unwrap();
    let lm = f32_array(vec![names.len(), 478, 2], &all);
    let npz = write_npz(&[("names", &names), ("landmarks", &lm)]).unwrap();
    std::fs::write(d.join("landmarks.npz"), npz).unwrap();
    d
}

#[test]
fn per_image_layout_with_fan() {
    let d = temp_dir("per-image");
    for sub in ["images/sub", "mp/sub", "fan/sub"] {
        std::fs::create_dir_all(d.join(sub)).unwrap();
    }
    for n in ["a.png", "b.png", "sub/c.png", "no_landmarks.png"] {
        std::fs::write(d.join("images").join(n), png()).unwrap();
    }
    std::fs::write(d.join("images/notes.txt"), "not an image").unwrap();
    let mp = ring(478, 20.0);
    let with_z: Vec<f32> = mp.iter().flat_map(|p| [p[0], p[1], 0.5]).collect();
    let mp3 = NdArray::new(vec![478, 3], ArrayData::F32(with_z)).unwrap();
    std::fs::write(d.join("mp/a.npy"), write_npy(&mp3).unwrap()).unwrap();
    std::fs::write(
        d.join("mp/b.npy"),
        write_npy(&f32_array(vec![478, 2], &mp)).unwrap(),
    )
    .unwrap();
    std::fs::write(d.join("mp/sub/c.npy"), write_npy(&mp3).unwrap()).unwrap();
    let fan = ring(68, 18.0);
    // The official `[faces][68][2]` (first face taken) and a plain 68 x 2; b has none.
    let two_faces: Vec<[f32; 2]> = fan.iter().chain(ring(68, 5.0).iter()).copied().collect();
    let fan_a = f32_array(vec![2, 68, 2], &two_faces);
    std::fs::write(d.join("fan/a.npy"), write_npy(&fan_a).unwrap()).unwrap();
    let fan_c = f32_array(vec![68, 2], &fan);
    std::fs::write(d.join("fan/sub/c.npy"), write_npy(&fan_c).unwrap()).unwrap();

    let cfg = DatasetConfig::per_image(d.join("images"), d.join("mp")).with_fan(d.join("fan"));
    let ds = Dataset::open(&cfg).unwrap();
    assert_eq!(
        ds.item_names().collect::<Vec<_>>(),
        ["a.png", "b.png", "sub/c.png"]
    );
    assert!(
        ds.warnings()[0].contains("no_landmarks.png"),
        "{:?}",
        ds.warnings()
    );
    let size = 32;
    let loader = Loader::new(vec![ds.clone()], config(size, AugmentConfig::none())).unwrap();
    let b = loader.validation_batches(&[ds], 8).next().unwrap().unwrap();
    check_shapes(&b, 3, size);
    assert_eq!(b.fan_valid, [true, false, true]);
    assert!(
        b.landmarks_fan[68 * 2..2 * 68 * 2]
            .iter()
            .all(|&v| v == 0.0)
    );
    let (corner, step) = reference_crop(&mp, 1.6, size);
    for k in [0, 2] {
        for (j, p) in fan.iter().enumerate() {
            for c in 0..2 {
                let q = (p[c] as f64 - corner[c]) / step;
                let want = (q / size as f64 * 2.0 - 1.0) as f32;
                let got = b.landmarks_fan[(k * 68 + j) * 2 + c];
                assert!((got - want).abs() < 1e-4);
            }
        }
    }
    // With augmentation the FAN points move with the MediaPipe ones.
    let aug = Loader::new(
        vec![Dataset::open(&cfg).unwrap()],
        config(size, AugmentConfig::default()),
    )
    .unwrap();
    let b = aug.batch(0, 4).unwrap();
    check_shapes(&b, 4, size);
    let _ = std::fs::remove_dir_all(&d);
}

#[test]
fn bad_folders_are_errors_naming_them() {
    let missing = std::env::temp_dir().join("smirk-trainer-no-such-folder");
    let e = Dataset::open(&DatasetConfig::npz(&missing))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("smirk-trainer-no-such-folder") && e.contains("not a folder"),
        "{e}"
    );

    let empty = temp_dir("empty");
    let e = Dataset::open(&DatasetConfig::npz(&empty))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(&*empty.to_string_lossy()) && e.contains("landmarks.npz"),
        "{e}"
    );

    // landmarks.npz but no images.
    let d = npz_folder("no-images", &["x.png"], &[], &[]);
    std::fs::remove_file(d.join("images/x.png")).unwrap();
    let e = Dataset::open(&DatasetConfig::npz(&d))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains(&*d.to_string_lossy()) && e.contains("no usable items"),
        "{e}"
    );
    assert!(e.contains("image missing"), "{e}");

    // A filter that keeps nothing.
    let e = Dataset::open(&london().include(["nobody_"]))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("london") && e.contains("244 listed, 244 filtered out"),
        "{e}"
    );

    // Non-finite landmarks are skipped at open.
    let d = npz_folder("nan", &["a.png", "b.png"], &[], &["b.png"]);
    let ds = Dataset::open(&DatasetConfig::npz(&d)).unwrap();
    assert_eq!(ds.item_names().collect::<Vec<_>>(), ["a.png"]);
    assert!(
        ds.warnings()[0].contains("non-finite"),
        "{:?}",
        ds.warnings()
    );

    // An unreadable image is skipped (counted) and its slot draws again.
    let d = npz_folder(
        "corrupt",
        &["good1.png", "bad.png", "good2.png"],
        &["bad.png"],
        &[],
    );
    let loader = Loader::new(
        vec![Dataset::open(&DatasetConfig::npz(&d)).unwrap()],
        config(32, AugmentConfig::default()),
    )
    .unwrap();
    for it in 0..4 {
        let b = loader.batch(it, 6).unwrap();
        assert!(b.names.iter().all(|n| n != "bad.png"));
    }
    assert!(loader.skipped() > 0);
    let w = loader.drain_warnings();
    assert!(w[0].contains("bad.png"), "{w:?}");
    assert!(loader.drain_warnings().is_empty());

    // Nothing readable: the batch fails after a bounded number of draws.
    let d = npz_folder("all-bad", &["x.png", "y.png"], &["x.png", "y.png"], &[]);
    let loader = Loader::new(
        vec![Dataset::open(&DatasetConfig::npz(&d)).unwrap()],
        config(32, AugmentConfig::default()),
    )
    .unwrap();
    let e = loader.batch(0, 2).unwrap_err().to_string();
    assert!(
        e.contains("no usable item in 16 draws") && e.contains(".png"),
        "{e}"
    );

    // The per-image layout: a MediaPipe folder that is not there.
    let e = Dataset::open(&DatasetConfig::per_image(&d, d.join("nope")))
        .unwrap_err()
        .to_string();
    assert!(e.contains("nope"), "{e}");
    // Indices beyond the landmarks.
    let e = Loader::new(
        vec![Dataset::open(&london()).unwrap()],
        LoaderConfig::new(vec![0, 478]),
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("478"), "{e}");
}

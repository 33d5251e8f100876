//! The data pipeline on `../shared/data` (or `$SMIRK_SHARED/data`): shapes and ranges,
//! determinism, the crop against an independent recomputation, the mask following the landmarks
//! through the affine augmentation, percentage mixing and expression balance. Synthetic folders
//! are in `folders.rs`.

use std::collections::BTreeMap;
use std::path::Path;

use rand_chacha::ChaCha8Rng;
use rand_core::SeedableRng;
use smirk::image::crop::CropTransform;
use smirk::image::mask::hull_mask;
use smirk::io::image::RgbImage;
use smirk::io::read_npz;
use smirk_trainer::augment::{AugmentConfig, ShiftScaleRotate, warp_mask};
use smirk_trainer::data::{Batch, Dataset, DatasetConfig, Loader, LoaderConfig};

mod common;
use common::{check_shapes, config, london, mp_indices, reference_crop, shared};

/// `names` → 478 landmarks of a `landmarks.npz`, read directly.
fn table(dir: &Path) -> BTreeMap<String, Vec<[f32; 2]>> {
    let a = read_npz(&std::fs::read(dir.join("landmarks.npz")).unwrap()).unwrap();
    let names = a["names"].to_strings().unwrap();
    let lm = a["landmarks"].to_f32().unwrap();
    let p = a["landmarks"].shape[1];
    names
        .into_iter()
        .enumerate()
        .map(|(i, n)| {
            let pts = (0..p)
                .map(|k| [lm[(i * p + k) * 2], lm[(i * p + k) * 2 + 1]])
                .collect();
            (n, pts)
        })
        .collect()
}

#[test]
fn utkface_and_london_batches() {
    let utk = Dataset::open(&DatasetConfig::npz(shared("data/utkface"))).unwrap();
    let lon = Dataset::open(&london().include(["neutral_front_", "canada_*"])).unwrap();
    assert_eq!(utk.len(), 5000);
    assert_eq!(lon.len(), 142);
    assert!(
        lon.item_names()
            .all(|n| n.starts_with("neutral_front_") || n.starts_with("canada_"))
    );
    let loader = Loader::new(vec![utk, lon], config(128, AugmentConfig::default())).unwrap();
    let b = loader.batch(0, 12).unwrap();
    check_shapes(&b, 12, 128);
    assert!(b.fan_valid.iter().all(|v| !v));
    assert!(b.landmarks_fan.iter().all(|&v| v == 0.0));
    for k in 0..b.len {
        let mask = &b.hull_masks[k * 128 * 128..(k + 1) * 128 * 128];
        let hole = mask.iter().filter(|&&v| v == 0.0).count();
        assert!(hole > 128 * 128 / 10 && hole < 128 * 128 * 9 / 10, "{hole}");
        // The landmarks moved with the mask: nearly all lie in (or at the edge of) the hole.
        let lm = &b.landmarks_mp[k * 210..(k + 1) * 210];
        let inside = lm
            .chunks(2)
            .filter(|p| {
                let px = |u: f32| (((u + 1.0) / 2.0 * 128.0).round() as i64).clamp(0, 127);
                let (x, y) = (px(p[0]), px(p[1]));
                (-1..=1).any(|dy| {
                    (-1..=1).any(|dx| {
                        let (xx, yy) = ((x + dx).clamp(0, 127), (y + dy).clamp(0, 127));
                        mask[(yy * 128 + xx) as usize] == 0.0
                    })
                })
            })
            .count();
        assert!(inside >= 100, "{}: {inside} of 105 in the hole", b.names[k]);
        let ds = &loader.datasets()[b.datasets[k]];
        assert!(ds.item_names().any(|n| n == b.names[k]));
    }
    assert_eq!(loader.skipped(), 0);
}

#[test]
fn profiling_turns_training_faces_with_their_landmarks() {
    let bundle = std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../assets/smirk-open.bundle"
    ))
    .unwrap();
    let faces = smirk::model::bundle::Bundle::from_vec(bundle)
        .unwrap()
        .flame
        .faces;
    let data = london()
        .include(["neutral_front_"])
        .with_depth(shared("data/london/landmarks3d.npz"));
    let make = |profile: f64, faces: Vec<[u32; 3]>| {
        Loader::new(
            vec![Dataset::open(&data).unwrap()],
            LoaderConfig {
                profile,
                profile_faces: faces,
                seed: 3,
                ..config(64, AugmentConfig::none())
            },
        )
    };
    let (turned, plain) = (
        make(1.0, faces.clone()).unwrap(),
        make(0.0, vec![]).unwrap(),
    );
    let (a, b) = (turned.batch(0, 4).unwrap(), plain.batch(0, 4).unwrap());
    check_shapes(&a, 4, 64);
    assert_eq!(a.names, b.names, "profiling draws after the items");
    assert_ne!(a.images, b.images);
    assert_ne!(a.landmarks_mp, b.landmarks_mp);
    assert_eq!(a, turned.batch(0, 4).unwrap(), "seeded");
    // The head-pose teacher's targets come from the same file and turn with the face.
    assert!(a.pose_valid.iter().chain(&b.pose_valid).all(|&v| v));
    assert_ne!(a.pose_forward, b.pose_forward);
    // The crop follows the turned landmarks: they stay inside it (normalised coordinates).
    assert!(a.landmarks_mp.iter().all(|&v| (-1.0..1.0).contains(&v)));
    // Bad settings are errors.
    assert!(make(1.0, vec![]).is_err());
    assert!(make(1.5, faces).is_err());
}

#[test]
fn batches_are_a_pure_function_of_seed_and_iteration() {
    let make = |threads| {
        let lon = Dataset::open(&london()).unwrap();
        Loader::new(
            vec![lon],
            LoaderConfig {
                threads,
                seed: 7,
                ..config(64, AugmentConfig::default())
            },
        )
        .unwrap()
    };
    let (a, b) = (make(2), make(1));
    let x = a.batch(5, 6).unwrap();
    assert_eq!(x, a.batch(5, 6).unwrap(), "same loader, same iteration");
    assert_eq!(
        x,
        b.batch(5, 6).unwrap(),
        "fresh loader, other thread count"
    );
    let y = a.batch(6, 6).unwrap();
    assert_ne!(x.images, y.images);
    assert_ne!(x.names, y.names);
    let other_seed = Loader::new(
        vec![Dataset::open(&london()).unwrap()],
        LoaderConfig {
            seed: 8,
            ..config(64, AugmentConfig::default())
        },
    )
    .unwrap();
    assert_ne!(x.images, other_seed.batch(5, 6).unwrap().images);
}

#[test]
fn unaugmented_crops_match_a_recomputation() {
    let size = 96;
    let dir = shared("data/london");
    let lm = table(&dir);
    let smiling = || london().include(["smiling_front_"]);
    let val = vec![Dataset::open(&smiling()).unwrap()];
    let train = Loader::new(
        vec![Dataset::open(&smiling()).unwrap()],
        LoaderConfig {
            scale_min: 1.6,
            scale_max: 1.6,
            ..config(size, AugmentConfig::none())
        },
    )
    .unwrap();
    let first_val = train.validation_batches(&val, 3).next().unwrap().unwrap();
    let first_train = train.batch(3, 3).unwrap();
    let idx = mp_indices();
    for b in [&first_val, &first_train] {
        check_shapes(b, 3, size);
        for k in 0..3 {
            let pts = &lm[&b.names[k]];
            let (corner, step) = reference_crop(pts, 1.6, size);
            let to_crop = |p: [f32; 2]| {
                [
                    (p[0] as f64 - corner[0]) / step,
                    (p[1] as f64 - corner[1]) / step,
                ]
            };
            // The box centre lands on the crop centre.
            let c = to_crop([
                (pts.iter().map(|p| p[0]).fold(f32::MAX, f32::min)
                    + pts.iter().map(|p| p[0]).fold(f32::MIN, f32::max))
                    / 2.0,
                (pts.iter().map(|p| p[1]).fold(f32::MAX, f32::min)
                    + pts.iter().map(|p| p[1]).fold(f32::MIN, f32::max))
                    / 2.0,
            ]);
            let mid = (size - 1) as f64 / 2.0;
            assert!(
                (c[0] - mid).abs() < 1e-3 && (c[1] - mid).abs() < 1e-3,
                "{c:?}"
            );
            // Normalised landmarks: pixel / size · 2 − 1.
            for (j, &i) in idx.iter().enumerate() {
                let q = to_crop(pts[i as usize]);
                for (d, qd) in q.iter().enumerate() {
                    let want = (qd / size as f64 * 2.0 - 1.0) as f32;
                    let got = b.landmarks_mp[(k * 105 + j) * 2 + d];
                    assert!((got - want).abs() < 1e-4, "{} point {j}", b.names[k]);
                }
            }
            // Pixels: the bilinear sample of the photo at the recomputed position, truncated
            // to 8 bits.
            let photo =
                RgbImage::decode(&std::fs::read(dir.join("images").join(&b.names[k])).unwrap())
                    .unwrap();
            let u8s = photo.to_u8();
            let at = |x: i64, y: i64, ch: usize| -> f64 {
                if x < 0 || y < 0 || x >= photo.width as i64 || y >= photo.height as i64 {
                    0.0
                } else {
                    u8s[(y as usize * photo.width + x as usize) * 3 + ch] as f64
                }
            };
            let mut exact = 0;
            let probes = [(0, 0), (size / 2, size / 3), (size - 1, size / 2), (10, 70)];
            for &(col, row) in &probes {
                let (x, y) = (corner[0] + col as f64 * step, corner[1] + row as f64 * step);
                let (x0, y0) = (x.floor(), y.floor());
                let (fx, fy) = (x - x0, y - y0);
                for ch in 0..3 {
                    let (xi, yi) = (x0 as i64, y0 as i64);
                    let v = (1.0 - fy) * ((1.0 - fx) * at(xi, yi, ch) + fx * at(xi + 1, yi, ch))
                        + fy * ((1.0 - fx) * at(xi, yi + 1, ch) + fx * at(xi + 1, yi + 1, ch));
                    let want = v.trunc() / 255.0;
                    let got = b.images[((k * 3 + ch) * size + row) * size + col] as f64;
                    assert!((got - want).abs() <= 1.0 / 255.0 + 1e-6);
                    exact += ((got - want).abs() < 1e-6) as usize;
                }
            }
            assert!(exact >= 3 * probes.len() - 1, "{exact}");
        }
    }
    // Validation covers every item once, in order, the last batch short.
    let all: Vec<Batch> = train
        .validation_batches(&val, 40)
        .collect::<Result<_, _>>()
        .unwrap();
    assert_eq!(all.iter().map(|b| b.len).collect::<Vec<_>>(), [40, 40, 22]);
    let names: Vec<&str> = all
        .iter()
        .flat_map(|b| b.names.iter().map(String::as_str))
        .collect();
    assert_eq!(names, val[0].item_names().collect::<Vec<_>>());
}

#[test]
fn the_mask_follows_the_landmarks_through_the_affine_warp() {
    let size = 128;
    let lm = table(&shared("data/london"));
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let strong = AugmentConfig {
        rotate_limit: 30.0,
        scale_limit: 0.2,
        shift_limit: 0.1,
        ..AugmentConfig::default()
    };
    for (name, pts) in lm.iter().step_by(20) {
        let t = CropTransform::from_landmarks(pts, 1.4, size).unwrap();
        let cropped = t.points_to_crop(pts);
        let mask = hull_mask(&cropped, size).unwrap();
        let ssr = ShiftScaleRotate::sample(&mut rng, &strong);
        let moved_mask = warp_mask(&mask, size, &ssr.transform(size)).unwrap();
        let moved_pts = ssr.transform(size).points_to_crop(&cropped);
        let hull = hull_mask(&moved_pts, size).unwrap();
        let agree = hull.iter().zip(&moved_mask).filter(|(a, b)| a == b).count();
        let frac = agree as f64 / (size * size) as f64;
        assert!(frac >= 0.98, "{name} {ssr:?}: {frac}");
    }
}

#[test]
fn datasets_mix_by_percentage() {
    let utk = Dataset::open(&DatasetConfig::npz(shared("data/utkface")).percentage(70.0)).unwrap();
    let lon = Dataset::open(&london().percentage(30.0)).unwrap();
    let loader = Loader::new(vec![utk, lon], config(64, AugmentConfig::none())).unwrap();
    let mut counts = [0usize; 2];
    let mut london_items = std::collections::BTreeSet::new();
    for it in 0..300 {
        for (d, i) in loader.plan(it, 32) {
            counts[d] += 1;
            if d == 1 {
                london_items.insert(i);
            }
        }
    }
    let frac = counts[0] as f64 / 9600.0;
    assert!((frac - 0.7).abs() < 0.02, "{frac}");
    // Items are uniform: ~2900 draws from 244 items leave none out.
    assert_eq!(london_items.len(), 244);
    let b = loader.batch(4, 16).unwrap();
    let plan: Vec<usize> = loader.plan(4, 16).into_iter().map(|p| p.0).collect();
    assert_eq!(b.datasets, plan);
    // A zero share is never drawn; all-zero shares are an error.
    let only = Loader::new(
        vec![
            Dataset::open(&london().percentage(0.0)).unwrap(),
            Dataset::open(&london().include(["canada_"])).unwrap(),
        ],
        config(64, AugmentConfig::none()),
    )
    .unwrap();
    assert!((0..20).all(|it| only.plan(it, 8).iter().all(|p| p.0 == 1)));
    let e = Loader::new(
        vec![Dataset::open(&london().percentage(0.0)).unwrap()],
        config(64, AugmentConfig::none()),
    )
    .unwrap_err();
    assert!(e.to_string().contains("sum to 0"), "{e}");
}

#[test]
fn expression_balance_draws_rare_expressions_more_often() {
    let dir = shared("data/utkface");
    let lm = table(&dir);
    let ds = Dataset::open(&DatasetConfig::npz(&dir)).unwrap();
    // Eye closure and mouth opening recomputed here from the raw points (1 − lid gap / eye
    // width, mean of both eyes; inner-lip gap / outer-eye-corner distance).
    let d = |p: &[[f32; 2]], a: usize, b: usize| {
        ((p[a][0] - p[b][0]).powi(2) + (p[a][1] - p[b][1]).powi(2)).sqrt()
    };
    let measure: Vec<[f32; 2]> = ds
        .item_names()
        .map(|n| {
            let p = &lm[n];
            let eyes =
                (2.0 - d(p, 159, 145) / d(p, 33, 133) - d(p, 386, 374) / d(p, 362, 263)) / 2.0;
            [eyes, d(p, 13, 14) / d(p, 33, 263)]
        })
        .collect();
    for (a, b) in ds.expression_measures().iter().zip(&measure) {
        let a = a.unwrap();
        assert!((a[0] - b[0]).abs() < 1e-5 && (a[1] - b[1]).abs() < 1e-5);
    }
    // Closed eyes: the top fifth of the closure range, a few percent of the photos.
    let (lo, hi) = measure
        .iter()
        .fold((f32::MAX, f32::MIN), |(l, h), m| (l.min(m[0]), h.max(m[0])));
    let closed: Vec<bool> = measure
        .iter()
        .map(|m| m[0] > hi - 0.2 * (hi - lo))
        .collect();
    let uniform_share = closed.iter().filter(|&&c| c).count() as f64 / closed.len() as f64;
    assert!(
        uniform_share > 0.0 && uniform_share < 0.05,
        "{uniform_share}"
    );
    let share = |balance: f64| {
        let cfg = LoaderConfig {
            expression_balance: balance,
            ..config(64, AugmentConfig::none())
        };
        let loader = Loader::new(vec![ds.clone()], cfg).unwrap();
        let probs = &loader.draw_probabilities()[0];
        assert!((probs.iter().sum::<f64>() - 1.0).abs() < 1e-9);
        let expected: f64 = probs
            .iter()
            .zip(&closed)
            .filter(|p| *p.1)
            .map(|p| p.0)
            .sum();
        let draws: Vec<usize> = (0..200)
            .flat_map(|it| loader.plan(it, 50))
            .map(|p| p.1)
            .collect();
        let drawn = draws.iter().filter(|&&i| closed[i]).count() as f64 / draws.len() as f64;
        // Draws follow the probabilities (10,000 draws: ±3 standard errors).
        let se = (expected * (1.0 - expected) / draws.len() as f64).sqrt();
        assert!(
            (drawn - expected).abs() < 3.0 * se + 1e-3,
            "{balance}: {drawn} vs {expected}"
        );
        expected
    };
    assert!((share(0.0) - uniform_share).abs() < 1e-9);
    let half = share(0.5);
    let full = share(1.0);
    assert!(
        half > 3.0 * uniform_share && full > half,
        "{uniform_share} {half} {full}"
    );
    let e = Loader::new(
        vec![ds],
        LoaderConfig {
            expression_balance: 1.5,
            ..config(64, AugmentConfig::none())
        },
    )
    .unwrap_err();
    assert!(e.to_string().contains("expression balance 1.5"), "{e}");
}

/// Batch-loading speed (run with `--ignored --nocapture`).
#[test]
#[ignore]
fn bench_batches() {
    for size in [224, 128] {
        let loader = Loader::new(
            vec![
                Dataset::open(&DatasetConfig::npz(shared("data/utkface"))).unwrap(),
                Dataset::open(&london().include(["neutral_front_", "canada_"])).unwrap(),
            ],
            config(size, AugmentConfig::default()),
        )
        .unwrap();
        loader.batch(0, 32).unwrap();
        let t = std::time::Instant::now();
        let n = 10;
        for it in 1..=n {
            loader.batch(it, 32).unwrap();
        }
        println!(
            "size {size}: {:.1} ms per batch of 32",
            t.elapsed().as_secs_f64() * 1e3 / n as f64
        );
    }
}

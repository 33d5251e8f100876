use super::*;
use rand_core::SeedableRng;

#[test]
fn hull_of_a_square() {
    let pts = [[2.0, 2.0], [6.9, 2.0], [6.0, 6.0], [2.0, 6.0], [4.0, 4.0]];
    let m = hull_mask(&pts, 10).unwrap();
    for y in 0..10 {
        for x in 0..10 {
            let inside = (2..=6).contains(&x) && (2..=6).contains(&y);
            assert_eq!(m[y * 10 + x], if inside { 0.0 } else { 1.0 }, "({x}, {y})");
        }
    }
    assert_eq!(
        convex_hull(&[[0, 0], [2, 0], [1, 0], [2, 2], [0, 2], [1, 1]]).len(),
        4
    );
    assert!(hull_mask(&[[f32::NAN, 0.0]], 10).is_err());
}

#[test]
fn hull_of_a_triangle_contains_its_interior() {
    let m = hull_mask(&[[1.0, 1.0], [18.0, 3.0], [5.0, 17.0]], 20).unwrap();
    assert_eq!(m[5 * 20 + 6], 0.0);
    assert_eq!(m[19 * 20 + 19], 1.0);
    assert_eq!(m[20 + 1], 0.0);
}

#[test]
fn dilation_grows_a_single_hole_pixel() {
    let mut m = vec![1.0f32; 25 * 25];
    m[12 * 25 + 12] = 0.0;
    let d = dilate_hole(&m, 25, 3).unwrap();
    for y in 0..25usize {
        for x in 0..25usize {
            let inside = y.abs_diff(12) <= 3 && x.abs_diff(12) <= 3;
            assert_eq!(d[y * 25 + x], if inside { 0.0 } else { 1.0 });
        }
    }
    // At a corner the window is clipped.
    let mut m = vec![1.0f32; 25 * 25];
    m[0] = 0.0;
    let d = dilate_hole(&m, 25, 3).unwrap();
    assert_eq!(d.iter().filter(|&&v| v == 0.0).count(), 16);
}

/// The max-pool by its definition: every window read.
fn max_pool_by_windows(img: &[f32], size: usize, r: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; img.len()];
    for y in 0..size {
        for x in 0..size {
            let mut m = f32::NEG_INFINITY;
            for yy in y.saturating_sub(r)..(y + r + 1).min(size) {
                for xx in x.saturating_sub(r)..(x + r + 1).min(size) {
                    m = m.max(img[yy * size + xx]);
                }
            }
            out[y * size + x] = m;
        }
    }
    out
}

#[test]
fn max_pool_matches_its_definition() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    for (size, r) in [
        (1, 0),
        (1, 3),
        (7, 0),
        (7, 1),
        (9, 4),
        (10, 10),
        (23, 5),
        (40, 10),
    ] {
        let mut img: Vec<f32> = (0..size * size).map(|_| normal(&mut rng)).collect();
        if size > 5 {
            img[5] = f32::NAN;
        }
        assert_eq!(
            max_pool(&img, size, r),
            max_pool_by_windows(&img, size, r),
            "{size} px, radius {r}"
        );
    }
}

/// [`perturb_extra_points`] as first written: every value noised, the centres max-pooled.
fn perturb_everything(
    extra: &[f32],
    size: usize,
    noise: MaskingNoise,
    rng: &mut ChaCha8Rng,
) -> Vec<f32> {
    let n = size * size;
    let mut extra = extra.to_vec();
    if noise.extra_noise_std > 0.0 {
        for e in extra.iter_mut() {
            *e *= normal(rng) * noise.extra_noise_std + 1.0;
        }
    }
    if noise.random_mask > 0.0 {
        let centres: Vec<f32> = (0..n)
            .map(|_| f32::from(uniform_f32(rng) < noise.random_mask))
            .collect();
        let removed = max_pool_by_windows(&centres, size, 5);
        for plane in extra.chunks_exact_mut(n) {
            for (e, r) in plane.iter_mut().zip(&removed) {
                *e *= 1.0 - r;
            }
        }
    }
    extra
}

#[test]
fn perturbing_the_sampled_points_only_gives_the_same_values_and_stream() {
    let size = 48;
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    // A few sampled points, the rest 0, as transfer_pixels leaves them; none; all.
    let sparse: Vec<f32> = (0..3 * size * size)
        .map(|_| {
            if uniform_f32(&mut rng) < 0.05 {
                uniform_f32(&mut rng)
            } else {
                0.0
            }
        })
        .collect();
    let (none, all) = (vec![0.0; 3 * size * size], vec![0.5; 3 * size * size]);
    for (extra, noise) in [&sparse, &none, &all].into_iter().flat_map(|e| {
        [
            MaskingNoise::TRAINING,
            MaskingNoise::CYCLE,
            MaskingNoise {
                extra_noise_std: 0.05,
                random_mask: 0.0,
            },
            MaskingNoise {
                extra_noise_std: 0.0,
                random_mask: 0.02,
            },
        ]
        .map(|n| (e, n))
    }) {
        for seed in 0..4 {
            let (mut a, mut b) = (
                ChaCha8Rng::seed_from_u64(seed),
                ChaCha8Rng::seed_from_u64(seed),
            );
            let got = perturb_extra_points(extra, size, noise, &mut a).unwrap();
            let want = perturb_everything(extra, size, noise, &mut b);
            assert_eq!(got, want, "{noise:?}, seed {seed}");
            assert!(
                got.iter()
                    .zip(&want)
                    .all(|(g, w)| g.to_bits() == w.to_bits())
            );
            assert_eq!(a.next_u64(), b.next_u64(), "the stream after it");
        }
    }
}

#[test]
fn region_overlaps_take_the_later_weight() {
    let mut masks: BTreeMap<String, Vec<u32>> = REGION_WEIGHTS
        .iter()
        .map(|(n, _)| (n.to_string(), vec![]))
        .collect();
    masks.insert("lips".into(), vec![0, 1]);
    masks.insert("cleaner_lips".into(), vec![1]);
    masks.insert("neck".into(), vec![2]);
    masks.insert("nose".into(), vec![2]);
    assert_eq!(region_weights(&masks, 4).unwrap(), vec![0.5, 1.0, 0.5, 0.0]);
    masks.remove("forehead");
    assert!(matches!(
        region_weights(&masks, 4),
        Err(SmirkError::Missing { .. })
    ));
}

#[test]
fn sampling_follows_the_weights() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let s = sample_mesh_points(&[0.0, 3.0, 0.0, 1.0], 4000, &mut rng).unwrap();
    assert!(s.faces.iter().all(|&f| f == 1 || f == 3));
    let ones = s.faces.iter().filter(|&&f| f == 1).count() as f32 / 4000.0;
    assert!((ones - 0.75).abs() < 0.03, "{ones}");
    for b in &s.bary {
        assert!(b.iter().all(|&x| (0.0..=1.0).contains(&x)));
        assert!((b.iter().sum::<f32>() - 1.0).abs() < 1e-6);
    }
    let again = sample_mesh_points(
        &[0.0, 3.0, 0.0, 1.0],
        4000,
        &mut ChaCha8Rng::seed_from_u64(7),
    )
    .unwrap();
    assert_eq!(s, again);
    assert!(sample_mesh_points(&[0.0, 0.0], 5, &mut rng).is_err());
    assert!(sample_mesh_points(&[f32::NAN], 5, &mut rng).is_err());
    assert_eq!(num_sample_points(MASK_RATIO, 224), 501);
}

#[test]
fn noise_and_patches() {
    let size = 16;
    let image = vec![0.5f32; 3 * size * size];
    let mask = vec![0.0f32; size * size];
    let extra = vec![1.0f32; 3 * size * size];
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let plain = masked_image(&image, &mask, &extra, size, MaskingNoise::NONE, &mut rng).unwrap();
    assert!(plain.iter().all(|&v| v == 1.0));
    let noisy = masked_image(
        &image,
        &mask,
        &extra,
        size,
        MaskingNoise {
            extra_noise_std: 0.05,
            random_mask: 0.0,
        },
        &mut rng,
    )
    .unwrap();
    let mean = noisy.iter().sum::<f32>() / noisy.len() as f32;
    assert!((mean - 1.0).abs() < 0.01 && noisy.iter().any(|&v| v != 1.0));
    let holes = masked_image(
        &image,
        &mask,
        &extra,
        size,
        MaskingNoise {
            extra_noise_std: 0.0,
            random_mask: 0.02,
        },
        &mut rng,
    )
    .unwrap();
    // Removed extra points fall back to image · mask = 0, in whole 11 x 11 patches.
    assert!(holes.contains(&0.0));
}

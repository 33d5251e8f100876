use super::*;
use crate::camera::CROP_SIZE;
use crate::io::image::{Pixels, RgbImage};

#[test]
fn box_corners_map_to_crop_corners() {
    let lm = [[100.0f32, 50.0], [300.0, 250.0], [200.0, 120.0]];
    let t = CropTransform::from_landmarks(&lm, 1.0, CROP_SIZE).unwrap();
    // Box 100..300 x 50..250: side 200, centre (200, 150).
    let c = t.to_crop([100.0, 50.0]);
    assert!(c[0].abs() < 1e-9 && c[1].abs() < 1e-9);
    let c = t.to_crop([300.0, 250.0]);
    assert!((c[0] - 223.0).abs() < 1e-9 && (c[1] - 223.0).abs() < 1e-9);
    // Scale truncates the side like the official int(old_size · scale).
    let t = CropTransform::from_landmarks(&lm, 1.4, CROP_SIZE).unwrap();
    assert!((t.matrix[0][0] - 223.0 / 280.0).abs() < 1e-12);
    assert!(t.matrix[0][1].abs() < 1e-12);
}

#[test]
fn round_trip() {
    let t = CropTransform::estimate_similarity(
        &[[10.0, 20.0], [40.0, 25.0], [12.0, 70.0]],
        &[[0.0, 0.0], [30.0, 0.0], [0.0, 50.0]],
    )
    .unwrap();
    for p in [[0.0, 0.0], [123.5, -7.25], [1e3, 4e2]] {
        let q = t.to_image(t.to_crop(p));
        assert!((q[0] - p[0]).abs() < 1e-9 && (q[1] - p[1]).abs() < 1e-9);
    }
    // A pure rotation + scale + shift is recovered exactly.
    let (a, b) = (0.8f64, 0.6f64);
    let src = [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0], [3.0, 2.0]];
    let dst: Vec<[f64; 2]> = src
        .iter()
        .map(|p| {
            [
                2.0 * (a * p[0] - b * p[1]) + 5.0,
                2.0 * (b * p[0] + a * p[1]) - 1.0,
            ]
        })
        .collect();
    let t = CropTransform::estimate_similarity(&src, &dst).unwrap();
    assert!((t.matrix[0][0] - 1.6).abs() < 1e-12 && (t.matrix[1][0] - 1.2).abs() < 1e-12);
    assert!((t.matrix[0][2] - 5.0).abs() < 1e-12 && (t.matrix[1][2] + 1.0).abs() < 1e-12);
}

#[test]
fn crop_of_a_known_pattern() {
    // Photo 64 x 48 whose pixel (x, y) holds (x, y, 7); a crop of the box 8..40 x 4..36.
    let (w, h) = (64usize, 48usize);
    let mut img = vec![0.0f32; w * h * 3];
    for y in 0..h {
        for x in 0..w {
            img[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&[x as f32, y as f32, 7.0]);
        }
    }
    let lm = [[8.0f32, 4.0], [40.0, 36.0]];
    let t = CropTransform::from_landmarks(&lm, 1.0, 33).unwrap();
    let crop = warp_to_crop(&img, w, h, 3, &t, 33).unwrap();
    let n = 33 * 33;
    for r in 0..33 {
        for c in 0..33 {
            assert!((crop[r * 33 + c] - (8 + c) as f32).abs() < 1e-4);
            assert!((crop[n + r * 33 + c] - (4 + r) as f32).abs() < 1e-4);
            assert_eq!(crop[2 * n + r * 33 + c], 7.0);
        }
    }
    // Outside the photo the crop is zero; half a pixel out, half the value.
    let t =
        CropTransform::estimate_similarity(&[[-0.5, 0.0], [0.5, 0.0]], &[[0.0, 0.0], [1.0, 0.0]])
            .unwrap();
    let crop = warp_to_crop(&img, w, h, 3, &t, 4).unwrap();
    assert!((crop[2 * 16] - 3.5).abs() < 1e-6);
    let t =
        CropTransform::estimate_similarity(&[[-10.0, 0.0], [-9.0, 0.0]], &[[0.0, 0.0], [1.0, 0.0]])
            .unwrap();
    assert!(
        warp_to_crop(&img, w, h, 3, &t, 4)
            .unwrap()
            .iter()
            .all(|&v| v == 0.0)
    );
}

/// skimage's bilinear warp as first written here: libm's floor and ceil, every tap's bounds
/// checked per channel, the photo widened to f32 first.
fn warp_by_definition(
    image: &[f32],
    w: usize,
    h: usize,
    ch: usize,
    t: &CropTransform,
    size: usize,
) -> Vec<f32> {
    let inv = t.inverse().matrix;
    let n = size * size;
    let mut out = vec![0.0f32; ch * n];
    for r in 0..size {
        for c in 0..size {
            let [x, y] = apply(&inv, [c as f64, r as f64]);
            let (minr, minc, maxr, maxc) = (y.floor(), x.floor(), y.ceil(), x.ceil());
            let (dr, dc) = (y - minr, x - minc);
            let get = |rr: f64, cc: f64, k: usize| {
                if rr < 0.0 || cc < 0.0 || rr >= h as f64 || cc >= w as f64 {
                    0.0
                } else {
                    image[(rr as usize * w + cc as usize) * ch + k] as f64
                }
            };
            for k in 0..ch {
                let top = (1.0 - dc) * get(minr, minc, k) + dc * get(minr, maxc, k);
                let bottom = (1.0 - dc) * get(maxr, minc, k) + dc * get(maxr, maxc, k);
                out[k * n + r * size + c] = ((1.0 - dr) * top + dr * bottom) as f32;
            }
        }
    }
    out
}

#[test]
fn warps_match_their_definition_bit_for_bit() {
    let (w, h) = (37usize, 29usize);
    let bytes: Vec<u8> = (0..w * h * 3).map(|i| (i * 7919 % 256) as u8).collect();
    let floats: Vec<f32> = bytes.iter().map(|&b| b as f32 - 100.0).collect();
    // Boxes inside, across the border, outside; on whole-pixel and fractional grids
    // (unrotated, as every crop of landmarks); and turned ones.
    let boxes = [
        [[3.0f32, 2.0], [30.0, 25.0]],
        [[-6.5, -4.25], [20.0, 14.0]],
        [[10.0, 8.0], [50.0, 40.0]],
        [[0.0, 0.0], [36.0, 28.0]],
        [[-40.0, -30.0], [-10.0, -5.0]],
        [[5.3, 7.9], [11.1, 14.2]],
    ]
    .iter()
    .enumerate()
    .map(|(i, lm)| CropTransform::from_landmarks(lm, 1.0 + 0.1 * i as f64, 24).unwrap());
    let turned = [
        ([[4.0, 3.0], [30.0, 20.0]], [[0.0, 0.0], [23.0, 0.0]]),
        ([[30.0, 2.0], [2.0, 27.0]], [[0.0, 0.0], [23.0, 0.0]]),
        ([[-5.0, 10.0], [12.0, -3.0]], [[0.0, 0.0], [23.0, 0.0]]),
    ]
    .map(|(src, dst)| CropTransform::estimate_similarity(&src, &dst).unwrap());
    for (i, t) in boxes.chain(turned).enumerate() {
        let as_f32: Vec<f32> = bytes.iter().map(|&b| b as f32).collect();
        let want: Vec<f32> = warp_by_definition(&as_f32, w, h, 3, &t, 24)
            .iter()
            .map(|v| v.trunc().clamp(0.0, 255.0) / 255.0)
            .collect();
        let got = crop_rgb8(&bytes, w, h, &t, 24).unwrap();
        assert!(
            got.iter()
                .zip(&want)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "box {i}"
        );
        let want = warp_by_definition(&floats, w, h, 3, &t, 24);
        let got = warp_to_crop(&floats, w, h, 3, &t, 24).unwrap();
        assert!(
            got.iter()
                .zip(&want)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "box {i}"
        );
    }
    for x in [
        -2.5,
        -1.0,
        -0.5,
        -0.0,
        0.0,
        0.25,
        1.0,
        7.75,
        1e16,
        -1e16,
        f64::INFINITY,
    ] {
        let (f, c) = floor_ceil(x);
        assert_eq!((f.to_bits(), c), (x.floor().to_bits(), x.ceil()), "{x}");
    }
    let (f, c) = floor_ceil(f64::NAN);
    assert!(f.is_nan() && c.is_nan());
}

#[test]
fn rgb8_crop_truncates() {
    let img = [10u8, 20, 30, 11, 21, 31];
    let t =
        CropTransform::estimate_similarity(&[[0.0, 0.0], [1.0, 0.0]], &[[0.0, 0.0], [2.0, 0.0]])
            .unwrap();
    let crop = crop_rgb8(&img, 2, 1, &t, 2).unwrap();
    // Crop column 1 samples x = 0.5: 10.5 → 10.
    assert_eq!(crop[1], 10.0 / 255.0);
}

#[test]
fn paste_puts_the_crop_back() {
    let (w, h) = (40usize, 30usize);
    let photo = vec![0.25f32; w * h * 3];
    let lm = [[10.0f32, 5.0], [30.0, 25.0]];
    let size = 21;
    let t = CropTransform::from_landmarks(&lm, 1.0, size).unwrap();
    let rgb = vec![1.0f32; 3 * size * size];
    let mut alpha = vec![0.0f32; size * size];
    for r in 5..15 {
        for c in 5..15 {
            alpha[r * size + c] = 1.0;
        }
    }
    let out = paste_to_image(&photo, w, h, &rgb, &alpha, size, &t).unwrap();
    // Crop (c, r) = photo (10 + c, 5 + r): inside the alpha square is 1, far outside 0.25.
    assert_eq!(out[3 * (12 * w + 20)], 1.0);
    assert_eq!(out[3 * (2 * w + 2)], 0.25);
    assert_eq!(out[3 * (5 * w + 10)], 0.25);
}

#[test]
fn paste_tests_only_the_footprint_and_changes_nothing_else() {
    // Every photo pixel tested, as first written.
    fn paste_everywhere(
        photo: &[f32],
        w: usize,
        h: usize,
        rgb: &[f32],
        alpha: &[f32],
        size: usize,
        t: &CropTransform,
    ) -> Vec<f32> {
        let n = size * size;
        let mut rgba = vec![0.0f32; 4 * n];
        for k in 0..n {
            for c in 0..3 {
                rgba[4 * k + c] = rgb[c * n + k] * alpha[k];
            }
            rgba[4 * k + 3] = alpha[k];
        }
        let mut out = photo.to_vec();
        for y in 0..h {
            for x in 0..w {
                let q = t.to_crop([x as f64, y as f64]);
                if q[0] <= -1.0 || q[1] <= -1.0 || q[0] >= size as f64 || q[1] >= size as f64 {
                    continue;
                }
                let taps = Taps::new(size, size, 4, q[0], q[1]);
                let px: Vec<f64> = (0..4).map(|c| taps.sample(|i| rgba[i] as f64, c)).collect();
                let a = px[3] as f32;
                for c in 0..3 {
                    let o = &mut out[3 * (y * w + x) + c];
                    *o = *o * (1.0 - a) + px[c] as f32;
                }
            }
        }
        out
    }
    let (w, h, size) = (61usize, 47usize, 16usize);
    let photo: Vec<f32> = (0..w * h * 3)
        .map(|i| (i * 37 % 101) as f32 / 100.0)
        .collect();
    let rgb: Vec<f32> = (0..3 * size * size)
        .map(|i| (i * 13 % 17) as f32 / 16.0)
        .collect();
    // α scattered over the crop; in a box (as a render's mask), zeros inside it; nowhere.
    let scattered: Vec<f32> = (0..size * size).map(|i| (i * 7 % 5) as f32 / 4.0).collect();
    let boxed: Vec<f32> = (0..size * size)
        .map(|i| {
            let (r, c) = (i / size, i % size);
            let inside = (4..10).contains(&r) && (5..13).contains(&c) && i % 3 != 0;
            if inside {
                (i % 4 + 1) as f32 / 4.0
            } else {
                0.0
            }
        })
        .collect();
    let none = vec![0.0f32; size * size];
    // Upright, turned, scaled up and down, partly and wholly outside the photo.
    let transforms = [
        ([[10.0, 8.0], [30.0, 8.0]], [[0.0, 0.0], [15.0, 0.0]]),
        ([[20.0, 10.0], [34.0, 24.0]], [[0.0, 0.0], [15.0, 0.0]]),
        ([[50.0, 40.0], [40.0, 46.0]], [[0.0, 0.0], [15.0, 0.0]]),
        ([[-8.0, -6.0], [2.0, -6.0]], [[0.0, 0.0], [15.0, 0.0]]),
        ([[5.0, 5.0], [7.0, 5.5]], [[0.0, 0.0], [15.0, 0.0]]),
        ([[0.0, 0.0], [200.0, 0.0]], [[0.0, 0.0], [15.0, 0.0]]),
        ([[-90.0, -90.0], [-80.0, -90.0]], [[0.0, 0.0], [15.0, 0.0]]),
    ];
    for (alpha, (src, dst)) in [&scattered, &boxed, &none]
        .into_iter()
        .flat_map(|a| transforms.map(|t| (a, t)))
    {
        let alpha = &alpha[..];
        let t = CropTransform::estimate_similarity(&src, &dst).unwrap();
        let got = paste_to_image(&photo, w, h, &rgb, alpha, size, &t).unwrap();
        let want = paste_everywhere(&photo, w, h, &rgb, alpha, size, &t);
        assert!(
            got.iter()
                .zip(&want)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "{src:?}"
        );
        // As bytes: what the float paste then to_rgba8 give.
        let image = RgbImage {
            width: w,
            height: h,
            data: photo.clone(),
        };
        let want = RgbImage {
            width: w,
            height: h,
            data: want,
        }
        .to_rgba8();
        assert_eq!(
            paste_to_rgba8(&image, &rgb, alpha, size, &t).unwrap(),
            want,
            "{src:?}"
        );
        // And the crop of a float photo, its bytes made per tap: as of its to_u8().
        let mut odd = photo.clone();
        odd[..6].copy_from_slice(&[-0.5, 1.5, f32::NAN, 0.5, 1.0 / 255.0, 0.999]);
        let image = RgbImage {
            width: w,
            height: h,
            data: odd,
        };
        let want = crop_rgb8(&image.to_u8(), w, h, &t, size).unwrap();
        let got = crop_photo(&image, &t, size).unwrap();
        assert!(
            got.iter()
                .zip(&want)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "{src:?}"
        );
        // A photo of bytes, RGBA (alpha not read) and RGB, every byte value in it: its
        // crop and paste read in place are those of its floats.
        let rgba: Vec<u8> = (0..w * h * 4).map(|i| (i * 37 % 256) as u8).collect();
        let rgb8: Vec<u8> = rgba
            .chunks_exact(4)
            .flat_map(|p| [p[0], p[1], p[2]])
            .collect();
        let floats = RgbImage::from_u8(&rgba, w, h, 4).unwrap();
        let crop = crop_photo(&floats, &t, size).unwrap();
        let pasted = paste_to_rgba8(&floats, &rgb, alpha, size, &t).unwrap();
        for (bytes, channels) in [(&rgba, 4), (&rgb8, 3)] {
            let px = Pixels::with_channels(bytes, w, h, channels).unwrap();
            let got = crop_photo(px, &t, size).unwrap();
            assert!(
                got.iter()
                    .zip(&crop)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{src:?} x{channels}"
            );
            let got = paste_to_rgba8(px, &rgb, alpha, size, &t).unwrap();
            assert_eq!(got, pasted, "{src:?} x{channels}");
        }
    }
}

#[test]
fn bytes_read_back_as_themselves() {
    for c in 0..=255u8 {
        assert_eq!(to_byte(byte_value(c)), c);
    }
}

#[test]
fn bad_input() {
    assert!(matches!(
        CropTransform::from_landmarks(&[[f32::NAN, 1.0]], 1.4, 224),
        Err(SmirkError::Invalid(_))
    ));
    assert!(matches!(
        CropTransform::from_landmarks(&[], 1.4, 224),
        Err(SmirkError::Invalid(_))
    ));
    assert!(matches!(
        CropTransform::from_landmarks(&[[1.0, 1.0], [1.0, 1.0]], 1.4, 224),
        Err(SmirkError::Invalid(_))
    ));
    let t = CropTransform::from_landmarks(&[[0.0, 0.0], [10.0, 10.0]], 1.0, 224).unwrap();
    assert!(matches!(
        warp_to_crop(&[0.0; 5], 2, 1, 3, &t, 4),
        Err(SmirkError::Shape { .. })
    ));
    assert!(matches!(
        crop_rgb8(&[0; 5], 2, 1, &t, 4),
        Err(SmirkError::Shape { .. })
    ));
}

use super::*;

/// Direct convolution, the definition: `x` zero- or reflect-padded by `pads`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn reference_conv(
    x: &Fmap,
    w: &[f32],
    b: &[f32],
    k: usize,
    stride: usize,
    pads: [usize; 4],
    mode: Pad,
    groups: usize,
) -> Fmap {
    let cout = b.len();
    let cin_g = x.c / groups;
    let cout_g = cout / groups;
    let (hp, wp) = (x.h + pads[0] + pads[2], x.w + pads[1] + pads[3]);
    let (oh, ow) = ((hp - k) / stride + 1, (wp - k) / stride + 1);
    let mut planes = vec![0.0; x.c * hp * wp];
    for c in 0..x.c {
        pad_plane(
            x.plane(c),
            x.h,
            x.w,
            pads,
            mode,
            &mut planes[c * hp * wp..(c + 1) * hp * wp],
        );
    }
    let mut out = Fmap::zeros(cout, oh, ow);
    for co in 0..cout {
        let g = co / cout_g;
        for oy in 0..oh {
            for ox in 0..ow {
                let mut acc = b[co] as f64;
                for ci in 0..cin_g {
                    let c = g * cin_g + ci;
                    for ky in 0..k {
                        for kx in 0..k {
                            acc += (w[((co * cin_g + ci) * k + ky) * k + kx]
                                * planes[(c * hp + oy * stride + ky) * wp + ox * stride + kx])
                                as f64;
                        }
                    }
                }
                out.data[(co * oh + oy) * ow + ox] = acc as f32;
            }
        }
    }
    out
}

pub(crate) fn rand(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

pub(crate) fn fmap(c: usize, h: usize, w: usize, seed: u64) -> Fmap {
    Fmap {
        c,
        h,
        w,
        data: rand(c * h * w, seed),
    }
}

pub(crate) fn assert_close(a: &Fmap, b: &Fmap, tol: f32) {
    assert_eq!((a.c, a.h, a.w), (b.c, b.h, b.w));
    let worst = a
        .data
        .iter()
        .zip(&b.data)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0f32, |m, d| if d.is_nan() || d > m { d } else { m });
    assert!(worst <= tol, "worst difference {worst}");
}

/// Fills the pooled buffers with NaN, so that a kernel leaving part of a reused map
/// unwritten fails [`assert_close`] instead of passing on the last call's values.
pub(crate) fn poison_pool() {
    with_pool(|p| p.iter_mut().for_each(|v| v.fill(f32::NAN)));
}

/// The definition of a stride-1 3x3 convolution with one pixel of padding, then `act`
/// (None or ReLU).
pub(crate) fn reference_3x3(x: &Fmap, k: &[f32], b: &[f32], act: Act, pad: Pad) -> Fmap {
    let want = reference_conv(x, k, b, 3, 1, [1; 4], pad, 1);
    if act == Act::Relu { relu(want) } else { want }
}

pub(crate) fn relu(mut f: Fmap) -> Fmap {
    f.data.iter_mut().for_each(|v| *v = v.max(0.0));
    f
}

#[test]
fn same_padding_puts_the_odd_pixel_last() {
    assert_eq!(same_padding(224, 224, 3, 2), [0, 0, 1, 1]);
    assert_eq!(same_padding(7, 7, 3, 2), [1, 1, 1, 1]);
    assert_eq!(same_padding(14, 15, 3, 1), [1, 1, 1, 1]);
}

#[test]
fn reflect_padding_matches_torch() {
    // ReflectionPad2d(1) of [[1,2,3]] over 2 rows [[1,2,3],[4,5,6]].
    let src = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
    let mut dst = vec![0.0; 4 * 5];
    pad_plane(&src, 2, 3, [1, 1, 1, 1], Pad::Reflect, &mut dst);
    #[rustfmt::skip]
    let want = [5.0, 4.0, 5.0, 6.0, 5.0,
                2.0, 1.0, 2.0, 3.0, 2.0,
                5.0, 4.0, 5.0, 6.0, 5.0,
                2.0, 1.0, 2.0, 3.0, 2.0];
    assert_eq!(dst, want);
}

#[test]
fn pointwise_with_skip_matches_the_definition() {
    let x = fmap(5, 6, 7, 1);
    let w = rand(4 * 5, 2);
    let b = rand(4, 3);
    let skip = fmap(4, 6, 7, 4);
    let got = Conv1x1::new(w.clone(), b.clone(), Act::None).forward(&x, Some(&skip));
    let mut want = reference_conv(&x, &w, &b, 1, 1, [0; 4], Pad::Zero, 1);
    want.data
        .iter_mut()
        .zip(&skip.data)
        .for_each(|(a, s)| *a += s);
    assert_close(&got, &want, 1e-5);
}

#[test]
fn winograd_matches_the_definition_zero_and_reflect_even_and_odd() {
    for (h, w, pad) in [
        (8, 8, Pad::Zero),
        (6, 10, Pad::Reflect),
        (7, 5, Pad::Zero),
        (3, 3, Pad::Reflect),
    ] {
        let (cin, cout) = (6, 5);
        let x = fmap(cin, h, w, 11);
        let k = rand(cout * cin * 9, 12);
        let b = rand(cout, 13);
        let got = Winograd3x3::new(&k, b.clone(), cin, Act::None, pad).forward(&x);
        let want = reference_conv(&x, &k, &b, 3, 1, [1; 4], pad, 1);
        assert_close(&got, &want, 2e-5);
    }
}

#[test]
fn winograd_blocks_of_tile_rows_agree_with_one_block() {
    // Enough channels that a block holds fewer tile rows than the map.
    let (cin, cout, h, w) = (96, 64, 40, 40);
    let x = fmap(cin, h, w, 14);
    let k = rand(cout * cin * 9, 15);
    let b = rand(cout, 16);
    let got = Winograd3x3::new(&k, b.clone(), cin, Act::Relu, Pad::Zero).forward(&x);
    let want = relu(reference_conv(&x, &k, &b, 3, 1, [1; 4], Pad::Zero, 1));
    assert_close(&got, &want, 1e-4);
    // U (16·cin·cout floats) past the cache budget: one block as large as U, with
    // channel-major products (232 outputs) and tile-major ones (256); split for several
    // threads, by output channels (3 parts of 78, 78, 76; 2 of 128 for 3 threads).
    for (cin, cout, h, w, act, pad) in [
        (224, 232, 13, 14, Act::None, Pad::Reflect),
        (256, 256, 9, 10, Act::Relu, Pad::Zero),
    ] {
        let x = fmap(cin, h, w, 17);
        let k = rand(cout * cin * 9, 18);
        let b = rand(cout, 19);
        let conv = Winograd3x3::new(&k, b.clone(), cin, act, pad);
        let want = reference_3x3(&x, &k, &b, act, pad);
        for workers in [1, 2, 3] {
            poison_pool();
            assert_close(&conv.forward_for(&x, workers), &want, 1e-4);
        }
    }
}

#[test]
fn transposed_conv_matches_the_definition() {
    let (cin, cout, h, w) = (4, 3, 3, 5);
    let x = fmap(cin, h, w, 17);
    let k = rand(cin * cout * 4, 18);
    let b = rand(cout, 19);
    let conv = ConvTranspose2x2::new(&k, b.clone(), cin);
    let got = conv.forward(&x);
    // Written into a concatenation: the same values, then the skip's planes.
    let skip = fmap(2, 2 * h, 2 * w, 20);
    let cat = conv.forward_concat(&x, &skip);
    assert_eq!(cat.c, cout + 2);
    assert_eq!(cat.data, [&got.data[..], &skip.data[..]].concat());
    let mut want = Fmap::zeros(cout, 2 * h, 2 * w);
    for co in 0..cout {
        for y in 0..2 * h {
            for xx in 0..2 * w {
                let mut acc = b[co];
                for ci in 0..cin {
                    acc += k[(ci * cout + co) * 4 + (y % 2) * 2 + xx % 2]
                        * x.data[(ci * h + y / 2) * w + xx / 2];
                }
                want.data[(co * 2 * h + y) * 2 * w + xx] = acc;
            }
        }
    }
    assert_close(&got, &want, 1e-5);
}

#[test]
fn exp_and_sigmoid_match_f64_to_a_few_ulp() {
    let mut worst = 0.0f64;
    for i in 0..=200_000 {
        let x = -87.0 + 175.0 * i as f64 / 200_000.0;
        let (got, want) = (exp_poly(x as f32) as f64, (x as f32 as f64).exp());
        worst = worst.max((got - want).abs() / want);
    }
    assert!(worst < 5e-7, "exp relative error {worst}");
    let mut worst = 0.0f64;
    for i in 0..=200_000 {
        let v = -120.0 + 240.0 * i as f64 / 200_000.0;
        let want = 1.0 / (1.0 + (-(v as f32 as f64)).exp());
        worst = worst.max((sigmoid(v as f32) as f64 - want).abs());
    }
    assert!(worst < 2e-7, "sigmoid error {worst}");
    assert_eq!(sigmoid(0.0), 0.5);
    assert_eq!((sigmoid(200.0), sigmoid(-200.0) < 1e-37), (1.0, true));
    assert!(sigmoid(f32::NAN).is_nan());
}

#[test]
fn max_pool_matches_the_definition_on_every_channel() {
    // Several channels (tasks of a few with `threads`), odd sizes (the last row and column
    // dropped).
    let x = fmap(11, 7, 9, 21);
    let got = max_pool2(&x);
    assert_eq!((got.c, got.h, got.w), (11, 3, 4));
    for c in 0..11 {
        for y in 0..3 {
            for xx in 0..4 {
                let at = |dy: usize, dx: usize| x.plane(c)[(2 * y + dy) * 9 + 2 * xx + dx];
                let want = at(0, 0).max(at(0, 1)).max(at(1, 0)).max(at(1, 1));
                assert_eq!(got.plane(c)[y * 4 + xx], want);
            }
        }
    }
}

#[test]
fn max_pool_and_dense() {
    let x = Fmap {
        c: 1,
        h: 2,
        w: 4,
        data: vec![1.0, 5.0, 2.0, 0.0, 3.0, 4.0, -1.0, 7.0],
    };
    assert_eq!(max_pool2(&x).data, vec![5.0, 7.0]);
    let d = Dense::new(vec![1.0, 2.0, 3.0, 4.0], vec![0.5, -0.5]);
    assert_eq!(d.forward(&[1.0, 1.0]), vec![4.5, 5.5]);
}

use super::*;
use crate::kernels::tests::{assert_close, fmap, rand, reference_conv, relu as relu_map};
use crate::kernels::{Pad, same_padding};

#[test]
fn layout_round_trip_and_mean_pool() {
    let x = fmap(5, 3, 4, 11);
    let y = Hwc::from_chw(&x);
    assert_eq!(y.data[(4 + 1) * 5 + 2], x.data[2 * 12 + 4 + 1]);
    assert_eq!(y.to_chw(), x);
    let want: Vec<f32> = (0..5)
        .map(|c| x.data[c * 12..(c + 1) * 12].iter().sum::<f32>() / 12.0)
        .collect();
    let got = y.mean_pool();
    for (g, w) in got.iter().zip(&want) {
        assert!((g - w).abs() < 1e-6, "{g} vs {w}");
    }
}

#[test]
fn pointwise_with_and_without_relu_and_skip_matches_the_definition() {
    for (cin, cout, h, wd) in [
        (5, 4, 6, 7),
        (16, 24, 6, 7),
        (3, 17, 5, 7),
        (24, 72, 5, 7),
        (40, 40, 1, 1),
        // the deep layers' shapes: an expansion on the direct kernel (three 64-channel
        // blocks, the last partial) and a projection (on gemm with AVX-512, direct with AVX2)
        (80, 184, 7, 9),
        (184, 80, 7, 9),
    ] {
        let x = fmap(cin, h, wd, 1);
        let w = rand(cout * cin, 2);
        let b = rand(cout, 3);
        let skip = fmap(cout, h, wd, 4);
        for act in [Act::Relu, Act::None] {
            for with_skip in [false, true] {
                let s = with_skip.then(|| Hwc::from_chw(&skip));
                let got =
                    PointwiseHwc::new(&w, b.clone(), act).forward(&Hwc::from_chw(&x), s.as_ref());
                let mut want = reference_conv(&x, &w, &b, 1, 1, [0; 4], Pad::Zero, 1);
                if act == Act::Relu {
                    want = relu_map(want);
                }
                if with_skip {
                    want.data
                        .iter_mut()
                        .zip(&skip.data)
                        .for_each(|(a, s)| *a += s);
                }
                assert_close(&got.to_chw(), &want, 1e-5);
            }
        }
    }
}

/// Each direct 1x1 kernel the CPU has (not only the one it picks): partial channel blocks
/// and vectors (cout 17, 24, 184), every count of pixels left after the six-pixel tiles.
#[cfg(target_arch = "x86_64")]
#[test]
fn every_direct_pointwise_kernel_of_this_cpu_matches_the_definition() {
    let isas: Vec<Isa> = Isa::all_available().collect();
    for (cin, cout, h, wd) in [
        (3, 17, 5, 7),
        (16, 24, 6, 7),
        (24, 72, 2, 1),
        (80, 184, 7, 9),
        (8, 40, 1, 4),
        (8, 40, 1, 3),
    ] {
        let x = fmap(cin, h, wd, 1);
        let w = rand(cout * cin, 2);
        let b = rand(cout, 3);
        let skip = Hwc::from_chw(&fmap(cout, h, wd, 4));
        for &isa in &isas {
            for act in [Act::Relu, Act::None] {
                for with_skip in [false, true] {
                    let conv = PointwiseHwc::new(&w, b.clone(), act);
                    let (pw, pb) = conv.pack(isa);
                    let mut got = Hwc::from_chw(&Fmap::zeros(cout, h, wd));
                    got.data.fill(f32::NAN);
                    let s = with_skip.then_some(&skip.data[..]);
                    conv.forward_direct(isa, (&pw, &pb), &Hwc::from_chw(&x).data, &mut got.data, s);
                    let mut want = reference_conv(&x, &w, &b, 1, 1, [0; 4], Pad::Zero, 1);
                    if act == Act::Relu {
                        want = relu_map(want);
                    }
                    let mut want = Hwc::from_chw(&want);
                    if with_skip {
                        want.data
                            .iter_mut()
                            .zip(&skip.data)
                            .for_each(|(a, s)| *a += s);
                    }
                    assert_close(&got.to_chw(), &want.to_chw(), 1e-5);
                }
            }
        }
    }
}

#[test]
fn depthwise_matches_the_definition_for_both_strides_odd_sizes_and_channel_counts() {
    for (c, h, w, s) in [
        (3, 8, 8, 1),
        (16, 8, 8, 2),
        (19, 7, 9, 2),
        (8, 5, 6, 1),
        (24, 2, 5, 1),
        (9, 3, 3, 1),
        (5, 1, 1, 2),
        (16, 1, 7, 1),
        (40, 6, 11, 1),
        (32, 9, 10, 2),
        (17, 14, 14, 2),
        (8, 7, 7, 1),
    ] {
        let x = fmap(c, h, w, 5);
        let k = rand(9 * c, 6);
        let b = rand(c, 7);
        for act in [Act::Relu, Act::None] {
            let got = DepthwiseHwc::new(&k, b.clone(), s, act).forward(&Hwc::from_chw(&x));
            let pads = same_padding(h, w, 3, s);
            let mut want = reference_conv(&x, &k, &b, 3, s, pads, Pad::Zero, c);
            if act == Act::Relu {
                want = relu_map(want);
            }
            assert_close(&got.to_chw(), &want, 1e-5);
        }
    }
}

#[test]
#[cfg(target_arch = "x86_64")]
fn fused_blocks_match_the_layers_one_by_one() {
    if Isa::detect().is_none() {
        eprintln!("neither AVX-512 nor AVX2 on this CPU: the fused blocks never run here");
        return;
    }
    // (cin, expanded, cout, h, w, stride, expand, skip): channel counts off the 16-lane
    // vectors and the 64-channel blocks, odd sizes, both strides, pixels not a multiple of
    // six; bands of three rows, a few KiB and the whole map.
    for (cin, ce, cout, h, w, s, expand, skip) in [
        (16, 64, 24, 28, 28, 2, true, false),
        (16, 72, 24, 29, 31, 2, true, false),
        (24, 72, 24, 30, 28, 1, true, true),
        (24, 88, 24, 7, 9, 1, true, false),
        (40, 120, 40, 28, 29, 1, true, true),
        (16, 16, 16, 28, 30, 1, false, true),
        (16, 16, 16, 31, 29, 2, false, false),
        (17, 17, 70, 9, 28, 1, false, false),
    ] {
        let x = Hwc::from_chw(&fmap(cin, h, w, 11));
        let e = PointwiseHwc::new(&rand(ce * cin, 12), rand(ce, 13), Act::Relu);
        let d = DepthwiseHwc::new(&rand(9 * ce, 14), rand(ce, 15), s, Act::Relu);
        let p = PointwiseHwc::new(&rand(cout * ce, 16), rand(cout, 17), Act::None);
        let expanded = expand.then(|| e.forward(&x, None));
        let want = p.forward(
            &d.forward(expanded.as_ref().unwrap_or(&x)),
            skip.then_some(&x),
        );
        for band in [1, 4 << 10, 1 << 30] {
            let got = fused_bands(expand.then_some(&e), &d, &p, &x, skip, band);
            assert_eq!((got.h, got.w, got.c), (want.h, want.w, want.c));
            // Summed in another order than gemm's: relative to the outputs' size.
            let scale = want.data.iter().fold(1.0f32, |m, v| m.max(v.abs()));
            assert_close(&got.to_chw(), &want.to_chw(), 2e-6 * scale);
        }
    }
    // Under 28x28 the caller runs the layers.
    let x = Hwc::from_chw(&fmap(16, 27, 28, 18));
    let d = DepthwiseHwc::new(&rand(9 * 16, 19), rand(16, 20), 1, Act::Relu);
    let p = PointwiseHwc::new(&rand(16 * 16, 21), rand(16, 22), Act::None);
    assert!(fused_block(None, &d, &p, &x, true).is_none());
}

#[test]
fn direct_stem_matches_the_definition() {
    // 16 outputs take the AVX-512 path where the CPU has it (rows of eights, then a four,
    // then ones: 15 = 8 + 4 + 3·1, 21 = 2·8 + 4 + 1, and rows under eight), 4 and 17 the
    // portable one.
    for (cout, h, w, s, act) in [
        (4, 10, 12, 2, Act::Relu),
        (4, 9, 7, 2, Act::None),
        (16, 10, 13, 2, Act::Relu),
        (16, 9, 7, 2, Act::None),
        (16, 5, 6, 1, Act::Relu),
        (16, 6, 30, 2, Act::Relu),
        (16, 4, 21, 1, Act::None),
        (17, 9, 11, 2, Act::Relu),
    ] {
        let x = fmap(3, h, w, 8);
        let wt = rand(cout * 3 * 9, 9);
        let b = rand(cout, 10);
        let got = StemConv::new(wt.clone(), b.clone(), 3, 3, s, act).forward(&x);
        let mut want = reference_conv(&x, &wt, &b, 3, s, same_padding(h, w, 3, s), Pad::Zero, 1);
        if act == Act::Relu {
            want = relu_map(want);
        }
        assert_close(&got.to_chw(), &want, 1e-5);
    }
}

/// The AVX2 stem rows against the portable ones, on CPUs that have AVX2 (so that an
/// AVX-512 machine, whose forward takes its own path, still checks them).
#[cfg(target_arch = "x86_64")]
#[test]
fn avx2_stem_rows_match_the_portable_ones() {
    if !(std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")) {
        return;
    }
    // Rows of 4s and 1s: 1, 3, 4, 9 pixels; both strides.
    for (ow, s, relu) in [(1, 1, true), (3, 2, false), (4, 1, false), (9, 2, true)] {
        let (k, cin) = (3, 3);
        let wp = ow * s + k;
        let hp = k;
        let padded = rand(cin * hp * wp, 11);
        let offs: Vec<usize> = (0..cin)
            .flat_map(|c| (0..k).flat_map(move |ky| (0..k).map(move |kx| (c * hp + ky) * wp + kx)))
            .collect();
        let (wt, b) = (rand(27 * 16, 12), rand(16, 13));
        let mut want = vec![0.0; ow * 16];
        stem_row(&mut want, &padded, 0, s, &offs, &wt, &b, relu);
        let mut got = vec![f32::NAN; ow * 16];
        // SAFETY: AVX2 and FMA checked above; the last tap of the last pixel,
        // (ow - 1)·s + (2·hp + 2)·wp + 2, is inside `padded`.
        unsafe { stem_row16_avx2(&mut got, &padded, 0, s, &offs, &wt, &b, relu) };
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() <= 1e-5 * (1.0 + w.abs()), "{g} vs {w}");
        }
    }
}

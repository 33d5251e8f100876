//! Depthwise 3x3 convolution on channels-last maps: one vector loop over each pixel's channels
//! with the nine taps' weights in registers.

use super::*;

/// Depthwise 3x3 convolution, TensorFlow 'SAME' padding, stride 1 or 2, fused bias + ReLU, on
/// channels-last maps.
#[derive(Debug, Clone)]
pub struct DepthwiseHwc {
    pub(crate) stride: usize,
    /// `[9, c]`: tap-major, so that one tap's weights for a run of channels are contiguous.
    pub(crate) w: Vec<f32>,
    pub(crate) b: Vec<f32>,
    pub(crate) relu: bool,
}

impl DepthwiseHwc {
    /// `w` as PyTorch stores it, `[c, 1, 3, 3]`.
    pub fn new(w: &[f32], b: Vec<f32>, stride: usize, act: Act) -> Self {
        let c = b.len();
        assert_eq!(w.len(), 9 * c, "depthwise weights");
        assert!(stride == 1 || stride == 2, "depthwise stride");
        let relu = match act {
            Act::None => false,
            Act::Relu => true,
            Act::Sigmoid => panic!("depthwise layers end in ReLU or nothing"),
        };
        let mut tw = vec![0.0; 9 * c];
        for ch in 0..c {
            for t in 0..9 {
                tw[t * c + ch] = w[ch * 9 + t];
            }
        }
        DepthwiseHwc {
            stride,
            w: tw,
            b,
            relu,
        }
    }

    pub fn forward(&self, x: &Hwc) -> Hwc {
        let c = self.b.len();
        assert_eq!(x.c, c, "depthwise channels");
        let s = self.stride;
        let (oh, ow) = (x.h.div_ceil(s), x.w.div_ceil(s));
        let mut out = Hwc::scratch(oh, ow, c);
        self.forward_rows(&x.data, 0, [x.h, x.w], 0..oh, &mut out.data);
        out
    }

    /// Output rows `oys` of an `[h, w]` map into `out` (`oys.len()` rows), from `rows`: the
    /// map's rows from `row0` on, as many as those outputs read (a band of a map that is never
    /// whole, see [`fused_block`]). Each row goes as runs of pixels that read the same taps —
    /// the interior, and each border pixel with the taps inside the map (zero padding) — so the
    /// border takes the same vector kernel as the interior.
    pub(crate) fn forward_rows(
        &self,
        rows: &[f32],
        row0: usize,
        [h, w]: [usize; 2],
        oys: std::ops::Range<usize>,
        out: &mut [f32],
    ) {
        let c = self.b.len();
        let s = self.stride;
        let [pt, pl, _, _] = same_padding(h, w, 3, s);
        let ow = w.div_ceil(s);
        assert_eq!(out.len(), oys.len() * ow * c, "depthwise output rows");
        // Output columns whose three taps all lie inside the row: ox·s ≥ pl and
        // ox·s − pl + 2 ≤ w − 1.
        let lo = pl.div_ceil(s).min(ow);
        let hi = if w + pl >= 3 {
            ((w + pl - 3) / s + 1).min(ow)
        } else {
            0
        };
        let hi = hi.max(lo);
        // The taps' rows (or columns) inside the map for a window starting at `at`, of `n`.
        let inside = |at: isize, n: usize| {
            (
                (-at).max(0) as usize,
                (n as isize - at).clamp(0, 3) as usize,
            )
        };
        let oy0 = oys.start;
        for oy in oys {
            let y0 = (oy * s) as isize - pt as isize;
            let (ky0, ky1) = inside(y0, h);
            let orow = &mut out[(oy - oy0) * ow * c..(oy - oy0 + 1) * ow * c];
            let mut ox = 0;
            while ox < ow {
                let x0 = (ox * s) as isize - pl as isize;
                let (end, (kx0, kx1)) = if (lo..hi).contains(&ox) {
                    (hi, (0, 3))
                } else {
                    (ox + 1, inside(x0, w))
                };
                let run = &mut orow[ox * c..end * c];
                if ky0 >= ky1 || kx0 >= kx1 {
                    // No tap inside (not with 'SAME' padding): the bias alone.
                    for px in run.chunks_exact_mut(c) {
                        px.iter_mut().zip(&self.b).for_each(|(o, &b)| {
                            *o = if self.relu {
                                crate::kernels::relu(b)
                            } else {
                                b
                            }
                        });
                    }
                    ox = end;
                    continue;
                }
                let mut taps = Taps {
                    n: 0,
                    offs: [0; 9],
                    idx: [0; 9],
                };
                for ky in ky0..ky1 {
                    for kx in kx0..kx1 {
                        taps.offs[taps.n] = ((ky - ky0) * w + kx - kx0) * c;
                        taps.idx[taps.n] = 3 * ky + kx;
                        taps.n += 1;
                    }
                }
                let first = (y0 + ky0 as isize) as usize - row0;
                let first = (first * w + (x0 + kx0 as isize) as usize) * c;
                depthwise_run(
                    run,
                    &rows[first..],
                    &taps,
                    s * c,
                    &self.w,
                    &self.b,
                    self.relu,
                );
                ox = end;
            }
        }
    }
}

/// The taps that a run of depthwise output pixels all read: tap `j` (of `n`, in the 3x3's
/// row-major order) at input offset `offs[j]` from the pixel's first tap, weights row `idx[j]`.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Taps {
    pub(crate) n: usize,
    pub(crate) offs: [usize; 9],
    pub(crate) idx: [usize; 9],
}

/// A run of depthwise outputs that read the same taps: output pixel p reads tap j at
/// `x[p·step + taps.offs[j] ..]`, for `c = bias.len()` channels (`w` is `[9, c]`). The channels
/// go in vector steps with the taps' weights held in registers across the run (explicit SIMD:
/// LLVM's auto-vectoriser split this loop into 2-wide pieces with spills; four pixels side by
/// side spilled too and ran slower in the encoder), fused multiply-adds where the instruction
/// set has them; the channels left over one at a time. Sums go in tap order.
pub(crate) fn depthwise_run(
    out: &mut [f32],
    x: &[f32],
    taps: &Taps,
    step: usize,
    w: &[f32],
    bias: &[f32],
    relu: bool,
) {
    let c = bias.len();
    let n = out.len() / c;
    if n == 0 {
        return;
    }
    let (offs, idx) = (&taps.offs[..taps.n], &taps.idx[..taps.n]);
    let last = offs.iter().copied().max().expect("at least one tap");
    assert!(
        x.len() >= (n - 1) * step + last + c,
        "depthwise input too short"
    );
    assert!(
        idx.iter().all(|&t| t < 9) && w.len() >= 9 * c && out.len() == n * c,
        "depthwise weights / output"
    );
    // One instantiation per tap count a 3x3 window can have inside a map (rows × columns).
    macro_rules! by_taps {
        ($f:ident, $($arg:expr),*) => {
            match taps.n {
                9 => simd::$f::<9>($($arg),*),
                6 => simd::$f::<6>($($arg),*),
                4 => simd::$f::<4>($($arg),*),
                3 => simd::$f::<3>($($arg),*),
                2 => simd::$f::<2>($($arg),*),
                1 => simd::$f::<1>($($arg),*),
                _ => 0,
            }
        };
    }
    #[cfg(target_arch = "x86_64")]
    let done = {
        let mut done = 0;
        if std::is_x86_feature_detected!("avx512f") {
            // SAFETY: the CPU has AVX-512F; the asserts above bound every load and store.
            done = unsafe { by_taps!(depthwise_run_avx512, out, x, taps, step, w, c, bias, relu) };
        }
        if done + 8 <= c && Isa::Avx2.available() {
            // SAFETY: the CPU has AVX2 and FMA; the asserts above bound every load and store.
            done += unsafe {
                by_taps!(
                    depthwise_run_avx2,
                    &mut out[done..],
                    &x[done..],
                    taps,
                    step,
                    &w[done..],
                    c,
                    &bias[done..],
                    relu
                )
            };
        }
        done
    };
    // SAFETY: the asserts above bound every load and store.
    #[cfg(all(target_arch = "wasm32", target_feature = "simd128"))]
    let done = unsafe { by_taps!(depthwise_run_simd128, out, x, taps, step, w, c, bias, relu) };
    #[cfg(not(any(
        target_arch = "x86_64",
        all(target_arch = "wasm32", target_feature = "simd128")
    )))]
    let done = 0;
    for ch in done..c {
        for p in 0..n {
            let base = p * step + ch;
            let mut v = bias[ch];
            for (&o, &t) in offs.iter().zip(idx) {
                v += w[t * c + ch] * x[base + o];
            }
            out[p * c + ch] = if relu { crate::kernels::relu(v) } else { v };
        }
    }
}

/// The vector steps of [`depthwise_run`], one per instruction set, from one template: each
/// does the leading whole vectors of `bias.len()` channels of pixels `c` apart (the slices
/// start at the first channel to do) for `N` taps and returns how many channels it wrote.
/// Callers bound the slices (pixel p, tap j, channel ch read at `p·step + offs[j] + ch`).
mod simd {
    use super::Taps;

    /// `$load`, `$store`, `$fma` (`a + w·x`), `$relu` are the instruction set's operations
    /// written over the names the caller gives (pure substitution, so each intrinsic is called
    /// from inside the function that enables it).
    macro_rules! depthwise_vector {
        ($(#[$attr:meta])* $name:ident, $lanes:literal, $v:ty,
         load: |$lp:ident| $load:expr, store: |$sp:ident, $sv:ident| $store:expr,
         fma: |$f0:ident, $f1:ident, $f2:ident| $fma:expr,
         relu: |$rv:ident| $relu:expr) => {
            $(#[$attr])*
            #[allow(clippy::too_many_arguments)]
            pub unsafe fn $name<const N: usize>(
                out: &mut [f32],
                x: &[f32],
                taps: &Taps,
                step: usize,
                w: &[f32],
                c: usize,
                bias: &[f32],
                relu: bool,
            ) -> usize {
                let n = (out.len() + c - bias.len()) / c;
                let (xp, wp, op) = (x.as_ptr(), w.as_ptr(), out.as_mut_ptr());
                let offs: [usize; N] = std::array::from_fn(|j| taps.offs[j]);
                let rows: [usize; N] = std::array::from_fn(|j| taps.idx[j] * c);
                let done = bias.len() / $lanes * $lanes;
                for ch in (0..done).step_by($lanes) {
                    // SAFETY (all pointer offsets, from the slices' start): idx[j]·c + ch +
                    // lanes ≤ w.len(); p·step + offs[j] + ch + lanes ≤ x.len(); p·c + ch +
                    // lanes ≤ out.len(), as the caller bounds them.
                    unsafe {
                        let wk: [$v; N] = std::array::from_fn(|j| {
                            let $lp = wp.add(rows[j] + ch);
                            $load
                        });
                        let b = {
                            let $lp = bias.as_ptr().add(ch);
                            $load
                        };
                        for p in 0..n {
                            let base = xp.add(p * step + ch);
                            let mut acc = b;
                            for j in 0..N {
                                let v = {
                                    let $lp = base.add(offs[j]);
                                    $load
                                };
                                acc = {
                                    let ($f0, $f1, $f2) = (acc, wk[j], v);
                                    $fma
                                };
                            }
                            if relu {
                                acc = {
                                    let $rv = acc;
                                    $relu
                                };
                            }
                            let ($sp, $sv) = (op.add(p * c + ch), acc);
                            $store;
                        }
                    }
                }
                done
            }
        };
    }

    #[cfg(all(target_arch = "wasm32", target_feature = "simd128"))]
    use core::arch::wasm32::*;
    #[cfg(target_arch = "x86_64")]
    use std::arch::x86_64::*;

    // max(v, 0) and pmax(0, v) return 0 for NaN and −0, as `relu` does.
    depthwise_vector!(
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx512f")]
        depthwise_run_avx512, 16, __m512,
        load: |p| _mm512_loadu_ps(p), store: |p, v| _mm512_storeu_ps(p, v),
        fma: |a, w, x| _mm512_fmadd_ps(w, x, a),
        relu: |v| _mm512_max_ps(v, _mm512_setzero_ps())
    );
    depthwise_vector!(
        #[cfg(target_arch = "x86_64")]
        #[target_feature(enable = "avx2,fma")]
        depthwise_run_avx2, 8, __m256,
        load: |p| _mm256_loadu_ps(p), store: |p, v| _mm256_storeu_ps(p, v),
        fma: |a, w, x| _mm256_fmadd_ps(w, x, a),
        relu: |v| _mm256_max_ps(v, _mm256_setzero_ps())
    );
    depthwise_vector!(
        #[cfg(all(target_arch = "wasm32", target_feature = "simd128"))]
        depthwise_run_simd128, 4, v128,
        load: |p| v128_load(p as *const v128), store: |p, v| v128_store(p as *mut v128, v),
        fma: |a, w, x| f32x4_add(a, f32x4_mul(w, x)),
        relu: |v| f32x4_pmax(f32x4_splat(0.0), v)
    );
}

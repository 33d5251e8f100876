//! Dense 3x3 convolution (stride 1, one pixel of zero or reflected padding) computed directly,
//! natively with AVX-512: for the translator's layers with few channels, where Winograd's
//! transforms (16 values per 2x2 tile, each written and read back) outweigh its saving in
//! multiplications — the open default's whole U-Net and the released one's first layer.
//! Each step: eight output channels by up to 48 pixels of one row (24 accumulators), each input
//! vector loaded once for the eight, each weight broadcast from memory. With AVX2 (sixteen
//! registers) four channels by up to 16 pixels (8 accumulators). x86_64 only (wasm and CPUs
//! with neither keep Winograd).

use super::{Act, Buf, Fmap, Isa, Pad, Shared, for_each_index_with, pad_rows_strided, scratch};

/// Output channels per step.
const CB: usize = 8;

/// A 3x3 convolution with bias and ReLU (or nothing) fused, weights packed for the kernel.
#[derive(Debug, Clone)]
pub struct Direct3x3 {
    cin: usize,
    cout: usize,
    /// `[cout / 8][cin][9][8]` (cout rounded up, zeros past it): one step's weights contiguous.
    w: Vec<f32>,
    /// Rounded up like the weights.
    b: Vec<f32>,
    relu: bool,
    pad: Pad,
}

impl Direct3x3 {
    /// Whether this CPU runs the kernel (natively with AVX-512F, or AVX2 and FMA).
    pub fn available() -> bool {
        Isa::detect().is_some()
    }

    /// `w`: `[cout, cin, 3, 3]` (PyTorch layout); `act` ReLU or none.
    pub fn new(w: &[f32], b: Vec<f32>, cin: usize, act: Act, pad: Pad) -> Self {
        let cout = b.len();
        assert_eq!(w.len(), cout * cin * 9, "3x3 weights");
        let relu = match act {
            Act::None => false,
            Act::Relu => true,
            Act::Sigmoid => panic!("3x3 convolutions end in ReLU or nothing"),
        };
        let nb = cout.div_ceil(CB);
        let mut p = vec![0.0; nb * cin * 9 * CB];
        for co in 0..cout {
            let (blk, c) = (co / CB, co % CB);
            for ci in 0..cin {
                for t in 0..9 {
                    p[((blk * cin + ci) * 9 + t) * CB + c] = w[(co * cin + ci) * 9 + t];
                }
            }
        }
        let mut bp = b;
        bp.resize(nb * CB, 0.0);
        Direct3x3 {
            cin,
            cout,
            w: p,
            b: bp,
            relu,
            pad,
        }
    }

    pub fn forward(&self, x: &Fmap) -> Fmap {
        let isa = Isa::detect().expect("the direct 3x3 kernel needs AVX-512F or AVX2");
        self.forward_on(x, isa)
    }

    /// [`Self::forward`] on `isa`'s kernel, which the CPU must have.
    fn forward_on(&self, x: &Fmap, isa: Isa) -> Fmap {
        assert_eq!(x.c, self.cin, "3x3 conv input channels");
        assert!(isa.available(), "{isa:?} on this CPU");
        let (h, w, cin) = (x.h, x.w, self.cin);
        assert!(
            self.pad == Pad::Zero || (h >= 2 && w >= 2),
            "reflection padding needs 2 pixels"
        );
        // Padded rows `pw` wide: one pixel each side, zeros to a whole vector past it.
        let pw = w.div_ceil(16) * 16 + 2;
        let mut out = Fmap::scratch(self.cout, h, w);
        let o = Shared::new(&mut out.data);
        // Bands of rows: every step of a row reuses its three input rows from cache. Each band
        // pads its own input rows (ROWS + 2 of every channel, 77 KiB at 8 channels of 224 px)
        // into its worker's buffer, read back from cache: a padded copy of the whole map (1.7
        // MiB at 8 channels) had been written and read back from memory, a twentieth of the
        // open default translator's time.
        const ROWS: usize = 8;
        let band_len = cin * (ROWS.min(h) + 2) * pw;
        for_each_index_with(
            h.div_ceil(ROWS),
            || Buf(scratch(band_len)),
            |xp, band| {
                let rows = [band * ROWS, ((band + 1) * ROWS).min(h)];
                let hb = rows[1] - rows[0] + 2;
                for ci in 0..cin {
                    let plane = &mut xp.0[ci * hb * pw..(ci + 1) * hb * pw];
                    let padded = rows[0]..rows[1] + 2;
                    pad_rows_strided(x.plane(ci), h, w, [1; 4], self.pad, plane, pw, padded);
                }
                let geometry = [h, w, pw, hb, rows[0]];
                // SAFETY: the CPU has `isa` (asserted); the band's output rows are its own.
                unsafe {
                    match isa {
                        Isa::Avx512 => self.rows_avx512(o, &xp.0, geometry, rows),
                        Isa::Avx2 => self.rows_avx2(o, &xp.0, geometry, rows),
                    }
                }
            },
        );
        out
    }

    /// Output rows `y0..y1` of every channel.
    ///
    /// # Safety
    /// AVX-512F; `out` is `[cout, h, w]`, no other task writes those rows meanwhile; `xp` the
    /// padded input rows `yb..yb + hb` of every channel, `pw` wide (padded coordinates: output
    /// row y reads padded rows y..y + 3), as [`Self::forward`] makes them.
    #[target_feature(enable = "avx512f")]
    unsafe fn rows_avx512(
        &self,
        out: Shared,
        xp: &[f32],
        [h, w, pw, hb, yb]: [usize; 5],
        [y0, y1]: [usize; 2],
    ) {
        let vecs = w.div_ceil(16);
        assert!(
            xp.len() >= self.cin * hb * pw && pw >= 16 * vecs + 2 && yb <= y0 && y1 + 2 <= yb + hb
        );
        for y in y0..y1 {
            for blk in 0..self.cout.div_ceil(CB) {
                let mut v0 = 0;
                // SAFETY: vectors v0.. < vecs, so every load stays in the padded rows (pw ≥
                // 16·vecs + 2) and every store is masked to the row.
                unsafe {
                    while v0 + 3 <= vecs {
                        self.step::<3>(out, xp, [h, w, pw, hb, yb], y, blk, v0);
                        v0 += 3;
                    }
                    match vecs - v0 {
                        2 => self.step::<2>(out, xp, [h, w, pw, hb, yb], y, blk, v0),
                        1 => self.step::<1>(out, xp, [h, w, pw, hb, yb], y, blk, v0),
                        _ => {}
                    }
                }
            }
        }
    }

    /// Output row `y`, channels `8·blk..`, vectors `v0..v0 + NV` of the row.
    ///
    /// # Safety
    /// As [`Self::rows_avx512`], `v0 + NV ≤ ⌈w / 16⌉`.
    #[target_feature(enable = "avx512f")]
    #[inline]
    #[allow(clippy::too_many_arguments)]
    unsafe fn step<const NV: usize>(
        &self,
        out: Shared,
        xp: &[f32],
        [h, w, pw, hb, yb]: [usize; 5],
        y: usize,
        blk: usize,
        v0: usize,
    ) {
        use std::arch::x86_64::*;
        let cin = self.cin;
        let x0 = 16 * v0;
        // SAFETY: offsets inside xp, the packed weights and bias (the caller's contract).
        unsafe {
            let bias: [__m512; CB] =
                std::array::from_fn(|c| _mm512_set1_ps(*self.b.get_unchecked(blk * CB + c)));
            let mut acc: [[__m512; NV]; CB] = std::array::from_fn(|c| [bias[c]; NV]);
            let mut wt = self.w.as_ptr().add(blk * cin * 9 * CB);
            for ci in 0..cin {
                let base = xp.as_ptr().add((ci * hb + y - yb) * pw + x0);
                for dy in 0..3 {
                    for dx in 0..3 {
                        let r = base.add(dy * pw + dx);
                        let xv: [__m512; NV] =
                            std::array::from_fn(|v| _mm512_loadu_ps(r.add(16 * v)));
                        for (c, a) in acc.iter_mut().enumerate() {
                            let wv = _mm512_set1_ps(*wt.add(c));
                            for v in 0..NV {
                                a[v] = _mm512_fmadd_ps(wv, xv[v], a[v]);
                            }
                        }
                        wt = wt.add(CB);
                    }
                }
            }
            let zero = _mm512_setzero_ps();
            for (c, a) in acc.iter().enumerate() {
                let co = blk * CB + c;
                if co >= self.cout {
                    break;
                }
                for (v, &r) in a.iter().enumerate() {
                    let xs = x0 + 16 * v;
                    let mask = ((1u32 << (w - xs).min(16)) - 1) as __mmask16;
                    let r = if self.relu { _mm512_max_ps(r, zero) } else { r };
                    let dst = out.slice((co * h + y) * w + xs, (w - xs).min(16));
                    _mm512_mask_storeu_ps(dst.as_mut_ptr(), mask, r);
                }
            }
        }
    }
}

impl Direct3x3 {
    /// [`Self::rows_avx512`] with AVX2 and FMA.
    ///
    /// # Safety
    /// AVX2 and FMA; otherwise as [`Self::rows_avx512`].
    #[target_feature(enable = "avx2,fma")]
    unsafe fn rows_avx2(
        &self,
        out: Shared,
        xp: &[f32],
        [h, w, pw, hb, yb]: [usize; 5],
        [y0, y1]: [usize; 2],
    ) {
        let vecs = w.div_ceil(8);
        assert!(
            xp.len() >= self.cin * hb * pw && pw >= 8 * vecs + 2 && yb <= y0 && y1 + 2 <= yb + hb
        );
        let halves = self.cout.div_ceil(CB / 2);
        for y in y0..y1 {
            // Steps of 16 pixels, every group of four channels on each (each 8-channel block's
            // weights in two halves): eight sums, two input vectors and a weight broadcast
            // leave registers spare (four channels by 24 pixels filled all sixteen and ran
            // at half the speed; eight by 8 loaded a broadcast per multiply-add).
            let mut v0 = 0;
            while v0 < vecs {
                let nv = (vecs - v0).min(2);
                for half in 0..halves {
                    // SAFETY: vectors v0..v0 + nv ≤ vecs, so every load stays in the padded
                    // rows (pw ≥ 8·vecs + 2) and every store is masked to the row.
                    unsafe {
                        if nv == 2 {
                            self.step_avx2::<2>(out, xp, [h, w, pw, hb, yb], y, half, v0);
                        } else {
                            self.step_avx2::<1>(out, xp, [h, w, pw, hb, yb], y, half, v0);
                        }
                    }
                }
                v0 += nv;
            }
        }
    }

    /// Output row `y`, channels `4·half..4·half + 4`, vectors `v0..v0 + NV` of 8 pixels.
    ///
    /// # Safety
    /// As [`Self::rows_avx2`], `v0 + NV ≤ ⌈w / 8⌉`.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    #[allow(clippy::too_many_arguments)]
    unsafe fn step_avx2<const NV: usize>(
        &self,
        out: Shared,
        xp: &[f32],
        [h, w, pw, hb, yb]: [usize; 5],
        y: usize,
        half: usize,
        v0: usize,
    ) {
        use std::arch::x86_64::*;
        const C: usize = CB / 2;
        let cin = self.cin;
        let (blk, c0) = (half / 2, (half % 2) * C);
        let x0 = 8 * v0;
        // SAFETY: offsets inside xp, the packed weights and bias (the caller's contract).
        unsafe {
            let bias: [__m256; C] =
                std::array::from_fn(|c| _mm256_set1_ps(*self.b.get_unchecked(blk * CB + c0 + c)));
            let mut acc: [[__m256; NV]; C] = std::array::from_fn(|c| [bias[c]; NV]);
            let mut wt = self.w.as_ptr().add(blk * cin * 9 * CB + c0);
            for ci in 0..cin {
                let base = xp.as_ptr().add((ci * hb + y - yb) * pw + x0);
                for dy in 0..3 {
                    for dx in 0..3 {
                        let r = base.add(dy * pw + dx);
                        let xv: [__m256; NV] =
                            std::array::from_fn(|v| _mm256_loadu_ps(r.add(8 * v)));
                        for (c, a) in acc.iter_mut().enumerate() {
                            let wv = _mm256_broadcast_ss(&*wt.add(c));
                            for v in 0..NV {
                                a[v] = _mm256_fmadd_ps(wv, xv[v], a[v]);
                            }
                        }
                        wt = wt.add(CB);
                    }
                }
            }
            let zero = _mm256_setzero_ps();
            let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
            for (c, a) in acc.iter().enumerate() {
                let co = blk * CB + c0 + c;
                if co >= self.cout {
                    break;
                }
                for (v, &r) in a.iter().enumerate() {
                    let xs = x0 + 8 * v;
                    let n = (w - xs).min(8);
                    let r = if self.relu { _mm256_max_ps(r, zero) } else { r };
                    let dst = out.slice((co * h + y) * w + xs, n);
                    if n == 8 {
                        _mm256_storeu_ps(dst.as_mut_ptr(), r);
                    } else {
                        let mask = _mm256_cmpgt_epi32(_mm256_set1_epi32(n as i32), lane);
                        _mm256_maskstore_ps(dst.as_mut_ptr(), mask, r);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::{assert_close, fmap, rand, reference_3x3};
    use super::*;

    #[test]
    fn direct_matches_the_definition() {
        // Every kernel the CPU has, not only the one it picks.
        let isas: Vec<Isa> = Isa::all_available().collect();
        if isas.is_empty() {
            eprintln!("neither AVX-512F nor AVX2: the direct 3x3 kernel is not used here");
        }
        // Channel counts off the 8- and 4-channel steps, widths off the 8-, 16- and 48-pixel steps.
        for (cin, cout, h, w, pad, act) in [
            (6, 8, 9, 37, Pad::Zero, Act::Relu),
            (3, 13, 5, 16, Pad::Reflect, Act::None),
            (16, 32, 12, 50, Pad::Reflect, Act::Relu),
            (8, 5, 2, 2, Pad::Reflect, Act::Relu),
            (24, 16, 7, 96, Pad::Zero, Act::None),
        ] {
            let x = fmap(cin, h, w, 31);
            let k = rand(cout * cin * 9, 32);
            let b = rand(cout, 33);
            let conv = Direct3x3::new(&k, b.clone(), cin, act, pad);
            for &isa in &isas {
                let got = conv.forward_on(&x, isa);
                assert_close(&got, &reference_3x3(&x, &k, &b, act, pad), 5e-5);
            }
        }
    }
}

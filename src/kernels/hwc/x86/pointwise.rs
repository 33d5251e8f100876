//! The AVX-512 and AVX2 bodies of the fused blocks' pointwise products.

use super::super::*;

/// `out[p, co] = relu?(b[co] + Σ_k x[p, k]·w[k, co]) + skip[p, co]` with AVX-512, reading
/// the pixels in place: 64 output channels (four vectors) by six pixels a step, each weight
/// row loaded once for the six and each input broadcast from memory; the channel block
/// outermost, so that its weights stay in cache across all pixels.
///
/// # Safety
/// The CPU has AVX-512F; `x` has `px·cin` values, `out` and `skip` `px·cout`; `w` and `b`
/// are [`PointwiseHwc`]'s packed weights and bias for these sizes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
pub(crate) unsafe fn pointwise_avx512(
    out: &mut [f32],
    x: &[f32],
    w: &[f32],
    b: &[f32],
    skip: Option<&[f32]>,
    [px, cin, cout]: [usize; 3],
    relu: bool,
) {
    pub(crate) const NP: usize = 6;
    if px == 0 {
        return;
    }
    let mut c0 = 0;
    while c0 < cout {
        let nv = (cout - c0).div_ceil(16).min(4);
        let t = PwTile {
            x: x.as_ptr(),
            w: w[c0 * cin..].as_ptr(),
            b: b[c0..].as_ptr(),
            skip: skip.map(|s| s[c0..].as_ptr()),
            out: out[c0..].as_mut_ptr(),
            cin,
            cout,
            lanes_left: cout - c0,
            relu,
        };
        let full = px / NP * NP;
        let mut prefetch = NextWeights {
            next: (c0 + 64 < cout).then(|| {
                let lanes = (cout - c0 - 64).div_ceil(16).min(4) * 16;
                (w[(c0 + 64) * cin..].as_ptr(), (cin * lanes).div_ceil(16))
            }),
            tiles: (full / NP).max(1),
            fetched: 0,
        };
        // SAFETY: pixels `p0..p0+P` < px, channels `c0..c0 + 16·nv` inside the packed
        // weights and bias (stores past cout masked off), as the contract bounds.
        unsafe {
            macro_rules! run {
                ($v:literal) => {{
                    let mut p0 = 0;
                    while p0 < full {
                        t.tile::<NP, $v>(p0);
                        prefetch.after(p0 / NP);
                        p0 += NP;
                    }
                    match px - full {
                        1 => t.tile::<1, $v>(p0),
                        2 => t.tile::<2, $v>(p0),
                        3 => t.tile::<3, $v>(p0),
                        4 => t.tile::<4, $v>(p0),
                        5 => t.tile::<5, $v>(p0),
                        _ => {}
                    }
                }};
            }
            match nv {
                4 => run!(4),
                3 => run!(3),
                2 => run!(2),
                _ => run!(1),
            }
        }
        c0 += 64;
    }
}

/// The operands of [`pointwise_avx512`] for one block of output channels (pointers at its
/// first channel).
#[cfg(target_arch = "x86_64")]
pub(crate) struct PwTile {
    pub(crate) x: *const f32,
    pub(crate) w: *const f32,
    pub(crate) b: *const f32,
    pub(crate) skip: Option<*const f32>,
    pub(crate) out: *mut f32,
    pub(crate) cin: usize,
    pub(crate) cout: usize,
    /// Output channels from the block's first to cout.
    pub(crate) lanes_left: usize,
    pub(crate) relu: bool,
}

#[cfg(target_arch = "x86_64")]
impl PwTile {
    /// Pixels `p0..p0+P`, the block's `16·V` channels (stores clipped to cout).
    ///
    /// # Safety
    /// As [`pointwise_avx512`], with `p0 + P ≤ px`.
    #[target_feature(enable = "avx512f")]
    #[inline]
    pub(crate) unsafe fn tile<const P: usize, const V: usize>(&self, p0: usize) {
        use std::arch::x86_64::*;
        let (cin, cout) = (self.cin, self.cout);
        // SAFETY: as the caller's contract bounds the offsets.
        unsafe {
            let masks: [__mmask16; V] = std::array::from_fn(|v| {
                let left = self.lanes_left.saturating_sub(v * 16).min(16);
                ((1u32 << left) - 1) as __mmask16
            });
            let bias: [__m512; V] = std::array::from_fn(|v| _mm512_loadu_ps(self.b.add(v * 16)));
            let mut acc = [bias; P];
            let xrow: [*const f32; P] = std::array::from_fn(|j| self.x.add((p0 + j) * cin));
            let mut wrow = self.w;
            for k in 0..cin {
                let w: [__m512; V] = std::array::from_fn(|v| _mm512_loadu_ps(wrow.add(v * 16)));
                for j in 0..P {
                    let xv = _mm512_set1_ps(*xrow[j].add(k));
                    for v in 0..V {
                        acc[j][v] = _mm512_fmadd_ps(xv, w[v], acc[j][v]);
                    }
                }
                wrow = wrow.add(16 * V);
            }
            let zero = _mm512_setzero_ps();
            for (j, a) in acc.iter().enumerate() {
                for v in 0..V {
                    let o = (p0 + j) * cout + v * 16;
                    let mut r = if self.relu {
                        _mm512_max_ps(a[v], zero)
                    } else {
                        a[v]
                    };
                    if let Some(sp) = self.skip {
                        r = _mm512_add_ps(r, _mm512_maskz_loadu_ps(masks[v], sp.add(o)));
                    }
                    _mm512_mask_storeu_ps(self.out.add(o), masks[v], r);
                }
            }
        }
    }
}

/// [`pointwise_avx512`] with AVX2 and FMA: 16 output channels (two vectors) by six pixels a
/// step (twelve sums, two weight vectors and a broadcast in the sixteen registers). Against
/// gemm it reads the pixels in place instead of packing them, and fuses bias, ReLU and skip.
///
/// # Safety
/// The CPU has AVX2 and FMA; `x` has `px·cin` values, `out` and `skip` `px·cout`; `w` and `b`
/// are [`PointwiseHwc::pack`]'s for [`Isa::Avx2`] and these sizes.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
pub(crate) unsafe fn pointwise_avx2(
    out: &mut [f32],
    x: &[f32],
    w: &[f32],
    b: &[f32],
    skip: Option<&[f32]>,
    [px, cin, cout]: [usize; 3],
    relu: bool,
) {
    pub(crate) const NP: usize = 6;
    pub(crate) const BW: usize = 16;
    if px == 0 {
        return;
    }
    let mut c0 = 0;
    while c0 < cout {
        let nv = (cout - c0).div_ceil(8).min(2);
        let t = PwTile {
            x: x.as_ptr(),
            w: w[c0 * cin..].as_ptr(),
            b: b[c0..].as_ptr(),
            skip: skip.map(|s| s[c0..].as_ptr()),
            out: out[c0..].as_mut_ptr(),
            cin,
            cout,
            lanes_left: cout - c0,
            relu,
        };
        let full = px / NP * NP;
        let mut prefetch = NextWeights {
            next: (c0 + BW < cout).then(|| {
                let lanes = (cout - c0 - BW).div_ceil(8).min(2) * 8;
                (w[(c0 + BW) * cin..].as_ptr(), (cin * lanes).div_ceil(16))
            }),
            tiles: (full / NP).max(1),
            fetched: 0,
        };
        // SAFETY: pixels `p0..p0+P` < px, channels `c0..c0 + 8·nv` inside the packed
        // weights and bias (stores past cout masked off), as the contract bounds.
        unsafe {
            macro_rules! run {
                ($v:literal) => {{
                    let mut p0 = 0;
                    while p0 < full {
                        t.tile_avx2::<NP, $v>(p0);
                        prefetch.after(p0 / NP);
                        p0 += NP;
                    }
                    match px - full {
                        1 => t.tile_avx2::<1, $v>(p0),
                        2 => t.tile_avx2::<2, $v>(p0),
                        3 => t.tile_avx2::<3, $v>(p0),
                        4 => t.tile_avx2::<4, $v>(p0),
                        5 => t.tile_avx2::<5, $v>(p0),
                        _ => {}
                    }
                }};
            }
            match nv {
                2 => run!(2),
                _ => run!(1),
            }
        }
        c0 += BW;
    }
}

#[cfg(target_arch = "x86_64")]
impl PwTile {
    /// [`Self::tile`] with AVX2: the block's `8·V` channels.
    ///
    /// # Safety
    /// As [`pointwise_avx2`], with `p0 + P ≤ px`.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    pub(crate) unsafe fn tile_avx2<const P: usize, const V: usize>(&self, p0: usize) {
        use std::arch::x86_64::*;
        let (cin, cout) = (self.cin, self.cout);
        // SAFETY: as the caller's contract bounds the offsets.
        unsafe {
            let left: [usize; V] =
                std::array::from_fn(|v| self.lanes_left.saturating_sub(v * 8).min(8));
            let masks: [__m256i; V] = std::array::from_fn(|v| {
                let l = left[v] as i32;
                _mm256_cmpgt_epi32(
                    _mm256_set1_epi32(l),
                    _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7),
                )
            });
            let bias: [__m256; V] = std::array::from_fn(|v| _mm256_loadu_ps(self.b.add(v * 8)));
            let mut acc = [bias; P];
            let xrow: [*const f32; P] = std::array::from_fn(|j| self.x.add((p0 + j) * cin));
            let mut wrow = self.w;
            for k in 0..cin {
                let w: [__m256; V] = std::array::from_fn(|v| _mm256_loadu_ps(wrow.add(v * 8)));
                for j in 0..P {
                    let xv = _mm256_broadcast_ss(&*xrow[j].add(k));
                    for v in 0..V {
                        acc[j][v] = _mm256_fmadd_ps(xv, w[v], acc[j][v]);
                    }
                }
                wrow = wrow.add(8 * V);
            }
            let zero = _mm256_setzero_ps();
            for (j, a) in acc.iter().enumerate() {
                for v in 0..V {
                    let o = (p0 + j) * cout + v * 8;
                    let mut r = if self.relu {
                        _mm256_max_ps(a[v], zero)
                    } else {
                        a[v]
                    };
                    if left[v] == 8 {
                        if let Some(sp) = self.skip {
                            r = _mm256_add_ps(r, _mm256_loadu_ps(sp.add(o)));
                        }
                        _mm256_storeu_ps(self.out.add(o), r);
                    } else {
                        if let Some(sp) = self.skip {
                            r = _mm256_add_ps(r, _mm256_maskload_ps(sp.add(o), masks[v]));
                        }
                        _mm256_maskstore_ps(self.out.add(o), masks[v], r);
                    }
                }
            }
        }
    }
}

//! The encoder's kernels in channels-last layout (`[h, w, c]`): MobileNet's maps get small and
//! deep (7x7 by 960 channels at the end), where a per-channel plane loop spends its time on
//! borders and set-up; channels-last, a depthwise convolution is one vector loop over the
//! channels of each pixel with the nine taps' weights held in registers, and a pointwise one
//! is the same matrix product as in CHW with the operands' strides swapped. Natively with
//! AVX-512 or AVX2 the blocks at 28x28 and up run fused over bands of rows ([`fused_block`]):
//! layer by layer, those are bound by moving maps of up to 3 MiB, not by arithmetic.

#[cfg(target_arch = "x86_64")]
use super::Isa;
use super::{Act, Fmap, recycle, relu, same_padding, scratch};
#[cfg(not(all(target_arch = "wasm32", target_feature = "simd128")))]
use super::{bias_act, matmul_raw, scratch_written};

/// One image's feature map, `[h, w, c]` row-major (channels-last).
#[derive(Debug, Clone, PartialEq)]
pub struct Hwc {
    pub h: usize,
    pub w: usize,
    pub c: usize,
    pub data: Vec<f32>,
}

impl Hwc {
    /// A map whose every value the caller writes (contents unspecified until then).
    fn scratch(h: usize, w: usize, c: usize) -> Self {
        Hwc {
            h,
            w,
            c,
            data: scratch(h * w * c),
        }
    }

    pub fn from_chw(x: &Fmap) -> Hwc {
        let n = x.h * x.w;
        let mut out = Hwc::scratch(x.h, x.w, x.c);
        for (p, px) in out.data.chunks_exact_mut(x.c.max(1)).enumerate() {
            for (c, v) in px.iter_mut().enumerate() {
                *v = x.data[c * n + p];
            }
        }
        out
    }

    pub fn to_chw(&self) -> Fmap {
        let n = self.h * self.w;
        let mut data = vec![0.0; self.data.len()];
        for (p, px) in self.data.chunks_exact(self.c.max(1)).enumerate() {
            for (c, v) in px.iter().enumerate() {
                data[c * n + p] = *v;
            }
        }
        Fmap {
            c: self.c,
            h: self.h,
            w: self.w,
            data,
        }
    }

    /// Global average pooling: one value per channel.
    pub fn mean_pool(&self) -> Vec<f32> {
        let mut sum = vec![0.0f32; self.c];
        for px in self.data.chunks_exact(self.c.max(1)) {
            super::add_assign(&mut sum, px);
        }
        let n = (self.h * self.w) as f32;
        sum.iter_mut().for_each(|v| *v /= n);
        sum
    }
}

impl Drop for Hwc {
    fn drop(&mut self) {
        recycle(std::mem::take(&mut self.data));
    }
}

/// Whether the pointwise products run on `kernels::tiled` (wasm only) (wasm with SIMD128) rather than gemm.
pub(super) const TILED: bool = cfg!(all(target_arch = "wasm32", target_feature = "simd128"));

/// Pointwise convolution (+ bias, activation, skip) on channels-last maps: one matrix product
/// `out[pixels×cout] = x[pixels×cin] · wᵀ`. Natively by the `gemm` crate, then bias, activation
/// and skip in one pass (inside [`fused_block`] by `pointwise_avx512`, which is slower than
/// gemm on the small deep maps it is not used for); in wasm by `kernels::tiled`, which is
/// faster there than gemm's SIMD128.
#[derive(Debug, Clone)]
pub struct PointwiseHwc {
    cout: usize,
    cin: usize,
    /// gemm: `wᵀ`, `[cin, cout]` (its row-major right-hand side); tiled: `w` packed by
    /// `tiled::pack`.
    wt: Vec<f32>,
    /// `[cout]`; tiled: zero-padded to whole tiles.
    b: Vec<f32>,
    act: Act,
    /// The direct kernels' weights and bias ([`Self::pack`] for this CPU's [`Isa`]). Packed
    /// on first use: layers that never run on them (the small deep maps' projections, CPUs
    /// with neither extension) keep one copy of their weights.
    #[cfg(target_arch = "x86_64")]
    packed: std::sync::OnceLock<(Vec<f32>, Vec<f32>)>,
}

impl PointwiseHwc {
    /// `w` as PyTorch stores it, `[cout, cin]`.
    pub fn new(w: &[f32], b: Vec<f32>, act: Act) -> Self {
        let cout = b.len();
        assert!(cout > 0 && w.len().is_multiple_of(cout), "1x1 weights");
        assert!(
            act != Act::Sigmoid,
            "pointwise layers end in ReLU or nothing"
        );
        let cin = w.len() / cout;
        #[cfg(all(target_arch = "wasm32", target_feature = "simd128"))]
        let (wt, b) = (
            super::tiled::pack(cout, cin, |co, ci| w[co * cin + ci]),
            super::tiled::pack_bias(&b),
        );
        #[cfg(not(all(target_arch = "wasm32", target_feature = "simd128")))]
        let wt = {
            let mut wt = vec![0.0; w.len()];
            for co in 0..cout {
                for ci in 0..cin {
                    wt[ci * cout + co] = w[co * cin + ci];
                }
            }
            wt
        };
        PointwiseHwc {
            cout,
            cin,
            wt,
            b,
            act,
            #[cfg(target_arch = "x86_64")]
            packed: std::sync::OnceLock::new(),
        }
    }

    /// The weights and bias packed for `isa`'s kernel, from gemm's `wᵀ`: per block of
    /// [`pw_block`] output channels `[cin][lanes]`, lanes rounded up to whole vectors
    /// (zero past cout), the bias zero-padded to whole vectors.
    #[cfg(target_arch = "x86_64")]
    fn pack(&self, isa: Isa) -> (Vec<f32>, Vec<f32>) {
        let (cin, cout, vl, bw) = (self.cin, self.cout, isa.lanes(), pw_block(isa));
        let mut p = vec![0.0; cin * cout.div_ceil(vl) * vl];
        for c0 in (0..cout).step_by(bw) {
            let lanes = (cout - c0).div_ceil(vl).min(bw / vl) * vl;
            for ci in 0..cin {
                for j in 0..lanes.min(cout - c0) {
                    p[c0 * cin + ci * lanes + j] = self.wt[ci * cout + c0 + j];
                }
            }
        }
        let mut bp = self.b.clone();
        bp.resize(cout.div_ceil(vl) * vl, 0.0);
        (p, bp)
    }

    /// [`Self::forward`] on raw channels-last pixels (`x`: `px·cin`, `out` and `skip`:
    /// `px·cout`) with this CPU's direct kernel ([`Isa::detect`], which must be `Some`): a
    /// band of rows inside [`fused_block`], or a whole map.
    #[cfg(target_arch = "x86_64")]
    fn forward_band(&self, x: &[f32], out: &mut [f32], skip: Option<&[f32]>) {
        let isa = Isa::detect().expect("a direct 1x1 kernel for this CPU");
        let (w, b) = self.packed.get_or_init(|| self.pack(isa));
        self.forward_direct(isa, (w, b), x, out, skip);
    }

    /// [`Self::forward_band`] on `isa`'s kernel (which the CPU must have) with its packing.
    #[cfg(target_arch = "x86_64")]
    fn forward_direct(
        &self,
        isa: Isa,
        (w, b): (&[f32], &[f32]),
        x: &[f32],
        out: &mut [f32],
        skip: Option<&[f32]>,
    ) {
        assert!(isa.available(), "{isa:?} on this CPU");
        let px = x.len() / self.cin;
        let vl = isa.lanes();
        assert!(
            x.len() == px * self.cin
                && out.len() == px * self.cout
                && skip.is_none_or(|s| s.len() == out.len())
                && w.len() == self.cin * self.cout.div_ceil(vl) * vl
                && b.len() == self.cout.div_ceil(vl) * vl,
            "1x1 conv band"
        );
        let dims = [px, self.cin, self.cout];
        let relu = self.act == Act::Relu;
        // SAFETY: the CPU has the kernel's features (asserted) and the assert bounds every
        // operand.
        unsafe {
            match isa {
                Isa::Avx512 => pointwise_avx512(out, x, w, b, skip, dims, relu),
                Isa::Avx2 => pointwise_avx2(out, x, w, b, skip, dims, relu),
            }
        }
    }

    pub fn forward(&self, x: &Hwc, skip: Option<&Hwc>) -> Hwc {
        assert_eq!(x.c, self.cin, "1x1 conv input channels");
        let px = x.h * x.w;
        let skip = skip.map(|s| &s.data[..]);
        if let Some(s) = skip {
            assert_eq!(s.len(), px * self.cout, "skip shape");
        }
        #[cfg(all(target_arch = "wasm32", target_feature = "simd128"))]
        let out = {
            let mut out = Hwc::scratch(x.h, x.w, self.cout);
            super::tiled::matmul_tiled::<super::tiled::Simd128>(super::tiled::Operands {
                out: &mut out.data,
                out_ld: None,
                x: &x.data,
                xs: [self.cin, 1],
                w: &self.wt,
                bias: &self.b,
                skip,
                px,
                cin: self.cin,
                cout: self.cout,
                relu: self.act == Act::Relu,
            });
            out
        };
        // Expansions (few inputs, many outputs) run faster on the direct kernel than on gemm
        // at every map size (the encoder 1-3% faster); with AVX-512 projections' long
        // reductions do not, with AVX2 they do too (Zen 3: 3-18% a layer, the encoder 3-5%).
        #[cfg(target_arch = "x86_64")]
        if Isa::detect().is_some_and(|isa| self.cin < self.cout || isa == Isa::Avx2) {
            let mut out = Hwc::scratch(x.h, x.w, self.cout);
            self.forward_band(&x.data[..px * self.cin], &mut out.data, skip);
            return out;
        }
        #[cfg(not(all(target_arch = "wasm32", target_feature = "simd128")))]
        let out = {
            let n = px * self.cout;
            assert!(x.data.len() >= px * self.cin && self.wt.len() >= self.cin * self.cout);
            // SAFETY: the product writes all px·cout outputs (row-major, row stride cout) and
            // reads only `x` and the weights, whose lengths the assert checks.
            let data = unsafe {
                scratch_written(n, |dst| {
                    if n > 0 {
                        matmul_raw(
                            px,
                            self.cout,
                            self.cin,
                            dst,
                            [self.cout, 1],
                            &x.data,
                            [self.cin, 1],
                            &self.wt,
                            [self.cout, 1],
                        )
                    }
                })
            };
            let mut out = Hwc {
                h: x.h,
                w: x.w,
                c: self.cout,
                data,
            };
            bias_act_skip(&mut out.data, &self.b, self.act, skip);
            out
        };
        out
    }
}

/// An inverted-residual block — expansion 1x1 (optional), depthwise 3x3, projection 1x1, the
/// block's input added when `skip` — over bands of output rows, so that the expanded and
/// depthwise maps (3 MiB at 112x112x64) only ever exist a band at a time, in L2: at the
/// encoder's large maps each layer alone is bound by memory traffic. Consecutive bands share
/// the expanded rows their taps overlap on (kept, not recomputed). `None` where it does not
/// pay or cannot run (neither AVX-512 nor AVX2, maps under 28x28): the caller runs the layers
/// one by one.
#[cfg(target_arch = "x86_64")]
pub fn fused_block(
    expand: Option<&PointwiseHwc>,
    dw: &DepthwiseHwc,
    project: &PointwiseHwc,
    x: &Hwc,
    skip: bool,
) -> Option<Hwc> {
    // Bands of 128 KiB of expanded rows: 128 and 256 timed alike here (2 MiB of L2), and
    // smaller leaves room on CPUs with less.
    (x.h * x.w >= 784 && Isa::detect().is_some())
        .then(|| fused_bands(expand, dw, project, x, skip, 128 << 10))
}

/// [`fused_block`] with bands of about `band_bytes` of expanded rows (at least three rows).
#[cfg(target_arch = "x86_64")]
fn fused_bands(
    expand: Option<&PointwiseHwc>,
    dw: &DepthwiseHwc,
    project: &PointwiseHwc,
    x: &Hwc,
    skip: bool,
    band_bytes: usize,
) -> Hwc {
    let (h, w, cin) = (x.h, x.w, x.c);
    let ce = dw.b.len();
    let s = dw.stride;
    let (oh, ow) = (h.div_ceil(s), w.div_ceil(s));
    assert!(
        expand.map_or(cin, |e| {
            assert_eq!(e.cin, cin, "expansion input channels");
            e.cout
        }) == ce
            && project.cin == ce,
        "block channels"
    );
    if skip {
        assert!(s == 1 && project.cout == cin, "a skip needs equal shapes");
    }
    let [pt, _, _, _] = same_padding(h, w, 3, s);
    let row = w * ce;
    let rows_in = (band_bytes / (4 * row)).max(3);
    let band = (rows_in - 3) / s + 1;
    let mut out = Hwc::scratch(oh, ow, project.cout);
    let mut ebuf = match expand {
        Some(_) => scratch(((band - 1) * s + 3) * row),
        None => Vec::new(),
    };
    let mut dbuf = scratch(band * ow * ce);
    // Expanded rows [have.0, have.1) of the map, held at the start of `ebuf`.
    let mut have = (0, 0);
    let mut oy0 = 0;
    while oy0 < oh {
        let oy1 = (oy0 + band).min(oh);
        let need0 = (oy0 * s).saturating_sub(pt);
        let need1 = ((oy1 - 1) * s + 3).saturating_sub(pt).min(h);
        let rows: &[f32] = match expand {
            Some(e) => {
                let keep0 = need0.clamp(have.0, have.1);
                ebuf.copy_within((keep0 - have.0) * row..(have.1 - have.0) * row, 0);
                let from = have.1.max(need0);
                e.forward_band(
                    &x.data[from * w * cin..need1 * w * cin],
                    &mut ebuf[(from - need0) * row..(need1 - need0) * row],
                    None,
                );
                have = (need0, need1);
                &ebuf[..(need1 - need0) * row]
            }
            None => &x.data[need0 * row..need1 * row],
        };
        let d = &mut dbuf[..(oy1 - oy0) * ow * ce];
        dw.forward_rows(rows, need0, [h, w], oy0..oy1, d);
        let pc = project.cout;
        project.forward_band(
            d,
            &mut out.data[oy0 * ow * pc..oy1 * ow * pc],
            skip.then(|| &x.data[oy0 * w * cin..oy1 * w * cin]),
        );
        oy0 = oy1;
    }
    recycle(ebuf);
    recycle(dbuf);
    out
}

/// Output channels per block of the direct 1x1 kernels: as many vectors as six pixels' sums
/// keep in registers.
#[cfg(target_arch = "x86_64")]
fn pw_block(isa: Isa) -> usize {
    match isa {
        Isa::Avx512 => 64,
        Isa::Avx2 => 16,
    }
}

/// Prefetches, a share per tile, the next block's weights (`lines` cache lines from `next`)
/// towards L2 while this block runs: in the network the weights come from L3 (tens of MB a
/// forward pass), and the small deep maps have few tiles to hide that in.
#[cfg(target_arch = "x86_64")]
struct NextWeights {
    next: Option<(*const f32, usize)>,
    tiles: usize,
    fetched: usize,
}

#[cfg(target_arch = "x86_64")]
impl NextWeights {
    /// After tile `tile` of `tiles`.
    fn after(&mut self, tile: usize) {
        if let Some((ptr, lines)) = self.next {
            let upto = lines * (tile + 1) / self.tiles;
            while self.fetched < upto {
                // SAFETY: a prefetch has no effect on memory; the address is inside the
                // weights (`lines` lines from `ptr`).
                unsafe {
                    use std::arch::x86_64::{_MM_HINT_T1, _mm_prefetch};
                    _mm_prefetch::<_MM_HINT_T1>(ptr.add(self.fetched * 16) as *const i8);
                }
                self.fetched += 1;
            }
        }
    }
}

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
unsafe fn pointwise_avx512(
    out: &mut [f32],
    x: &[f32],
    w: &[f32],
    b: &[f32],
    skip: Option<&[f32]>,
    [px, cin, cout]: [usize; 3],
    relu: bool,
) {
    const NP: usize = 6;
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
struct PwTile {
    x: *const f32,
    w: *const f32,
    b: *const f32,
    skip: Option<*const f32>,
    out: *mut f32,
    cin: usize,
    cout: usize,
    /// Output channels from the block's first to cout.
    lanes_left: usize,
    relu: bool,
}

#[cfg(target_arch = "x86_64")]
impl PwTile {
    /// Pixels `p0..p0+P`, the block's `16·V` channels (stores clipped to cout).
    ///
    /// # Safety
    /// As [`pointwise_avx512`], with `p0 + P ≤ px`.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn tile<const P: usize, const V: usize>(&self, p0: usize) {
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
unsafe fn pointwise_avx2(
    out: &mut [f32],
    x: &[f32],
    w: &[f32],
    b: &[f32],
    skip: Option<&[f32]>,
    [px, cin, cout]: [usize; 3],
    relu: bool,
) {
    const NP: usize = 6;
    const BW: usize = 16;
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
    unsafe fn tile_avx2<const P: usize, const V: usize>(&self, p0: usize) {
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

/// Depthwise 3x3 convolution, TensorFlow 'SAME' padding, stride 1 or 2, fused bias + ReLU, on
/// channels-last maps.
#[derive(Debug, Clone)]
pub struct DepthwiseHwc {
    stride: usize,
    /// `[9, c]`: tap-major, so that one tap's weights for a run of channels are contiguous.
    w: Vec<f32>,
    b: Vec<f32>,
    relu: bool,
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
    fn forward_rows(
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
                        px.iter_mut()
                            .zip(&self.b)
                            .for_each(|(o, &b)| *o = if self.relu { super::relu(b) } else { b });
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
struct Taps {
    n: usize,
    offs: [usize; 9],
    idx: [usize; 9],
}

/// A run of depthwise outputs that read the same taps: output pixel p reads tap j at
/// `x[p·step + taps.offs[j] ..]`, for `c = bias.len()` channels (`w` is `[9, c]`). The channels
/// go in vector steps with the taps' weights held in registers across the run (explicit SIMD:
/// LLVM's auto-vectoriser split this loop into 2-wide pieces with spills; four pixels side by
/// side spilled too and ran slower in the encoder), fused multiply-adds where the instruction
/// set has them; the channels left over one at a time. Sums go in tap order.
fn depthwise_run(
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
            out[p * c + ch] = if relu { super::relu(v) } else { v };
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

super::multiversion! {
    /// One output row of [`StemConv`]: pixel `ox` reads tap `t` at `base + ox·s + offs[t]`.
    #[allow(clippy::too_many_arguments)]
    fn stem_row(
        row: &mut [f32],
        padded: &[f32],
        base: usize,
        s: usize,
        offs: &[usize],
        wt: &[f32],
        b: &[f32],
        relu: bool,
    ) {
        let cout = b.len();
        for (ox, px) in row.chunks_exact_mut(cout).enumerate() {
            px.copy_from_slice(b);
            let p = base + ox * s;
            for (t, &o) in offs.iter().enumerate() {
                let v = padded[p + o];
                px.iter_mut().zip(&wt[t * cout..(t + 1) * cout]).for_each(|(a, w)| *a += v * w);
            }
            if relu {
                px.iter_mut().for_each(|v| *v = super::relu(*v));
            }
        }
    }

    /// `v = act(v + b) (+ skip)`, element by element.
    #[cfg(not(all(target_arch = "wasm32", target_feature = "simd128")))]
    fn bias_act_run(v: &mut [f32], b: &[f32], relu: bool, skip: Option<&[f32]>) {
        match (relu, skip) {
            (false, None) => v.iter_mut().zip(b).for_each(|(x, b)| *x += b),
            (true, None) => v.iter_mut().zip(b).for_each(|(x, b)| *x = super::relu(*x + b)),
            (false, Some(s)) => v
                .iter_mut()
                .zip(b.iter().zip(s))
                .for_each(|(x, (b, s))| *x += b + s),
            (true, Some(s)) => v
                .iter_mut()
                .zip(b.iter().zip(s))
                .for_each(|(x, (b, s))| *x = super::relu(*x + b) + s),
        }
    }
}

#[cfg(not(all(target_arch = "wasm32", target_feature = "simd128")))]
/// Per pixel `v += bias`, then the activation, then the skip, over a channels-last buffer: the
/// bias repeated to a run of at least 256 values, so that the vector loop stays long where a
/// pixel has only 16 channels.
fn bias_act_skip(v: &mut [f32], bias: &[f32], act: Act, skip: Option<&[f32]>) {
    let relu = match act {
        Act::None => false,
        Act::Relu => true,
        Act::Sigmoid => return bias_act(v, bias, act),
    };
    let c = bias.len();
    let run_len = 256usize.div_ceil(c) * c;
    let run: Vec<f32> = bias.iter().cycle().take(run_len).copied().collect();
    for (i, chunk) in v.chunks_mut(run_len).enumerate() {
        let s = skip.map(|s| &s[i * run_len..i * run_len + chunk.len()]);
        bias_act_run(chunk, &run[..chunk.len()], relu, s);
    }
}

/// A dense k×k convolution computed directly, tap by tap, from the zero-padded CHW image into a
/// channels-last map, TensorFlow 'SAME' padding: the encoder's 3-channel stem, whose 27-long
/// products are too short for a matrix product (its im2col cost more than the arithmetic).
#[derive(Debug, Clone)]
pub struct StemConv {
    cout: usize,
    cin: usize,
    k: usize,
    stride: usize,
    /// Tap-major `[(ci, ky, kx)][cout]`.
    wt: Vec<f32>,
    b: Vec<f32>,
    act: Act,
}

impl StemConv {
    /// From PyTorch's `[cout, cin, k, k]` weights.
    pub fn new(w: Vec<f32>, b: Vec<f32>, cin: usize, k: usize, stride: usize, act: Act) -> Self {
        let cout = b.len();
        let taps = cin * k * k;
        assert_eq!(w.len(), cout * taps, "conv weights");
        assert!(act != Act::Sigmoid, "the stem ends in ReLU or nothing");
        let mut wt = vec![0.0; w.len()];
        for co in 0..cout {
            for t in 0..taps {
                wt[t * cout + co] = w[co * taps + t];
            }
        }
        StemConv {
            cout,
            cin,
            k,
            stride,
            wt,
            b,
            act,
        }
    }

    pub fn forward(&self, x: &Fmap) -> Hwc {
        assert_eq!(x.c, self.cin, "conv input channels");
        let (k, s, cout) = (self.k, self.stride, self.cout);
        let pads = same_padding(x.h, x.w, k, s);
        let (hp, wp) = (x.h + pads[0] + pads[2], x.w + pads[1] + pads[3]);
        let (oh, ow) = (x.h.div_ceil(s), x.w.div_ceil(s));
        let mut padded = scratch(self.cin * hp * wp);
        for (c, plane) in padded.chunks_exact_mut(hp * wp).enumerate() {
            super::pad_plane(x.plane(c), x.h, x.w, pads, super::Pad::Zero, plane);
        }
        // Where each tap of an output pixel sits, from the pixel's top-left input.
        let offs: Vec<usize> = (0..self.cin)
            .flat_map(|c| (0..k).flat_map(move |ky| (0..k).map(move |kx| (c * hp + ky) * wp + kx)))
            .collect();
        let mut out = Hwc::scratch(oh, ow, cout);
        let relu = self.act == Act::Relu;
        if oh * ow > 0 {
            // Every tap of every output pixel lies inside the padded image.
            let last = ((oh - 1) * wp + ow - 1) * s + offs.last().copied().unwrap_or(0);
            assert!(last < padded.len() && self.wt.len() == offs.len() * cout);
            #[cfg(target_arch = "x86_64")]
            let (avx512, avx2) = (
                cout == 16 && std::is_x86_feature_detected!("avx512f"),
                cout == 16
                    && std::is_x86_feature_detected!("avx2")
                    && std::is_x86_feature_detected!("fma"),
            );
            for (oy, row) in out.data.chunks_exact_mut(ow * cout).enumerate() {
                let base = oy * s * wp;
                #[cfg(target_arch = "x86_64")]
                if avx512 {
                    // SAFETY: AVX-512F is present, cout is 16 and the assert above bounds
                    // every tap of every pixel of the row.
                    unsafe {
                        stem_row16_avx512(row, &padded, base, s, &offs, &self.wt, &self.b, relu)
                    };
                    continue;
                } else if avx2 {
                    // SAFETY: AVX2 and FMA are present, the rest as above.
                    unsafe {
                        stem_row16_avx2(row, &padded, base, s, &offs, &self.wt, &self.b, relu)
                    };
                    continue;
                }
                stem_row(row, &padded, base, s, &offs, &self.wt, &self.b, relu);
            }
        }
        recycle(padded);
        out
    }
}

/// [`stem_row`] for 16 output channels with AVX-512: eight pixels at a time (eight
/// independent sums; with four the stem took 0.17 ms a branch, with eight 0.14), each tap's
/// weights loaded once for the eight; the row's last pixels four, then one, at a time.
///
/// # Safety
/// The CPU has AVX-512F; `b` has 16 values, `wt` 16 per tap, and every
/// `base + ox·s + offs[t]` of the row's pixels is inside `padded`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn stem_row16_avx512(
    row: &mut [f32],
    padded: &[f32],
    base: usize,
    s: usize,
    offs: &[usize],
    wt: &[f32],
    b: &[f32],
    relu: bool,
) {
    let ow = row.len() / 16;
    let mut ox = 0;
    // SAFETY: as the function's contract bounds them (each call writes pixels ox..ox+N).
    unsafe {
        while ox + 8 <= ow {
            stem_pixels16::<8>(row, padded, base, s, offs, wt, b, relu, ox);
            ox += 8;
        }
        while ox + 4 <= ow {
            stem_pixels16::<4>(row, padded, base, s, offs, wt, b, relu, ox);
            ox += 4;
        }
        while ox < ow {
            stem_pixels16::<1>(row, padded, base, s, offs, wt, b, relu, ox);
            ox += 1;
        }
    }
}

/// `N` pixels of [`stem_row16_avx512`] from pixel `ox` on.
///
/// # Safety
/// As [`stem_row16_avx512`], for pixels `ox..ox + N` of the row.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn stem_pixels16<const N: usize>(
    row: &mut [f32],
    padded: &[f32],
    base: usize,
    s: usize,
    offs: &[usize],
    wt: &[f32],
    b: &[f32],
    relu: bool,
    ox: usize,
) {
    use std::arch::x86_64::*;
    let (xp, wp, op) = (
        padded[base + ox * s..].as_ptr(),
        wt.as_ptr(),
        row.as_mut_ptr(),
    );
    // SAFETY: as the function's contract bounds them.
    unsafe {
        let mut acc = [_mm512_loadu_ps(b.as_ptr()); N];
        for (t, &o) in offs.iter().enumerate() {
            let w = _mm512_loadu_ps(wp.add(t * 16));
            for (j, a) in acc.iter_mut().enumerate() {
                let v = _mm512_set1_ps(*xp.add(j * s + o));
                *a = _mm512_fmadd_ps(v, w, *a);
            }
        }
        let zero = _mm512_setzero_ps();
        for (j, a) in acc.iter().enumerate() {
            let v = if relu { _mm512_max_ps(*a, zero) } else { *a };
            _mm512_storeu_ps(op.add((ox + j) * 16), v);
        }
    }
}

/// [`stem_row16_avx512`] with AVX2 and FMA (CPUs without AVX-512: AMD before Zen 4, most
/// Intel laptops): a pixel's 16 outputs in two 8-lane vectors, four pixels at a time (eight
/// independent sums, two weight vectors and a broadcast in the sixteen registers), then one.
/// The compiler's vectorised [`stem_row`] broadcast every tap of every pixel through memory:
/// 1.5 ms a branch on a Zen 3 core, a fifth of the encoder.
///
/// # Safety
/// The CPU has AVX2 and FMA; otherwise as [`stem_row16_avx512`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn stem_row16_avx2(
    row: &mut [f32],
    padded: &[f32],
    base: usize,
    s: usize,
    offs: &[usize],
    wt: &[f32],
    b: &[f32],
    relu: bool,
) {
    let ow = row.len() / 16;
    let mut ox = 0;
    // SAFETY: as the function's contract bounds them (each call writes pixels ox..ox+N).
    unsafe {
        while ox + 4 <= ow {
            stem_pixels16_avx2::<4>(row, padded, base, s, offs, wt, b, relu, ox);
            ox += 4;
        }
        while ox < ow {
            stem_pixels16_avx2::<1>(row, padded, base, s, offs, wt, b, relu, ox);
            ox += 1;
        }
    }
}

/// `N` pixels of [`stem_row16_avx2`] from pixel `ox` on.
///
/// # Safety
/// As [`stem_row16_avx2`], for pixels `ox..ox + N` of the row.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
#[allow(clippy::too_many_arguments)]
unsafe fn stem_pixels16_avx2<const N: usize>(
    row: &mut [f32],
    padded: &[f32],
    base: usize,
    s: usize,
    offs: &[usize],
    wt: &[f32],
    b: &[f32],
    relu: bool,
    ox: usize,
) {
    use std::arch::x86_64::*;
    let (xp, wp, op) = (
        padded[base + ox * s..].as_ptr(),
        wt.as_ptr(),
        row.as_mut_ptr(),
    );
    // SAFETY: as the function's contract bounds them.
    unsafe {
        let (b0, b1) = (
            _mm256_loadu_ps(b.as_ptr()),
            _mm256_loadu_ps(b.as_ptr().add(8)),
        );
        let mut acc = [(b0, b1); N];
        for (t, &o) in offs.iter().enumerate() {
            let w0 = _mm256_loadu_ps(wp.add(t * 16));
            let w1 = _mm256_loadu_ps(wp.add(t * 16 + 8));
            for (j, (a0, a1)) in acc.iter_mut().enumerate() {
                let v = _mm256_broadcast_ss(&*xp.add(j * s + o));
                *a0 = _mm256_fmadd_ps(v, w0, *a0);
                *a1 = _mm256_fmadd_ps(v, w1, *a1);
            }
        }
        let zero = _mm256_setzero_ps();
        for (j, (a0, a1)) in acc.iter().enumerate() {
            let (v0, v1) = if relu {
                (_mm256_max_ps(*a0, zero), _mm256_max_ps(*a1, zero))
            } else {
                (*a0, *a1)
            };
            _mm256_storeu_ps(op.add((ox + j) * 16), v0);
            _mm256_storeu_ps(op.add((ox + j) * 16 + 8), v1);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::{assert_close, fmap, rand, reference_conv, relu as relu_map};
    use super::super::{Pad, same_padding};
    use super::*;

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
                    let got = PointwiseHwc::new(&w, b.clone(), act)
                        .forward(&Hwc::from_chw(&x), s.as_ref());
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
                        conv.forward_direct(
                            isa,
                            (&pw, &pb),
                            &Hwc::from_chw(&x).data,
                            &mut got.data,
                            s,
                        );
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
            let mut want =
                reference_conv(&x, &wt, &b, 3, s, same_padding(h, w, 3, s), Pad::Zero, 1);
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
                .flat_map(|c| {
                    (0..k).flat_map(move |ky| (0..k).map(move |kx| (c * hp + ky) * wp + kx))
                })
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
}

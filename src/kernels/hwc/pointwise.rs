//! Pointwise convolution on channels-last maps.

use super::*;

/// Pointwise convolution (+ bias, activation, skip) on channels-last maps: one matrix product
/// `out[pixels×cout] = x[pixels×cin] · wᵀ`. Natively by the `gemm` crate, then bias, activation
/// and skip in one pass (inside [`fused_block`] by `pointwise_avx512`, which is slower than
/// gemm on the small deep maps it is not used for); in wasm by `kernels::tiled`, which is
/// faster there than gemm's SIMD128.
#[derive(Debug, Clone)]
pub struct PointwiseHwc {
    pub(crate) cout: usize,
    pub(crate) cin: usize,
    /// gemm: `wᵀ`, `[cin, cout]` (its row-major right-hand side); tiled: `w` packed by
    /// `tiled::pack`.
    pub(crate) wt: Vec<f32>,
    /// `[cout]`; tiled: zero-padded to whole tiles.
    pub(crate) b: Vec<f32>,
    pub(crate) act: Act,
    /// The direct kernels' weights and bias ([`Self::pack`] for this CPU's [`Isa`]). Packed
    /// on first use: layers that never run on them (the small deep maps' projections, CPUs
    /// with neither extension) keep one copy of their weights.
    #[cfg(target_arch = "x86_64")]
    pub(crate) packed: std::sync::OnceLock<(Vec<f32>, Vec<f32>)>,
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
            crate::kernels::tiled::pack(cout, cin, |co, ci| w[co * cin + ci]),
            crate::kernels::tiled::pack_bias(&b),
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
    pub(crate) fn pack(&self, isa: Isa) -> (Vec<f32>, Vec<f32>) {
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
    pub(crate) fn forward_band(&self, x: &[f32], out: &mut [f32], skip: Option<&[f32]>) {
        let isa = Isa::detect().expect("a direct 1x1 kernel for this CPU");
        let (w, b) = self.packed.get_or_init(|| self.pack(isa));
        self.forward_direct(isa, (w, b), x, out, skip);
    }

    /// [`Self::forward_band`] on `isa`'s kernel (which the CPU must have) with its packing.
    #[cfg(target_arch = "x86_64")]
    pub(crate) fn forward_direct(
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
            crate::kernels::tiled::matmul_tiled::<crate::kernels::tiled::Simd128>(
                crate::kernels::tiled::Operands {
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
                },
            );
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

#[cfg(not(all(target_arch = "wasm32", target_feature = "simd128")))]
/// Per pixel `v += bias`, then the activation, then the skip, over a channels-last buffer: the
/// bias repeated to a run of at least 256 values, so that the vector loop stays long where a
/// pixel has only 16 channels.
pub(crate) fn bias_act_skip(v: &mut [f32], bias: &[f32], act: Act, skip: Option<&[f32]>) {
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

//! The encoder's first layer (3 → 16 channels, 3x3 stride 2) on channels-last maps.

use super::*;

crate::kernels::multiversion! {
    /// One output row of [`StemConv`]: pixel `ox` reads tap `t` at `base + ox·s + offs[t]`.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn stem_row(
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
                px.iter_mut().for_each(|v| *v = crate::kernels::relu(*v));
            }
        }
    }

    /// `v = act(v + b) (+ skip)`, element by element.
    #[cfg(not(all(target_arch = "wasm32", target_feature = "simd128")))]
    pub(crate) fn bias_act_run(v: &mut [f32], b: &[f32], relu: bool, skip: Option<&[f32]>) {
        match (relu, skip) {
            (false, None) => v.iter_mut().zip(b).for_each(|(x, b)| *x += b),
            (true, None) => v.iter_mut().zip(b).for_each(|(x, b)| *x = crate::kernels::relu(*x + b)),
            (false, Some(s)) => v
                .iter_mut()
                .zip(b.iter().zip(s))
                .for_each(|(x, (b, s))| *x += b + s),
            (true, Some(s)) => v
                .iter_mut()
                .zip(b.iter().zip(s))
                .for_each(|(x, (b, s))| *x = crate::kernels::relu(*x + b) + s),
        }
    }
}

/// A dense k×k convolution computed directly, tap by tap, from the zero-padded CHW image into a
/// channels-last map, TensorFlow 'SAME' padding: the encoder's 3-channel stem, whose 27-long
/// products are too short for a matrix product (its im2col cost more than the arithmetic).
#[derive(Debug, Clone)]
pub struct StemConv {
    pub(crate) cout: usize,
    pub(crate) cin: usize,
    pub(crate) k: usize,
    pub(crate) stride: usize,
    /// Tap-major `[(ci, ky, kx)][cout]`.
    pub(crate) wt: Vec<f32>,
    pub(crate) b: Vec<f32>,
    pub(crate) act: Act,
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
            crate::kernels::pad_plane(x.plane(c), x.h, x.w, pads, crate::kernels::Pad::Zero, plane);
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

//! The translator's 2x2 stride-2 transposed convolution on CHW maps.

use crate::kernels::*;

/// `ConvTranspose2d(cin, cout, 2, stride=2)`: four matrix products, one per output phase.
#[derive(Debug, Clone)]
pub struct ConvTranspose2x2 {
    pub(crate) cout: usize,
    pub(crate) cin: usize,
    /// `[4 (dy·2+dx), cout, cin]`
    pub(crate) w: Weights,
    pub(crate) b: Vec<f32>,
}

impl ConvTranspose2x2 {
    /// `w`: `[cin, cout, 2, 2]` (PyTorch layout).
    pub fn new(w: &[f32], b: Vec<f32>, cin: usize) -> Self {
        let cout = b.len();
        assert_eq!(w.len(), cin * cout * 4, "transposed conv weights");
        let mut t = vec![0.0; 4 * cout * cin];
        for ci in 0..cin {
            for co in 0..cout {
                for p in 0..4 {
                    t[(p * cout + co) * cin + ci] = w[(ci * cout + co) * 4 + p];
                }
            }
        }
        ConvTranspose2x2 {
            cout,
            cin,
            w: Weights::new(4 * cout, cin, t),
            b,
        }
    }

    pub fn forward(&self, x: &Fmap) -> Fmap {
        let mut out = Fmap::scratch(self.cout, 2 * x.h, 2 * x.w);
        self.forward_into(x, &mut out.data, None);
        out
    }

    /// `torch.cat([self(x), skip], dim=1)` without a copy of the result: it is written
    /// straight into the concatenation (the U-Net's decoder inputs).
    pub fn forward_concat(&self, x: &Fmap, skip: &Fmap) -> Fmap {
        let (oh, ow) = (2 * x.h, 2 * x.w);
        assert_eq!((skip.h, skip.w), (oh, ow), "concat of unequal maps");
        let mut out = Fmap::scratch(self.cout + skip.c, oh, ow);
        self.forward_into(x, &mut out.data, Some(skip));
        out
    }

    /// Into the first `cout` planes of `out`, and `skip` (if any) into the planes after them.
    pub(crate) fn forward_into(&self, x: &Fmap, out: &mut [f32], skip: Option<&Fmap>) {
        assert_eq!(x.c, self.cin, "transposed conv input channels");
        let (hw, cout) = (x.h * x.w, self.cout);
        let (oh, ow) = (2 * x.h, 2 * x.w);
        let planes = cout + skip.map_or(0, |s| s.c);
        assert_eq!(out.len(), planes * oh * ow, "transposed conv output");
        let o = Shared::new(out);
        // Bands of input rows side by side, each its own output rows of every plane: the four
        // phases stacked as one [4·cout, cin] · [cin, band] product, interleaved, and the
        // band's rows of the skip copied after them.
        for_each_row_band(x.h, |y0, y1| {
            let n = (y1 - y0) * x.w;
            let phases = self.w.product_cols(&x.data[y0 * x.w..], hw, n);
            for co in 0..cout {
                let bias = self.b[co];
                // SAFETY: output rows 2·y0..2·y1 of each plane are this band's alone.
                let dst = unsafe { o.slice((co * oh + 2 * y0) * ow, 2 * (y1 - y0) * ow) };
                for y in 0..y1 - y0 {
                    for dy in 0..2 {
                        let a = &phases[((2 * dy) * cout + co) * n + y * x.w..][..x.w];
                        let b = &phases[((2 * dy + 1) * cout + co) * n + y * x.w..][..x.w];
                        interleave(&mut dst[(2 * y + dy) * ow..][..ow], a, b, bias);
                    }
                }
            }
            recycle(phases);
            for (c, plane) in skip
                .map_or(&[][..], |s| &s.data[..])
                .chunks_exact(oh * ow)
                .enumerate()
            {
                let span = 2 * y0 * ow..2 * y1 * ow;
                // SAFETY: as above.
                let dst = unsafe { o.slice((cout + c) * oh * ow + span.start, span.len()) };
                dst.copy_from_slice(&plane[span]);
            }
        });
    }
}

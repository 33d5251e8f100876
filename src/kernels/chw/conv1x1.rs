//! Pointwise convolution on CHW maps: one matrix product over the plane.

use crate::kernels::*;

/// Pointwise convolution (+ bias, activation, skip): a matrix product over the plane.
#[derive(Debug, Clone)]
pub struct Conv1x1 {
    pub(crate) cout: usize,
    pub(crate) cin: usize,
    /// `[cout, cin]`
    pub(crate) w: Weights,
    pub(crate) b: Vec<f32>,
    pub(crate) act: Act,
}

impl Conv1x1 {
    pub fn new(w: Vec<f32>, b: Vec<f32>, act: Act) -> Self {
        let cout = b.len();
        assert!(cout > 0 && w.len().is_multiple_of(cout), "1x1 weights");
        let cin = w.len() / cout;
        Conv1x1 {
            cout,
            cin,
            w: Weights::new(cout, cin, w),
            b,
            act,
        }
    }

    pub fn forward(&self, x: &Fmap, skip: Option<&Fmap>) -> Fmap {
        assert_eq!(x.c, self.cin, "1x1 conv input channels");
        let (hw, w) = (x.h * x.w, x.w);
        let mut out = Fmap::scratch(self.cout, x.h, x.w);
        let o = Shared::new(&mut out.data);
        // Bands of rows side by side: the product of each band's columns, then its epilogue.
        for_each_row_band(x.h, |y0, y1| {
            let n = (y1 - y0) * w;
            let part = self.w.product_cols(&x.data[y0 * w..], hw, n);
            for (c, v) in part.chunks_exact(n).enumerate() {
                // SAFETY: rows y0..y1 of plane c are this band's alone.
                let dst = unsafe { o.slice(c * hw + y0 * w, n) };
                dst.copy_from_slice(v);
                let s = skip.map(|s| &s.plane(c)[y0 * w..y1 * w]);
                epilogue(dst, self.b[c], self.act, s);
            }
            recycle(part);
        });
        out
    }
}

//! A fully connected layer (the encoder's heads).

use super::*;

/// `y = x · W + b` with burn's `[d_in, d_out]` weight layout.
#[derive(Debug, Clone)]
pub struct Dense {
    pub(crate) d_in: usize,
    pub(crate) d_out: usize,
    pub(crate) w: Vec<f32>,
    pub(crate) b: Vec<f32>,
}

impl Dense {
    pub fn new(w: Vec<f32>, b: Vec<f32>) -> Self {
        let d_out = b.len();
        assert!(d_out > 0 && w.len().is_multiple_of(d_out), "linear weights");
        Dense {
            d_in: w.len() / d_out,
            d_out,
            w,
            b,
        }
    }

    pub fn forward(&self, x: &[f32]) -> Vec<f32> {
        assert_eq!(x.len(), self.d_in, "linear input");
        let mut y = self.b.clone();
        for (xi, row) in x.iter().zip(self.w.chunks_exact(self.d_out)) {
            axpy(&mut y, *xi, row);
        }
        y
    }
}

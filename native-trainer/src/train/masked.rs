//! SMIRK's masked photos, the translator's second input (the official
//! `src/utils/masking.py`): the face hole cut by the hull and the render, plus pixels moved
//! along the mesh from one face to another.

use rand_chacha::ChaCha8Rng;

use smirk::error::Result;
use smirk::image::mask::{self, MaskingNoise};

use super::Trainer;
use crate::data::Batch;

/// Where a batch's extra points are sampled and moved (host copies).
pub(super) struct MaskInputs<'a> {
    /// Screen-space vertices (`len x V x 3`) the points are sampled on.
    pub from: &'a [f32],
    /// The same vertices where the points move to (`from` itself in the reconstruction path).
    pub to: &'a [f32],
    /// The renders' masks, `len x S x S`.
    pub rendered: &'a [f32],
    pub noise: MaskingNoise,
}

impl Trainer {
    /// SMIRK's masked images for a batch (host): the hull hole dilated and cut by the render,
    /// plus mesh-sampled "extra points" moved from `from` to `to` screen vertices.
    pub(super) fn masked_images(
        &self,
        batch: &Batch,
        m: &MaskInputs,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<f32>> {
        let (s, n) = (batch.size, batch.len);
        let v3 = m.from.len() / n;
        let count = mask::num_sample_points(self.cfg.train.mask_ratio as f32, s);
        let mut out = Vec::with_capacity(n * 3 * s * s);
        for i in 0..n {
            let (a, b) = (&m.from[i * v3..(i + 1) * v3], &m.to[i * v3..(i + 1) * v3]);
            let img = &batch.images[i * 3 * s * s..(i + 1) * 3 * s * s];
            let weights = mask::sampling_weights(a, &self.faces, &self.region_weights)?;
            let samples = match mask::sample_mesh_points(&weights, count, rng) {
                Ok(x) => x,
                Err(_) => mask::MeshSamples {
                    faces: vec![],
                    bary: vec![],
                },
            };
            let p1 = mask::locate_points(a, &self.faces, &samples, s)?;
            let p2 = mask::locate_points(b, &self.faces, &samples, s)?;
            let extra = mask::transfer_pixels(img, s, &p1, &p2)?;
            let hull = &batch.hull_masks[i * s * s..(i + 1) * s * s];
            let rmask = &m.rendered[i * s * s..(i + 1) * s * s];
            let hole = mask::face_hole_mask(hull, rmask, s, self.dilation_radius(s))?;
            out.extend(mask::masked_image(img, &hole, &extra, s, m.noise, rng)?);
        }
        Ok(out)
    }

    /// The hull dilation radius, given for 224 px, scaled to the crop size.
    fn dilation_radius(&self, size: usize) -> usize {
        ((self.cfg.train.mask_dilation_radius * size) as f64 / 224.0).round() as usize
    }
}

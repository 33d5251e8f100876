//! The render handed to the translator on the GPU, without a trip through the host.

use super::edit::Translated;
use super::reconstruct::Placed;
use super::*;

impl Smirk {
    /// The GPU rasterizer, when the render can be handed to the translator on the device: the
    /// networks run on burn's cubecl backend (here: burn-wgpu), which the renderer must share.
    #[cfg(feature = "wgpu")]
    pub(super) fn device_render(&self) -> Option<&crate::render::gpu::GpuRenderer> {
        let on_cube = matches!(
            self.device.as_dispatch(),
            burn::backend::DispatchDevice::Cube(_)
        );
        self.gpu_render.as_ref().filter(|_| on_cube)
    }

    /// [`Self::render_and_translate`] on the device (see there).
    #[cfg(feature = "wgpu")]
    pub(super) async fn translate_on_device(
        &self,
        renderer: &crate::render::gpu::GpuRenderer,
        placed: Placed,
        crop_image: &[f32],
        hole: Vec<f32>,
        extra: Vec<f32>,
        (timings, clock): (&mut Timings, &mut Instant),
    ) -> Result<Translated> {
        let t = self.translator.as_ref().expect("checked by callers");
        let s = self.size;
        let (value, drawn) = renderer
            .render_to_tensor(
                &placed.screen_vertices,
                &placed.vertices,
                self.flame.faces(),
                &self.render_triangles,
                s,
                &self.device,
            )
            .await?;
        timings.lap("flame+render", clock);
        let upload = |v: Vec<f32>, c: usize| {
            Tensor::<4>::from_data(TensorData::new(v, [1, c, s, s]), &self.device)
        };
        let (crop, hole, extra) = (
            upload(crop_image.to_vec(), 3),
            upload(hole, 1),
            upload(extra, 3),
        );
        // As on the host: the render's mask is value ≠ 0, the hole hides it, and the extra
        // points replace the masked photo where they are > 0 (the same products of 0s and 1s).
        let rendered = value.clone().not_equal_elem(0.0).float();
        let hole = hole * rendered.neg().add_scalar(1.0);
        let masked = (crop * hole).mask_where(extra.clone().greater_elem(0.0), extra);
        let input = Tensor::cat(vec![value.repeat_dim(1, 3), masked.clone()], 1);
        timings.lap("mask", clock);
        let synth = t.forward(input)?;
        // One readback for both pictures, then the render's (already drawn) for the caller.
        let both = host(Tensor::cat(vec![masked, synth], 1)).await?;
        let render = drawn.read().await?;
        timings.lap("translator", clock);
        let (masked, synth) = both.split_at(3 * s * s);
        Ok(Translated {
            posed: placed.with_render(render),
            masked: masked.to_vec(),
            synth: synth.to_vec(),
        })
    }
}

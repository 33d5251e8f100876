//! Parameters → photo: the render of new parameters, the translator's masked input and its
//! re-synthesis.

use super::reconstruct::Placed;
use super::*;

/// A render with the translator's input and output for it.
pub(super) struct Translated {
    pub(super) posed: Posed,
    pub(super) masked: Vec<f32>,
    pub(super) synth: Vec<f32>,
}

/// The result of an edit.
#[derive(Debug, Clone)]
pub struct Edit {
    pub posed: Posed,
    pub masked: Vec<f32>,
    pub synth: Vec<f32>,
    /// Milliseconds per stage (see [`Timings`]).
    pub timings: Timings,
}

/// What an edit needs of its reconstruction ([`Reconstruction::edit_base`]): the crop, the
/// points its hull mask was built from (crop pixels) and the posed mesh's screen vertices.
#[derive(Debug, Clone, Copy)]
pub struct EditBase<'a> {
    pub crop_image: &'a [f32],
    pub hull_points: &'a [[f32; 2]],
    pub screen_vertices: &'a [f32],
}

impl Smirk {
    /// Re-synthesise the photo of `recon` with new parameters (the cycle path's pixel transfer).
    pub fn edit(
        &self,
        recon: &Reconstruction,
        params: &FaceParams,
        mask: MaskOptions,
    ) -> Result<Edit> {
        run(self.edit_async(recon, params, mask))
    }

    /// [`Self::edit`], awaiting readbacks.
    pub async fn edit_async(
        &self,
        recon: &Reconstruction,
        params: &FaceParams,
        mask: MaskOptions,
    ) -> Result<Edit> {
        self.edit_base_async(recon.edit_base(), params, mask).await
    }

    /// The edit as the whole photo (opaque RGBA bytes, the photo's size): [`Edit::synth`], its
    /// colours matched to the crop's, pasted back through `crop` (the reconstruction's) under
    /// a feathered mask of what the edit changed in the face
    /// ([`crate::image::compose::edit_alpha`]; `params` are the unedited parameters, whose
    /// render it is compared with). Every photo pixel the mask does not reach keeps its bytes.
    pub fn edit_photo_rgba8<'a>(
        &self,
        photo: impl Into<Photo<'a>>,
        crop: &CropTransform,
        base: EditBase<'_>,
        params: &FaceParams,
        edit: &Edit,
    ) -> Result<Vec<u8>> {
        run(self.edit_photo_rgba8_async(photo.into(), crop, base, params, edit))
    }

    /// [`Self::edit_photo_rgba8`], awaiting readbacks.
    pub async fn edit_photo_rgba8_async(
        &self,
        photo: Photo<'_>,
        crop: &CropTransform,
        base: EditBase<'_>,
        params: &FaceParams,
        edit: &Edit,
    ) -> Result<Vec<u8>> {
        use crate::image::compose;
        let before = self.pose_async(params).await?.render;
        let alpha = compose::edit_alpha(base.hull_points, &before, &edit.posed.render, self.size)?;
        let synth = compose::match_colours(&edit.synth, base.crop_image, &alpha, self.size)?;
        crop::paste_to_rgba8(photo, &synth, &alpha, self.size, crop)
    }

    /// [`Self::edit`] from what an edit needs of its reconstruction ([`Self::edit_base_async`]).
    pub fn edit_base(
        &self,
        recon: EditBase<'_>,
        params: &FaceParams,
        mask: MaskOptions,
    ) -> Result<Edit> {
        run(self.edit_base_async(recon, params, mask))
    }

    /// [`Self::edit_async`] from what an edit needs of its reconstruction, held by the caller
    /// (the npm package keeps it in JavaScript). Errors: parts of the wrong size for this model.
    pub async fn edit_base_async(
        &self,
        recon: EditBase<'_>,
        params: &FaceParams,
        mask: MaskOptions,
    ) -> Result<Edit> {
        let (s, v) = (self.size, self.flame.num_vertices());
        for (what, len, want, shape) in [
            (
                "reconstruction crop",
                recon.crop_image.len(),
                3 * s * s,
                format!("3x{s}x{s}"),
            ),
            (
                "reconstruction screen vertices",
                recon.screen_vertices.len(),
                3 * v,
                format!("{v}x3"),
            ),
        ] {
            if len != want {
                return Err(SmirkError::shape(what, shape, format!("{len} values")));
            }
        }
        if recon.hull_points.len() < 3 {
            return Err(SmirkError::shape(
                "reconstruction hull points",
                "at least 3 points".to_string(),
                format!("{} points", recon.hull_points.len()),
            ));
        }
        if self.translator.is_none() {
            return Err(SmirkError::Invalid(
                "this bundle has no translator weights: edits need the neural renderer".into(),
            ));
        }
        let mut timings = Timings::default();
        let mut clock = Instant::now();
        let placed = self.place(params).await?;
        timings.lap("flame+render", &mut clock);
        let samples = self.sample(recon.screen_vertices, mask)?;
        let faces = self.flame.faces();
        let from = mask::locate_points(recon.screen_vertices, faces, &samples, self.size)?;
        let to = mask::locate_points(&placed.screen_vertices, faces, &samples, self.size)?;
        let t = self
            .render_and_translate(
                placed,
                recon.crop_image,
                recon.hull_points,
                &from,
                &to,
                mask,
                (&mut timings, &mut clock),
            )
            .await?;
        Ok(Edit {
            posed: t.posed,
            masked: t.masked,
            synth: t.synth,
            timings,
        })
    }

    pub(super) fn sample(&self, screen_vertices: &[f32], mask: MaskOptions) -> Result<MeshSamples> {
        let weights =
            mask::sampling_weights(screen_vertices, self.flame.faces(), &self.region_weights)?;
        let count = mask::num_sample_points(mask.ratio, self.size);
        let mut rng = ChaCha8Rng::seed_from_u64(mask.seed);
        match mask::sample_mesh_points(&weights, count, &mut rng) {
            Ok(s) => Ok(s),
            // A face turned fully away has no visible triangle: no extra points.
            Err(_) if weights.iter().all(|w| *w == 0.0) => Ok(MeshSamples {
                faces: vec![],
                bary: vec![],
            }),
            Err(e) => Err(e),
        }
    }

    /// The translator's mask input up to the render, from host data alone: the hull hole
    /// (dilated; [`mask::hide_rendered`] with the render's mask finishes it) and the extra
    /// points moved `from` → `to` and perturbed.
    pub(super) fn mask_parts(
        &self,
        crop_image: &[f32],
        hull_points: &[[f32; 2]],
        from: &[mask::PixelPoint],
        to: &[mask::PixelPoint],
        mask: MaskOptions,
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        let hull = mask::hull_mask(hull_points, self.size)?;
        let hole = mask::dilate_hole(&hull, self.size, self.dilation_radius())?;
        let extra = mask::transfer_pixels(crop_image, self.size, from, to)?;
        let mut rng = ChaCha8Rng::seed_from_u64(mask.seed.wrapping_add(1));
        let extra = mask::perturb_extra_points(&extra, self.size, mask.noise, &mut rng)?;
        Ok((hole, extra))
    }

    /// Render `placed`, build the translator's input (render ⊕ masked photo) and run it.
    ///
    /// With the GPU rasterizer on the networks' burn-wgpu device the render never comes back
    /// for this: it lands in a burn tensor by a GPU copy, the masked photo is assembled on the
    /// device from it and the host parts ([`Self::mask_parts`]), and the render, the masked
    /// photo and the re-render are read back once the translator is queued (the caller gets
    /// them). Otherwise the render is read back, the mask finished on the host and the input
    /// uploaded.
    #[allow(clippy::too_many_arguments)]
    pub(super) async fn render_and_translate(
        &self,
        placed: Placed,
        crop_image: &[f32],
        hull_points: &[[f32; 2]],
        from: &[mask::PixelPoint],
        to: &[mask::PixelPoint],
        mask: MaskOptions,
        (timings, clock): (&mut Timings, &mut Instant),
    ) -> Result<Translated> {
        let (mut hole, extra) = self.mask_parts(crop_image, hull_points, from, to, mask)?;
        timings.lap("mask", clock);
        #[cfg(feature = "wgpu")]
        if let Some(r) = self.device_render() {
            return self
                .translate_on_device(r, placed, crop_image, hole, extra, (timings, clock))
                .await;
        }
        let render = self
            .rasterize(&placed.screen_vertices, &placed.vertices)
            .await?;
        timings.lap("flame+render", clock);
        mask::hide_rendered(&mut hole, &render.mask);
        let masked = mask::combine_masked(crop_image, &hole, &extra, self.size)?;
        timings.lap("mask", clock);
        let synth = self.translate(&render, &masked).await?;
        timings.lap("translator", clock);
        Ok(Translated {
            posed: placed.with_render(render),
            masked,
            synth,
        })
    }

    pub(super) async fn translate(&self, render: &Render, masked: &[f32]) -> Result<Vec<f32>> {
        let t = self.translator.as_ref().expect("checked by callers");
        let input: Vec<f32> = render.image.iter().chain(masked).copied().collect();
        let x = Tensor::<4>::from_data(
            TensorData::new(input, [1, 6, self.size, self.size]),
            &self.device,
        );
        host(t.forward(x)?).await
    }
}

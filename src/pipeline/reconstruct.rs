//! Photo → parameters: the crop, the encoder's reads (views, mirror averaging), FLAME, the
//! projection and the render.

use super::*;

/// One mesh placed in the crop: model-space and screen-space vertices and its render.
#[derive(Debug, Clone)]
pub struct Posed {
    /// V x 3, model space (metres).
    pub vertices: Vec<f32>,
    /// V x 3, screen space ([`crate::camera`]).
    pub screen_vertices: Vec<f32>,
    /// The 105 MediaPipe landmarks in crop pixels.
    pub landmarks_mp_crop: Vec<[f32; 2]>,
    pub render: Render,
}

/// A [`Posed`] before its render.
pub(crate) struct Placed {
    pub(super) vertices: Vec<f32>,
    pub(super) screen_vertices: Vec<f32>,
    pub(super) landmarks_mp_crop: Vec<[f32; 2]>,
}

impl Placed {
    pub(super) fn with_render(self, render: Render) -> Posed {
        Posed {
            vertices: self.vertices,
            screen_vertices: self.screen_vertices,
            landmarks_mp_crop: self.landmarks_mp_crop,
            render,
        }
    }
}

/// Everything a reconstruction produced.
#[derive(Debug, Clone)]
pub struct Reconstruction {
    pub params: FaceParams,
    /// Photo → crop similarity.
    pub crop: CropTransform,
    /// The 224 crop the encoder saw, CHW in [0, 1].
    pub crop_image: Vec<f32>,
    pub posed: Posed,
    /// The 105 MediaPipe landmarks in photo pixels.
    pub landmarks_mp_image: Vec<[f32; 2]>,
    /// Points the hull mask was built from (crop pixels).
    pub hull_points: Vec<[f32; 2]>,
    /// Translator input and output, when the model has a translator (CHW 224).
    pub masked: Option<Vec<f32>>,
    pub synth: Option<Vec<f32>>,
    /// Things the caller should know (e.g. a skipped self-crop).
    pub warnings: Vec<String>,
    /// Milliseconds per stage, in the order first run (see [`Timings`]).
    pub timings: Timings,
    /// The test-time fit, when one ran ([`Smirk::set_fit`]); `params` are then its result.
    pub fit: Option<crate::model::fit::Fit>,
    /// SMIRK's cycle on the re-render (`super::cycle`), when the model has a translator.
    pub cycle: Option<super::Cycle>,
    /// The networks' read before the test-time fit replaced it, when a fit was kept.
    pub network_params: Option<FaceParams>,
}

impl Reconstruction {
    /// The networks' own read: `params` before a test-time fit (what the bundle's ARKit map was
    /// fitted to; the fit's parameters lie outside what it learnt), else `params`.
    pub fn read_params(&self) -> &FaceParams {
        self.network_params.as_ref().unwrap_or(&self.params)
    }
}

impl Smirk {
    /// The parameters for the face in crop `tform` (`crop_chw`, cut by `crop_of`): the mean of
    /// the reads of every view ([`Self::set_views`]) in `tform`'s frame, or with `centre_only`
    /// of the crop alone; with mirror averaging each view's read is the mean of its crop's and
    /// its mirrored crop's (mirrored back). All crops go through the encoder as one batch.
    pub(super) async fn encode_views(
        &self,
        crop_of: &dyn Fn(&CropTransform) -> Result<Vec<f32>>,
        tform: &CropTransform,
        crop_chw: &[f32],
        centre_only: bool,
    ) -> Result<FaceParams> {
        let views = if centre_only {
            vec![View::CENTRE]
        } else {
            self.views()
        };
        let mirror = self.mirror.get().filter(|_| self.mirror_average());
        let frames: Vec<CropTransform> = views.iter().map(|v| v.of(tform, self.size)).collect();
        // Every crop to read: each view's, followed by its mirror image with mirror averaging.
        let per_crop = 3 * self.size * self.size;
        let mut batch =
            Vec::with_capacity(views.len() * (1 + mirror.is_some() as usize) * per_crop);
        for (v, t) in views.iter().zip(&frames) {
            let start = batch.len();
            if v.is_centre() {
                batch.extend_from_slice(crop_chw);
            } else {
                batch.extend(crop_of(t)?);
            }
            if mirror.is_some() {
                let flipped = crate::model::flame::mirror::flip_chw(&batch[start..], self.size);
                batch.extend(flipped);
            }
        }
        let mut reads = self.encode_batch(batch).await?.into_iter();
        let mut per_view = Vec::with_capacity(views.len());
        for (v, t) in views.iter().zip(&frames) {
            let direct = reads.next().expect("one read per crop");
            let read = match mirror {
                Some(m) => {
                    let flipped = reads.next().expect("one read per crop");
                    let axis = camera::crop_mirror_axis(t.scale(), self.size);
                    FaceParams::mean(&[direct, m.apply(&flipped, axis)?]).expect("two reads")
                }
                None => direct,
            };
            per_view.push(if v.is_centre() {
                read
            } else {
                crate::image::views::reframe(&read, t, tform, self.size)?
            });
        }
        FaceParams::mean(&per_view).ok_or_else(|| SmirkError::Invalid("no views to read".into()))
    }

    /// The encoder's parameters for each crop of `batch` (crops of `3 x size x size`, one
    /// after another), in one encoder call.
    pub(super) async fn encode_batch(&self, batch: Vec<f32>) -> Result<Vec<FaceParams>> {
        let encoder = self.encoder.as_ref().ok_or_else(|| {
            SmirkError::Invalid(
                "this bundle has no encoder weights: convert it with --checkpoint".into(),
            )
        })?;
        let n = batch.len() / (3 * self.size * self.size);
        if n == 0 {
            return Ok(vec![]);
        }
        let x = Tensor::<4>::from_data(
            TensorData::new(batch, [n, 3, self.size, self.size]),
            &self.device,
        );
        let o = encoder.forward(x)?;
        let (shape, expression, pose) = (
            host(o.shape_params).await?,
            host(o.expression_params).await?,
            host(o.pose_params).await?,
        );
        let (jaw, eyelid, cam) = (
            host(o.jaw_params).await?,
            host(o.eyelid_params).await?,
            host(o.cam).await?,
        );
        // Row i of an [n, k] output.
        let row = |v: &[f32], i: usize| {
            let k = v.len() / n;
            v[i * k..(i + 1) * k].to_vec()
        };
        Ok((0..n)
            .map(|i| FaceParams {
                shape: row(&shape, i),
                expression: row(&expression, i),
                pose: row(&pose, i),
                jaw: row(&jaw, i),
                eyelid: row(&eyelid, i),
                cam: row(&cam, i),
            })
            .collect())
    }

    /// FLAME, projection and render of one parameter set.
    pub fn pose(&self, params: &FaceParams) -> Result<Posed> {
        run(self.pose_async(params))
    }

    /// [`Self::pose`], awaiting readbacks.
    pub async fn pose_async(&self, params: &FaceParams) -> Result<Posed> {
        let placed = self.place(params).await?;
        let render = self
            .rasterize(&placed.screen_vertices, &placed.vertices)
            .await?;
        Ok(placed.with_render(render))
    }

    /// FLAME and projection: everything of [`Posed`] but the render.
    pub(super) async fn place(&self, params: &FaceParams) -> Result<Placed> {
        let out = self.flame.forward(&params.to_flame(&self.flame_device)?)?;
        let vertices = host(out.vertices).await?;
        let cam = params.cam3();
        let screen_vertices = camera::project_vertices(&vertices, cam)?;
        let lmk = camera::project_vertices(&host(out.landmarks_mp).await?, cam)?;
        let landmarks_mp_crop = lmk
            .chunks_exact(3)
            .map(|p| {
                [
                    camera::ndc_to_pixel(p[0], self.size),
                    camera::ndc_to_pixel(p[1], self.size),
                ]
            })
            .collect();
        Ok(Placed {
            vertices,
            screen_vertices,
            landmarks_mp_crop,
        })
    }

    /// The shaded render of the face region: on the GPU when the pipeline has its rasterizer.
    pub(super) async fn rasterize(
        &self,
        screen_vertices: &[f32],
        vertices: &[f32],
    ) -> Result<Render> {
        #[cfg(feature = "wgpu")]
        if let Some(r) = &self.gpu_render {
            return r
                .render(
                    screen_vertices,
                    vertices,
                    self.flame.faces(),
                    &self.render_triangles,
                    self.size,
                )
                .await;
        }
        render::render(
            screen_vertices,
            vertices,
            self.flame.faces(),
            &self.render_triangles,
            self.size,
        )
    }

    /// Reconstruct the face in `image` (an [`RgbImage`], or [`crate::io::image::Pixels`]: the
    /// same results, without the photo widened to floats).
    pub fn reconstruct<'a>(
        &self,
        image: impl Into<Photo<'a>>,
        hint: &FaceHint,
        mask: MaskOptions,
    ) -> Result<Reconstruction> {
        run(self.reconstruct_async(image, hint, mask))
    }

    /// [`Self::reconstruct`], awaiting readbacks.
    pub async fn reconstruct_async<'a>(
        &self,
        image: impl Into<Photo<'a>>,
        hint: &FaceHint,
        mask: MaskOptions,
    ) -> Result<Reconstruction> {
        self.reconstruct_tracked_async(image.into(), hint, None, mask, true)
            .await
    }

    /// [`Self::reconstruct_async`] for a tracker: without landmarks, `projected` (a previous
    /// read's projected MediaPipe points, photo pixels) is the crop, at the self-crop's
    /// scale, read once; an error where it or the read is no face in the photo. `rerender:
    /// false` leaves the translator out (no masked photo, re-render or cycle).
    pub(crate) async fn reconstruct_tracked_async(
        &self,
        image: Photo<'_>,
        hint: &FaceHint,
        projected: Option<&[[f32; 2]]>,
        mask: MaskOptions,
        rerender: bool,
    ) -> Result<Reconstruction> {
        let mut timings = Timings::default();
        let mut clock = Instant::now();
        let crop_of = |t: &CropTransform| crop::crop_photo(image, t, self.size);
        let projected = projected.filter(|_| hint.landmarks.is_none());
        let (mut tform, hull_image_points) = match projected {
            Some(p) => {
                check_found(p, image)?;
                let t = CropTransform::from_landmarks(p, SELF_CROP_SCALE, self.size)?;
                (t, None)
            }
            None => first_crop(image, hint, self.size)?,
        };
        let mut crop_image = crop_of(&tform)?;
        timings.lap("crop", &mut clock);
        // Without landmarks the first read only finds the face: the views are for the last.
        let self_crop = hull_image_points.is_none() && projected.is_none();
        let mut params = self
            .encode_views(&crop_of, &tform, &crop_image, self_crop)
            .await?;
        timings.lap("encoder", &mut clock);
        // The mesh is rendered once, for the crop that stands (below).
        let mut placed = self.place(&params).await?;
        timings.lap("flame+render", &mut clock);
        let mut warnings = Vec::new();
        if self_crop {
            // Self-crop: once more, centred on the face FLAME found — unless what it found is
            // not a face in the photo (then the first crop stands, and the caller is told).
            let found = tform.points_to_image(&placed.landmarks_mp_crop);
            match check_found(&found, image) {
                Ok(()) => {
                    tform = CropTransform::from_landmarks(&found, SELF_CROP_SCALE, self.size)?;
                    crop_image = crop_of(&tform)?;
                    timings.lap("crop", &mut clock);
                    params = self
                        .encode_views(&crop_of, &tform, &crop_image, false)
                        .await?;
                    timings.lap("encoder", &mut clock);
                    placed = self.place(&params).await?;
                    timings.lap("flame+render", &mut clock);
                }
                Err(e) => {
                    warnings.push(format!("self-crop skipped ({e}); the first crop was kept"))
                }
            }
        }
        if projected.is_some() {
            check_found(&tform.points_to_image(&placed.landmarks_mp_crop), image)?;
        }
        let network = params.clone();
        let fit = self
            .fit_reconstruction(
                hull_image_points.as_deref(),
                &tform,
                &mut params,
                &mut placed,
                &mut warnings,
            )
            .await?;
        if fit.is_some() {
            timings.lap("fit", &mut clock);
        }
        let hull_points = match &hull_image_points {
            Some(l) => tform.points_to_crop(l),
            None => placed.landmarks_mp_crop.clone(),
        };
        let landmarks_mp_image = tform.points_to_image(&placed.landmarks_mp_crop);
        let (posed, masked, synth) = self
            .render_reconstruction(
                placed,
                &crop_image,
                &hull_points,
                mask,
                rerender,
                (&mut timings, &mut clock),
            )
            .await?;
        let cycle = match &synth {
            Some(s) => Some(self.cycle(s, &posed.landmarks_mp_crop).await?),
            None => None,
        };
        if cycle.is_some() {
            timings.lap("cycle", &mut clock);
        }
        Ok(Reconstruction {
            params,
            crop: tform,
            crop_image,
            posed,
            landmarks_mp_image,
            hull_points,
            masked,
            synth,
            warnings,
            timings,
            network_params: fit.as_ref().filter(|f| f.kept).map(|_| network),
            fit,
            cycle,
        })
    }

    /// The render of a reconstruction's mesh and, when the model has a translator, its masked
    /// photo and re-synthesis (the unedited re-render).
    pub(super) async fn render_reconstruction(
        &self,
        placed: Placed,
        crop_image: &[f32],
        hull_points: &[[f32; 2]],
        mask: MaskOptions,
        rerender: bool,
        (timings, clock): (&mut Timings, &mut Instant),
    ) -> Result<(Posed, Option<Vec<f32>>, Option<Vec<f32>>)> {
        if self.translator.is_none() || !rerender {
            let render = self
                .rasterize(&placed.screen_vertices, &placed.vertices)
                .await?;
            timings.lap("flame+render", clock);
            return Ok((placed.with_render(render), None, None));
        }
        let samples = self.sample(&placed.screen_vertices, mask)?;
        let pts = mask::locate_points(
            &placed.screen_vertices,
            self.flame.faces(),
            &samples,
            self.size,
        )?;
        let t = self
            .render_and_translate(
                placed,
                crop_image,
                hull_points,
                &pts,
                &pts,
                mask,
                (timings, clock),
            )
            .await?;
        Ok((t.posed, Some(t.masked), Some(t.synth)))
    }

    /// The render pasted onto the photo where it covers the face.
    pub fn overlay(
        &self,
        image: &RgbImage,
        crop: &CropTransform,
        render: &Render,
    ) -> Result<RgbImage> {
        let data = crop::paste_to_image(
            &image.data,
            image.width,
            image.height,
            &render.image,
            &render.mask,
            self.size,
            crop,
        )?;
        Ok(RgbImage {
            width: image.width,
            height: image.height,
            data,
        })
    }

    /// [`Self::overlay`] as interleaved opaque RGBA bytes (`overlay(...).to_rgba8()`, without
    /// the photo-sized float copy between), of an [`RgbImage`] or [`crate::io::image::Pixels`].
    pub fn overlay_rgba8<'a>(
        &self,
        image: impl Into<Photo<'a>>,
        crop: &CropTransform,
        render: &Render,
    ) -> Result<Vec<u8>> {
        crop::paste_to_rgba8(image, &render.image, &render.mask, self.size, crop)
    }
}

/// The crop the first read is made in, and the landmarks the hull mask comes from when the
/// caller gave them: the landmarks' box, else the caller's box, else the whole photo.
pub(super) fn first_crop(
    image: Photo,
    hint: &FaceHint,
    size: usize,
) -> Result<(CropTransform, Option<Vec<[f32; 2]>>)> {
    Ok(match (&hint.landmarks, hint.bbox) {
        (Some(l), _) => {
            check_landmarks(l, image)?;
            (
                CropTransform::from_landmarks(l, INFERENCE_SCALE, size)?,
                Some(l.clone()),
            )
        }
        (None, Some(b)) => (box_crop(b, image, size)?, None),
        (None, None) => (
            box_crop(
                [0.0, 0.0, image.width() as f32, image.height() as f32],
                image,
                size,
            )?,
            None,
        ),
    })
}

/// MediaPipe landmarks: 478 finite points, at least partly inside the photo.
pub(super) fn check_landmarks(l: &[[f32; 2]], image: Photo) -> Result<()> {
    if l.len() != MEDIAPIPE_POINTS {
        return Err(SmirkError::shape(
            "landmarks",
            format!("{MEDIAPIPE_POINTS} x 2 (MediaPipe face mesh)"),
            format!("{} points", l.len()),
        ));
    }
    if let Some(i) = l
        .iter()
        .position(|p| !(p[0].is_finite() && p[1].is_finite()))
    {
        return Err(SmirkError::Invalid(format!("landmark {i} is {:?}", l[i])));
    }
    check_found(l, image)
}

/// A face box that is a few pixels large and overlaps the photo; otherwise there is no face.
pub(super) fn check_found(points: &[[f32; 2]], image: Photo) -> Result<()> {
    let (mut x0, mut y0, mut x1, mut y1) = (
        f32::INFINITY,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::NEG_INFINITY,
    );
    for p in points {
        if !(p[0].is_finite() && p[1].is_finite()) {
            return Err(SmirkError::Invalid(
                "no face found: the model's landmarks are not finite".into(),
            ));
        }
        x0 = x0.min(p[0]);
        y0 = y0.min(p[1]);
        x1 = x1.max(p[0]);
        y1 = y1.max(p[1]);
    }
    let (w, h) = (image.width() as f32, image.height() as f32);
    if x1 - x0 < 4.0 || y1 - y0 < 4.0 || x1 < 0.0 || y1 < 0.0 || x0 > w || y0 > h {
        return Err(SmirkError::Invalid(format!(
            "no face found: landmarks span ({x0:.0}, {y0:.0})–({x1:.0}, {y1:.0}) in a {w}x{h} photo; give a face box or landmarks"
        )));
    }
    Ok(())
}

/// The crop of a box (x, y, w, h): its corners as the crop box, at scale 1 (the box is the crop).
pub(super) fn box_crop(b: [f32; 4], image: Photo, size: usize) -> Result<CropTransform> {
    if b.iter().any(|v| !v.is_finite()) || b[2] < 4.0 || b[3] < 4.0 {
        return Err(SmirkError::Invalid(format!(
            "box {b:?}: need finite x, y and width, height ≥ 4"
        )));
    }
    let corners = [[b[0], b[1]], [b[0] + b[2], b[1] + b[3]]];
    check_found(&corners, image)?;
    CropTransform::from_landmarks(&corners, 1.0, size)
}

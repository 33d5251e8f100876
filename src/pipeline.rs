//! The whole SMIRK inference path (SPEC §4, §5, §7), as the official demo runs it:
//! photo (+ 478 MediaPipe landmarks) → crop → encoder → FLAME → render → masked photo →
//! translator; and edit: new parameters → render → pixel transfer → translator.
//!
//! Without landmarks the crop comes from a caller's box (or the whole photo) and is redone
//! once from the projected FLAME landmarks ("self-crop"); the hull mask then uses the 105
//! projected MediaPipe points instead of MediaPipe's 478.

use burn::tensor::{Device, Tensor, TensorData};
use rand_chacha::ChaCha8Rng;
use rand_core::SeedableRng;
use web_time::Instant;

use crate::bundle::Bundle;
use crate::camera::{self, CROP_SIZE};
use crate::crop::{self, CropTransform, INFERENCE_SCALE};
use crate::encoder::{InferenceEncoder, SmirkEncoder};
use crate::error::{Result, SmirkError};
use crate::flame::{Flame, FlameConfig};
use crate::image_io::{Photo, RgbImage};
use crate::masking::{self, MaskingNoise, MeshSamples};
use crate::params::FaceParams;
use crate::render::{self, Render};
use crate::translator::{InferenceGenerator, SmirkGenerator};
use crate::views::View;

/// MediaPipe face mesh with irises.
pub const MEDIAPIPE_POINTS: usize = 478;

/// Crop scale for the self-crop from the 105 projected MediaPipe points: their box is about
/// 1.4x smaller than the 478-point box the official 1.4 applies to (mean ratio 1.41 on
/// `data/london`, 1.38 on `data/utkface`), so 1.4 · 1.4 frames the face the same way.
pub const SELF_CROP_SCALE: f64 = INFERENCE_SCALE * 1.4;

/// Knobs of the masking step. Defaults are the official demo's: 5 × the training ratio of
/// mesh points, its N(1, 0.05) noise and 1% random patches, from a fixed seed.
#[derive(Debug, Clone, Copy)]
pub struct MaskOptions {
    pub ratio: f32,
    pub noise: MaskingNoise,
    pub seed: u64,
}

impl Default for MaskOptions {
    fn default() -> Self {
        MaskOptions {
            ratio: 5.0 * masking::MASK_RATIO,
            noise: MaskingNoise::TRAINING,
            seed: 0,
        }
    }
}

/// Where the face is, when the caller knows.
#[derive(Debug, Clone, Default)]
pub struct FaceHint {
    /// MediaPipe's 478 landmarks in photo pixels.
    pub landmarks: Option<Vec<[f32; 2]>>,
    /// A box (x, y, width, height) in photo pixels.
    pub bbox: Option<[f32; 4]>,
}

impl FaceHint {
    /// MediaPipe's 478 landmarks from a flat `478 x 2` or `478 x 3` buffer (x, y[, z] per
    /// point, photo pixels; z is ignored) — what a `.npy` or a JavaScript `Float32Array` holds.
    pub fn landmarks_from_flat(values: &[f32]) -> Result<Vec<[f32; 2]>> {
        let columns = match values.len() {
            n if n == MEDIAPIPE_POINTS * 2 => 2,
            n if n == MEDIAPIPE_POINTS * 3 => 3,
            n => {
                return Err(SmirkError::shape(
                    "landmarks",
                    format!("{MEDIAPIPE_POINTS} x 2 or {MEDIAPIPE_POINTS} x 3 values"),
                    format!("{n} values"),
                ));
            }
        };
        Ok(values.chunks_exact(columns).map(|p| [p[0], p[1]]).collect())
    }

    /// A face box from `[x, y, width, height]` (checked when a reconstruction uses it).
    pub fn bbox_from_slice(values: &[f32]) -> Result<[f32; 4]> {
        <[f32; 4]>::try_from(values).map_err(|_| {
            SmirkError::shape(
                "box",
                "[x, y, width, height]",
                format!("{} values", values.len()),
            )
        })
    }
}

/// One mesh placed in the crop: model-space and screen-space vertices and its render.
#[derive(Debug, Clone)]
pub struct Posed {
    /// V x 3, model space (metres).
    pub vertices: Vec<f32>,
    /// V x 3, screen space (SPEC §4).
    pub screen_vertices: Vec<f32>,
    /// The 105 MediaPipe landmarks in crop pixels.
    pub landmarks_mp_crop: Vec<[f32; 2]>,
    pub render: Render,
}

/// A [`Posed`] before its render.
struct Placed {
    vertices: Vec<f32>,
    screen_vertices: Vec<f32>,
    landmarks_mp_crop: Vec<[f32; 2]>,
}

impl Placed {
    fn with_render(self, render: Render) -> Posed {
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
}

/// A render with the translator's input and output for it.
struct Translated {
    posed: Posed,
    masked: Vec<f32>,
    synth: Vec<f32>,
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

/// Wall-clock milliseconds per stage of a run: `crop`, `encoder`, `flame+render` (FLAME,
/// projection and rasterizer), `mask` (mesh points, pixel transfer, masked photo),
/// `translator`; a stage run twice (the self-crop) adds up. `web_time` because `std::time`
/// has no clock on `wasm32-unknown-unknown`; it is `std::time` natively.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Timings {
    pub stages: Vec<(&'static str, f64)>,
}

impl Timings {
    /// Add the time since `since` to `stage`, and restart `since`.
    fn lap(&mut self, stage: &'static str, since: &mut Instant) {
        let now = Instant::now();
        let ms = now.duration_since(*since).as_secs_f64() * 1e3;
        *since = now;
        match self.stages.iter_mut().find(|(s, _)| *s == stage) {
            Some((_, t)) => *t += ms,
            None => self.stages.push((stage, ms)),
        }
    }

    /// All stages together.
    pub fn total(&self) -> f64 {
        self.stages.iter().map(|(_, t)| t).sum()
    }
}

/// A loaded SMIRK model ready to run on one device.
///
/// Every step that reads a tensor back is `async` (`*_async`), because a browser's WebGPU
/// reads back asynchronously; the plain methods run those futures to completion, which
/// natively always works and in wasm works on the CPU backend (its futures are ready at once).
#[derive(Debug)]
pub struct Smirk {
    flame: Flame,
    /// Where FLAME runs (usually `device`; the CPU in a browser on WebGPU, where FLAME's
    /// synchronous read of the head rotation is not possible).
    flame_device: Device,
    /// The GPU rasterizer, when the pipeline has one; otherwise the CPU's.
    #[cfg(feature = "wgpu")]
    gpu_render: Option<crate::gpu_render::GpuRenderer>,
    /// The encoder in inference form (BatchNorm folded into the convolutions).
    encoder: Option<InferenceEncoder>,
    /// The translator in inference form (BatchNorm folded into the convolutions).
    translator: Option<InferenceGenerator>,
    /// Triangles of the `face` region (what the render shows).
    render_triangles: Vec<u32>,
    /// Per-triangle region weights for mesh-point sampling.
    region_weights: Vec<f32>,
    /// Side of the square crop the networks run at (the bundle's `image_size`; 224 for SMIRK).
    size: usize,
    device: Device,
    /// The face model's mirror, built the first time mirror averaging is turned on.
    mirror: std::sync::OnceLock<crate::mirror::Mirror>,
    /// Whether mirror averaging is on ([`Self::set_mirror_average`]).
    mirror_on: std::sync::atomic::AtomicBool,
    /// The views each reconstruction reads and averages ([`Self::set_views`]).
    views: std::sync::RwLock<Vec<View>>,
}

/// A tensor's values on the host, awaited (a GPU failure is a [`SmirkError::Backend`]).
async fn host<const D: usize>(t: Tensor<D>) -> Result<Vec<f32>> {
    t.into_data_async()
        .await
        .map_err(|e| SmirkError::Backend(format!("reading a result back: {e:?}")))?
        .convert::<f32>()
        .try_into_vec::<f32>()
        .map_err(|e| SmirkError::Backend(format!("{e:?}")))
}

/// Run a pipeline future to completion: natively by blocking; in wasm only when it is ready at
/// once (the CPU backend), else an error pointing at the async method — a misuse, not a failure
/// of the backend (so not [`SmirkError::Backend`], which the wasm API takes for a GPU failure).
fn run<T>(f: impl std::future::Future<Output = Result<T>>) -> Result<T> {
    burn::tensor::try_read_sync(f).unwrap_or_else(|| {
        Err(SmirkError::Invalid(
            "this backend reads results back asynchronously: use the *_async methods".into(),
        ))
    })
}

impl Smirk {
    /// Build from a bundle (model, assets and whatever networks it holds).
    pub fn from_bundle(bundle: &Bundle, device: &Device) -> Result<Self> {
        Self::from_bundle_split(bundle, device, device)
    }

    /// [`Self::from_bundle`] with the networks on `device` and FLAME on `flame_device`.
    pub fn from_bundle_split(
        bundle: &Bundle,
        device: &Device,
        flame_device: &Device,
    ) -> Result<Self> {
        let networks = bundle.networks(device)?;
        Self::from_networks(bundle, networks, device, flame_device)
    }

    /// [`Self::from_bundle_split`] that moves the weights out of `bundle` (see
    /// [`Bundle::take_networks`]) and turns each network layer by layer into its inference
    /// form, so loading holds about one copy of the weights at a time.
    pub fn from_bundle_taking_weights(
        bundle: &mut Bundle,
        device: &Device,
        flame_device: &Device,
    ) -> Result<Self> {
        let networks = bundle.take_networks(device)?;
        Self::from_networks(bundle, networks, device, flame_device)
    }

    fn from_networks(
        bundle: &Bundle,
        networks: Option<crate::weights::Networks>,
        device: &Device,
        flame_device: &Device,
    ) -> Result<Self> {
        let (encoder, translator) = match networks {
            Some(n) => (n.smirk_encoder, n.smirk_generator),
            None => (None, None),
        };
        let config = match &encoder {
            Some(e) => {
                let c = e.config();
                FlameConfig {
                    n_shape: c.n_shape,
                    n_exp: c.n_exp,
                }
            }
            None => bundle.manifest.flame,
        };
        let mut s = Self::new(
            &bundle.flame,
            &bundle.assets,
            config,
            encoder,
            translator,
            flame_device,
        )?;
        s.device = device.clone();
        s.size = bundle.manifest.image_size;
        Ok(s)
    }

    /// Rasterize with `renderer` (the GPU) instead of the CPU rasterizer. With the networks on
    /// burn-wgpu the renderer must be on burn's own wgpu device and queue (its `WgpuSetup`):
    /// the render then reaches the translator on the GPU (see `render_and_translate`), and a
    /// renderer on another device fails as a backend error.
    #[cfg(feature = "wgpu")]
    pub fn with_gpu_render(mut self, renderer: crate::gpu_render::GpuRenderer) -> Self {
        self.gpu_render = Some(renderer);
        self
    }

    pub fn new(
        flame: &crate::model_data::FlameData,
        assets: &crate::model_data::SmirkAssets,
        config: FlameConfig,
        encoder: Option<SmirkEncoder>,
        translator: Option<SmirkGenerator>,
        device: &Device,
    ) -> Result<Self> {
        let face = assets
            .vertex_masks
            .get("face")
            .ok_or_else(|| SmirkError::missing("assets vertex masks", vec!["face".into()]))?;
        let render_triangles = render::face_region_triangles(&flame.faces, face);
        let region_weights = masking::region_weights(&assets.triangle_masks, flame.faces.len())?;
        if let Some(t) = &translator {
            let c = t.config();
            if c.in_channels != 6 || c.out_channels != 3 {
                return Err(SmirkError::Invalid(format!(
                    "translator takes {} channels and gives {}; SMIRK's takes 6 (render + masked photo) and gives 3",
                    c.in_channels, c.out_channels
                )));
            }
        }
        Ok(Smirk {
            flame: Flame::new(flame, assets, config, device)?,
            flame_device: device.clone(),
            #[cfg(feature = "wgpu")]
            gpu_render: None,
            encoder: encoder.map(|e| e.for_inference()).transpose()?,
            translator: translator.map(|t| t.into_inference()).transpose()?,
            render_triangles,
            region_weights,
            size: CROP_SIZE,
            device: device.clone(),
            mirror: std::sync::OnceLock::new(),
            mirror_on: false.into(),
            views: std::sync::RwLock::new(vec![View::CENTRE]),
        })
    }

    /// SMIRK's hole dilation (10 px at 224) scaled to this crop size, as the trainer does.
    fn dilation_radius(&self) -> usize {
        (masking::DILATION_RADIUS * self.size + CROP_SIZE / 2) / CROP_SIZE
    }

    /// Side of the square crop everything runs at (renders, masks and re-renders have it).
    pub fn image_size(&self) -> usize {
        self.size
    }

    pub fn has_translator(&self) -> bool {
        self.translator.is_some()
    }

    pub fn flame(&self) -> &Flame {
        &self.flame
    }

    /// Mirror averaging on or off (off by default, as SMIRK): the encoder then also reads the
    /// crop mirrored left to right and its parameters, mirrored back, are averaged with the
    /// direct ones (`mirror`) — one more encoder call per reconstruction. Turning it on reads
    /// the face model's blendshapes back once to build their mirror.
    pub fn set_mirror_average(&self, on: bool) -> Result<()> {
        if on && self.mirror.get().is_none() {
            // Two threads turning it on at once both build it; the first one is kept.
            let _ = self.mirror.set(self.flame.mirror()?);
        }
        self.mirror_on
            .store(on, std::sync::atomic::Ordering::Relaxed);
        Ok(())
    }

    /// Whether reconstructions average the direct and the mirrored read.
    pub fn mirror_average(&self) -> bool {
        self.mirror_on.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// Test-time views (one by default, as SMIRK): each reconstruction's encoder also reads
    /// the face in these crops ([`View`]: zoomed or moved by a few per cent of the side; see
    /// [`View::preset`]) and averages the reads, brought into the main crop's frame — one more
    /// encoder call per view (two with mirror averaging). The first view should be
    /// [`View::CENTRE`] (every preset's is); the crop a reconstruction reports is the main one.
    ///
    /// Errors: no views, more than [`crate::views::MAX_VIEWS`], or a view out of range.
    pub fn set_views(&self, views: &[View]) -> Result<()> {
        crate::views::check_views(views)?;
        *self.views.write().unwrap_or_else(|e| e.into_inner()) = views.to_vec();
        Ok(())
    }

    /// The views each reconstruction reads ([`Self::set_views`]).
    pub fn views(&self) -> Vec<View> {
        self.views.read().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// The parameters for the face in crop `tform` (`crop_chw`, cut by `crop_of`): the mean of
    /// the reads of every view ([`Self::set_views`]) in `tform`'s frame, or with `centre_only`
    /// of the crop alone; with mirror averaging each view's read is the mean of its crop's and
    /// its mirrored crop's (mirrored back). All crops go through the encoder as one batch.
    async fn encode_views(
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
                let flipped = crate::mirror::flip_chw(&batch[start..], self.size);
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
                crate::views::reframe(&read, t, tform, self.size)?
            });
        }
        FaceParams::mean(&per_view).ok_or_else(|| SmirkError::Invalid("no views to read".into()))
    }

    /// The encoder's parameters for each crop of `batch` (crops of `3 x size x size`, one
    /// after another), in one encoder call.
    async fn encode_batch(&self, batch: Vec<f32>) -> Result<Vec<FaceParams>> {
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
    async fn place(&self, params: &FaceParams) -> Result<Placed> {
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
    async fn rasterize(&self, screen_vertices: &[f32], vertices: &[f32]) -> Result<Render> {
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

    /// Reconstruct the face in `image` (an [`RgbImage`], or [`crate::image_io::Pixels`]: the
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
        let image = image.into();
        let mut timings = Timings::default();
        let mut clock = Instant::now();
        let crop_of = |t: &CropTransform| crop::crop_photo(image, t, self.size);
        let (tform, hull_image_points) = match (&hint.landmarks, hint.bbox) {
            (Some(l), _) => {
                check_landmarks(l, image)?;
                (
                    CropTransform::from_landmarks(l, INFERENCE_SCALE, self.size)?,
                    Some(l.clone()),
                )
            }
            (None, Some(b)) => (box_crop(b, image, self.size)?, None),
            (None, None) => (
                box_crop(
                    [0.0, 0.0, image.width() as f32, image.height() as f32],
                    image,
                    self.size,
                )?,
                None,
            ),
        };
        let mut tform = tform;
        let mut crop_image = crop_of(&tform)?;
        timings.lap("crop", &mut clock);
        // Without landmarks the first read only finds the face: the views are for the last.
        let self_crop = hull_image_points.is_none();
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
        let hull_points = match &hull_image_points {
            Some(l) => tform.points_to_crop(l),
            None => placed.landmarks_mp_crop.clone(),
        };
        let landmarks_mp_image = tform.points_to_image(&placed.landmarks_mp_crop);
        let (posed, masked, synth) = if self.translator.is_some() {
            let samples = self.sample(&placed.screen_vertices, mask)?;
            let pts = masking::locate_points(
                &placed.screen_vertices,
                self.flame.faces(),
                &samples,
                self.size,
            )?;
            let t = self
                .render_and_translate(
                    placed,
                    &crop_image,
                    &hull_points,
                    &pts,
                    &pts,
                    mask,
                    (&mut timings, &mut clock),
                )
                .await?;
            (t.posed, Some(t.masked), Some(t.synth))
        } else {
            let render = self
                .rasterize(&placed.screen_vertices, &placed.vertices)
                .await?;
            timings.lap("flame+render", &mut clock);
            (placed.with_render(render), None, None)
        };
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
        })
    }

    /// Re-synthesise the photo of `recon` with new parameters (SPEC §5 pixel transfer).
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
        let from = masking::locate_points(recon.screen_vertices, faces, &samples, self.size)?;
        let to = masking::locate_points(&placed.screen_vertices, faces, &samples, self.size)?;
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

    fn sample(&self, screen_vertices: &[f32], mask: MaskOptions) -> Result<MeshSamples> {
        let weights =
            masking::sampling_weights(screen_vertices, self.flame.faces(), &self.region_weights)?;
        let count = masking::num_sample_points(mask.ratio, self.size);
        let mut rng = ChaCha8Rng::seed_from_u64(mask.seed);
        match masking::sample_mesh_points(&weights, count, &mut rng) {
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
    /// (dilated; [`masking::hide_rendered`] with the render's mask finishes it) and the extra
    /// points moved `from` → `to` and perturbed.
    fn mask_parts(
        &self,
        crop_image: &[f32],
        hull_points: &[[f32; 2]],
        from: &[masking::PixelPoint],
        to: &[masking::PixelPoint],
        mask: MaskOptions,
    ) -> Result<(Vec<f32>, Vec<f32>)> {
        let hull = masking::hull_mask(hull_points, self.size)?;
        let hole = masking::dilate_hole(&hull, self.size, self.dilation_radius())?;
        let extra = masking::transfer_pixels(crop_image, self.size, from, to)?;
        let mut rng = ChaCha8Rng::seed_from_u64(mask.seed.wrapping_add(1));
        let extra = masking::perturb_extra_points(&extra, self.size, mask.noise, &mut rng)?;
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
    async fn render_and_translate(
        &self,
        placed: Placed,
        crop_image: &[f32],
        hull_points: &[[f32; 2]],
        from: &[masking::PixelPoint],
        to: &[masking::PixelPoint],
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
        masking::hide_rendered(&mut hole, &render.mask);
        let masked = masking::combine_masked(crop_image, &hole, &extra, self.size)?;
        timings.lap("mask", clock);
        let synth = self.translate(&render, &masked).await?;
        timings.lap("translator", clock);
        Ok(Translated {
            posed: placed.with_render(render),
            masked,
            synth,
        })
    }

    /// The GPU rasterizer, when the render can be handed to the translator on the device: the
    /// networks run on burn's cubecl backend (here: burn-wgpu), which the renderer must share.
    #[cfg(feature = "wgpu")]
    fn device_render(&self) -> Option<&crate::gpu_render::GpuRenderer> {
        let on_cube = matches!(
            self.device.as_dispatch(),
            burn::backend::DispatchDevice::Cube(_)
        );
        self.gpu_render.as_ref().filter(|_| on_cube)
    }

    /// [`Self::render_and_translate`] on the device (see there).
    #[cfg(feature = "wgpu")]
    async fn translate_on_device(
        &self,
        renderer: &crate::gpu_render::GpuRenderer,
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

    async fn translate(&self, render: &Render, masked: &[f32]) -> Result<Vec<f32>> {
        let t = self.translator.as_ref().expect("checked by callers");
        let input: Vec<f32> = render.image.iter().chain(masked).copied().collect();
        let x = Tensor::<4>::from_data(
            TensorData::new(input, [1, 6, self.size, self.size]),
            &self.device,
        );
        host(t.forward(x)?).await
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
    /// the photo-sized float copy between), of an [`RgbImage`] or [`crate::image_io::Pixels`].
    pub fn overlay_rgba8<'a>(
        &self,
        image: impl Into<Photo<'a>>,
        crop: &CropTransform,
        render: &Render,
    ) -> Result<Vec<u8>> {
        crop::paste_to_rgba8(image, &render.image, &render.mask, self.size, crop)
    }
}

/// MediaPipe landmarks: 478 finite points, at least partly inside the photo.
fn check_landmarks(l: &[[f32; 2]], image: Photo) -> Result<()> {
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
fn check_found(points: &[[f32; 2]], image: Photo) -> Result<()> {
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
fn box_crop(b: [f32; 4], image: Photo, size: usize) -> Result<CropTransform> {
    if b.iter().any(|v| !v.is_finite()) || b[2] < 4.0 || b[3] < 4.0 {
        return Err(SmirkError::Invalid(format!(
            "box {b:?}: need finite x, y and width, height ≥ 4"
        )));
    }
    let corners = [[b[0], b[1]], [b[0] + b[2], b[1] + b[3]]];
    check_found(&corners, image)?;
    CropTransform::from_landmarks(&corners, 1.0, size)
}

/// What `params.json` holds: the parameters and enough of the reconstruction to edit it later
/// without running the encoder again.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Summary {
    #[serde(flatten)]
    pub params: FaceParams,
    /// Photo → crop similarity, a 3x3 matrix on (x, y, 1) pixel coordinates.
    pub crop_transform: [[f64; 3]; 3],
    /// [width, height] of the photo.
    pub image_size: [usize; 2],
    /// The 105 MediaPipe landmarks projected into the photo's pixels.
    pub landmarks_mp_image: Vec<[f32; 2]>,
    /// Which of MediaPipe's 478 points those are.
    pub landmarks_mp_indices: Vec<u32>,
    /// Hull-mask points in crop pixels.
    pub hull_points: Vec<[f32; 2]>,
}

/// What an edit needs of its reconstruction ([`Reconstruction::edit_base`]): the crop, the
/// points its hull mask was built from (crop pixels) and the posed mesh's screen vertices.
#[derive(Debug, Clone, Copy)]
pub struct EditBase<'a> {
    pub crop_image: &'a [f32],
    pub hull_points: &'a [[f32; 2]],
    pub screen_vertices: &'a [f32],
}

impl Reconstruction {
    /// The parts of it an edit reads.
    pub fn edit_base(&self) -> EditBase<'_> {
        EditBase {
            crop_image: &self.crop_image,
            hull_points: &self.hull_points,
            screen_vertices: &self.posed.screen_vertices,
        }
    }

    pub fn summary<'a>(&self, image: impl Into<Photo<'a>>, mediapipe_indices: &[u32]) -> Summary {
        let image = image.into();
        Summary {
            params: self.params.clone(),
            crop_transform: self.crop.matrix,
            image_size: [image.width(), image.height()],
            landmarks_mp_image: self.landmarks_mp_image.clone(),
            landmarks_mp_indices: mediapipe_indices.to_vec(),
            hull_points: self.hull_points.clone(),
        }
    }
}

impl Smirk {
    /// Rebuild a reconstruction of `image` from its summary (no encoder run).
    pub fn restore<'a>(&self, image: impl Into<Photo<'a>>, s: &Summary) -> Result<Reconstruction> {
        let image = image.into();
        let (w, h) = (image.width(), image.height());
        if s.image_size != [w, h] {
            return Err(SmirkError::shape(
                "photo for these parameters",
                format!("{}x{}", s.image_size[0], s.image_size[1]),
                format!("{w}x{h}"),
            ));
        }
        let crop = CropTransform {
            matrix: s.crop_transform,
        };
        let crop_image = crop::crop_photo(image, &crop, self.size)?;
        self.restore_crop(crop_image, s)
    }

    /// Rebuild a reconstruction from its summary and the 224 crop (CHW in [0, 1]) alone —
    /// what a caller that kept the crop but not the photo can do.
    pub fn restore_crop(&self, crop_image: Vec<f32>, s: &Summary) -> Result<Reconstruction> {
        if crop_image.len() != 3 * self.size * self.size {
            return Err(SmirkError::shape(
                "crop image",
                format!("3x{0}x{0}", self.size),
                format!("{} values", crop_image.len()),
            ));
        }
        if s.crop_transform.iter().flatten().any(|v| !v.is_finite()) {
            return Err(SmirkError::Invalid("crop_transform is not finite".into()));
        }
        if s.hull_points.len() < 3 || s.hull_points.iter().flatten().any(|v| !v.is_finite()) {
            return Err(SmirkError::Invalid(format!(
                "hull_points: need at least 3 finite points, got {}",
                s.hull_points.len()
            )));
        }
        let crop = CropTransform {
            matrix: s.crop_transform,
        };
        let posed = self.pose(&s.params)?;
        Ok(Reconstruction {
            params: s.params.clone(),
            landmarks_mp_image: crop.points_to_image(&posed.landmarks_mp_crop),
            crop,
            crop_image,
            posed,
            hull_points: s.hull_points.clone(),
            masked: None,
            synth: None,
            warnings: Vec::new(),
            timings: Timings::default(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flat_landmarks_take_two_or_three_columns() {
        let two: Vec<f32> = (0..MEDIAPIPE_POINTS * 2).map(|i| i as f32).collect();
        let three: Vec<f32> = (0..MEDIAPIPE_POINTS * 3).map(|i| i as f32).collect();
        let a = FaceHint::landmarks_from_flat(&two).unwrap();
        let b = FaceHint::landmarks_from_flat(&three).unwrap();
        assert_eq!((a.len(), a[1]), (MEDIAPIPE_POINTS, [2.0, 3.0]));
        assert_eq!((b.len(), b[1]), (MEDIAPIPE_POINTS, [3.0, 4.0]));
        let e = FaceHint::landmarks_from_flat(&two[..10]).unwrap_err();
        assert!(e.to_string().contains("10 values"), "{e}");
        assert!(FaceHint::bbox_from_slice(&[1.0, 2.0, 3.0]).is_err());
        assert_eq!(
            FaceHint::bbox_from_slice(&[1.0, 2.0, 3.0, 4.0]).unwrap(),
            [1.0, 2.0, 3.0, 4.0]
        );
    }

    #[test]
    fn timings_add_up_per_stage() {
        let mut t = Timings::default();
        let mut clock = Instant::now();
        t.lap("a", &mut clock);
        t.lap("b", &mut clock);
        t.lap("a", &mut clock);
        let names: Vec<&str> = t.stages.iter().map(|(s, _)| *s).collect();
        assert_eq!(names, ["a", "b"]);
        assert!(t.total() >= 0.0);
    }
}

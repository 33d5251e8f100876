//! The whole SMIRK inference path, as the official `demo.py` runs it:
//! photo (+ 478 MediaPipe landmarks) → crop → encoder → FLAME → render → masked photo →
//! translator; and edit: new parameters → render → pixel transfer → translator.
//!
//! Without landmarks the crop comes from a caller's box (or the whole photo) and is redone
//! once from the projected FLAME landmarks ("self-crop"); the hull mask then uses the 105
//! projected MediaPipe points instead of MediaPipe's 478.

mod cycle;
mod edit;
mod fit;
#[cfg(feature = "wgpu")]
mod on_gpu;
mod reconstruct;
mod summary;
mod timings;

pub use cycle::{CYCLE_SCALE, Cycle};
pub use edit::{Edit, EditBase};
pub use fit::FitOptions;
pub use reconstruct::{Posed, Reconstruction};
pub use summary::Summary;
pub use timings::Timings;

use burn::tensor::{Device, Tensor, TensorData};
use rand_chacha::ChaCha8Rng;
use rand_core::SeedableRng;
use web_time::Instant;

use crate::camera::{self, CROP_SIZE};
use crate::device::to_host_async as host;
use crate::error::{Result, SmirkError};
use crate::image::crop::{self, CropTransform, INFERENCE_SCALE};
use crate::image::mask::{self, MaskingNoise, MeshSamples};
use crate::image::views::View;
use crate::io::image::{Photo, RgbImage};
use crate::model::bundle::Bundle;
use crate::model::encoder::{InferenceEncoder, SmirkEncoder};
use crate::model::flame::{Flame, FlameConfig};
use crate::model::translator::{InferenceTranslator, Translator};
use crate::params::FaceParams;
use crate::render::{self, Render};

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
            ratio: 5.0 * mask::MASK_RATIO,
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
    gpu_render: Option<crate::render::gpu::GpuRenderer>,
    /// The encoder in inference form (BatchNorm folded into the convolutions).
    encoder: Option<InferenceEncoder>,
    /// The translator in inference form (BatchNorm folded into the convolutions).
    translator: Option<InferenceTranslator>,
    /// Triangles of the `face` region (what the render shows).
    render_triangles: Vec<u32>,
    /// Per-triangle region weights for mesh-point sampling.
    region_weights: Vec<f32>,
    /// Side of the square crop the networks run at (the bundle's `image_size`; 224 for SMIRK).
    size: usize,
    device: Device,
    /// The face model's mirror, built the first time mirror averaging is turned on.
    mirror: std::sync::OnceLock<crate::model::flame::mirror::Mirror>,
    /// Whether mirror averaging is on ([`Self::set_mirror_average`]).
    mirror_on: std::sync::atomic::AtomicBool,
    /// The views each reconstruction reads and averages ([`Self::set_views`]).
    views: std::sync::RwLock<Vec<View>>,
    /// Test-time landmark fitting ([`Self::set_fit`]).
    fit: std::sync::RwLock<FitOptions>,
    /// The MediaPipe index of each of the model's landmarks (what a fit's targets are).
    mediapipe_indices: Vec<u32>,
    /// The bundle's map to ARKit's blendshape scores, when it has one ([`Self::blendshapes`]).
    arkit: Option<crate::model::arkit::ArkitMap>,
}

/// Run a pipeline future to completion: natively by blocking; in wasm only when it is ready at
/// once (the CPU backend), else an error pointing at the async method — a misuse, not a failure
/// of the backend (so not [`SmirkError::Backend`], which the wasm API takes for a GPU failure).
pub(crate) fn run<T>(f: impl std::future::Future<Output = Result<T>>) -> Result<T> {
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
        networks: Option<crate::model::weights::Networks>,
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
        let mut s = Self::from_parts(
            &bundle.flame,
            &bundle.assets,
            config,
            encoder,
            translator,
            flame_device,
        )?;
        s.device = device.clone();
        s.size = bundle.manifest.image_size;
        s.arkit = bundle.manifest.arkit.clone();
        Ok(s)
    }

    /// Rasterize with `renderer` (the GPU) instead of the CPU rasterizer. With the networks on
    /// burn-wgpu the renderer must be on burn's own wgpu device and queue (its `WgpuSetup`):
    /// the render then reaches the translator on the GPU (see `render_and_translate`), and a
    /// renderer on another device fails as a backend error.
    #[cfg(feature = "wgpu")]
    pub fn with_gpu_render(mut self, renderer: crate::render::gpu::GpuRenderer) -> Self {
        self.gpu_render = Some(renderer);
        self
    }

    /// The pipeline from a face model, its assets and the networks in training form (each turned
    /// into its inference form here). The bundle constructors above are the public way in.
    fn from_parts(
        flame: &crate::io::model_data::FlameData,
        assets: &crate::io::model_data::SmirkAssets,
        config: FlameConfig,
        encoder: Option<SmirkEncoder>,
        translator: Option<Translator>,
        device: &Device,
    ) -> Result<Self> {
        let face = assets
            .vertex_masks
            .get("face")
            .ok_or_else(|| SmirkError::missing("assets vertex masks", vec!["face".into()]))?;
        let render_triangles = render::face_region_triangles(&flame.faces, face);
        let region_weights = mask::region_weights(&assets.triangle_masks, flame.faces.len())?;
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
            fit: Default::default(),
            mediapipe_indices: assets.mediapipe_indices.clone(),
            arkit: None,
        })
    }

    /// SMIRK's hole dilation (10 px at 224) scaled to this crop size, as the trainer does.
    fn dilation_radius(&self) -> usize {
        (mask::DILATION_RADIUS * self.size + CROP_SIZE / 2) / CROP_SIZE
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
    /// Errors: no views, more than [`crate::image::views::MAX_VIEWS`], or a view out of range.
    pub fn set_views(&self, views: &[View]) -> Result<()> {
        crate::image::views::check_views(views)?;
        *self.views.write().unwrap_or_else(|e| e.into_inner()) = views.to_vec();
        Ok(())
    }

    /// ARKit's blendshape scores of `params` (name → score in [0, 1], in the map's order), or
    /// `None` when the bundle has no map (see `smirk blendshapes`); an error where the
    /// parameters' lengths are not the map's inputs.
    pub fn blendshapes(
        &self,
        params: &FaceParams,
    ) -> Option<Result<crate::model::arkit::Blendshapes>> {
        self.arkit.as_ref().map(|m| m.named_scores(params))
    }

    /// The bundle's blendshape map, when it has one.
    pub fn arkit_map(&self) -> Option<&crate::model::arkit::ArkitMap> {
        self.arkit.as_ref()
    }

    /// The views each reconstruction reads ([`Self::set_views`]).
    pub fn views(&self) -> Vec<View> {
        self.views.read().unwrap_or_else(|e| e.into_inner()).clone()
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

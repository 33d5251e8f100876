//! The JavaScript surface of the core (wasm32 only), the low-level half of the npm package:
//! `pkg/index.js` is the public API over it (image normalisation, bundle download, typed
//! results). A thin layer in the manner of burn's `mnist-inference-web`: one exported model
//! struct whose methods return `Result<_, JsError>`, plus a panic hook. Every error is a JS
//! `Error` with the core's message; methods take `&self`, so a failed call leaves the instance
//! as it was. Structured values cross as JSON (parameters, changes, manifest, timings),
//! pictures as RGBA bytes, arrays as typed arrays.
//!
//! Backends: the CPU (burn's flex) always; WebGPU (burn-wgpu on the browser's `navigator.gpu`,
//! with the GPU rasterizer of `gpu_render.rs` on the same device) in a build with the `wgpu`
//! feature: `initWebGpu()` once per page, then `SmirkCore.newWebGpu(bundle)`. WebGPU reads
//! results back asynchronously, so the `*Async` methods (Promises) are the ones that work on
//! both; the synchronous ones work on the CPU. When a call fails on the GPU (a lost device, a
//! failed readback) the core says so in `gpuFailure` and the package falls back to the CPU.

use std::cell::RefCell;
use std::rc::Rc;

use wasm_bindgen::prelude::*;
use wasm_bindgen_futures::future_to_promise;

mod files;
mod results;
mod track;

pub use files::{DecodedImage, asset_file_names, convert, decode_image};
pub use results::{EditCore, ReconstructionCore};

use crate::error::SmirkError;
use crate::io::image::{Pixels, RgbImage};
use crate::model::bundle::Bundle;
use crate::params::FaceParams;
use crate::pipeline::{self, EditBase, FaceHint, MaskOptions, Smirk, Timings};

/// Panics (bugs, never bad input) are logged to the console with their message.
#[wasm_bindgen(start)]
fn start() {
    console_error_panic_hook::set_once();
}

fn js(e: SmirkError) -> JsError {
    JsError::new(&e.to_string())
}

fn json<T: serde::Serialize>(v: &T) -> Result<String, JsError> {
    serde_json::to_string(v).map_err(|e| JsError::new(&e.to_string()))
}

/// A square CHW picture in [0, 1] (the crop size: 224 for SMIRK) as RGBA bytes.
fn rgba224(chw: &[f32]) -> Result<Vec<u8>, JsError> {
    let side = ((chw.len() / 3) as f64).sqrt().round() as usize;
    Ok(RgbImage::from_chw(chw, side, side).map_err(js)?.to_rgba8())
}

fn timings_json(t: &Timings) -> Result<String, JsError> {
    let mut m: serde_json::Map<String, serde_json::Value> = t
        .stages
        .iter()
        .map(|(k, v)| (k.to_string(), (*v).into()))
        .collect();
    m.insert("total".into(), t.total().into());
    json(&m)
}

/// Parameters from their JSON (`FaceParams`' field names), with `changes_json` applied.
fn params_from_json(
    params_json: &str,
    changes_json: Option<String>,
) -> Result<FaceParams, JsError> {
    let mut p: FaceParams =
        serde_json::from_str(params_json).map_err(|e| JsError::new(&format!("params: {e}")))?;
    if let Some(c) = changes_json {
        p.apply_changes_json(&c).map_err(js)?;
    }
    p.validate().map_err(js)?;
    Ok(p)
}

/// The adapter name of the CPU backend.
pub const CPU_ADAPTER: &str = "cpu (burn flex)";

fn cpu() -> Result<burn::tensor::Device, JsError> {
    crate::device::parse_device("cpu").map_err(js)
}

/// Whether this build has the WebGPU backend (the `wgpu` feature).
#[wasm_bindgen(js_name = hasWebGpu)]
pub fn has_webgpu() -> bool {
    cfg!(feature = "wgpu")
}

#[cfg(feature = "wgpu")]
mod webgpu;

/// Start the WebGPU backend for this page (burn-wgpu on `navigator.gpu`, and the GPU
/// rasterizer); resolves to the adapter's name. Once per page: later calls resolve at once.
#[cfg(feature = "wgpu")]
#[wasm_bindgen(js_name = initWebGpu)]
pub async fn init_webgpu() -> Result<String, JsError> {
    let w = webgpu::init().await.map_err(|e| JsError::new(&e))?;
    Ok(w.adapter.clone())
}

/// The page's `GPUDevice` (burn's and the rasterizer's), for its `lost` promise: a lost device
/// can leave GPU calls pending forever, so the package watches it. `undefined` before
/// `initWebGpu()`.
#[cfg(feature = "wgpu")]
#[wasm_bindgen(js_name = webGpuDevice)]
pub fn webgpu_device() -> JsValue {
    webgpu::get()
        .and_then(|w| w.setup.device.as_webgpu().map(|d| JsValue::from(d.clone())))
        .unwrap_or(JsValue::UNDEFINED)
}

/// For tests: destroy the page's WebGPU device, as a GPU reset would lose it.
#[cfg(feature = "wgpu")]
#[wasm_bindgen(js_name = loseWebGpuDeviceForTesting)]
pub fn lose_webgpu_device_for_testing() -> bool {
    match webgpu::get() {
        Some(w) => {
            w.setup.device.destroy();
            true
        }
        None => false,
    }
}

/// Where a core runs, and how its GPU calls failed (shared with its pending calls).
#[derive(Clone)]
struct Engine {
    smirk: Rc<Smirk>,
    backend: &'static str,
    adapter: String,
    gpu_failure: Rc<RefCell<Option<String>>>,
}

impl Engine {
    /// A core error as a JS `Error`; on the GPU, a backend error (a failed readback or draw,
    /// a lost device) is also recorded, for the package to fall back to the CPU.
    fn fail(&self, e: SmirkError) -> JsError {
        if self.backend == "webgpu"
            && let Some(m) = e.backend_failure()
        {
            *self.gpu_failure.borrow_mut() = Some(m.to_string());
            #[cfg(feature = "wgpu")]
            if let Some(w) = webgpu::get() {
                w.failed.borrow_mut().get_or_insert_with(|| m.to_string());
            }
        }
        js(e)
    }
}

fn mask_options(seed: u32) -> MaskOptions {
    MaskOptions {
        seed: seed.into(),
        ..MaskOptions::default()
    }
}

/// The face hint of a reconstruct call.
fn face_hint(landmarks: Option<Vec<f32>>, bbox: Option<Vec<f32>>) -> Result<FaceHint, JsError> {
    Ok(FaceHint {
        landmarks: landmarks
            .map(|l| FaceHint::landmarks_from_flat(&l))
            .transpose()
            .map_err(js)?,
        bbox: bbox
            .map(|b| FaceHint::bbox_from_slice(&b))
            .transpose()
            .map_err(js)?,
    })
}

/// `N x 2` points from a flat buffer; an odd length is an error saying so.
fn points2(flat: &[f32]) -> Result<Vec<[f32; 2]>, JsError> {
    if !flat.len().is_multiple_of(2) {
        return Err(js(SmirkError::shape(
            "hull points",
            "N x 2 values",
            format!("{} values", flat.len()),
        )));
    }
    Ok(flat.chunks_exact(2).map(|p| [p[0], p[1]]).collect())
}

fn reconstruction_core(
    smirk: &Smirk,
    image: Pixels,
    rec: pipeline::Reconstruction,
) -> Result<ReconstructionCore, JsError> {
    let overlay = smirk
        .overlay_rgba8(image, &rec.crop, &rec.posed.render)
        .map_err(js)?;
    Ok(ReconstructionCore {
        blendshapes: blendshapes_json(smirk, rec.read_params())?,
        overlay,
        width: image.width(),
        height: image.height(),
        rec: Rc::new(rec),
    })
}

/// A crop transform from JavaScript's 3x3 row-major numbers.
fn crop_of(t: &[f64]) -> Result<crate::image::crop::CropTransform, JsError> {
    if t.len() != 9 || t.iter().any(|v| !v.is_finite()) {
        return Err(JsError::new(&format!(
            "crop transform: expected 9 finite numbers (3x3 row-major), got {}",
            t.len()
        )));
    }
    Ok(crate::image::crop::CropTransform {
        matrix: std::array::from_fn(|i| std::array::from_fn(|j| t[3 * i + j])),
    })
}

/// ARKit's blendshape scores of `params` as a JSON object (name → score), or `null` when the
/// bundle has no map.
fn blendshapes_json(smirk: &Smirk, params: &FaceParams) -> Result<String, JsError> {
    match smirk.blendshapes(params) {
        Some(b) => json(&b.map_err(js)?),
        None => Ok("null".into()),
    }
}

fn edit_core(
    smirk: &Smirk,
    params: &FaceParams,
    edit: &pipeline::Edit,
) -> Result<EditCore, JsError> {
    Ok(EditCore {
        blendshapes: blendshapes_json(smirk, params)?,
        photo: None,
        params: json(params)?,
        vertices: edit.posed.vertices.clone(),
        landmarks_crop: edit
            .posed
            .landmarks_mp_crop
            .iter()
            .flatten()
            .copied()
            .collect(),
        render: rgba224(&edit.posed.render.image)?,
        masked: rgba224(&edit.masked)?,
        synth: rgba224(&edit.synth)?,
        timings: timings_json(&edit.timings)?,
    })
}

/// A loaded bundle on one backend.
#[wasm_bindgen]
pub struct SmirkCore {
    engine: Engine,
    manifest: String,
    mediapipe_indices: Vec<u32>,
}

impl SmirkCore {
    /// The bundle is taken, not borrowed: its weights move into the networks (see
    /// [`Bundle::from_vec`], [`Smirk::from_bundle_taking_weights`]), since the wasm heap never
    /// shrinks and every copy made while loading stays in it.
    fn build(
        bundle: Vec<u8>,
        backend: &'static str,
        adapter: String,
        make: impl FnOnce(&mut Bundle) -> crate::Result<Smirk>,
    ) -> Result<SmirkCore, JsError> {
        let mut b = Bundle::from_vec(bundle).map_err(js)?;
        let smirk = make(&mut b).map_err(js)?;
        Ok(SmirkCore {
            engine: Engine {
                smirk: Rc::new(smirk),
                backend,
                adapter,
                gpu_failure: Rc::new(RefCell::new(None)),
            },
            manifest: json(&b.manifest)?,
            mediapipe_indices: b.assets.mediapipe_indices,
        })
    }

    fn smirk(&self) -> &Smirk {
        &self.engine.smirk
    }
}

#[wasm_bindgen]
impl SmirkCore {
    /// Parse a bundle (its bytes) and build the model on the CPU backend.
    #[wasm_bindgen(constructor)]
    pub fn new(bundle: Vec<u8>) -> Result<SmirkCore, JsError> {
        let device = cpu()?;
        Self::build(bundle, "cpu", CPU_ADAPTER.into(), |b| {
            Smirk::from_bundle_taking_weights(b, &device, &device)
        })
    }

    /// Parse a bundle and build the model on WebGPU (after `initWebGpu()`): the networks on
    /// burn-wgpu, the rasterizer on the same GPU, FLAME on the CPU (its head-rotation read is
    /// synchronous, which WebGPU cannot do).
    #[cfg(feature = "wgpu")]
    #[wasm_bindgen(js_name = newWebGpu)]
    pub fn new_webgpu(bundle: Vec<u8>) -> Result<SmirkCore, JsError> {
        let w = webgpu::get()
            .ok_or_else(|| JsError::new("WebGPU is not started: call initWebGpu() first"))?;
        if let Some(why) = w.failed.borrow().as_ref() {
            return Err(JsError::new(&format!(
                "WebGPU failed earlier in this page ({why}); reload the page to use it again"
            )));
        }
        let device = cpu()?;
        Self::build(bundle, "webgpu", w.adapter.clone(), |b| {
            Ok(Smirk::from_bundle_taking_weights(b, &w.device, &device)?
                .with_gpu_render(w.renderer.clone()))
        })
    }

    /// Mirror averaging on or off (off by default): reconstructions then also encode the crop
    /// mirrored left to right and average the two reads (one more encoder call; a lower
    /// landmark error on the open model, open-model/README.md).
    #[wasm_bindgen(js_name = setMirrorAverage)]
    pub fn set_mirror_average(&self, on: bool) -> Result<(), JsError> {
        self.smirk().set_mirror_average(on).map_err(js)
    }

    #[wasm_bindgen(getter, js_name = mirrorAverage)]
    pub fn mirror_average(&self) -> bool {
        self.smirk().mirror_average()
    }

    /// Test-time views: reconstructions read the face in `n` crops (1, 3, 5, 7 or 9; the
    /// crop itself, zoomed by ±7% and/or moved by 2% of its side) and average the reads (one
    /// encoder call per view, two with mirror averaging). 1 by default.
    #[wasm_bindgen(js_name = setViews)]
    pub fn set_views(&self, n: usize) -> Result<(), JsError> {
        let views = crate::image::views::View::preset(n).map_err(js)?;
        self.smirk().set_views(&views).map_err(js)
    }

    #[wasm_bindgen(getter)]
    pub fn views(&self) -> usize {
        self.smirk().views().len()
    }

    /// Test-time landmark fitting: reconstructions given MediaPipe's landmarks take `steps`
    /// Levenberg-Marquardt steps on them after the encoder (0, the default, turns it off).
    #[wasm_bindgen(js_name = setFit)]
    pub fn set_fit(&self, steps: usize) -> Result<(), JsError> {
        self.smirk()
            .set_fit(crate::pipeline::FitOptions::steps(steps))
            .map_err(js)
    }

    #[wasm_bindgen(getter)]
    pub fn fit(&self) -> usize {
        self.smirk().fit_options().steps
    }

    /// The bundle's manifest, JSON.
    #[wasm_bindgen(getter)]
    pub fn manifest(&self) -> String {
        self.manifest.clone()
    }

    /// "cpu" or "webgpu".
    #[wasm_bindgen(getter)]
    pub fn backend(&self) -> String {
        self.engine.backend.into()
    }

    #[wasm_bindgen(getter, js_name = adapterName)]
    pub fn adapter_name(&self) -> String {
        self.engine.adapter.clone()
    }

    /// Why a call on the GPU failed (then the package moves this model to the CPU).
    #[wasm_bindgen(getter, js_name = gpuFailure)]
    pub fn gpu_failure(&self) -> Option<String> {
        self.engine.gpu_failure.borrow().clone()
    }

    /// Triangles, F x 3 flattened.
    #[wasm_bindgen(getter)]
    pub fn faces(&self) -> Vec<u32> {
        self.smirk()
            .flame()
            .faces()
            .iter()
            .flatten()
            .copied()
            .collect()
    }

    /// Which of MediaPipe's 478 points the 105 projected landmarks are.
    #[wasm_bindgen(getter, js_name = landmarkIndices)]
    pub fn landmark_indices(&self) -> Vec<u32> {
        self.mediapipe_indices.clone()
    }

    /// Reconstruct the face in an RGBA or RGB photo. `landmarks`: MediaPipe's 478 points,
    /// 478 x 2 or 478 x 3 flattened; `bbox`: [x, y, w, h] when there are none. Synchronous:
    /// the CPU backend only (see `reconstructAsync`).
    pub fn reconstruct(
        &self,
        pixels: &[u8],
        width: usize,
        height: usize,
        landmarks: Option<Vec<f32>>,
        bbox: Option<Vec<f32>>,
        seed: u32,
    ) -> Result<ReconstructionCore, JsError> {
        let image = Pixels::new(pixels, width, height).map_err(js)?;
        let hint = face_hint(landmarks, bbox)?;
        let rec = self
            .smirk()
            .reconstruct(image, &hint, mask_options(seed))
            .map_err(|e| self.engine.fail(e))?;
        reconstruction_core(self.smirk(), image, rec)
    }

    /// `reconstruct` on any backend: a Promise of a `ReconstructionCore`.
    #[wasm_bindgen(js_name = reconstructAsync)]
    pub fn reconstruct_async(
        &self,
        pixels: Vec<u8>,
        width: usize,
        height: usize,
        landmarks: Option<Vec<f32>>,
        bbox: Option<Vec<f32>>,
        seed: u32,
    ) -> Result<js_sys::Promise, JsError> {
        // Checked here, so that bad pixels throw rather than reject; the bytes move into the
        // future (taken as a Vec: wasm-bindgen's copy into the wasm memory is the only one).
        Pixels::new(&pixels, width, height).map_err(js)?;
        let hint = face_hint(landmarks, bbox)?;
        let engine = self.engine.clone();
        Ok(future_to_promise(async move {
            let image = Pixels::new(&pixels, width, height).map_err(js)?;
            let rec = engine
                .smirk
                .reconstruct_async(image, &hint, mask_options(seed))
                .await
                .map_err(|e| engine.fail(e))?;
            Ok(reconstruction_core(&engine.smirk, image, rec)?.into())
        }))
    }

    /// The neural re-render of a reconstruction, from the parts of it an edit needs (its
    /// `cropImage`, `hullPoints` and `screenVertices`, which the caller keeps: nothing of a
    /// reconstruction need stay in the wasm memory), with `params_json` (FaceParams JSON, e.g.
    /// the reconstruction's own) changed by `changes_json` (see `FaceParams::apply_changes_json`).
    /// Synchronous: the CPU backend only (see `editAsync`).
    pub fn edit(
        &self,
        crop_image: &[f32],
        hull_points: &[f32],
        screen_vertices: &[f32],
        params_json: &str,
        changes_json: Option<String>,
        seed: u32,
    ) -> Result<EditCore, JsError> {
        let params = params_from_json(params_json, changes_json)?;
        let hull = points2(hull_points)?;
        let base = EditBase {
            crop_image,
            hull_points: &hull,
            screen_vertices,
        };
        let edit = self
            .smirk()
            .edit_base(base, &params, mask_options(seed))
            .map_err(|e| self.engine.fail(e))?;
        edit_core(self.smirk(), &params, &edit)
    }

    /// `edit` on any backend: a Promise of an `EditCore`. With the reconstruction's photo
    /// (RGBA `width x height`) and its `crop_transform` (3x3 row-major), the edit comes back as
    /// that photo too (`takePhoto`), the re-render pasted in where the edit changed the face.
    #[allow(clippy::too_many_arguments)] // the flat form JavaScript calls
    #[wasm_bindgen(js_name = editAsync)]
    pub fn edit_async(
        &self,
        crop_image: Vec<f32>,
        hull_points: &[f32],
        screen_vertices: Vec<f32>,
        params_json: &str,
        changes_json: Option<String>,
        seed: u32,
        photo: Option<Vec<u8>>,
        width: usize,
        height: usize,
        crop_transform: Option<Vec<f64>>,
    ) -> Result<js_sys::Promise, JsError> {
        let unedited = params_from_json(params_json, None)?;
        let params = params_from_json(params_json, changes_json)?;
        let hull = points2(hull_points)?;
        let target = match (photo, crop_transform) {
            (Some(px), Some(t)) => {
                Pixels::new(&px, width, height).map_err(js)?;
                Some((px, crop_of(&t)?))
            }
            (None, None) => None,
            _ => {
                return Err(JsError::new(
                    "edit: the photo and its crop transform go together",
                ));
            }
        };
        let engine = self.engine.clone();
        Ok(future_to_promise(async move {
            let base = EditBase {
                crop_image: &crop_image,
                hull_points: &hull,
                screen_vertices: &screen_vertices,
            };
            let edit = engine
                .smirk
                .edit_base_async(base, &params, mask_options(seed))
                .await
                .map_err(|e| engine.fail(e))?;
            let mut core = edit_core(&engine.smirk, &params, &edit)?;
            if let Some((px, tform)) = target {
                let image = Pixels::new(&px, width, height).map_err(js)?;
                let rgba = engine
                    .smirk
                    .edit_photo_rgba8_async(image.into(), &tform, base, &unedited, &edit)
                    .await
                    .map_err(|e| engine.fail(e))?;
                core.photo = Some(rgba);
            }
            Ok(core.into())
        }))
    }

    /// The shaded 224 render (RGBA) of `params_json` (FaceParams JSON). Synchronous: the CPU
    /// backend only (see `renderAsync`).
    pub fn render(&self, params_json: &str) -> Result<Vec<u8>, JsError> {
        let p = params_from_json(params_json, None)?;
        let posed = self.smirk().pose(&p).map_err(|e| self.engine.fail(e))?;
        rgba224(&posed.render.image)
    }

    /// `render` on any backend: a Promise of the RGBA bytes (a `Uint8Array`).
    #[wasm_bindgen(js_name = renderAsync)]
    pub fn render_async(&self, params_json: &str) -> Result<js_sys::Promise, JsError> {
        let p = params_from_json(params_json, None)?;
        let engine = self.engine.clone();
        Ok(future_to_promise(async move {
            let posed = engine
                .smirk
                .pose_async(&p)
                .await
                .map_err(|e| engine.fail(e))?;
            Ok(js_sys::Uint8Array::from(rgba224(&posed.render.image)?.as_slice()).into())
        }))
    }

    /// Wavefront OBJ of model-space vertices (V x 3 flattened) on the model's triangles.
    #[wasm_bindgen(js_name = exportObj)]
    pub fn export_obj(&self, vertices: &[f32]) -> Result<String, JsError> {
        let v = self.smirk().flame().num_vertices() * 3;
        if vertices.len() != v {
            return Err(js(SmirkError::shape(
                "vertices",
                format!("{v} values"),
                vertices.len().to_string(),
            )));
        }
        Ok(crate::io::obj::to_obj(
            vertices,
            self.smirk().flame().faces(),
        ))
    }

    /// glTF 2.0 binary of `params_json` (FaceParams JSON): the neutral shaped mesh, the
    /// expression (the `targets` strongest blendshapes, all when absent) and eyelids as morph
    /// targets, FLAME's joints as a skin with the jaw (and, with `global_pose`, the head)
    /// rotation (`model::flame::rig`).
    #[wasm_bindgen(js_name = exportGlb)]
    pub fn export_glb(
        &self,
        params_json: &str,
        targets: Option<u32>,
        global_pose: bool,
    ) -> Result<Vec<u8>, JsError> {
        let p = params_from_json(params_json, None)?;
        let rig = crate::model::flame::rig::Rig::new(self.smirk().flame()).map_err(js)?;
        let options = crate::model::flame::rig::GltfOptions {
            targets: targets.map(|n| n as usize),
            global_pose,
        };
        rig.glb(&p, &options).map_err(js)
    }
}

//! The JavaScript surface of the core (wasm32 only), the low-level half of the npm package:
//! `pkg/index.js` is the public API over it (image normalisation, bundle download, typed
//! results). A thin layer in the manner of burn's `mnist-inference-web`: one exported model
//! struct whose methods return `Result<_, JsError>`, plus a panic hook. Every error is a JS
//! `Error` with the core's message; methods take `&self`, so a failed call leaves the instance
//! as it was. Structured values cross as JSON (parameters, changes, manifest, timings),
//! pictures as RGBA bytes, arrays as typed arrays.

use wasm_bindgen::prelude::*;

use crate::bundle::{self, Bundle, ConvertInfo, Storage};
use crate::camera::CROP_SIZE;
use crate::error::SmirkError;
use crate::image_io::RgbImage;
use crate::io::AssetFiles;
use crate::params::FaceParams;
use crate::pipeline::{self, FaceHint, MaskOptions, Smirk, Timings};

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

/// A 224 CHW picture in [0, 1] as RGBA bytes.
fn rgba224(chw: &[f32]) -> Result<Vec<u8>, JsError> {
    Ok(RgbImage::from_chw(chw, CROP_SIZE, CROP_SIZE)
        .map_err(js)?
        .to_rgba8())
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

/// The name of the only backend this build runs on.
pub const CPU_ADAPTER: &str = "cpu (burn flex)";

fn cpu() -> Result<burn::tensor::Device, JsError> {
    crate::device::parse_device("cpu").map_err(js)
}

/// A loaded bundle on the CPU backend.
#[wasm_bindgen]
pub struct SmirkCore {
    smirk: Smirk,
    manifest: String,
    mediapipe_indices: Vec<u32>,
}

#[wasm_bindgen]
impl SmirkCore {
    /// Parse a bundle (its bytes) and build the model.
    #[wasm_bindgen(constructor)]
    pub fn new(bundle: &[u8]) -> Result<SmirkCore, JsError> {
        let b = Bundle::from_bytes(bundle).map_err(js)?;
        let smirk = Smirk::from_bundle(&b, &cpu()?).map_err(js)?;
        Ok(SmirkCore {
            smirk,
            manifest: json(&b.manifest)?,
            mediapipe_indices: b.assets.mediapipe_indices,
        })
    }

    /// The bundle's manifest, JSON.
    #[wasm_bindgen(getter)]
    pub fn manifest(&self) -> String {
        self.manifest.clone()
    }

    #[wasm_bindgen(getter, js_name = adapterName)]
    pub fn adapter_name(&self) -> String {
        CPU_ADAPTER.into()
    }

    /// Triangles, F x 3 flattened.
    #[wasm_bindgen(getter)]
    pub fn faces(&self) -> Vec<u32> {
        self.smirk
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
    /// 478 x 2 or 478 x 3 flattened; `bbox`: [x, y, w, h] when there are none.
    pub fn reconstruct(
        &self,
        pixels: &[u8],
        width: usize,
        height: usize,
        landmarks: Option<Vec<f32>>,
        bbox: Option<Vec<f32>>,
        seed: u32,
    ) -> Result<ReconstructionCore, JsError> {
        let image = RgbImage::from_pixels(pixels, width, height).map_err(js)?;
        let hint = FaceHint {
            landmarks: landmarks
                .map(|l| FaceHint::landmarks_from_flat(&l))
                .transpose()
                .map_err(js)?,
            bbox: bbox
                .map(|b| FaceHint::bbox_from_slice(&b))
                .transpose()
                .map_err(js)?,
        };
        let mask = MaskOptions {
            seed: seed.into(),
            ..MaskOptions::default()
        };
        let rec = self.smirk.reconstruct(&image, &hint, mask).map_err(js)?;
        let overlay = self
            .smirk
            .overlay(&image, &rec.crop, &rec.posed.render)
            .map_err(js)?;
        Ok(ReconstructionCore {
            overlay: overlay.to_rgba8(),
            width,
            height,
            rec,
        })
    }

    /// The neural re-render of `rec` with `params_json` (FaceParams JSON, e.g. the
    /// reconstruction's own) changed by `changes_json` (see `FaceParams::apply_changes_json`).
    pub fn edit(
        &self,
        rec: &ReconstructionCore,
        params_json: &str,
        changes_json: Option<String>,
        seed: u32,
    ) -> Result<EditCore, JsError> {
        let params = params_from_json(params_json, changes_json)?;
        let mask = MaskOptions {
            seed: seed.into(),
            ..MaskOptions::default()
        };
        let edit = self.smirk.edit(&rec.rec, &params, mask).map_err(js)?;
        Ok(EditCore {
            params: json(&params)?,
            render: rgba224(&edit.posed.render.image)?,
            masked: rgba224(&edit.masked)?,
            synth: rgba224(&edit.synth)?,
            timings: timings_json(&edit.timings)?,
        })
    }

    /// The shaded 224 render (RGBA) of `params_json` (FaceParams JSON).
    pub fn render(&self, params_json: &str) -> Result<Vec<u8>, JsError> {
        let p = params_from_json(params_json, None)?;
        let posed = self.smirk.pose(&p).map_err(js)?;
        rgba224(&posed.render.image)
    }

    /// Wavefront OBJ of model-space vertices (V x 3 flattened) on the model's triangles.
    #[wasm_bindgen(js_name = exportObj)]
    pub fn export_obj(&self, vertices: &[f32]) -> Result<String, JsError> {
        let v = self.smirk.flame().num_vertices() * 3;
        if vertices.len() != v {
            return Err(js(SmirkError::shape(
                "vertices",
                format!("{v} values"),
                vertices.len().to_string(),
            )));
        }
        Ok(crate::obj::to_obj(vertices, self.smirk.flame().faces()))
    }
}

/// One reconstruction: the core's state (kept for edits) and its results.
#[wasm_bindgen]
pub struct ReconstructionCore {
    rec: pipeline::Reconstruction,
    overlay: Vec<u8>,
    width: usize,
    height: usize,
}

#[wasm_bindgen]
impl ReconstructionCore {
    /// FaceParams JSON.
    #[wasm_bindgen(getter)]
    pub fn params(&self) -> Result<String, JsError> {
        json(&self.rec.params)
    }

    #[wasm_bindgen(getter)]
    pub fn vertices(&self) -> Vec<f32> {
        self.rec.posed.vertices.clone()
    }

    /// The 105 MediaPipe landmarks in photo pixels, 105 x 2 flattened.
    #[wasm_bindgen(getter)]
    pub fn landmarks(&self) -> Vec<f32> {
        self.rec
            .landmarks_mp_image
            .iter()
            .flatten()
            .copied()
            .collect()
    }

    /// Photo → crop, 3x3 row-major.
    #[wasm_bindgen(getter, js_name = cropTransform)]
    pub fn crop_transform(&self) -> Vec<f64> {
        self.rec.crop.matrix.iter().flatten().copied().collect()
    }

    /// RGBA 224.
    #[wasm_bindgen(getter)]
    pub fn crop(&self) -> Result<Vec<u8>, JsError> {
        rgba224(&self.rec.crop_image)
    }

    /// RGBA 224.
    #[wasm_bindgen(getter)]
    pub fn render(&self) -> Result<Vec<u8>, JsError> {
        rgba224(&self.rec.posed.render.image)
    }

    /// RGBA, the photo's size.
    #[wasm_bindgen(getter)]
    pub fn overlay(&self) -> Vec<u8> {
        self.overlay.clone()
    }

    #[wasm_bindgen(getter)]
    pub fn width(&self) -> usize {
        self.width
    }

    #[wasm_bindgen(getter)]
    pub fn height(&self) -> usize {
        self.height
    }

    /// RGBA 224, when the bundle has a translator.
    #[wasm_bindgen(getter)]
    pub fn masked(&self) -> Result<Option<Vec<u8>>, JsError> {
        self.rec.masked.as_deref().map(rgba224).transpose()
    }

    /// RGBA 224, when the bundle has a translator.
    #[wasm_bindgen(getter)]
    pub fn synth(&self) -> Result<Option<Vec<u8>>, JsError> {
        self.rec.synth.as_deref().map(rgba224).transpose()
    }

    #[wasm_bindgen(getter)]
    pub fn warnings(&self) -> Vec<String> {
        self.rec.warnings.clone()
    }

    /// `{stage: ms, ..., total}` JSON.
    #[wasm_bindgen(getter)]
    pub fn timings(&self) -> Result<String, JsError> {
        timings_json(&self.rec.timings)
    }
}

/// The results of an edit.
#[wasm_bindgen]
pub struct EditCore {
    params: String,
    render: Vec<u8>,
    masked: Vec<u8>,
    synth: Vec<u8>,
    timings: String,
}

#[wasm_bindgen]
impl EditCore {
    /// FaceParams JSON (the edited parameters).
    #[wasm_bindgen(getter)]
    pub fn params(&self) -> String {
        self.params.clone()
    }
    /// RGBA 224.
    #[wasm_bindgen(getter)]
    pub fn render(&self) -> Vec<u8> {
        self.render.clone()
    }
    /// RGBA 224.
    #[wasm_bindgen(getter)]
    pub fn masked(&self) -> Vec<u8> {
        self.masked.clone()
    }
    /// RGBA 224.
    #[wasm_bindgen(getter)]
    pub fn synth(&self) -> Vec<u8> {
        self.synth.clone()
    }
    /// `{stage: ms, ..., total}` JSON.
    #[wasm_bindgen(getter)]
    pub fn timings(&self) -> String {
        self.timings.clone()
    }
}

/// The asset file names `convert` takes, in the official repository's `assets/` layout.
#[wasm_bindgen(js_name = assetFileNames)]
pub fn asset_file_names() -> Vec<String> {
    crate::io::ASSET_FILE_NAMES
        .iter()
        .map(|s| s.to_string())
        .collect()
}

/// Build a bundle from a FLAME model, SMIRK's assets (`names[i]` is the file name of
/// `files[i]`, a `Uint8Array`) and optionally a `SMIRK_em1.pt`, as `smirk convert` does.
#[wasm_bindgen]
pub fn convert(
    flame: &[u8],
    names: Vec<String>,
    files: js_sys::Array,
    checkpoint: Option<Vec<u8>>,
    f16: bool,
) -> Result<Vec<u8>, JsError> {
    let bytes: Vec<Vec<u8>> = files
        .iter()
        .map(|f| js_sys::Uint8Array::new(&f).to_vec())
        .collect();
    let assets = AssetFiles::from_named("assets", |n| {
        names
            .iter()
            .position(|m| m == n)
            .and_then(|i| bytes.get(i))
            .map(Vec::as_slice)
    })
    .map_err(js)?;
    let device = cpu()?;
    let networks = checkpoint
        .map(|c| crate::weights::checkpoint_from_bytes(&c, &device))
        .transpose()
        .map_err(js)?;
    let storage = if f16 { Storage::F16 } else { Storage::F32 };
    let b = bundle::convert(
        flame,
        &assets,
        networks.as_ref(),
        storage,
        ConvertInfo::default(),
    )
    .map_err(js)?;
    b.to_bytes().map_err(js)
}

/// Decode PNG, JPEG, WebP or BMP bytes to RGBA (for callers without a canvas, e.g. Node).
#[wasm_bindgen(js_name = decodeImage)]
pub fn decode_image(bytes: &[u8]) -> Result<DecodedImage, JsError> {
    let img = RgbImage::decode(bytes).map_err(js)?;
    Ok(DecodedImage {
        data: img.to_rgba8(),
        width: img.width,
        height: img.height,
    })
}

/// An RGBA picture.
#[wasm_bindgen]
pub struct DecodedImage {
    data: Vec<u8>,
    width: usize,
    height: usize,
}

#[wasm_bindgen]
impl DecodedImage {
    #[wasm_bindgen(getter)]
    pub fn data(&self) -> Vec<u8> {
        self.data.clone()
    }
    #[wasm_bindgen(getter)]
    pub fn width(&self) -> usize {
        self.width
    }
    #[wasm_bindgen(getter)]
    pub fn height(&self) -> usize {
        self.height
    }
}

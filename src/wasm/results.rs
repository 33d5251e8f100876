//! What a reconstruction and an edit hand to JavaScript: parameters as JSON, pictures as RGBA
//! bytes, arrays as typed arrays.

use std::rc::Rc;

use wasm_bindgen::prelude::*;

use super::{json, rgba224, timings_json};
use crate::pipeline;

/// One reconstruction: the core's state (kept for edits) and its results.
#[wasm_bindgen]
pub struct ReconstructionCore {
    pub(super) rec: Rc<pipeline::Reconstruction>,
    pub(super) overlay: Vec<u8>,
    pub(super) width: usize,
    pub(super) height: usize,
    /// ARKit's blendshape scores as JSON (`null` without a map in the bundle).
    pub(super) blendshapes: String,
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

    /// The 224 crop the encoder saw, CHW in [0, 1]: for `edit`.
    #[wasm_bindgen(getter, js_name = cropImage)]
    pub fn crop_image(&self) -> Vec<f32> {
        self.rec.crop_image.clone()
    }

    /// The points the hull mask was built from (crop pixels, N x 2 flattened): for `edit`.
    #[wasm_bindgen(getter, js_name = hullPoints)]
    pub fn hull_points(&self) -> Vec<f32> {
        self.rec.hull_points.iter().flatten().copied().collect()
    }

    /// The posed mesh's screen vertices (V x 3 flattened): for `edit`.
    #[wasm_bindgen(getter, js_name = screenVertices)]
    pub fn screen_vertices(&self) -> Vec<f32> {
        self.rec.posed.screen_vertices.clone()
    }

    /// The overlay (RGBA, the photo's size), moved out: a copy of a photo-sized buffer would
    /// cost as much again in the wasm memory. Once; later calls give an empty array.
    #[wasm_bindgen(js_name = takeOverlay)]
    pub fn take_overlay(&mut self) -> Vec<u8> {
        std::mem::take(&mut self.overlay)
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

    /// The cycle's confidence in (0, 1] (higher is better), when the bundle has a translator.
    #[wasm_bindgen(getter)]
    pub fn confidence(&self) -> Option<f32> {
        self.rec.cycle.map(|c| c.confidence)
    }

    /// ARKit's 52 blendshape scores, `{name: score}` JSON in [0, 1], or `null` when the
    /// bundle has no map.
    #[wasm_bindgen(getter)]
    pub fn blendshapes(&self) -> String {
        self.blendshapes.clone()
    }

    /// `{stage: ms, ..., total}` JSON.
    #[wasm_bindgen(getter)]
    pub fn timings(&self) -> Result<String, JsError> {
        timings_json(&self.rec.timings)
    }

    /// The test-time fit as JSON (`steps`, `errorBeforePx`, `errorAfterPx`, `kept`), or
    /// `null` when none ran.
    #[wasm_bindgen(getter)]
    pub fn fit(&self) -> String {
        match &self.rec.fit {
            Some(f) => serde_json::json!({
                "steps": f.steps,
                "errorBeforePx": f.error_before_px,
                "errorAfterPx": f.error_after_px,
                "kept": f.kept,
            })
            .to_string(),
            None => "null".into(),
        }
    }
}

/// The results of an edit.
#[wasm_bindgen]
pub struct EditCore {
    /// The edited photo (RGBA, the photo's size), when the photo was given.
    pub(super) photo: Option<Vec<u8>>,
    pub(super) params: String,
    /// The edited mesh: model-space vertices (V x 3) and its landmarks in crop pixels (L x 2).
    pub(super) vertices: Vec<f32>,
    pub(super) landmarks_crop: Vec<f32>,
    pub(super) render: Vec<u8>,
    pub(super) masked: Vec<u8>,
    pub(super) synth: Vec<u8>,
    pub(super) timings: String,
    /// ARKit's blendshape scores of the edited parameters as JSON (`null` without a map).
    pub(super) blendshapes: String,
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
    /// ARKit's blendshape scores of the edited parameters, `{name: score}` JSON or `null`.
    #[wasm_bindgen(getter)]
    pub fn blendshapes(&self) -> String {
        self.blendshapes.clone()
    }
    /// The edited mesh's model-space vertices, V x 3 flattened.
    #[wasm_bindgen(getter)]
    pub fn vertices(&self) -> Vec<f32> {
        self.vertices.clone()
    }
    /// The edited mesh's MediaPipe landmarks in crop pixels, L x 2 flattened.
    #[wasm_bindgen(getter, js_name = landmarksCrop)]
    pub fn landmarks_crop(&self) -> Vec<f32> {
        self.landmarks_crop.clone()
    }
    /// The edited photo (RGBA, the photo's size), moved out (a second call gives `undefined`).
    #[wasm_bindgen(js_name = takePhoto)]
    pub fn take_photo(&mut self) -> Option<Vec<u8>> {
        self.photo.take()
    }
}

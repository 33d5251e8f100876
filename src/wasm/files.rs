//! Files across the boundary: the asset names a bundle needs, a bundle converted from FLAME +
//! SMIRK files in the page, and a photo decoded to RGBA.

use wasm_bindgen::prelude::*;

use super::{cpu, js};
use crate::io::AssetFiles;
use crate::io::image as image_io;
use crate::model::bundle::{self, ConvertInfo, Storage};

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
        .map(|c| crate::model::weights::checkpoint_from_bytes(&c, &device))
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
    let (data, width, height) = image_io::decode_rgba8(bytes).map_err(js)?;
    Ok(DecodedImage {
        data,
        width,
        height,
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
    /// The pixels, moved out (a photo-sized copy would cost as much again in the wasm
    /// memory). Once; later calls give an empty array.
    #[wasm_bindgen(js_name = takeData)]
    pub fn take_data(&mut self) -> Vec<u8> {
        std::mem::take(&mut self.data)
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

//! Network weights: the official SMIRK checkpoint (`SMIRK_em1.pt` layout: natively from its file
//! through burn-store's `PytorchStore`, on every target from its bytes) and the bundle's own
//! safetensors blob (every target, from bytes).
//! Loading is strict: a missing key or one nothing reads (other than BatchNorm's
//! `num_batches_tracked`) is an error that names it.

use burn::module::Module;
use std::collections::BTreeMap;

use burn::store::{
    ApplyResult, FloatCastAdapter, HalfPrecisionAdapter, KeyRemapper, ModuleSnapshot, ModuleStore,
    PyTorchToBurnAdapter, SafetensorsStore,
};
use burn::tensor::DType;
use burn::tensor::Device;

use crate::error::{Result, SmirkError};
use crate::io::ArrayData;
use crate::model::encoder::{EncoderConfig, SmirkEncoder};
use crate::model::translator::{Translator, TranslatorConfig};
use safetensors::tensor::{Dtype, TensorView};

/// Renames the translator's per-block layer names (`encoder1.enc1conv1`) to `UNetBlock`/`ResBlock`
/// fields, after the `smirk_generator.` prefix is stripped.
pub const TRANSLATOR_REMAP: &[(&str, &str)] = &[
    (
        r"^(encoder\d|decoder\d)\.(?:enc|dec)\d(conv|norm)(\d)\.",
        "${1}.${2}${3}.",
    ),
    (
        r"^bottleneck\.bottleneck(conv|norm)(\d)\.",
        "bottleneck.${1}${2}.",
    ),
    (
        r"^resnet_blocks\.(\d+)\.conv_block\.1\.",
        "resnet_blocks.${1}.conv1.",
    ),
    (
        r"^resnet_blocks\.(\d+)\.conv_block\.2\.",
        "resnet_blocks.${1}.norm1.",
    ),
    (
        r"^resnet_blocks\.(\d+)\.conv_block\.5\.",
        "resnet_blocks.${1}.conv2.",
    ),
    (
        r"^resnet_blocks\.(\d+)\.conv_block\.6\.",
        "resnet_blocks.${1}.norm2.",
    ),
];

pub const ENCODER_PREFIX: &str = "smirk_encoder.";
pub const TRANSLATOR_PREFIX: &str = "smirk_generator.";

/// The trained networks a bundle or checkpoint may hold (either can be absent). The field
/// names are the official checkpoint's top-level keys, which are also the tensor prefixes of a
/// bundle's weights: renaming them would change the file format.
#[derive(Module, Debug)]
pub struct Networks {
    pub smirk_encoder: Option<SmirkEncoder>,
    pub smirk_generator: Option<Translator>,
}

/// Sizes of the networks present, as recorded in a bundle manifest.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, Default)]
pub struct NetworkConfig {
    pub encoder: Option<EncoderConfig>,
    pub translator: Option<TranslatorConfig>,
}

impl Networks {
    pub fn new(config: NetworkConfig, device: &Device) -> Self {
        Networks {
            smirk_encoder: config.encoder.map(|c| SmirkEncoder::new(c, device)),
            smirk_generator: config.translator.map(|c| Translator::new(c, device)),
        }
    }

    pub fn config(&self) -> NetworkConfig {
        NetworkConfig {
            encoder: self.smirk_encoder.as_ref().map(|e| e.config()),
            translator: self.smirk_generator.as_ref().map(|g| g.config()),
        }
    }

    /// Serialise to safetensors bytes (burn's parameter names), optionally as f16.
    pub fn to_safetensors(&self, f16: bool) -> Result<Vec<u8>> {
        let mut store = SafetensorsStore::from_bytes(None);
        if f16 {
            store = store.with_to_adapter(HalfPrecisionAdapter::new());
        }
        self.save_into(&mut store)
            .map_err(|e| SmirkError::format("network weights", e.to_string()))?;
        store
            .get_bytes()
            .map_err(|e| SmirkError::format("network weights", e.to_string()))
    }

    /// Load from safetensors bytes written by [`Networks::to_safetensors`].
    pub fn from_safetensors(
        bytes: Vec<u8>,
        config: NetworkConfig,
        device: &Device,
    ) -> Result<Self> {
        let mut net = Networks::new(config, device);
        let tensors = lazy_safetensors(bytes)?;
        // Target-driven: f16 or f32 storage both load as f32 (HalfPrecisionAdapter would flip
        // f32 sources to f16).
        let adapter = Box::new(FloatCastAdapter::to(DType::F32));
        let result = net.apply(tensors, None, Some(adapter), false);
        strict("bundle weights", &result, |_| false)?;
        Ok(net)
    }
}

/// The tensors of a safetensors blob for [`ModuleSnapshot::apply`], its header parsed once;
/// each tensor's bytes are copied out when the applier asks for them. burn-store 0.22.1's
/// `SafetensorsStore` does the same but parses the whole header again for every tensor: with
/// the ~1,000 tensors of the three encoders that was 43% of loading a bundle (quadratic in the
/// tensor count).
fn lazy_safetensors(bytes: Vec<u8>) -> Result<Vec<burn::store::burn_pack::Tensor>> {
    use burn::store::bridge;
    use burn::tensor::TensorData;
    let bad = |e: String| SmirkError::format("bundle weights", e);
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| bad(e.to_string()))?;
    let views: Vec<_> = st
        .tensors()
        .into_iter()
        .map(|(name, v)| {
            let dtype = match v.dtype() {
                Dtype::F32 => DType::F32,
                Dtype::F16 => DType::F16,
                Dtype::BF16 => DType::BF16,
                Dtype::F64 => DType::F64,
                Dtype::I64 => DType::I64,
                Dtype::I32 => DType::I32,
                other => return Err(bad(format!("tensor {name}: unsupported dtype {other:?}"))),
            };
            let range = crate::io::range_in(&bytes, v.data());
            Ok((name, dtype, v.shape().to_vec(), range))
        })
        .collect::<Result<_>>()?;
    drop(st);
    let bytes = std::sync::Arc::new(bytes);
    Ok(views
        .into_iter()
        .map(|(name, dtype, shape, range)| {
            let (bytes, data_shape) = (bytes.clone(), shape.clone());
            bridge::deferred(name, dtype, shape.into(), None, move || {
                TensorData::try_from_bytes_vec(
                    bytes[range.clone()].to_vec(),
                    data_shape.clone(),
                    dtype,
                )
                .map_err(|e| burn::store::burn_pack::Error::TensorBytesSizeMismatch(e.to_string()))
            })
        })
        .collect())
}

/// Turn an [`ApplyResult`] into an error naming what is missing, unexpected or mis-shaped.
fn strict(what: &str, result: &ApplyResult, ignore_unused: impl Fn(&str) -> bool) -> Result<()> {
    if let Some(e) = result.errors.first() {
        return Err(SmirkError::format(what, e.to_string()));
    }
    if !result.missing.is_empty() {
        let keys = result.missing.iter().map(|(k, _)| k.clone()).collect();
        return Err(SmirkError::missing(what, keys));
    }
    let unused: Vec<String> = result
        .unused
        .iter()
        .filter(|k| !k.ends_with("num_batches_tracked") && !ignore_unused(k))
        .cloned()
        .collect();
    if !unused.is_empty() {
        return Err(SmirkError::Unexpected {
            what: what.to_string(),
            keys: unused,
        });
    }
    Ok(())
}

/// The stores' key remapping for one network of the official checkpoint: its prefix
/// (`strip`, a regex) removed and, for the translator, [`TRANSLATOR_REMAP`].
fn remapper(strip: &str, extra: &[(&str, &str)]) -> KeyRemapper {
    std::iter::once((strip, ""))
        .chain(extra.iter().copied())
        .try_fold(KeyRemapper::new(), |r, (f, t)| r.add_pattern(f, t))
        .expect("the remapping patterns are valid regexes")
}

/// Sizes of the networks a checkpoint holds (from its keys and shapes), and an error for keys
/// outside both networks.
pub fn infer_config(shapes: &BTreeMap<String, Vec<usize>>) -> Result<NetworkConfig> {
    let stray: Vec<String> = shapes
        .keys()
        .filter(|k| !k.starts_with(ENCODER_PREFIX) && !k.starts_with(TRANSLATOR_PREFIX))
        .cloned()
        .collect();
    if !stray.is_empty() {
        return Err(SmirkError::Unexpected {
            what: "checkpoint".into(),
            keys: stray,
        });
    }
    let has = |p: &str| shapes.keys().any(|k| k.starts_with(p));
    let encoder = if has(ENCODER_PREFIX) {
        let out = |k: &str| {
            let key = format!("{ENCODER_PREFIX}{k}");
            shapes
                .get(&key)
                .and_then(|s| s.first().copied())
                .ok_or_else(|| SmirkError::missing("checkpoint", vec![key]))
        };
        let n_exp = out("expression_encoder.expression_layers.0.weight")?;
        if n_exp <= 5 {
            return Err(SmirkError::Invalid(format!(
                "checkpoint: expression head has {n_exp} outputs, need > 5"
            )));
        }
        Some(EncoderConfig {
            n_shape: out("shape_encoder.shape_layers.0.weight")?,
            n_exp: n_exp - 5,
        })
    } else {
        None
    };
    let translator = if has(TRANSLATOR_PREFIX) {
        Some(TranslatorConfig::infer(|k| {
            shapes.get(&format!("{TRANSLATOR_PREFIX}{k}")).cloned()
        })?)
    } else {
        None
    };
    if encoder.is_none() && translator.is_none() {
        return Err(SmirkError::missing(
            "checkpoint",
            vec!["smirk_encoder.*".into(), "smirk_generator.*".into()],
        ));
    }
    Ok(NetworkConfig {
        encoder,
        translator,
    })
}

/// Load the networks of a checkpoint in the official layout, one network at a time from
/// `store_for(prefix, remapper)` (a store over the checkpoint, or at least over its keys
/// starting with `prefix`, with that key remapping), each strictly: every key of the network read, none left over but the other network's. The
/// file path and the bytes path differ only in the store they give.
fn load_official<S: ModuleStore>(
    what: &str,
    config: NetworkConfig,
    device: &Device,
    mut store_for: impl FnMut(&str, KeyRemapper) -> S,
) -> Result<Networks> {
    let mut net = Networks::new(config, device);
    if let Some(enc) = net.smirk_encoder.as_mut() {
        let mut store = store_for(ENCODER_PREFIX, remapper(r"^smirk_encoder\.", &[]));
        let r = enc
            .load_from(&mut store)
            .map_err(|e| SmirkError::format(what, e.to_string()))?;
        strict(what, &r, |k| k.starts_with(TRANSLATOR_PREFIX))?;
    }
    if let Some(translator) = net.smirk_generator.as_mut() {
        let mut store = store_for(
            TRANSLATOR_PREFIX,
            remapper(r"^smirk_generator\.", TRANSLATOR_REMAP),
        );
        let r = translator
            .load_from(&mut store)
            .map_err(|e| SmirkError::format(what, e.to_string()))?;
        strict(what, &r, |k| k.starts_with(ENCODER_PREFIX))?;
    }
    Ok(net)
}

/// Load `SMIRK_em1.pt` (or any checkpoint in its layout) from its bytes, on every target: the
/// torch archive is read by [`crate::io::read_checkpoint`], its tensors are repacked under
/// their PyTorch names as safetensors, and loaded through burn-store with the same adapter
/// (`PyTorchToBurnAdapter`), remapping and strict checks as the file path
/// ([`checkpoint::load`]), so both give the same weights.
pub fn checkpoint_from_bytes(bytes: &[u8], device: &Device) -> Result<Networks> {
    let what = "checkpoint";
    let arrays = crate::io::read_checkpoint(bytes)?;
    let shapes = arrays
        .iter()
        .map(|(k, a)| (k.clone(), a.shape.clone()))
        .collect();
    let config = infer_config(&shapes)?;
    // One safetensors blob per network, so neither is copied for the other's store.
    let mut blobs: BTreeMap<&str, Vec<u8>> = BTreeMap::new();
    let mut arrays = arrays;
    for prefix in [ENCODER_PREFIX, TRANSLATOR_PREFIX] {
        let keys: Vec<String> = arrays
            .keys()
            .filter(|k| k.starts_with(prefix))
            .cloned()
            .collect();
        let mut owned = Vec::with_capacity(keys.len());
        for k in keys {
            let a = arrays.remove(&k).expect("listed above");
            let values = match a.data {
                ArrayData::F32(v) => v,
                _ => a.to_f32().map_err(crate::io::in_key(&k))?,
            };
            let raw: Vec<u8> = values.iter().flat_map(|x| x.to_le_bytes()).collect();
            owned.push((k, a.shape, raw));
        }
        let views = owned
            .iter()
            .map(|(k, shape, raw)| {
                TensorView::new(Dtype::F32, shape.clone(), raw)
                    .map(|v| (k.clone(), v))
                    .map_err(|e| SmirkError::format(what, format!("{k}: {e}")))
            })
            .collect::<Result<Vec<_>>>()?;
        let blob = safetensors::serialize(views, None)
            .map_err(|e| SmirkError::format(what, e.to_string()))?;
        blobs.insert(prefix, blob);
    }
    load_official(what, config, device, |prefix, remap| {
        SafetensorsStore::from_bytes(blobs.remove(prefix))
            .with_from_adapter(PyTorchToBurnAdapter)
            .skip_enum_variants(true)
            .remap(remap)
            .allow_partial(true)
    })
}

/// The official checkpoint, read natively from its file by burn-store's `PytorchStore`.
#[cfg(not(target_arch = "wasm32"))]
pub mod checkpoint {
    use super::*;
    use burn::store::PytorchStore;
    use burn::store::pytorch_reader::PytorchReader;
    use std::path::Path;

    /// Keys and shapes of a checkpoint, for inferring network sizes.
    pub fn shapes(path: &Path) -> Result<BTreeMap<String, Vec<usize>>> {
        let what = path.display().to_string();
        let reader =
            PytorchReader::new(path).map_err(|e| SmirkError::format(&what, e.to_string()))?;
        Ok(reader
            .tensors()
            .iter()
            .map(|(k, t)| (k.clone(), t.shape().to_vec()))
            .collect())
    }

    pub use super::infer_config;

    /// Load `SMIRK_em1.pt` (or any checkpoint in its layout) strictly.
    pub fn load(path: &Path, device: &Device) -> Result<Networks> {
        let what = path.display().to_string();
        let config = infer_config(&shapes(path)?)?;
        load_official(&what, config, device, |_, remap| {
            PytorchStore::from_file(path)
                .remap(remap)
                .map_indices_contiguous(false)
                .allow_partial(true)
        })
    }
}

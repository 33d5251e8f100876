//! The bundle: one file with a face model, its assets and (optionally) network weights — what
//! the browser downloads. A safetensors container (bounds-checked, readable from bytes on every
//! target): model arrays as named tensors, the networks as a nested safetensors blob written by
//! burn-store, and a versioned JSON manifest in the header metadata.

mod convert;
mod reader;

pub use convert::*;
pub(crate) use reader::*;

use std::collections::{BTreeMap, HashMap};

use burn::tensor::Device;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

use crate::error::{Result, SmirkError};
use crate::io::model_data::{FlameData, LandmarkEmbedding, SmirkAssets};
use crate::model::flame::FlameConfig;
use crate::model::weights::{NetworkConfig, Networks};

/// Bumped when the layout changes; readers refuse newer versions.
pub const BUNDLE_VERSION: u32 = 1;
const FORMAT: &str = "smirk-bundle";
const MANIFEST_KEY: &str = "smirk.manifest";

/// How float arrays are stored. f16 halves the download; FLAME's template, regressor and
/// skinning weights stay f32 so vertices keep sub-micrometre precision.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Storage {
    F32,
    F16,
}

/// Where a part came from and under what licence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct Provenance {
    pub name: String,
    pub licence: String,
    #[serde(default)]
    pub source: String,
}

/// What a bundle holds, readable without loading the arrays.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    pub storage: Storage,
    /// The face model (e.g. FLAME 2020) and SMIRK's assets.
    pub model: Provenance,
    pub assets: Provenance,
    /// The networks, when present (e.g. the released SMIRK weights).
    pub weights: Option<Provenance>,
    pub num_vertices: usize,
    pub num_faces: usize,
    pub num_joints: usize,
    /// Components in the file / used by the layer.
    pub shape_total: usize,
    pub exp_total: usize,
    pub flame: FlameConfig,
    pub networks: NetworkConfig,
    /// Parameter counts by part ("encoder", "translator", "face_model").
    pub parameter_counts: BTreeMap<String, usize>,
    pub created_by: String,
    /// Side of the square crop the networks were trained on and run at (224 for SMIRK; the
    /// open default is trained smaller on a 2-core machine). Older manifests lack it: 224.
    #[serde(default = "default_image_size")]
    pub image_size: usize,
    /// The side the encoder's pose and shape branches run at, when smaller than `image_size`
    /// (the crop resized for them; [`crate::model::encoder::SmirkEncoder::pose_shape_size`]). Absent:
    /// all three branches see the `image_size` crop.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pose_shape_image_size: Option<usize>,
    /// Free-form notes on how the bundle was made (training recipe, compromises).
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub notes: String,
    /// The map from the parameters to ARKit's 52 blendshape scores (`smirk blendshapes`),
    /// when fitted. Absent in older bundles; readers that predate it ignore it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub arkit: Option<crate::model::arkit::ArkitMap>,
}

fn default_image_size() -> usize {
    crate::camera::CROP_SIZE
}

/// A loaded bundle: model, assets and the networks' weight blob (decoded on demand).
#[derive(Debug, Clone)]
pub struct Bundle {
    pub manifest: Manifest,
    pub flame: FlameData,
    pub assets: SmirkAssets,
    /// safetensors bytes from [`Networks::to_safetensors`].
    pub weights: Option<Vec<u8>>,
}

/// Owned tensor bytes for serialisation.
struct Owned {
    dtype: Dtype,
    shape: Vec<usize>,
    data: Vec<u8>,
}

fn f32s(v: &[f32], shape: Vec<usize>, storage: Storage) -> Owned {
    match storage {
        Storage::F32 => Owned {
            dtype: Dtype::F32,
            shape,
            data: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        },
        Storage::F16 => Owned {
            dtype: Dtype::F16,
            shape,
            data: v
                .iter()
                .flat_map(|x| half::f16::from_f32(*x).to_le_bytes())
                .collect(),
        },
    }
}

fn u32s(v: &[u32]) -> Owned {
    Owned {
        dtype: Dtype::U32,
        shape: vec![v.len()],
        data: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
    }
}

impl Bundle {
    /// Assemble a bundle; the manifest's sizes are filled in from the parts.
    pub fn new(
        flame: FlameData,
        assets: SmirkAssets,
        networks: Option<&Networks>,
        storage: Storage,
        provenance: (Provenance, Provenance, Option<Provenance>),
        flame_config: FlameConfig,
    ) -> Result<Self> {
        let mut counts = BTreeMap::new();
        counts.insert(
            "face_model".to_string(),
            flame.v_template.len()
                + flame.shapedirs.len()
                + flame.posedirs.len()
                + flame.j_regressor.len()
                + flame.weights.len(),
        );
        let (weights, net_config) = match networks {
            Some(n) => {
                if let Some(e) = &n.smirk_encoder {
                    counts.insert("encoder".into(), burn::module::Module::num_params(e));
                }
                if let Some(g) = &n.smirk_generator {
                    counts.insert("translator".into(), burn::module::Module::num_params(g));
                }
                (Some(n.to_safetensors(storage == Storage::F16)?), n.config())
            }
            None => (None, NetworkConfig::default()),
        };
        let manifest = Manifest {
            format: FORMAT.into(),
            version: BUNDLE_VERSION,
            storage,
            model: provenance.0,
            assets: provenance.1,
            weights: provenance.2.filter(|_| weights.is_some()),
            num_vertices: flame.num_vertices,
            num_faces: flame.faces.len(),
            num_joints: flame.num_joints,
            shape_total: flame.shape_total,
            exp_total: flame.exp_total,
            flame: flame_config,
            networks: net_config,
            parameter_counts: counts,
            created_by: format!("smirk-rs {}", env!("CARGO_PKG_VERSION")),
            image_size: crate::camera::CROP_SIZE,
            pose_shape_image_size: None,
            notes: String::new(),
            arkit: None,
        };
        Ok(Bundle {
            manifest,
            flame,
            assets,
            weights,
        })
    }

    /// Serialise to the bundle file format.
    pub fn to_bytes(&self) -> Result<Vec<u8>> {
        let (f, a, s) = (&self.flame, &self.assets, self.manifest.storage);
        let (v, j, k) = (f.num_vertices, f.num_joints, f.shape_total + f.exp_total);
        let mut t: Vec<(String, Owned)> = vec![
            (
                "flame.v_template".into(),
                f32s(&f.v_template, vec![v, 3], Storage::F32),
            ),
            (
                "flame.shapedirs".into(),
                f32s(&f.shapedirs, vec![v, 3, k], s),
            ),
            (
                "flame.posedirs".into(),
                f32s(&f.posedirs, vec![v, 3, 9 * (j - 1)], s),
            ),
            (
                "flame.j_regressor".into(),
                f32s(&f.j_regressor, vec![j, v], Storage::F32),
            ),
            (
                "flame.weights".into(),
                f32s(&f.weights, vec![v, j], Storage::F32),
            ),
            (
                "flame.parents".into(),
                Owned {
                    dtype: Dtype::I64,
                    shape: vec![j],
                    data: f.parents.iter().flat_map(|x| x.to_le_bytes()).collect(),
                },
            ),
            ("flame.faces".into(), {
                let flat: Vec<u32> = f.faces.iter().flatten().copied().collect();
                Owned {
                    shape: vec![f.faces.len(), 3],
                    ..u32s(&flat)
                }
            }),
            ("assets.l_eyelid".into(), f32s(&a.l_eyelid, vec![v, 3], s)),
            ("assets.r_eyelid".into(), f32s(&a.r_eyelid, vec![v, 3], s)),
            (
                "assets.mediapipe_indices".into(),
                u32s(&a.mediapipe_indices),
            ),
        ];
        for (name, e) in [
            ("mediapipe", &a.mediapipe),
            ("fan_static", &a.fan_static),
            ("fan_dynamic", &a.fan_dynamic),
            ("fan_full", &a.fan_full),
        ] {
            t.push((format!("assets.{name}.faces"), u32s(&e.faces)));
            let flat: Vec<f32> = e.bary.iter().flatten().copied().collect();
            t.push((
                format!("assets.{name}.bary"),
                f32s(&flat, vec![e.bary.len(), 3], Storage::F32),
            ));
        }
        for (name, m) in &a.vertex_masks {
            t.push((format!("assets.vertex_mask.{name}"), u32s(m)));
        }
        for (name, m) in &a.triangle_masks {
            t.push((format!("assets.triangle_mask.{name}"), u32s(m)));
        }
        if let Some(w) = &self.weights {
            t.push((
                "weights".into(),
                Owned {
                    dtype: Dtype::U8,
                    shape: vec![w.len()],
                    data: w.clone(),
                },
            ));
        }
        let views: Vec<(String, TensorView)> = t
            .iter()
            .map(|(name, o)| {
                TensorView::new(o.dtype, o.shape.clone(), &o.data)
                    .map(|view| (name.clone(), view))
                    .map_err(|e| SmirkError::format(format!("bundle tensor {name}"), e.to_string()))
            })
            .collect::<Result<_>>()?;
        let manifest = serde_json::to_string(&self.manifest)
            .map_err(|e| SmirkError::format("manifest", e.to_string()))?;
        let meta: HashMap<String, String> = [(MANIFEST_KEY.to_string(), manifest)].into();
        safetensors::serialize(views, Some(meta))
            .map_err(|e| SmirkError::format("bundle", e.to_string()))
    }

    /// Read just the manifest.
    pub fn read_manifest(bytes: &[u8]) -> Result<Manifest> {
        let (_, meta) = SafeTensors::read_metadata(bytes).map_err(not_a_bundle)?;
        let json = meta
            .metadata()
            .as_ref()
            .and_then(|m| m.get(MANIFEST_KEY))
            .ok_or_else(|| SmirkError::format("bundle", "no smirk manifest: not a smirk bundle"))?;
        let manifest: Manifest = serde_json::from_str(json)
            .map_err(|e| SmirkError::format("bundle manifest", e.to_string()))?;
        if manifest.format != FORMAT {
            return Err(SmirkError::format(
                "bundle",
                format!("format is {:?}, expected {FORMAT:?}", manifest.format),
            ));
        }
        if manifest.version > BUNDLE_VERSION {
            return Err(SmirkError::format(
                "bundle",
                format!(
                    "version {} is newer than this library reads ({BUNDLE_VERSION}); upgrade smirk",
                    manifest.version
                ),
            ));
        }
        if let Some(p) = manifest.pose_shape_image_size
            && (!(32..=manifest.image_size).contains(&p) || !p.is_multiple_of(16))
        {
            return Err(SmirkError::format(
                "bundle manifest",
                format!(
                    "pose_shape_image_size {p} is not a multiple of 16 in 32..=image_size ({})",
                    manifest.image_size
                ),
            ));
        }
        if !(32..=1024).contains(&manifest.image_size) || !manifest.image_size.is_multiple_of(16) {
            return Err(SmirkError::format(
                "bundle manifest",
                format!(
                    "image_size {} is not a multiple of 16 in 32..=1024",
                    manifest.image_size
                ),
            ));
        }
        if let Some(map) = &manifest.arkit {
            map.check()
                .map_err(|e| SmirkError::format("bundle manifest arkit", e.to_string()))?;
        }
        Ok(manifest)
    }

    /// Parse a bundle from bytes (a download, a file); the weights are copied out of them.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self> {
        let (mut bundle, weights) = Self::parse(bytes)?;
        bundle.weights = weights.map(|r| bytes[r].to_vec());
        Ok(bundle)
    }

    /// [`Self::from_bytes`] taking the bytes: the weights (most of a bundle) stay in their
    /// allocation, moved to its front, rather than being copied — one bundle-sized buffer at
    /// a time, which is what a wasm loader's peak memory is made of.
    pub fn from_vec(mut bytes: Vec<u8>) -> Result<Self> {
        let (mut bundle, weights) = Self::parse(&bytes)?;
        bundle.weights = weights.map(|r| {
            let n = r.len();
            bytes.copy_within(r, 0);
            bytes.truncate(n);
            bytes.shrink_to_fit();
            bytes
        });
        Ok(bundle)
    }

    /// Everything but the weights, and where the weights lie in `bytes`.
    fn parse(bytes: &[u8]) -> Result<(Self, Option<std::ops::Range<usize>>)> {
        let manifest = Self::read_manifest(bytes)?;
        let st = SafeTensors::deserialize(bytes).map_err(not_a_bundle)?;
        let r = Reader { st: &st };
        let (v, j) = (manifest.num_vertices, manifest.num_joints);
        if j < 3 || v == 0 {
            return Err(SmirkError::Invalid(format!(
                "bundle manifest: {v} vertices and {j} joints"
            )));
        }
        let n = Sizes::of(&manifest)?;
        let faces_flat = r.u32s("flame.faces", Some(n.faces))?;
        let flame = FlameData {
            num_vertices: v,
            num_joints: j,
            v_template: r.f32s("flame.v_template", n.vertices)?,
            shapedirs: r.f32s("flame.shapedirs", n.shapedirs)?,
            shape_total: manifest.shape_total,
            exp_total: manifest.exp_total,
            posedirs: r.f32s("flame.posedirs", n.posedirs)?,
            j_regressor: r.f32s("flame.j_regressor", n.joints_by_vertices)?,
            weights: r.f32s("flame.weights", n.joints_by_vertices)?,
            parents: r.i64s("flame.parents", j)?,
            faces: faces_flat
                .chunks_exact(3)
                .map(|c| [c[0], c[1], c[2]])
                .collect(),
        };
        let emb = |name: &str| -> Result<LandmarkEmbedding> {
            let faces = r.u32s(&format!("assets.{name}.faces"), None)?;
            let bary = r.f32s(&format!("assets.{name}.bary"), faces.len() * 3)?;
            Ok(LandmarkEmbedding {
                faces,
                bary: bary.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
            })
        };
        let masks = |prefix: &str| -> Result<BTreeMap<String, Vec<u32>>> {
            let mut out = BTreeMap::new();
            for name in st.names() {
                if let Some(region) = name.strip_prefix(prefix) {
                    out.insert(region.to_string(), r.u32s(name, None)?);
                }
            }
            Ok(out)
        };
        let assets = SmirkAssets {
            l_eyelid: r.f32s("assets.l_eyelid", n.vertices)?,
            r_eyelid: r.f32s("assets.r_eyelid", n.vertices)?,
            mediapipe: emb("mediapipe")?,
            mediapipe_indices: r.u32s("assets.mediapipe_indices", None)?,
            fan_static: emb("fan_static")?,
            fan_dynamic: emb("fan_dynamic")?,
            fan_full: emb("fan_full")?,
            vertex_masks: masks("assets.vertex_mask.")?,
            triangle_masks: masks("assets.triangle_mask.")?,
        };
        let weights = match st.tensor("weights") {
            Ok(t) if t.dtype() == Dtype::U8 => Some(crate::io::range_in(bytes, t.data())),
            Ok(t) => {
                return Err(SmirkError::format(
                    "bundle weights",
                    format!("dtype {:?}, expected U8", t.dtype()),
                ));
            }
            Err(_) => None,
        };
        if weights.is_none()
            && (manifest.networks.encoder.is_some() || manifest.networks.translator.is_some())
        {
            return Err(SmirkError::missing("bundle", vec!["weights".into()]));
        }
        let bundle = Bundle {
            manifest,
            flame,
            assets,
            weights: None,
        };
        Ok((bundle, weights))
    }

    /// Decode the networks onto `device`, the encoder with the manifest's
    /// `pose_shape_image_size` (None when the bundle has no weights).
    pub fn networks(&self, device: &Device) -> Result<Option<Networks>> {
        self.weights
            .clone()
            .map(|w| self.decode_networks(w, device))
            .transpose()
    }

    /// [`Self::networks`] that moves the weights out of the bundle (`weights` is None after)
    /// instead of copying them, for a loader that keeps only the model.
    pub fn take_networks(&mut self, device: &Device) -> Result<Option<Networks>> {
        self.weights
            .take()
            .map(|w| self.decode_networks(w, device))
            .transpose()
    }

    fn decode_networks(&self, weights: Vec<u8>, device: &Device) -> Result<Networks> {
        let mut n = Networks::from_safetensors(weights, self.manifest.networks, device)?;
        if let Some(e) = n.smirk_encoder.as_mut() {
            e.pose_shape_size = self.manifest.pose_shape_image_size;
        }
        Ok(n)
    }
}

/// How many values each FLAME tensor of a bundle holds, by its manifest's sizes (V·3,
/// V·3·K, V·3·9·(J−1), J·V, F·3) — an error where they overflow, as a corrupt manifest's do.
struct Sizes {
    faces: usize,
    vertices: usize,
    shapedirs: usize,
    posedirs: usize,
    joints_by_vertices: usize,
}

impl Sizes {
    /// For a manifest with at least one joint.
    fn of(m: &Manifest) -> Result<Self> {
        let mul = |xs: &[usize]| xs.iter().try_fold(1usize, |a, &x| a.checked_mul(x));
        let (v, j) = (m.num_vertices, m.num_joints);
        let sizes = (|| {
            Some(Sizes {
                faces: mul(&[m.num_faces, 3])?,
                vertices: mul(&[v, 3])?,
                shapedirs: mul(&[v, 3, m.shape_total.checked_add(m.exp_total)?])?,
                posedirs: mul(&[v, 3, 9, j.checked_sub(1)?])?,
                joints_by_vertices: mul(&[j, v])?,
            })
        })();
        sizes.ok_or_else(|| {
            SmirkError::Invalid(format!(
                "bundle manifest: sizes overflow ({v} vertices, {} faces, {j} joints, {} + {} components)",
                m.num_faces, m.shape_total, m.exp_total
            ))
        })
    }
}

fn not_a_bundle(e: safetensors::SafeTensorError) -> SmirkError {
    SmirkError::format(
        "bundle",
        format!("not a readable smirk bundle (truncated or corrupt?): {e}"),
    )
}

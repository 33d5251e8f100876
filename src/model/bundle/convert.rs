//! A bundle made from the files users have: FLAME, SMIRK's assets and (optionally) a checkpoint.

use super::*;

/// Default names and licences recorded in a manifest (`smirk convert`'s defaults too).
pub const DEFAULT_MODEL_NAME: &str = "FLAME 2020";
pub const DEFAULT_MODEL_LICENCE: &str = "FLAME licence: non-commercial scientific research only";
pub const DEFAULT_ASSETS_NAME: &str = "SMIRK assets";
pub const DEFAULT_ASSETS_LICENCE: &str = "MIT (FLAME-derived data: research use)";
pub const DEFAULT_WEIGHTS_NAME: &str = "SMIRK";
pub const DEFAULT_WEIGHTS_LICENCE: &str =
    "SMIRK code MIT; the released weights follow FLAME's licence";

/// What a bundle's manifest says of the parts it is made from, by default the names and
/// licences of FLAME 2020, SMIRK's assets and the released SMIRK weights.
#[derive(Debug, Clone, PartialEq)]
pub struct ConvertInfo {
    pub model: Provenance,
    pub assets: Provenance,
    /// Recorded only when the bundle has networks.
    pub weights: Provenance,
}

impl Default for ConvertInfo {
    fn default() -> Self {
        ConvertInfo {
            model: Provenance {
                name: DEFAULT_MODEL_NAME.into(),
                licence: DEFAULT_MODEL_LICENCE.into(),
                source: String::new(),
            },
            assets: Provenance {
                name: DEFAULT_ASSETS_NAME.into(),
                licence: DEFAULT_ASSETS_LICENCE.into(),
                source: String::new(),
            },
            weights: Provenance {
                name: DEFAULT_WEIGHTS_NAME.into(),
                licence: DEFAULT_WEIGHTS_LICENCE.into(),
                source: String::new(),
            },
        }
    }
}

/// Build a bundle from the bytes of a FLAME model (`generic_model.pkl` or an `.npz` with its
/// arrays), SMIRK's asset files and, optionally, networks already loaded from a checkpoint —
/// what `smirk convert` and the browser's `Smirk.convert` both do. The layer's sizes are the
/// encoder's (else the model's, at most 300 shape and 50 expression components), and the
/// model must have that many.
pub fn convert(
    flame: &[u8],
    assets: &crate::io::AssetFiles,
    networks: Option<&Networks>,
    storage: Storage,
    info: ConvertInfo,
) -> Result<Bundle> {
    let flame = crate::io::load_flame(flame)?;
    let assets = crate::io::load_assets(assets, flame.num_vertices)?;
    crate::io::check_assets(&assets, &flame)?;
    let config = match networks.and_then(|n| n.smirk_encoder.as_ref()) {
        Some(e) => {
            let c = e.config();
            FlameConfig {
                n_shape: c.n_shape,
                n_exp: c.n_exp,
            }
        }
        None => FlameConfig {
            n_shape: flame.shape_total.min(300),
            n_exp: flame.exp_total.min(50),
        },
    };
    crate::io::check_components(&flame, config.n_shape, config.n_exp)?;
    let provenance = (info.model, info.assets, networks.map(|_| info.weights));
    Bundle::new(flame, assets, networks, storage, provenance, config)
}

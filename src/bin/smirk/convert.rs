//! `smirk convert`: FLAME + SMIRK assets (+ a checkpoint) into a bundle.

use std::path::{Path, PathBuf};
use std::time::Instant;

use clap::Args;

use smirk::device::parse_device;
use smirk::error::Result;
use smirk::io::{AssetFiles, fs};
use smirk::model::bundle::{self, ConvertInfo, Provenance, Storage};
use smirk::model::weights::checkpoint;

use crate::DeviceArg;

/// Build a bundle from a FLAME model, SMIRK's assets and (optionally) a SMIRK checkpoint.
#[derive(Args)]
pub struct ConvertArgs {
    /// FLAME 2020 `generic_model.pkl` (or an .npz with the same arrays).
    #[arg(long)]
    pub flame: PathBuf,
    /// Directory with SMIRK's assets (l_eyelid.npy, landmark_embedding.npy, ...).
    #[arg(long)]
    pub assets: PathBuf,
    /// `SMIRK_em1.pt` or a checkpoint in its layout.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Store network weights and blendshapes as f16 (half the size).
    #[arg(long)]
    pub f16: bool,
    #[arg(long)]
    pub out: PathBuf,
    /// Name and licence recorded in the manifest for the face model.
    #[arg(long, default_value = bundle::DEFAULT_MODEL_NAME)]
    pub model_name: String,
    #[arg(long, default_value = bundle::DEFAULT_MODEL_LICENCE)]
    pub model_licence: String,
    /// Name and licence recorded for the assets (eyelids, embeddings, masks).
    #[arg(long, default_value = bundle::DEFAULT_ASSETS_NAME)]
    pub assets_name: String,
    #[arg(long, default_value = bundle::DEFAULT_ASSETS_LICENCE)]
    pub assets_licence: String,
    #[arg(long, default_value = bundle::DEFAULT_WEIGHTS_NAME)]
    pub weights_name: String,
    #[arg(long, default_value = bundle::DEFAULT_WEIGHTS_LICENCE)]
    pub weights_licence: String,
    #[command(flatten)]
    pub device: DeviceArg,
}

pub fn run(args: ConvertArgs) -> Result<()> {
    let ConvertArgs {
        flame,
        assets,
        checkpoint: ckpt,
        f16,
        out,
        model_name,
        model_licence,
        assets_name,
        assets_licence,
        weights_name,
        weights_licence,
        device,
    } = args;
    let device = parse_device(&device.device)?;
    let t = Instant::now();
    let networks = match &ckpt {
        Some(p) => Some(checkpoint::load(p, &device)?),
        None => None,
    };
    let source = |p: &Path| {
        p.file_name()
            .map(|f| f.to_string_lossy().into_owned())
            .unwrap_or_default()
    };
    let info = ConvertInfo {
        model: Provenance {
            name: model_name,
            licence: model_licence,
            source: source(&flame),
        },
        assets: Provenance {
            name: assets_name,
            licence: assets_licence,
            source: source(&assets),
        },
        weights: Provenance {
            name: weights_name,
            licence: weights_licence,
            source: ckpt.as_deref().map(source).unwrap_or_default(),
        },
    };
    let storage = if f16 { Storage::F16 } else { Storage::F32 };
    let files = fs::read_asset_files(&assets)?;
    let what = format!("assets directory {}", assets.display());
    let bundle = bundle::convert(
        &fs::read(&flame)?,
        &AssetFiles::from_named(&what, |n| files.get(n).map(Vec::as_slice))?,
        networks.as_ref(),
        storage,
        info,
    )?;
    let bytes = bundle.to_bytes()?;
    fs::write(&out, &bytes)?;
    eprintln!(
        "wrote {} ({:.1} MB, {:?}) in {:.1}s: {}",
        out.display(),
        bytes.len() as f64 / 1e6,
        storage,
        t.elapsed().as_secs_f64(),
        serde_json::to_string(&bundle.manifest.parameter_counts).unwrap_or_default()
    );
    Ok(())
}

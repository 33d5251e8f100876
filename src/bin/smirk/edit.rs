//! `smirk edit`: a reconstruction (`params.json`) re-synthesised with edited parameters.

use std::path::PathBuf;
use std::time::Instant;

use clap::Args;

use smirk::device::parse_device;
use smirk::error::{Result, SmirkError};
use smirk::io::fs;
use smirk::io::image::{self as image_io, Pixels};
use smirk::pipeline::{MaskOptions, Summary};

use crate::{DeviceArg, bundle_or_default, load_bundle, write_chw};

/// Neural re-render of a reconstruction with edited parameters.
#[derive(Args)]
pub struct EditArgs {
    /// The bundle (default: $SMIRK_BUNDLE, else the open model in assets/).
    #[arg(long)]
    pub bundle: Option<PathBuf>,
    #[arg(long)]
    pub image: PathBuf,
    /// params.json written by `reconstruct`.
    #[arg(long)]
    pub params: PathBuf,
    /// Edits: `jaw=0.3,expression.3=1.5,eyelid.0=1` (a bare name sets every element, except
    /// `jaw`, which means the opening jaw.0).
    #[arg(long)]
    pub set: String,
    /// `FILE.png`: the edited photo there, at the photo's size, and the re-rendered crop beside
    /// it as `FILE-synth.png`; a folder: `edit.png` and `synth.png` in it.
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub device: DeviceArg,
}

pub fn run(args: EditArgs) -> Result<()> {
    let EditArgs {
        bundle,
        image,
        params,
        set,
        out,
        seed,
        device,
    } = args;
    let device = parse_device(&device.device)?;
    let (_, smirk) = load_bundle(&bundle_or_default(bundle)?, &device)?;
    let (bytes, width, height) = image_io::decode_rgba8(&fs::read(&image)?)?;
    let photo = Pixels::new(&bytes, width, height)?;
    let summary: Summary = serde_json::from_slice(&fs::read(&params)?)
        .map_err(|e| SmirkError::format(params.display().to_string(), e.to_string()))?;
    let rec = smirk.restore(photo, &summary)?;
    let mut edited = summary.params.clone();
    edited.apply_edits(&set)?;
    let t = Instant::now();
    let e = smirk.edit(
        &rec,
        &edited,
        MaskOptions {
            seed,
            ..MaskOptions::default()
        },
    )?;
    let edit_ms = t.elapsed().as_secs_f64() * 1e3;
    let photo_rgba =
        smirk.edit_photo_rgba8(photo, &rec.crop, rec.edit_base(), &summary.params, &e)?;
    let (photo_path, synth_path) = out_paths(&out)?;
    fs::write(
        &photo_path,
        &image_io::rgba8_to_rgb_png(&photo_rgba, width, height)?,
    )?;
    write_chw(&synth_path, &e.synth)?;
    eprintln!(
        "edited in {edit_ms:.0} ms (the photo composed in {:.0} ms more); wrote {} and {}",
        t.elapsed().as_secs_f64() * 1e3 - edit_ms,
        photo_path.display(),
        synth_path.display()
    );
    Ok(())
}

/// Where `--out` puts the edited photo and the re-rendered crop: `FILE.png` and
/// `FILE-synth.png`, or `DIR/edit.png` and `DIR/synth.png` (the folder made if need be).
fn out_paths(out: &std::path::Path) -> Result<(PathBuf, PathBuf)> {
    let is_png = out
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("png"));
    if is_png {
        let stem = out.file_stem().unwrap_or_default().to_string_lossy();
        return Ok((
            out.to_path_buf(),
            out.with_file_name(format!("{stem}-synth.png")),
        ));
    }
    std::fs::create_dir_all(out).map_err(|source| SmirkError::Io {
        path: out.display().to_string(),
        source,
    })?;
    Ok((out.join("edit.png"), out.join("synth.png")))
}

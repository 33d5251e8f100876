//! `smirk reconstruct`: a photo in; params.json, mesh, render, overlay and re-render out.

use std::path::PathBuf;
use std::time::Instant;

use clap::Args;

use smirk::device::parse_device;
use smirk::error::{Result, SmirkError};
use smirk::io::fs;
use smirk::io::image::{self as image_io, Pixels};
use smirk::pipeline::{FaceHint, MaskOptions};

use crate::{
    DeviceArg, ReadArgs, bundle_or_default, load_bundle, parse_box, read_landmarks, write_chw,
};

/// Reconstruct the face in a photo: params.json, mesh.obj, render.png, overlay.png, synth.png.
#[derive(Args)]
pub struct ReconstructArgs {
    /// The bundle (default: $SMIRK_BUNDLE, else the open model in assets/).
    #[arg(long)]
    pub bundle: Option<PathBuf>,
    #[arg(long)]
    pub image: PathBuf,
    /// MediaPipe's 478 landmarks in photo pixels (.npy, 478x2 or 478x3).
    #[arg(long)]
    pub landmarks: Option<PathBuf>,
    /// Face box `x,y,w,h` in photo pixels, when there are no landmarks (it may start outside
    /// the photo: `--box -20,-10,200,220`).
    #[arg(long = "box", value_parser = parse_box, allow_hyphen_values = true)]
    pub bbox: Option<[f32; 4]>,
    #[arg(long)]
    pub out: PathBuf,
    /// Seed of the masking step's random mesh points.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Also write mesh.glb: glTF 2.0 with the expression blendshapes as morph targets and
    /// FLAME's joints as a skin (see docs/usage.md, "glTF export").
    #[arg(long)]
    pub glb: bool,
    #[command(flatten)]
    pub read: ReadArgs,
    #[command(flatten)]
    pub device: DeviceArg,
}

pub fn run(args: ReconstructArgs) -> Result<()> {
    let ReconstructArgs {
        bundle,
        image,
        landmarks,
        bbox,
        out,
        seed,
        glb,
        read,
        device,
    } = args;
    let device = parse_device(&device.device)?;
    let (b, smirk) = load_bundle(&bundle_or_default(bundle)?, &device)?;
    read.apply(&smirk)?;
    // As bytes: a 12-megapixel photo is 36 MB so, 144 MB as floats.
    let (bytes, width, height) = image_io::decode_rgba8(&fs::read(&image)?)?;
    let photo = Pixels::new(&bytes, width, height)?;
    let landmarks = landmarks.map(|p| read_landmarks(&p)).transpose()?;
    let t = Instant::now();
    let mask = MaskOptions {
        seed,
        ..MaskOptions::default()
    };
    let rec = smirk.reconstruct(photo, &FaceHint { landmarks, bbox }, mask)?;
    let elapsed = t.elapsed();
    for w in &rec.warnings {
        eprintln!("warning: {w}");
    }
    if let Some(f) = rec.fit.as_ref().filter(|f| f.kept) {
        eprintln!(
            "fitted to the landmarks in {} steps: {:.2} -> {:.2} crop px off on average",
            f.steps, f.error_before_px, f.error_after_px
        );
    }
    if let Some(c) = rec.cycle {
        eprintln!(
            "confidence {:.2} (the re-render read again moves the landmarks {:.1}% of the crop)",
            c.confidence,
            100.0 * c.movement
        );
    }
    std::fs::create_dir_all(&out).map_err(|source| SmirkError::Io {
        path: out.display().to_string(),
        source,
    })?;
    let mut summary = rec.summary(photo, &b.assets.mediapipe_indices);
    summary.blendshapes = smirk.blendshapes(rec.read_params()).transpose()?;
    let json =
        serde_json::to_string_pretty(&summary).map_err(|e| SmirkError::Invalid(e.to_string()))?;
    fs::write(&out.join("params.json"), json.as_bytes())?;
    fs::write(
        &out.join("mesh.obj"),
        smirk::io::obj::to_obj(&rec.posed.vertices, smirk.flame().faces()).as_bytes(),
    )?;
    if glb {
        let rig = smirk::model::flame::rig::Rig::new(smirk.flame())?;
        let options = smirk::model::flame::rig::GltfOptions::default();
        fs::write(&out.join("mesh.glb"), &rig.glb(&rec.params, &options)?)?;
    }
    write_chw(&out.join("render.png"), &rec.posed.render.image)?;
    write_chw(&out.join("crop.png"), &rec.crop_image)?;
    let overlay = smirk.overlay_rgba8(photo, &rec.crop, &rec.posed.render)?;
    fs::write(
        &out.join("overlay.png"),
        &image_io::rgba8_to_rgb_png(&overlay, width, height)?,
    )?;
    if let (Some(m), Some(s)) = (&rec.masked, &rec.synth) {
        write_chw(&out.join("masked.png"), m)?;
        write_chw(&out.join("synth.png"), s)?;
    }
    eprintln!(
        "reconstructed in {:.0} ms; wrote {}",
        elapsed.as_secs_f64() * 1e3,
        out.display()
    );
    Ok(())
}

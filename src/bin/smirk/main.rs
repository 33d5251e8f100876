//! `smirk`: convert FLAME + SMIRK weights into a bundle, reconstruct and edit faces in photos,
//! and numerical I/O (`eval`) for verification against the official implementation.

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use burn::tensor::Device;
use clap::{Args, Parser, Subcommand};

use smirk::error::{Result, SmirkError};
use smirk::image::views::View;
use smirk::io::image::RgbImage;
use smirk::io::{self, fs};
use smirk::model::bundle::Bundle;
use smirk::model::weights::{Networks, checkpoint};
use smirk::pipeline::{FitOptions, Smirk};

/// Cache-line-aligned large allocations: the CPU kernels' vector loads and stores stay
/// within one line (see `smirk::kernels::alloc`).
#[global_allocator]
static ALLOC: smirk::kernels::alloc::CacheAligned = smirk::kernels::alloc::CacheAligned;

mod bench;
mod blendshapes;
mod convert;
mod edit;
mod eval;
mod evaluate;
mod profile;
mod reconstruct;
mod track;
mod video;

#[derive(Parser)]
#[command(
    name = "smirk",
    version,
    about = "SMIRK 3D face reconstruction and neural re-rendering"
)]
struct Cli {
    /// Threads the CPU backend computes on (0: every core, or RAYON_NUM_THREADS when set).
    #[arg(long, global = true, default_value_t = 0)]
    threads: usize,
    #[command(subcommand)]
    command: Command,
}

#[derive(Args, Clone)]
struct DeviceArg {
    /// Where to run: cpu, or wgpu (builds with the `wgpu` feature).
    #[arg(long, default_value = "cpu")]
    device: String,
}

#[derive(Args, Clone)]
struct ReadArgs {
    /// Mirror averaging: the encoder also reads the crop mirrored left to right and the two
    /// reads are averaged (one more encoder call; lower landmark error, see docs/usage.md).
    #[arg(long)]
    mirror: bool,
    /// Test-time views: the encoder reads this many crops (1, 3, 5, 7 or 9: the crop itself,
    /// zoomed by ±7% and/or moved by 2% of its side) and averages the reads (one encoder call
    /// per view, two with --mirror; see docs/usage.md).
    #[arg(long, default_value_t = 1)]
    views: usize,
    /// Test-time landmark fitting: this many Levenberg-Marquardt steps on MediaPipe's
    /// landmarks after the encoder (0: off; needs landmarks; see docs/usage.md).
    #[arg(long, default_value_t = 0)]
    fit: usize,
}

impl ReadArgs {
    /// Sets the pipeline to read faces this way.
    fn apply(&self, smirk: &Smirk) -> Result<()> {
        smirk.set_mirror_average(self.mirror)?;
        smirk.set_views(&View::preset(self.views)?)?;
        smirk.set_fit(FitOptions::steps(self.fit))
    }
}

#[derive(Subcommand)]
enum Command {
    /// Build a bundle from a FLAME model, SMIRK's assets and (optionally) a SMIRK checkpoint.
    Convert(convert::ConvertArgs),
    /// Measure a bundle on a folder of photos with MediaPipe landmarks (`landmarks.npz` +
    /// `images/`): landmark NME, mouth/eyelid rank correlation with MediaPipe's blendshape
    /// scores, unedited re-render L1 inside the face.
    Evaluate(evaluate::EvaluateArgs),
    /// Reconstruct the face in a photo: params.json, mesh.obj, render.png, overlay.png, synth.png.
    Reconstruct(reconstruct::ReconstructArgs),
    /// Neural re-render of a reconstruction with edited parameters.
    Edit(edit::EditArgs),
    /// Numerical I/O with the fixtures' array names.
    #[command(subcommand)]
    Eval(eval::Eval),
    /// Time one component (batch 1, 224x224); ends with one JSON line on stdout.
    Bench(bench::BenchArgs),
    /// Turn the faces of a folder (`landmarks3d.npz` + `images/`) to large head poses: a
    /// synthetic set with exact landmarks and head poses, for `smirk evaluate`.
    Profile(profile::ProfileArgs),
    /// Fit the map from the parameters to ARKit's 52 blendshape scores on photos MediaPipe
    /// scored, and write the bundle with it.
    Blendshapes(blendshapes::BlendshapesArgs),
    /// Track the face through a video (or a folder of frames): frames.jsonl, one
    /// params.json-like line a frame, smoothed over time; track.json with jitter and lag.
    Track(track::TrackArgs),
}

fn parse_box(s: &str) -> std::result::Result<[f32; 4], String> {
    let v: Vec<f32> = s
        .split(',')
        .map(|x| x.trim().parse::<f32>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|e| e.to_string())?;
    <[f32; 4]>::try_from(v).map_err(|v| format!("expected x,y,w,h, got {} numbers", v.len()))
}

fn main() -> ExitCode {
    let cli = Cli::parse();
    let threads = cli.threads;
    match smirk::device::set_threads(threads).and_then(|()| run(cli.command, threads)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run(cmd: Command, threads: usize) -> Result<()> {
    match cmd {
        Command::Convert(args) => convert::run(args),
        Command::Evaluate(args) => evaluate::run(args),
        Command::Reconstruct(args) => reconstruct::run(args),
        Command::Edit(args) => edit::run(args),
        Command::Eval(e) => eval::run(e),
        Command::Bench(a) => bench::command(a),
        Command::Profile(a) => profile::run(a),
        Command::Blendshapes(a) => blendshapes::run(a),
        Command::Track(a) => track::run(a, threads),
    }
}

/// The open default bundle committed in the repository (`assets/smirk-open.bundle`).
const DEFAULT_BUNDLE: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/smirk-open.bundle");

/// `--bundle`, else `$SMIRK_BUNDLE`, else the open default.
fn bundle_or_default(bundle: Option<PathBuf>) -> Result<PathBuf> {
    let path = bundle
        .or_else(|| std::env::var_os("SMIRK_BUNDLE").map(PathBuf::from))
        .unwrap_or_else(|| PathBuf::from(DEFAULT_BUNDLE));
    if !path.is_file() {
        return Err(SmirkError::Invalid(format!(
            "no bundle at {}: pass --bundle FILE (or set SMIRK_BUNDLE)",
            path.display()
        )));
    }
    Ok(path)
}

fn load_bundle(path: &Path, device: &Device) -> Result<(Bundle, Smirk)> {
    let mut b = Bundle::from_vec(fs::read(path)?)
        .map_err(|e| SmirkError::format(path.display().to_string(), e.to_string()))?;
    let smirk = Smirk::from_bundle_taking_weights(&mut b, device, device)?;
    Ok((b, smirk))
}

/// A square CHW picture (the bundle's crop size) as PNG.
fn write_chw(path: &Path, chw: &[f32]) -> Result<()> {
    let side = ((chw.len() / 3) as f64).sqrt().round() as usize;
    fs::write(path, &RgbImage::from_chw(chw, side, side)?.to_png()?)
}

/// MediaPipe landmarks from .npy: 478 x 2 or 478 x 3 (a leading 1 is allowed), photo pixels.
fn read_landmarks(path: &Path) -> Result<Vec<[f32; 2]>> {
    let a = io::read_npy(&fs::read(path)?)
        .map_err(|e| SmirkError::format(path.display().to_string(), e.to_string()))?;
    let dims: Vec<usize> = a.shape.iter().copied().filter(|&d| d != 1).collect();
    let what = format!("landmarks {}", path.display());
    match dims.as_slice() {
        [n, c] if *c == 2 || *c == 3 => {
            let v = a.to_f32()?;
            Ok((0..*n).map(|i| [v[i * c], v[i * c + 1]]).collect())
        }
        _ => Err(SmirkError::shape(
            what,
            "478 x 2 or 478 x 3",
            format!("{:?}", a.shape),
        )),
    }
}

fn networks(path: &Path, device: &Device) -> Result<Networks> {
    let bytes = fs::read(path)?;
    // A torch checkpoint is a zip archive; anything else may be a bundle.
    if !io::is_zip(&bytes)
        && let Ok(b) = Bundle::from_bytes(&bytes)
    {
        return b.networks(device)?.ok_or_else(|| {
            SmirkError::Invalid(format!("{}: bundle has no weights", path.display()))
        });
    }
    checkpoint::load(path, device)
}

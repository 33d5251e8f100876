//! `smirk`: convert FLAME + SMIRK weights into a bundle, reconstruct and edit faces in photos,
//! and numerical I/O (`eval`) for verification against the official implementation.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use burn::tensor::{Device, Tensor, TensorData};
use clap::{Args, Parser, Subcommand};

use smirk::bundle::{self, Bundle, ConvertInfo, Provenance, Storage};
use smirk::camera::{self, CROP_SIZE};
use smirk::device::parse_device;
use smirk::error::{Result, SmirkError};
use smirk::flame::{Flame, FlameConfig, FlameParams};
use smirk::image_io::{self, Pixels, RgbImage};
use smirk::io::{self, ArrayData, AssetFiles, NdArray, fs};
use smirk::model_data::{FlameData, SmirkAssets};
use smirk::pipeline::{FaceHint, MaskOptions, Smirk, Summary};
use smirk::render;
use smirk::views::View;
use smirk::weights::{Networks, checkpoint};

/// Cache-line-aligned large allocations: the CPU kernels' vector loads and stores stay
/// within one line (see `smirk::alloc`).
#[global_allocator]
static ALLOC: smirk::alloc::CacheAligned = smirk::alloc::CacheAligned;

mod bench;

#[derive(Parser)]
#[command(
    name = "smirk",
    version,
    about = "SMIRK 3D face reconstruction and neural re-rendering"
)]
struct Cli {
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
    /// reads are averaged (one more encoder call; lower landmark error, see the README).
    #[arg(long)]
    mirror: bool,
    /// Test-time views: the encoder reads this many crops (1, 3, 5, 7 or 9: the crop itself,
    /// zoomed by ±7% and/or moved by 2% of its side) and averages the reads (one encoder call
    /// per view, two with --mirror; see the README).
    #[arg(long, default_value_t = 1)]
    views: usize,
}

impl ReadArgs {
    /// Sets the pipeline to read faces this way.
    fn apply(&self, smirk: &Smirk) -> Result<()> {
        smirk.set_mirror_average(self.mirror)?;
        smirk.set_views(&View::preset(self.views)?)
    }
}

#[derive(Subcommand)]
enum Command {
    /// Build a bundle from a FLAME model, SMIRK's assets and (optionally) a SMIRK checkpoint.
    Convert {
        /// FLAME 2020 `generic_model.pkl` (or an .npz with the same arrays).
        #[arg(long)]
        flame: PathBuf,
        /// Directory with SMIRK's assets (l_eyelid.npy, landmark_embedding.npy, ...).
        #[arg(long)]
        assets: PathBuf,
        /// `SMIRK_em1.pt` or a checkpoint in its layout.
        #[arg(long)]
        checkpoint: Option<PathBuf>,
        /// Store network weights and blendshapes as f16 (half the size).
        #[arg(long)]
        f16: bool,
        #[arg(long)]
        out: PathBuf,
        /// Name and licence recorded in the manifest for the face model.
        #[arg(long, default_value = bundle::DEFAULT_MODEL_NAME)]
        model_name: String,
        #[arg(long, default_value = bundle::DEFAULT_MODEL_LICENCE)]
        model_licence: String,
        /// Name and licence recorded for the assets (eyelids, embeddings, masks).
        #[arg(long, default_value = bundle::DEFAULT_ASSETS_NAME)]
        assets_name: String,
        #[arg(long, default_value = bundle::DEFAULT_ASSETS_LICENCE)]
        assets_licence: String,
        #[arg(long, default_value = bundle::DEFAULT_WEIGHTS_NAME)]
        weights_name: String,
        #[arg(long, default_value = bundle::DEFAULT_WEIGHTS_LICENCE)]
        weights_licence: String,
        #[command(flatten)]
        device: DeviceArg,
    },
    /// Measure a bundle on a folder of photos with MediaPipe landmarks (`landmarks.npz` +
    /// `images/`): landmark NME, mouth/eyelid rank correlation with MediaPipe's blendshape
    /// scores, unedited re-render L1 inside the face.
    Evaluate {
        /// The bundle (default: the open model in assets/).
        #[arg(long)]
        bundle: Option<PathBuf>,
        /// A folder with `landmarks.npz` (names, N x 478 x 2|3) and `images/`.
        #[arg(long)]
        data: PathBuf,
        /// Keep names with this prefix (or matching this `*`/`?` pattern); repeatable.
        #[arg(long)]
        include: Vec<String>,
        /// Drop names with this prefix or pattern; repeatable.
        #[arg(long)]
        exclude: Vec<String>,
        /// MediaPipe blendshape scores (`open-model/blendshapes.py`): names, categories, scores.
        #[arg(long)]
        blendshapes: Option<PathBuf>,
        /// At most this many photos (in name order).
        #[arg(long)]
        limit: Option<usize>,
        /// Per-photo numbers as CSV.
        #[arg(long)]
        csv: Option<PathBuf>,
        #[command(flatten)]
        read: ReadArgs,
        #[command(flatten)]
        device: DeviceArg,
    },
    /// Reconstruct the face in a photo: params.json, mesh.obj, render.png, overlay.png, synth.png.
    Reconstruct {
        /// The bundle (default: $SMIRK_BUNDLE, else the open model in assets/).
        #[arg(long)]
        bundle: Option<PathBuf>,
        #[arg(long)]
        image: PathBuf,
        /// MediaPipe's 478 landmarks in photo pixels (.npy, 478x2 or 478x3).
        #[arg(long)]
        landmarks: Option<PathBuf>,
        /// Face box `x,y,w,h` in photo pixels, when there are no landmarks.
        #[arg(long = "box", value_parser = parse_box)]
        bbox: Option<[f32; 4]>,
        #[arg(long)]
        out: PathBuf,
        /// Seed of the masking step's random mesh points.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[command(flatten)]
        read: ReadArgs,
        #[command(flatten)]
        device: DeviceArg,
    },
    /// Neural re-render of a reconstruction with edited parameters.
    Edit {
        /// The bundle (default: $SMIRK_BUNDLE, else the open model in assets/).
        #[arg(long)]
        bundle: Option<PathBuf>,
        #[arg(long)]
        image: PathBuf,
        /// params.json written by `reconstruct`.
        #[arg(long)]
        params: PathBuf,
        /// Edits: `jaw=0.3,expression.3=1.5,eyelid.0=1` (a bare name sets every element, except
        /// `jaw`, which means the opening jaw.0).
        #[arg(long)]
        set: String,
        #[arg(long)]
        out: PathBuf,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[command(flatten)]
        device: DeviceArg,
    },
    /// Numerical I/O with the fixtures' array names.
    #[command(subcommand)]
    Eval(Eval),
    /// Time one component (batch 1, 224x224); ends with one JSON line on stdout.
    Bench(BenchArgs),
}

#[derive(Args)]
struct BenchArgs {
    #[arg(long, value_enum)]
    component: bench::Component,
    /// Network weights for encoder / translator: a `.pt` checkpoint or a bundle.
    #[arg(long, conflicts_with = "random")]
    checkpoint: Option<PathBuf>,
    /// Freshly initialised weights instead: translator `in,out,F,R` (released: 6,3,32,5);
    /// encoder `n_shape,n_exp` (or no value: 300,50).
    #[arg(long, value_parser = parse_sizes, num_args = 0..=1, default_missing_value = "")]
    random: Option<Sizes>,
    /// Bundle for flame, render and pipeline.
    #[arg(long)]
    bundle: Option<PathBuf>,
    /// Photo for the pipeline (default: a grey 256x256 picture with a face box).
    #[arg(long)]
    image: Option<PathBuf>,
    /// MediaPipe's 478 landmarks for the pipeline's photo (.npy; no self-crop then).
    #[arg(long)]
    landmarks: Option<PathBuf>,
    /// Pipeline: time `edit` with these edits (e.g. `jaw=0.3`) instead of `reconstruct`.
    #[arg(long)]
    edit: Option<String>,
    /// Timed iterations.
    #[arg(long, default_value_t = 20)]
    iters: usize,
    /// Untimed calls after the first one.
    #[arg(long, default_value_t = 1)]
    warmup: usize,
    /// Encoder / translator: time the network as trained (separate BatchNorm passes) instead
    /// of its inference form (BatchNorm folded into the convolutions, what the pipeline runs).
    #[arg(long)]
    unfused: bool,
    /// Encoder / translator on the CPU: run the folded network on burn's modules instead of
    /// smirk's CPU kernels (src/kernels), to compare the two.
    #[arg(long)]
    burn_kernels: bool,
    /// Translator on the CPU kernels: each layer's median too (`stages_median_ms`, PyTorch's
    /// module names), to see which layers a machine or a build is slow on.
    #[arg(long)]
    layers: bool,
    #[command(flatten)]
    device: DeviceArg,
}

/// Comma-separated sizes (`--random`).
#[derive(Clone)]
struct Sizes(Vec<usize>);

/// `6,3,32,5` (or empty) as numbers.
fn parse_sizes(s: &str) -> std::result::Result<Sizes, String> {
    if s.trim().is_empty() {
        return Ok(Sizes(vec![]));
    }
    s.split(',')
        .map(|x| {
            x.trim()
                .parse::<usize>()
                .map_err(|_| format!("{x:?} is not a non-negative integer"))
        })
        .collect::<std::result::Result<_, _>>()
        .map(Sizes)
}

#[derive(Subcommand)]
enum Eval {
    /// FLAME outputs (vertices, landmarks_*, transformed_vertices, landmarks_mp_2d).
    Flame(ModelArgs),
    /// Encoder outputs and pooled features for `images` (N x 3 x 224 x 224 in [0, 1]).
    Encoder {
        #[arg(long)]
        checkpoint: PathBuf,
        #[arg(long)]
        images: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        device: DeviceArg,
    },
    /// Translator `output` for `input` (N x 6 x H x W).
    Translator {
        #[arg(long)]
        checkpoint: PathBuf,
        #[arg(long)]
        input: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        device: DeviceArg,
    },
    /// `rendered_img` and `rendered_mask` (plus vertices) for FLAME parameters.
    Render(ModelArgs),
}

#[derive(Args)]
struct ModelArgs {
    /// FLAME model (.pkl or .npz) or a bundle.
    #[arg(long)]
    model: PathBuf,
    /// SMIRK assets directory (not needed with a bundle).
    #[arg(long)]
    assets: Option<PathBuf>,
    /// Parameters .npz: shape_params, expression_params, pose_params, jaw_params, eyelid_params, cam.
    #[arg(long)]
    params: PathBuf,
    #[arg(long)]
    out: PathBuf,
    #[command(flatten)]
    device: DeviceArg,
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
    match run(cli.command) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

fn run(cmd: Command) -> Result<()> {
    match cmd {
        Command::Convert {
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
        } => {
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
        Command::Evaluate {
            bundle,
            data,
            include,
            exclude,
            blendshapes,
            limit,
            csv,
            read,
            device,
        } => {
            let device = parse_device(&device.device)?;
            let (b, smirk) = load_bundle(&bundle_or_default(bundle)?, &device)?;
            read.apply(&smirk)?;
            evaluate_folder(
                &b,
                &smirk,
                &EvalArgs {
                    data,
                    include,
                    exclude,
                    blendshapes,
                    limit,
                    csv,
                },
            )
        }
        Command::Reconstruct {
            bundle,
            image,
            landmarks,
            bbox,
            out,
            seed,
            read,
            device,
        } => {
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
            std::fs::create_dir_all(&out).map_err(|source| SmirkError::Io {
                path: out.display().to_string(),
                source,
            })?;
            let summary = rec.summary(photo, &b.assets.mediapipe_indices);
            let json = serde_json::to_string_pretty(&summary)
                .map_err(|e| SmirkError::Invalid(e.to_string()))?;
            fs::write(&out.join("params.json"), json.as_bytes())?;
            fs::write(
                &out.join("mesh.obj"),
                smirk::obj::to_obj(&rec.posed.vertices, smirk.flame().faces()).as_bytes(),
            )?;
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
        Command::Edit {
            bundle,
            image,
            params,
            set,
            out,
            seed,
            device,
        } => {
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
            write_chw(&out, &e.synth)?;
            eprintln!(
                "edited in {:.0} ms; wrote {}",
                t.elapsed().as_secs_f64() * 1e3,
                out.display()
            );
            Ok(())
        }
        Command::Eval(e) => eval(e),
        Command::Bench(a) => {
            if a.iters == 0 {
                return Err(SmirkError::Invalid("--iters must be at least 1".into()));
            }
            let device = parse_device(&a.device.device)?;
            let weights = match (a.checkpoint, a.random) {
                (Some(p), _) => Some(bench::Weights::File(p)),
                (None, Some(v)) => Some(bench::Weights::Random(v.0)),
                (None, None) => None,
            };
            let landmarks = a.landmarks.map(|p| read_landmarks(&p)).transpose()?;
            let line = bench::run(
                bench::Request {
                    component: a.component,
                    device_name: a.device.device,
                    device,
                    weights,
                    bundle: a.bundle,
                    image: a.image,
                    landmarks,
                    edit: a.edit,
                    unfused: a.unfused,
                    burn_kernels: a.burn_kernels,
                    layers: a.layers,
                    plan: bench::Plan {
                        iters: a.iters,
                        warmup: a.warmup,
                    },
                },
                networks,
            )?;
            println!("{line}");
            Ok(())
        }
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

struct EvalArgs {
    data: PathBuf,
    include: Vec<String>,
    exclude: Vec<String>,
    blendshapes: Option<PathBuf>,
    limit: Option<usize>,
    csv: Option<PathBuf>,
}

/// `*` / `?` patterns match the whole name; anything else is a prefix.
fn name_matches(pattern: &str, name: &str) -> bool {
    fn glob(p: &[u8], n: &[u8]) -> bool {
        match (p.first(), n.first()) {
            (None, None) => true,
            (Some(b'*'), _) => glob(&p[1..], n) || (!n.is_empty() && glob(p, &n[1..])),
            (Some(b'?'), Some(_)) => glob(&p[1..], &n[1..]),
            (Some(a), Some(b)) if a == b => glob(&p[1..], &n[1..]),
            _ => false,
        }
    }
    if pattern.contains(['*', '?']) {
        glob(pattern.as_bytes(), name.as_bytes())
    } else {
        name.starts_with(pattern)
    }
}

/// A `names` + 2D/3D points table from an .npz (`landmarks.npz`, blendshape scores).
fn npz_table(path: &Path, key: &str) -> Result<(Vec<String>, Vec<usize>, Vec<f32>)> {
    let a = io::read_npz(&fs::read(path)?)
        .map_err(|e| SmirkError::format(path.display().to_string(), e.to_string()))?;
    let get = |k: &str| {
        a.get(k)
            .ok_or_else(|| SmirkError::missing(path.display().to_string(), vec![k.into()]))
    };
    let names = get("names")?.to_strings()?;
    let t = get(key)?;
    if t.shape.first() != Some(&names.len()) {
        return Err(SmirkError::shape(
            format!("{} {key}", path.display()),
            format!("{} rows (one per name)", names.len()),
            format!("{:?}", t.shape),
        ));
    }
    Ok((names, t.shape.clone(), t.to_f32()?))
}

fn evaluate_folder(b: &Bundle, smirk: &Smirk, args: &EvalArgs) -> Result<()> {
    use smirk::evaluate::{
        EYES, INNER_LIP_MIDPOINTS, JAW_POINTS, OUTER_EYE_CORNERS, eye_closure, jaw_opening,
        landmark_ratio, masked_l1, mouth_opening, nme, read_blendshapes, spearman,
        spearman_interval,
    };
    let (names, shape, lm) = npz_table(&args.data.join("landmarks.npz"), "landmarks")?;
    if shape.len() != 3 || shape[1] != 478 || !(2..=3).contains(&shape[2]) {
        return Err(SmirkError::shape(
            "landmarks.npz landmarks",
            "[N, 478, 2 or 3]",
            format!("{shape:?}"),
        ));
    }
    let (p, d) = (shape[1], shape[2]);
    let blend = match &args.blendshapes {
        Some(path) => Some(read_blendshapes(
            &fs::read(path)?,
            &path.display().to_string(),
        )?),
        None => None,
    };
    let keep: Vec<usize> = (0..names.len())
        .filter(|&i| {
            (args.include.is_empty() || args.include.iter().any(|p| name_matches(p, &names[i])))
                && !args.exclude.iter().any(|p| name_matches(p, &names[i]))
        })
        .take(args.limit.unwrap_or(usize::MAX))
        .collect();
    if keep.is_empty() {
        return Err(SmirkError::Invalid(format!(
            "{}: no photos left after --include/--exclude",
            args.data.display()
        )));
    }
    let idx = &b.assets.mediapipe_indices;
    let mut csv = String::from(
        "name,nme,mouth_opening,jaw_opening,jaw_param,eyelid_left,eyelid_right,eye_closure_right,eye_closure_left,l1_face,jawOpen,eyeBlinkLeft,eyeBlinkRight\n",
    );
    let (mut nmes, mut l1s) = (vec![], vec![]);
    let (mut ours, mut theirs): (Vec<[f64; 11]>, Vec<[f64; 3]>) = (vec![], vec![]);
    // The same measures on the detected landmarks: how far landmark geometry alone can go.
    let all: Vec<u32> = (0..478).collect();
    let t0 = Instant::now();
    for (k, &i) in keep.iter().enumerate() {
        let name = &names[i];
        let pts: Vec<[f32; 2]> = (0..p)
            .map(|j| [lm[(i * p + j) * d], lm[(i * p + j) * d + 1]])
            .collect();
        let (bytes, width, height) =
            image_io::decode_rgba8(&fs::read(&args.data.join("images").join(name))?)
                .map_err(|e| SmirkError::format(name.clone(), e.to_string()))?;
        let photo = Pixels::new(&bytes, width, height)?;
        let hint = FaceHint {
            landmarks: Some(pts.clone()),
            bbox: None,
        };
        let rec = smirk.reconstruct(photo, &hint, MaskOptions::default())?;
        let e = nme(&rec.landmarks_mp_image, &pts, idx)?;
        let mouth = mouth_opening(&rec, idx)?;
        // NaN where the model lacks the nose base (then that correlation is n/a).
        let jaw = jaw_opening(&rec, idx).unwrap_or(f32::NAN);
        // The jaw parameter's opening: the model's own mouth opening, free of the face's
        // proportions that the landmark ratios also carry.
        let jaw_param = rec.params.jaw.first().copied().unwrap_or(f32::NAN);
        let l1 = rec
            .synth
            .as_ref()
            .and_then(|s| masked_l1(s, &rec.crop_image, &rec.posed.render.mask));
        let lids = [rec.params.eyelid[0], rec.params.eyelid[1]];
        // NaN where the model lacks the eye points (then those correlations are n/a).
        let closure = eye_closure(&rec, idx).unwrap_or([f32::NAN; 2]);
        let detected =
            |gap, norm| landmark_ratio(&pts, &all, gap, norm).map_or(f64::NAN, |r| r as f64);
        let det = [
            detected(INNER_LIP_MIDPOINTS, OUTER_EYE_CORNERS),
            1.0 - detected(EYES[0].0, EYES[0].1),
            1.0 - detected(EYES[1].0, EYES[1].1),
            detected(JAW_POINTS, OUTER_EYE_CORNERS),
        ];
        nmes.push(e as f64);
        if let Some(l) = l1 {
            l1s.push(l as f64);
        }
        let bs = blend.as_ref().and_then(|m| m.get(name));
        if let Some(s) = bs {
            ours.push([
                mouth as f64,
                lids[0] as f64,
                lids[1] as f64,
                closure[0] as f64,
                closure[1] as f64,
                det[0],
                det[1],
                det[2],
                jaw as f64,
                det[3],
                jaw_param as f64,
            ]);
            theirs.push(s.map(|x| x as f64));
        }
        let f = |v: Option<f32>| v.map_or(String::new(), |x| format!("{x:.5}"));
        csv.push_str(&format!(
            "{name},{e:.5},{mouth:.5},{jaw:.5},{jaw_param:.5},{:.5},{:.5},{:.5},{:.5},{},{},{},{}\n",
            lids[0],
            lids[1],
            closure[0],
            closure[1],
            f(l1),
            f(bs.map(|s| s[0])),
            f(bs.map(|s| s[1])),
            f(bs.map(|s| s[2])),
        ));
        if (k + 1) % 25 == 0 || k + 1 == keep.len() {
            eprintln!(
                "  {}/{} photos, {:.0} ms each",
                k + 1,
                keep.len(),
                t0.elapsed().as_secs_f64() * 1e3 / (k + 1) as f64
            );
        }
    }
    if let Some(path) = &args.csv {
        fs::write(path, csv.as_bytes())?;
    }
    let mean = |v: &[f64]| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
    let pairs = |a: usize, b: usize| -> (Vec<f64>, Vec<f64>) {
        ours.iter()
            .zip(&theirs)
            .map(|(o, t)| (o[a], t[b]))
            .filter(|(o, t)| o.is_finite() && t.is_finite())
            .unzip()
    };
    let rho = |a: usize, b: usize| {
        let (x, y) = pairs(a, b);
        spearman(&x, &y)
    };
    // 95% bootstrap intervals of the headline correlations (1,000 draws, fixed seed).
    let ci = |a: usize, b: usize| {
        let (x, y) = pairs(a, b);
        spearman_interval(&x, &y, 1000, 0)
    };
    let mut sorted = nmes.clone();
    sorted.sort_by(f64::total_cmp);
    let report = serde_json::json!({
        "data": args.data.display().to_string(),
        "photos": keep.len(),
        "landmarks": idx.len(),
        "mirror_average": smirk.mirror_average(),
        "views": smirk.views().len(),
        "nme_mean": mean(&nmes),
        "nme_median": sorted[sorted.len() / 2],
        "mouth_vs_jawOpen_spearman": rho(0, 0),
        "jaw_opening_vs_jawOpen_spearman": rho(8, 0),
        "jaw_param_vs_jawOpen_spearman": rho(10, 0),
        "eyelid_left_vs_eyeBlinkLeft_spearman": rho(1, 1),
        "eyelid_right_vs_eyeBlinkRight_spearman": rho(2, 2),
        "eyelid_left_vs_eyeBlinkRight_spearman": rho(1, 2),
        "eyelid_right_vs_eyeBlinkLeft_spearman": rho(2, 1),
        "eye_closure_right_vs_eyeBlinkRight_spearman": rho(3, 2),
        "eye_closure_left_vs_eyeBlinkLeft_spearman": rho(4, 1),
        "eye_closure_right_vs_eyeBlinkLeft_spearman": rho(3, 1),
        "eye_closure_left_vs_eyeBlinkRight_spearman": rho(4, 2),
        "mouth_vs_jawOpen_spearman_ci95": ci(0, 0),
        "jaw_opening_vs_jawOpen_spearman_ci95": ci(8, 0),
        "jaw_param_vs_jawOpen_spearman_ci95": ci(10, 0),
        "eyelid_left_vs_eyeBlinkLeft_spearman_ci95": ci(1, 1),
        "eyelid_right_vs_eyeBlinkRight_spearman_ci95": ci(2, 2),
        "eye_closure_left_vs_eyeBlinkLeft_spearman_ci95": ci(4, 1),
        "eye_closure_right_vs_eyeBlinkRight_spearman_ci95": ci(3, 2),
        "detected_landmarks": {
            "mouth_vs_jawOpen_spearman": rho(5, 0),
            "jaw_opening_vs_jawOpen_spearman": rho(9, 0),
            "eye_closure_right_vs_eyeBlinkRight_spearman": rho(6, 2),
            "eye_closure_left_vs_eyeBlinkLeft_spearman": rho(7, 1),
        },
        "blendshape_photos": ours.len(),
        "rerender_l1_face": mean(&l1s),
    });
    let show = |v: &serde_json::Value| match v.as_f64() {
        Some(x) => format!("{x:.3}"),
        None => "n/a".into(),
    };
    // a correlation with its interval: "0.633 [0.50, 0.74]"
    let show_ci = |k: &str| match report[format!("{k}_ci95")].as_array() {
        Some(iv) if iv.len() == 2 => format!(
            "{} [{:.2}, {:.2}]",
            show(&report[k]),
            iv[0].as_f64().unwrap_or(f64::NAN),
            iv[1].as_f64().unwrap_or(f64::NAN)
        ),
        _ => show(&report[k]),
    };
    eprintln!(
        "\n{} photos of {}:\n  NME (landmarks / inter-ocular): mean {} median {}\n  mouth opening (lip gap) vs jawOpen (Spearman [95% bootstrap interval]): {}\n  jaw opening (nose base to lower lip) vs jawOpen: {}\n  jaw parameter (opening) vs jawOpen: {}\n  eyelids vs eyeBlinkLeft/Right (Spearman): {} / {} ({} photos with scores)\n  mesh eye closure (left / right eye) vs eyeBlinkLeft/Right (Spearman): {} / {}\n  the same on the detected landmarks (the ceiling of landmark geometry): mouth {}, jaw {}, eyes {} / {}\n  unedited re-render L1 inside the face: {}",
        keep.len(),
        args.data.display(),
        show(&report["nme_mean"]),
        show(&report["nme_median"]),
        show_ci("mouth_vs_jawOpen_spearman"),
        show_ci("jaw_opening_vs_jawOpen_spearman"),
        show_ci("jaw_param_vs_jawOpen_spearman"),
        show_ci("eyelid_left_vs_eyeBlinkLeft_spearman"),
        show_ci("eyelid_right_vs_eyeBlinkRight_spearman"),
        ours.len(),
        show_ci("eye_closure_left_vs_eyeBlinkLeft_spearman"),
        show_ci("eye_closure_right_vs_eyeBlinkRight_spearman"),
        show(&report["detected_landmarks"]["mouth_vs_jawOpen_spearman"]),
        show(&report["detected_landmarks"]["jaw_opening_vs_jawOpen_spearman"]),
        show(&report["detected_landmarks"]["eye_closure_left_vs_eyeBlinkLeft_spearman"]),
        show(&report["detected_landmarks"]["eye_closure_right_vs_eyeBlinkRight_spearman"]),
        show(&report["rerender_l1_face"]),
    );
    println!("{report}");
    Ok(())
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

type Arrays = BTreeMap<String, NdArray>;

fn read_npz_file(path: &Path) -> Result<Arrays> {
    io::read_npz(&fs::read(path)?)
        .map_err(|e| SmirkError::format(path.display().to_string(), e.to_string()))
}

fn write_npz_file(path: &Path, arrays: Vec<(&str, NdArray)>) -> Result<()> {
    let refs: Vec<(&str, &NdArray)> = arrays.iter().map(|(k, a)| (*k, a)).collect();
    fs::write(path, &io::write_npz(&refs)?)
}

fn array<const D: usize>(t: Tensor<D>) -> Result<NdArray> {
    let shape = t.dims().to_vec();
    NdArray::new(shape, ArrayData::F32(smirk::device::to_host(t)?))
}

fn get<'a>(a: &'a Arrays, key: &str, what: &str) -> Result<&'a NdArray> {
    a.get(key)
        .ok_or_else(|| SmirkError::missing(what.to_string(), vec![key.to_string()]))
}

fn tensor<const D: usize>(a: &Arrays, key: &str, what: &str, device: &Device) -> Result<Tensor<D>> {
    let x = get(a, key, what)?;
    if x.shape.len() != D {
        return Err(SmirkError::shape(
            format!("{what} {key}"),
            format!("{D}-D"),
            format!("{:?}", x.shape),
        ));
    }
    Ok(Tensor::from_data(
        TensorData::new(x.to_f32()?, x.shape.clone()),
        device,
    ))
}

/// FLAME model and assets from a bundle or from FLAME file + assets directory.
fn model(args: &ModelArgs) -> Result<(FlameData, SmirkAssets)> {
    let bytes = fs::read(&args.model)?;
    if let Ok(b) = Bundle::from_bytes(&bytes) {
        return Ok((b.flame, b.assets));
    }
    let flame = io::load_flame(&bytes)
        .map_err(|e| SmirkError::format(args.model.display().to_string(), e.to_string()))?;
    let dir = args
        .assets
        .as_ref()
        .ok_or_else(|| SmirkError::Invalid("--assets is needed with a FLAME file".into()))?;
    let assets = fs::assets_from_dir(dir, flame.num_vertices)?;
    io::check_assets(&assets, &flame)?;
    Ok((flame, assets))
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

fn eval(e: Eval) -> Result<()> {
    match e {
        Eval::Flame(args) => {
            let device = parse_device(&args.device.device)?;
            let (out, cam, _, _) = run_flame(&args, &device)?;
            let transformed = project_batch(&out.vertices, &cam)?;
            let lmk2d = project_batch(&out.landmarks_mp, &cam)?;
            let [n, l, _] = lmk2d.dims();
            let lmk2d = lmk2d.slice([0..n, 0..l, 0..2]);
            write_npz_file(
                &args.out,
                vec![
                    ("vertices", array(out.vertices)?),
                    ("landmarks_fan", array(out.landmarks_fan)?),
                    ("landmarks_fan_3d", array(out.landmarks_fan_3d)?),
                    ("landmarks_mp", array(out.landmarks_mp)?),
                    ("transformed_vertices", array(transformed)?),
                    ("landmarks_mp_2d", array(lmk2d)?),
                ],
            )
        }
        Eval::Render(args) => {
            let device = parse_device(&args.device.device)?;
            let (out, cam, flame, faces_mask) = run_flame(&args, &device)?;
            let [n, v, _] = out.vertices.dims();
            let verts = array(out.vertices.clone())?.to_f32()?;
            let cam = cam.to_f32()?;
            let tris = render::face_region_triangles(flame.faces(), &faces_mask);
            let (mut img, mut mask, mut tv) = (Vec::new(), Vec::new(), Vec::new());
            for b in 0..n {
                let vb = &verts[b * v * 3..(b + 1) * v * 3];
                let screen =
                    camera::project_vertices(vb, [cam[3 * b], cam[3 * b + 1], cam[3 * b + 2]])?;
                let r = render::render(&screen, vb, flame.faces(), &tris, CROP_SIZE)?;
                img.extend(r.image);
                mask.extend(r.mask);
                tv.extend(screen);
            }
            let s = CROP_SIZE;
            write_npz_file(
                &args.out,
                vec![
                    (
                        "vertices",
                        NdArray::new(vec![n, v, 3], ArrayData::F32(verts))?,
                    ),
                    (
                        "transformed_vertices",
                        NdArray::new(vec![n, v, 3], ArrayData::F32(tv))?,
                    ),
                    (
                        "rendered_img",
                        NdArray::new(vec![n, 3, s, s], ArrayData::F32(img))?,
                    ),
                    (
                        "rendered_mask",
                        NdArray::new(vec![n, 1, s, s], ArrayData::F32(mask))?,
                    ),
                ],
            )
        }
        Eval::Encoder {
            checkpoint,
            images,
            out,
            device,
        } => {
            let device = parse_device(&device.device)?;
            let net = networks(&checkpoint, &device)?;
            let enc = net.smirk_encoder.ok_or_else(|| {
                SmirkError::missing(
                    checkpoint.display().to_string(),
                    vec!["smirk_encoder.*".into()],
                )
            })?;
            let a = read_npz_file(&images)?;
            let x: Tensor<4> = tensor(&a, "images", "images npz", &device)?;
            let o = enc.forward(x)?;
            write_npz_file(
                &out,
                vec![
                    ("pose_params", array(o.pose_params)?),
                    ("cam", array(o.cam)?),
                    ("shape_params", array(o.shape_params)?),
                    ("expression_params", array(o.expression_params)?),
                    ("eyelid_params", array(o.eyelid_params)?),
                    ("jaw_params", array(o.jaw_params)?),
                    ("features_pose", array(o.features_pose)?),
                    ("features_shape", array(o.features_shape)?),
                    ("features_expression", array(o.features_expression)?),
                ],
            )
        }
        Eval::Translator {
            checkpoint,
            input,
            out,
            device,
        } => {
            let device = parse_device(&device.device)?;
            let net = networks(&checkpoint, &device)?;
            let g = net.smirk_generator.ok_or_else(|| {
                SmirkError::missing(
                    checkpoint.display().to_string(),
                    vec!["smirk_generator.*".into()],
                )
            })?;
            let a = read_npz_file(&input)?;
            let x: Tensor<4> = tensor(&a, "input", "translator input npz", &device)?;
            write_npz_file(&out, vec![("output", array(g.forward(x)?)?)])
        }
    }
}

/// FLAME on the parameters of an .npz (fixture names); returns outputs, cams and the layer.
fn run_flame(
    args: &ModelArgs,
    device: &Device,
) -> Result<(smirk::flame::FlameOutput, NdArray, Flame, Vec<u32>)> {
    let (data, assets) = model(args)?;
    let p = read_npz_file(&args.params)?;
    let what = "params npz";
    let shape: Tensor<2> = tensor(&p, "shape_params", what, device)?;
    let expression: Tensor<2> = tensor(&p, "expression_params", what, device)?;
    let config = FlameConfig {
        n_shape: shape.dims()[1],
        n_exp: expression.dims()[1],
    };
    let flame = Flame::new(&data, &assets, config, device)?;
    let params = FlameParams {
        shape,
        expression,
        pose: tensor(&p, "pose_params", what, device)?,
        jaw: tensor(&p, "jaw_params", what, device)?,
        eyelid: tensor(&p, "eyelid_params", what, device)?,
        neck: None,
        eyes: None,
    };
    let cam = get(&p, "cam", what)?.clone();
    let face = assets
        .vertex_masks
        .get("face")
        .cloned()
        .ok_or_else(|| SmirkError::missing("assets", vec!["face".into()]))?;
    Ok((flame.forward(&params)?, cam, flame, face))
}

/// Screen-space projection of a batch with per-row cameras.
fn project_batch(points: &Tensor<3>, cam: &NdArray) -> Result<Tensor<3>> {
    let [n, l, _] = points.dims();
    let c = cam.to_f32()?;
    if c.len() != 3 * n {
        return Err(SmirkError::shape(
            "cam",
            format!("{n} x 3"),
            format!("{:?}", cam.shape),
        ));
    }
    let p = array(points.clone())?.to_f32()?;
    let mut out = Vec::with_capacity(p.len());
    for b in 0..n {
        out.extend(camera::project_vertices(
            &p[b * l * 3..(b + 1) * l * 3],
            [c[3 * b], c[3 * b + 1], c[3 * b + 2]],
        )?);
    }
    Ok(Tensor::from_data(
        TensorData::new(out, [n, l, 3]),
        &points.device(),
    ))
}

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
use smirk::image_io::RgbImage;
use smirk::io::{self, ArrayData, AssetFiles, NdArray, fs};
use smirk::model_data::{FlameData, SmirkAssets};
use smirk::pipeline::{FaceHint, MaskOptions, Smirk, Summary};
use smirk::render;
use smirk::weights::{Networks, checkpoint};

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
        #[arg(long, default_value = bundle::DEFAULT_WEIGHTS_NAME)]
        weights_name: String,
        #[arg(long, default_value = bundle::DEFAULT_WEIGHTS_LICENCE)]
        weights_licence: String,
        #[command(flatten)]
        device: DeviceArg,
    },
    /// Reconstruct the face in a photo: params.json, mesh.obj, render.png, overlay.png, synth.png.
    Reconstruct {
        #[arg(long)]
        bundle: PathBuf,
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
        device: DeviceArg,
    },
    /// Neural re-render of a reconstruction with edited parameters.
    Edit {
        #[arg(long)]
        bundle: PathBuf,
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
                    source: source(&assets),
                    ..ConvertInfo::default().assets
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
        Command::Reconstruct {
            bundle,
            image,
            landmarks,
            bbox,
            out,
            seed,
            device,
        } => {
            let device = parse_device(&device.device)?;
            let (b, smirk) = load_bundle(&bundle, &device)?;
            let photo = RgbImage::decode(&fs::read(&image)?)?;
            let landmarks = landmarks.map(|p| read_landmarks(&p)).transpose()?;
            let t = Instant::now();
            let mask = MaskOptions {
                seed,
                ..MaskOptions::default()
            };
            let rec = smirk.reconstruct(&photo, &FaceHint { landmarks, bbox }, mask)?;
            let elapsed = t.elapsed();
            for w in &rec.warnings {
                eprintln!("warning: {w}");
            }
            std::fs::create_dir_all(&out).map_err(|source| SmirkError::Io {
                path: out.display().to_string(),
                source,
            })?;
            let summary = rec.summary(&photo, &b.assets.mediapipe_indices);
            let json = serde_json::to_string_pretty(&summary)
                .map_err(|e| SmirkError::Invalid(e.to_string()))?;
            fs::write(&out.join("params.json"), json.as_bytes())?;
            fs::write(
                &out.join("mesh.obj"),
                smirk::obj::to_obj(&rec.posed.vertices, smirk.flame().faces()).as_bytes(),
            )?;
            write_chw(&out.join("render.png"), &rec.posed.render.image)?;
            write_chw(&out.join("crop.png"), &rec.crop_image)?;
            fs::write(
                &out.join("overlay.png"),
                &smirk
                    .overlay(&photo, &rec.crop, &rec.posed.render)?
                    .to_png()?,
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
            let (_, smirk) = load_bundle(&bundle, &device)?;
            let photo = RgbImage::decode(&fs::read(&image)?)?;
            let summary: Summary = serde_json::from_slice(&fs::read(&params)?)
                .map_err(|e| SmirkError::format(params.display().to_string(), e.to_string()))?;
            let rec = smirk.restore(&photo, &summary)?;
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

fn load_bundle(path: &Path, device: &Device) -> Result<(Bundle, Smirk)> {
    let b = Bundle::from_bytes(&fs::read(path)?)
        .map_err(|e| SmirkError::format(path.display().to_string(), e.to_string()))?;
    let smirk = Smirk::from_bundle(&b, device)?;
    Ok((b, smirk))
}

fn write_chw(path: &Path, chw: &[f32]) -> Result<()> {
    fs::write(
        path,
        &RgbImage::from_chw(chw, CROP_SIZE, CROP_SIZE)?.to_png()?,
    )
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
    let v = t
        .into_data()
        .convert::<f32>()
        .try_into_vec::<f32>()
        .map_err(|e| SmirkError::Backend(format!("{e:?}")))?;
    NdArray::new(shape, ArrayData::F32(v))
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

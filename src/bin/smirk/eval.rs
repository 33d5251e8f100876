//! `smirk eval`: numerical I/O with the fixtures' array names, to compare each component with
//! the official implementation.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use burn::tensor::{Device, Tensor, TensorData};
use clap::{Args, Subcommand};

use smirk::camera::{self, CROP_SIZE};
use smirk::device::parse_device;
use smirk::error::{Result, SmirkError};
use smirk::io::model_data::{FlameData, SmirkAssets};
use smirk::io::{self, ArrayData, NdArray, fs};
use smirk::model::bundle::Bundle;
use smirk::model::flame::{Flame, FlameConfig};
use smirk::params::FlameParams;
use smirk::render;

use crate::{DeviceArg, networks};

#[derive(Subcommand)]
pub enum Eval {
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
pub struct ModelArgs {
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

pub fn run(e: Eval) -> Result<()> {
    match e {
        Eval::Flame(args) => flame(&args),
        Eval::Render(args) => render(&args),
        Eval::Encoder {
            checkpoint,
            images,
            out,
            device,
        } => encoder(&checkpoint, &images, &out, &device),
        Eval::Translator {
            checkpoint,
            input,
            out,
            device,
        } => translator(&checkpoint, &input, &out, &device),
    }
}

/// `smirk eval flame`: FLAME outputs and their projections.
fn flame(args: &ModelArgs) -> Result<()> {
    let device = parse_device(&args.device.device)?;
    let (out, cam, _, _) = run_flame(args, &device)?;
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

/// `smirk eval render`: the CPU render of FLAME meshes.
fn render(args: &ModelArgs) -> Result<()> {
    let device = parse_device(&args.device.device)?;
    let (out, cam, flame, faces_mask) = run_flame(args, &device)?;
    let [n, v, _] = out.vertices.dims();
    let verts = array(out.vertices.clone())?.to_f32()?;
    let cam = cam.to_f32()?;
    let tris = render::face_region_triangles(flame.faces(), &faces_mask);
    let (mut img, mut mask, mut tv) = (Vec::new(), Vec::new(), Vec::new());
    for b in 0..n {
        let vb = &verts[b * v * 3..(b + 1) * v * 3];
        let screen = camera::project_vertices(vb, [cam[3 * b], cam[3 * b + 1], cam[3 * b + 2]])?;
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

/// `smirk eval encoder`: the encoder's outputs and pooled features.
fn encoder(checkpoint: &Path, images: &Path, out: &Path, device: &DeviceArg) -> Result<()> {
    let device = parse_device(&device.device)?;
    let net = networks(checkpoint, &device)?;
    let enc = net.smirk_encoder.ok_or_else(|| {
        SmirkError::missing(
            checkpoint.display().to_string(),
            vec!["smirk_encoder.*".into()],
        )
    })?;
    let a = read_npz_file(images)?;
    let x: Tensor<4> = tensor(&a, "images", "images npz", &device)?;
    let o = enc.forward(x)?;
    write_npz_file(
        out,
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

/// `smirk eval translator`: the translator's output.
fn translator(checkpoint: &Path, input: &Path, out: &Path, device: &DeviceArg) -> Result<()> {
    let device = parse_device(&device.device)?;
    let net = networks(checkpoint, &device)?;
    let g = net.smirk_generator.ok_or_else(|| {
        SmirkError::missing(
            checkpoint.display().to_string(),
            vec!["smirk_generator.*".into()],
        )
    })?;
    let a = read_npz_file(input)?;
    let x: Tensor<4> = tensor(&a, "input", "translator input npz", &device)?;
    write_npz_file(out, vec![("output", array(g.forward(x)?)?)])
}

/// FLAME on the parameters of an .npz (fixture names); returns outputs, cams and the layer.
fn run_flame(
    args: &ModelArgs,
    device: &Device,
) -> Result<(smirk::model::flame::FlameOutput, NdArray, Flame, Vec<u32>)> {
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

//! `smirk profile`: a folder of photos with MediaPipe's 3D landmarks turned to large head poses
//! (face profiling, [`smirk::image::profile`]): a synthetic large-pose set with exact landmarks,
//! in the layout `smirk evaluate` reads.

use std::path::PathBuf;

use clap::Args;

use smirk::error::{Result, SmirkError};
use smirk::image::profile::profile;
use smirk::io::image::RgbImage;
use smirk::io::{self, ArrayData, NdArray, fs};
use smirk::model::bundle::Bundle;

use crate::bundle_or_default;

/// Turn the faces of a folder (`landmarks3d.npz` + `images/`) to large head poses: a synthetic
/// set with exact landmarks and head poses, for `smirk evaluate`.
#[derive(Args)]
pub struct ProfileArgs {
    /// A folder with `landmarks3d.npz` (names, N x 478 x 3, head_pose_deg) and `images/`.
    #[arg(long)]
    pub data: PathBuf,
    /// Keep names with this prefix; repeatable.
    #[arg(long)]
    pub include: Vec<String>,
    /// At most this many photos (in name order).
    #[arg(long)]
    pub limit: Option<usize>,
    /// Yaw turns in degrees, one image per photo and turn.
    #[arg(
        long,
        value_delimiter = ',',
        allow_hyphen_values = true,
        default_value = "-60,-40,-20,20,40,60"
    )]
    pub yaw: Vec<f32>,
    /// A pitch turn added to every image, in degrees.
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub pitch: f32,
    /// The bundle whose mesh triangulates MediaPipe's points (default: the open model, whose
    /// mesh is MediaPipe's tessellation).
    #[arg(long)]
    pub bundle: Option<PathBuf>,
    /// The folder to write: `images/`, `landmarks.npz`, `landmarks3d.npz`.
    #[arg(long)]
    pub out: PathBuf,
    /// Also a PNG grid of the first photos (rows: the original, then each turn).
    #[arg(long)]
    pub grid: Option<PathBuf>,
}

/// Side of a grid cell, in pixels.
const CELL: u32 = 128;
/// Photos in a grid.
const GRID_ROWS: usize = 4;

/// `img` as 8-bit RGB, scaled to a `CELL` square.
fn cell(img: &RgbImage) -> Result<image::RgbImage> {
    let bytes: Vec<u8> = img
        .to_rgba8()
        .chunks_exact(4)
        .flat_map(|p| [p[0], p[1], p[2]])
        .collect();
    let buf = image::RgbImage::from_raw(img.width as u32, img.height as u32, bytes)
        .ok_or_else(|| SmirkError::Invalid("grid: a picture of the wrong size".into()))?;
    Ok(image::imageops::resize(
        &buf,
        CELL,
        CELL,
        image::imageops::FilterType::Triangle,
    ))
}

pub fn run(args: ProfileArgs) -> Result<()> {
    let b = Bundle::from_vec(fs::read(&bundle_or_default(args.bundle.clone())?)?)?;
    if b.flame.num_vertices != smirk::image::profile::MESH_POINTS {
        return Err(SmirkError::Invalid(format!(
            "profile needs a bundle whose mesh is MediaPipe's 468 points (the open model); this one has {} vertices",
            b.flame.num_vertices
        )));
    }
    let path = args.data.join("landmarks3d.npz");
    let what = path.display().to_string();
    let a =
        io::read_npz(&fs::read(&path)?).map_err(|e| SmirkError::format(&what, e.to_string()))?;
    let get = |k: &str| {
        a.get(k)
            .ok_or_else(|| SmirkError::missing(&what, vec![k.into()]))
    };
    let names = get("names")?.to_strings()?;
    let lm = get("landmarks")?;
    if lm.shape != [names.len(), 478, 3] {
        return Err(SmirkError::shape(
            format!("{what} landmarks"),
            format!("[{}, 478, 3]", names.len()),
            format!("{:?}", lm.shape),
        ));
    }
    let lm = lm.to_f32()?;
    let poses = smirk::eval::read_head_poses(&fs::read(&path)?, &what)?;
    let keep: Vec<usize> = (0..names.len())
        .filter(|&i| {
            args.include.is_empty() || args.include.iter().any(|p| names[i].starts_with(p))
        })
        .take(args.limit.unwrap_or(usize::MAX))
        .collect();
    let images = args.out.join("images");
    std::fs::create_dir_all(&images).map_err(|source| SmirkError::Io {
        path: images.display().to_string(),
        source,
    })?;
    let (mut out_names, mut out_2d, mut out_3d, mut out_pose) = (vec![], vec![], vec![], vec![]);
    let mut rows: Vec<Vec<image::RgbImage>> = Vec::new();
    for (k, &i) in keep.iter().enumerate() {
        let photo = RgbImage::decode(&fs::read(&args.data.join("images").join(&names[i]))?)
            .map_err(|e| SmirkError::format(&names[i], e.to_string()))?;
        let pts: Vec<[f32; 3]> = (0..478)
            .map(|j| std::array::from_fn(|d| lm[(i * 478 + j) * 3 + d]))
            .collect();
        let mut row = Vec::new();
        if args.grid.is_some() && k < GRID_ROWS {
            row.push(cell(&photo)?);
        }
        for &yaw in &args.yaw {
            let p = profile(&photo, &pts, b.flame.faces.as_slice(), yaw, args.pitch)?;
            if args.grid.is_some() && k < GRID_ROWS {
                row.push(cell(&p.image)?);
            }
            let stem = names[i]
                .rsplit_once('.')
                .map_or(names[i].as_str(), |(s, _)| s);
            let name = format!("{stem}_yaw{yaw:+.0}_pitch{:+.0}.png", args.pitch);
            fs::write(&images.join(&name), &p.image.to_png()?)?;
            out_2d.extend(p.landmarks.iter().flat_map(|q| [q[0], q[1]]));
            out_3d.extend(p.landmarks.iter().flatten());
            // MediaPipe's yaw grows the other way round from the turn here (its camera frame
            // has y up and z towards the viewer); the pitch likewise.
            let base = poses
                .as_ref()
                .and_then(|m| m.get(&names[i]).copied())
                .unwrap_or([f32::NAN; 3]);
            out_pose.extend([base[0] - yaw, base[1] - args.pitch, base[2]]);
            out_names.push(name);
        }
        if !row.is_empty() {
            rows.push(row);
        }
        if (k + 1) % 20 == 0 || k + 1 == keep.len() {
            eprintln!("  {}/{} photos", k + 1, keep.len());
        }
    }
    let n = out_names.len();
    let arr = |shape: Vec<usize>, v: Vec<f32>| NdArray::new(shape, ArrayData::F32(v));
    let names_arr = NdArray::new(vec![n], ArrayData::Str(out_names))?;
    fs::write(
        &args.out.join("landmarks.npz"),
        &io::write_npz(&[
            ("names", &names_arr),
            ("landmarks", &arr(vec![n, 478, 2], out_2d)?),
        ])?,
    )?;
    fs::write(
        &args.out.join("landmarks3d.npz"),
        &io::write_npz(&[
            ("names", &names_arr),
            ("landmarks", &arr(vec![n, 478, 3], out_3d)?),
            ("head_pose_deg", &arr(vec![n, 3], out_pose)?),
        ])?,
    )?;
    if let (Some(path), false) = (&args.grid, rows.is_empty()) {
        let cols = rows[0].len() as u32;
        let mut grid = image::RgbImage::new(cols * CELL, rows.len() as u32 * CELL);
        for (r, row) in rows.iter().enumerate() {
            for (c, img) in row.iter().enumerate() {
                image::imageops::replace(
                    &mut grid,
                    img,
                    c as i64 * CELL as i64,
                    r as i64 * CELL as i64,
                );
            }
        }
        grid.save(path)
            .map_err(|e| SmirkError::Invalid(format!("{}: {e}", path.display())))?;
    }
    eprintln!("wrote {n} images to {}", args.out.display());
    Ok(())
}

//! `smirk evaluate`: a bundle measured on a folder of photos with MediaPipe landmarks.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use clap::Args;

use smirk::device::parse_device;
use smirk::error::{Result, SmirkError};
use smirk::eval::{
    EYES, INNER_LIP_MIDPOINTS, JAW_POINTS, OUTER_EYE_CORNERS, eye_closure, head_pose_deg,
    held_out_points, jaw_opening, landmark_ratio, masked_l1, mouth_opening, nme, nme_on,
    read_blendshapes, read_head_poses,
};
use smirk::io::image::{self as image_io, Pixels};
use smirk::io::{self, fs};
use smirk::model::bundle::Bundle;
use smirk::pipeline::{FaceHint, FitOptions, MaskOptions, Smirk};

use crate::{DeviceArg, ReadArgs, bundle_or_default, load_bundle};

mod arkit;
mod report;

use report::{Totals, print_summary, summary};

/// Measure a bundle on a folder of photos with MediaPipe landmarks (`landmarks.npz` +
/// `images/`): landmark NME (all points, and the points a `--fit` never sees), split by head
/// yaw and expression strength, the predicted head pose's error, mouth/eyelid rank correlation
/// with MediaPipe's blendshape scores, unedited re-render L1 inside the face.
#[derive(Args)]
pub struct EvaluateArgs {
    /// The bundle (default: the open model in assets/).
    #[arg(long)]
    pub bundle: Option<PathBuf>,
    /// A folder with `landmarks.npz` (names, N x 478 x 2|3) and `images/`.
    #[arg(long)]
    pub data: PathBuf,
    /// Keep names with this prefix (or matching this `*`/`?` pattern); repeatable.
    #[arg(long)]
    pub include: Vec<String>,
    /// Drop names with this prefix or pattern; repeatable.
    #[arg(long)]
    pub exclude: Vec<String>,
    /// MediaPipe blendshape scores (`open-model/blendshapes.py`): names, categories, scores.
    #[arg(long)]
    pub blendshapes: Option<PathBuf>,
    /// At most this many photos (in name order).
    #[arg(long)]
    pub limit: Option<usize>,
    /// Per-photo numbers as CSV.
    #[arg(long)]
    pub csv: Option<PathBuf>,
    /// Per-name agreement of the bundle's ARKit map with `--blendshapes`, as CSV.
    #[arg(long)]
    pub arkit_csv: Option<PathBuf>,
    #[command(flatten)]
    pub read: ReadArgs,
    #[command(flatten)]
    pub device: DeviceArg,
}

pub fn run(args: EvaluateArgs) -> Result<()> {
    let device = parse_device(&args.device.device)?;
    let (b, smirk) = load_bundle(&bundle_or_default(args.bundle.clone())?, &device)?;
    args.read.apply(&smirk)?;
    // A fit here never sees the points its held-out NME is measured on.
    smirk.set_fit(FitOptions {
        held_out: held_out_points(),
        ..smirk.fit_options()
    })?;
    evaluate_folder(&b, &smirk, &args)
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
pub(crate) fn npz_table(path: &Path, key: &str) -> Result<(Vec<String>, Vec<usize>, Vec<f32>)> {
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

/// Head poses (yaw, pitch, roll in degrees) by photo name.
type Poses = BTreeMap<String, [f32; 3]>;

/// The photos of a folder to evaluate: their names, MediaPipe landmarks (`p` points of `d`
/// coordinates each), blendshape scores, and which of them `--include` / `--exclude` /
/// `--limit` keep.
struct Folder {
    names: Vec<String>,
    landmarks: Vec<f32>,
    p: usize,
    d: usize,
    blend: Option<BTreeMap<String, [f32; 3]>>,
    /// MediaPipe's head pose (yaw, pitch, roll in degrees) per name, and where it came from.
    poses: Option<(Poses, String)>,
    keep: Vec<usize>,
}

impl Folder {
    fn read(args: &EvaluateArgs) -> Result<Self> {
        let (names, shape, landmarks) = npz_table(&args.data.join("landmarks.npz"), "landmarks")?;
        if shape.len() != 3 || shape[1] != 478 || !(2..=3).contains(&shape[2]) {
            return Err(SmirkError::shape(
                "landmarks.npz landmarks",
                "[N, 478, 2 or 3]",
                format!("{shape:?}"),
            ));
        }
        let blend = match &args.blendshapes {
            Some(path) => Some(read_blendshapes(
                &fs::read(path)?,
                &path.display().to_string(),
            )?),
            None => None,
        };
        let poses = Self::read_poses(args)?;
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
        Ok(Folder {
            names,
            landmarks,
            p: shape[1],
            d: shape[2],
            blend,
            poses,
            keep,
        })
    }

    /// `head_pose_deg` from the blendshapes file when it has one, else from the folder's
    /// `landmarks3d.npz`; `None` when neither has it (the pose is then estimated per photo).
    fn read_poses(args: &EvaluateArgs) -> Result<Option<(Poses, String)>> {
        let candidates = args
            .blendshapes
            .iter()
            .cloned()
            .chain([args.data.join("landmarks3d.npz")]);
        for path in candidates {
            if !path.exists() {
                continue;
            }
            let what = path.display().to_string();
            if let Some(p) = read_head_poses(&fs::read(&path)?, &what)? {
                return Ok(Some((p, what)));
            }
        }
        Ok(None)
    }

    /// Photo `i`'s landmarks in pixels.
    fn points(&self, i: usize) -> Vec<[f32; 2]> {
        let (p, d, lm) = (self.p, self.d, &self.landmarks);
        (0..p)
            .map(|j| [lm[(i * p + j) * d], lm[(i * p + j) * d + 1]])
            .collect()
    }
}

/// One photo's measures.
struct Row {
    nme: f32,
    mouth: f32,
    /// NaN where the model lacks the nose base (then that correlation is n/a).
    jaw: f32,
    /// The jaw parameter's opening: the model's own mouth opening, free of the face's
    /// proportions that the landmark ratios also carry.
    jaw_param: f32,
    l1: Option<f32>,
    lids: [f32; 2],
    /// NaN where the model lacks the eye points (then those correlations are n/a).
    closure: [f32; 2],
    /// The same measures on the detected landmarks: how far landmark geometry alone can go
    /// (lip gap, right and left eye closure, jaw opening).
    detected: [f64; 4],
    /// NME on [`held_out_points`] (NaN when the model has none of them).
    nme_held_out: f32,
    /// The reconstruction's head pose (yaw, pitch, roll in degrees, MediaPipe's convention).
    pose: [f32; 3],
    /// The reference pose: MediaPipe's, or where there is none a fit to the landmarks.
    reference_pose: [f32; 3],
    /// The fit's mean landmark error before and after (crop pixels) and its time (ms).
    fit: Option<[f32; 3]>,
    /// The bundle's ARKit scores, when it has a map.
    arkit: Option<Vec<f32>>,
    /// The cycle's confidence, when the bundle has a translator.
    confidence: Option<f32>,
}

impl Row {
    /// The columns paired with the blendshape scores, in the order the summary indexes them.
    fn columns(&self) -> [f64; 11] {
        [
            self.mouth as f64,
            self.lids[0] as f64,
            self.lids[1] as f64,
            self.closure[0] as f64,
            self.closure[1] as f64,
            self.detected[0],
            self.detected[1],
            self.detected[2],
            self.jaw as f64,
            self.detected[3],
            self.jaw_param as f64,
        ]
    }
}

/// Every MediaPipe point, in order: the detected landmarks' own indices.
const ALL_POINTS: [u32; 478] = {
    let mut all = [0; 478];
    let mut i = 0;
    while i < 478 {
        all[i] = i as u32;
        i += 1;
    }
    all
};

/// Reconstruct photo `name` (at `path`) from its landmarks and measure it.
fn measure_photo(
    smirk: &Smirk,
    idx: &[u32],
    path: &Path,
    name: &str,
    pts: &[[f32; 2]],
    reference_pose: Option<[f32; 3]>,
) -> Result<Row> {
    let (bytes, width, height) = image_io::decode_rgba8(&fs::read(path)?)
        .map_err(|e| SmirkError::format(name, e.to_string()))?;
    let photo = Pixels::new(&bytes, width, height)?;
    let hint = FaceHint {
        landmarks: Some(pts.to_vec()),
        bbox: None,
    };
    let rec = smirk.reconstruct(photo, &hint, MaskOptions::default())?;
    let detected =
        |gap, norm| landmark_ratio(pts, &ALL_POINTS, gap, norm).map_or(f64::NAN, |r| r as f64);
    let reference_pose = match reference_pose {
        Some(p) => p,
        // No MediaPipe pose: the best the landmarks say, a long fit on all of them.
        None => {
            let f = smirk.fit_params(&rec.params, pts, &rec.crop, &FitOptions::steps(20))?;
            head_pose_deg(&f.params.pose)
        }
    };
    let fit_ms = rec
        .timings
        .stages
        .iter()
        .find(|(s, _)| *s == "fit")
        .map_or(0.0, |(_, ms)| *ms as f32);
    Ok(Row {
        confidence: rec.cycle.map(|c| c.confidence),
        arkit: smirk
            .arkit_map()
            .map(|m| m.scores(rec.read_params()))
            .transpose()?,
        nme_held_out: nme_on(&rec.landmarks_mp_image, pts, idx, &held_out_points())?
            .unwrap_or(f32::NAN),
        pose: head_pose_deg(&rec.params.pose),
        reference_pose,
        fit: rec
            .fit
            .as_ref()
            .map(|f| [f.error_before_px, f.error_after_px, fit_ms]),
        nme: nme(&rec.landmarks_mp_image, pts, idx)?,
        mouth: mouth_opening(&rec, idx)?,
        jaw: jaw_opening(&rec, idx).unwrap_or(f32::NAN),
        jaw_param: rec.params.jaw.first().copied().unwrap_or(f32::NAN),
        l1: rec
            .synth
            .as_ref()
            .and_then(|s| masked_l1(s, &rec.crop_image, &rec.posed.render.mask)),
        lids: [rec.params.eyelid[0], rec.params.eyelid[1]],
        closure: eye_closure(&rec, idx).unwrap_or([f32::NAN; 2]),
        detected: [
            detected(INNER_LIP_MIDPOINTS, OUTER_EYE_CORNERS),
            1.0 - detected(EYES[0].0, EYES[0].1),
            1.0 - detected(EYES[1].0, EYES[1].1),
            detected(JAW_POINTS, OUTER_EYE_CORNERS),
        ],
    })
}

const CSV_HEADER: &str = "name,nme,mouth_opening,jaw_opening,jaw_param,eyelid_left,eyelid_right,eye_closure_right,eye_closure_left,l1_face,jawOpen,eyeBlinkLeft,eyeBlinkRight,nme_held_out,yaw,pitch,roll,reference_yaw,reference_pitch,reference_roll,fit_before_px,fit_after_px,fit_ms,confidence\n";

/// Photo `name`'s CSV line.
fn csv_line(name: &str, r: &Row, scores: Option<&[f32; 3]>) -> String {
    let f = |v: Option<f32>| v.map_or(String::new(), |x| format!("{x:.5}"));
    format!(
        "{name},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{},{},{},{},{:.5},{:.2},{:.2},{:.2},{:.2},{:.2},{:.2},{},{},{},{}\n",
        r.nme,
        r.mouth,
        r.jaw,
        r.jaw_param,
        r.lids[0],
        r.lids[1],
        r.closure[0],
        r.closure[1],
        f(r.l1),
        f(scores.map(|s| s[0])),
        f(scores.map(|s| s[1])),
        f(scores.map(|s| s[2])),
        r.nme_held_out,
        r.pose[0],
        r.pose[1],
        r.pose[2],
        r.reference_pose[0],
        r.reference_pose[1],
        r.reference_pose[2],
        f(r.fit.map(|x| x[0])),
        f(r.fit.map(|x| x[1])),
        f(r.fit.map(|x| x[2])),
        f(r.confidence),
    )
}

fn evaluate_folder(b: &Bundle, smirk: &Smirk, args: &EvaluateArgs) -> Result<()> {
    let folder = Folder::read(args)?;
    let idx = &b.assets.mediapipe_indices;
    let mut csv = String::from(CSV_HEADER);
    let mut totals = Totals::default();
    let mut arkit = arkit::Pairs::open(smirk, args)?;
    let t0 = Instant::now();
    let n = folder.keep.len();
    for (k, &i) in folder.keep.iter().enumerate() {
        let name = &folder.names[i];
        let path = args.data.join("images").join(name);
        let reference = folder
            .poses
            .as_ref()
            .and_then(|(p, _)| p.get(name).copied());
        let row = measure_photo(smirk, idx, &path, name, &folder.points(i), reference)?;
        totals.nmes.push(row.nme as f64);
        if let Some(l) = row.l1 {
            totals.l1s.push(l as f64);
        }
        let scores = folder.blend.as_ref().and_then(|m| m.get(name));
        if let Some(s) = scores {
            totals.ours.push(row.columns());
            totals.theirs.push(s.map(|x| x as f64));
        }
        csv.push_str(&csv_line(name, &row, scores));
        if let Some(a) = arkit.as_mut() {
            a.add(name, row.arkit.as_ref());
        }
        totals.add_split(&row, scores);
        if (k + 1) % 25 == 0 || k + 1 == n {
            eprintln!(
                "  {}/{n} photos, {:.0} ms each",
                k + 1,
                t0.elapsed().as_secs_f64() * 1e3 / (k + 1) as f64
            );
        }
    }
    if let Some(path) = &args.csv {
        fs::write(path, csv.as_bytes())?;
    }
    let source = folder.poses.as_ref().map(|(_, s)| s.as_str());
    let mut report = summary(args, smirk, n, idx.len(), &totals, source);
    print_summary(&report, n, args, totals.ours.len());
    if let Some(a) = arkit {
        a.finish(args, &mut report)?;
    }
    println!("{report}");
    Ok(())
}

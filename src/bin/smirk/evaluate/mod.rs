//! `smirk evaluate`: a bundle measured on a folder of photos with MediaPipe landmarks.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use clap::Args;

use smirk::device::parse_device;
use smirk::error::{Result, SmirkError};
use smirk::eval::{
    EYES, INNER_LIP_MIDPOINTS, JAW_POINTS, OUTER_EYE_CORNERS, eye_closure, jaw_opening,
    landmark_ratio, masked_l1, mouth_opening, nme, read_blendshapes, spearman, spearman_interval,
};
use smirk::io::image::{self as image_io, Pixels};
use smirk::io::{self, fs};
use smirk::model::bundle::Bundle;
use smirk::pipeline::{FaceHint, MaskOptions, Smirk};

use crate::{DeviceArg, ReadArgs, bundle_or_default, load_bundle};

/// Measure a bundle on a folder of photos with MediaPipe landmarks (`landmarks.npz` +
/// `images/`): landmark NME, mouth/eyelid rank correlation with MediaPipe's blendshape
/// scores, unedited re-render L1 inside the face.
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
    #[command(flatten)]
    pub read: ReadArgs,
    #[command(flatten)]
    pub device: DeviceArg,
}

pub fn run(args: EvaluateArgs) -> Result<()> {
    let device = parse_device(&args.device.device)?;
    let (b, smirk) = load_bundle(&bundle_or_default(args.bundle.clone())?, &device)?;
    args.read.apply(&smirk)?;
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

/// The photos of a folder to evaluate: their names, MediaPipe landmarks (`p` points of `d`
/// coordinates each), blendshape scores, and which of them `--include` / `--exclude` /
/// `--limit` keep.
struct Folder {
    names: Vec<String>,
    landmarks: Vec<f32>,
    p: usize,
    d: usize,
    blend: Option<BTreeMap<String, [f32; 3]>>,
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
            keep,
        })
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
    Ok(Row {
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

const CSV_HEADER: &str = "name,nme,mouth_opening,jaw_opening,jaw_param,eyelid_left,eyelid_right,eye_closure_right,eye_closure_left,l1_face,jawOpen,eyeBlinkLeft,eyeBlinkRight\n";

/// Photo `name`'s CSV line.
fn csv_line(name: &str, r: &Row, scores: Option<&[f32; 3]>) -> String {
    let f = |v: Option<f32>| v.map_or(String::new(), |x| format!("{x:.5}"));
    format!(
        "{name},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{},{},{},{}\n",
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
    )
}

/// What the photos add up to: NMEs, re-render L1s, and the measure columns paired with the
/// blendshape scores of the photos that have them.
#[derive(Default)]
struct Totals {
    nmes: Vec<f64>,
    l1s: Vec<f64>,
    ours: Vec<[f64; 11]>,
    theirs: Vec<[f64; 3]>,
}

fn evaluate_folder(b: &Bundle, smirk: &Smirk, args: &EvaluateArgs) -> Result<()> {
    let folder = Folder::read(args)?;
    let idx = &b.assets.mediapipe_indices;
    let mut csv = String::from(CSV_HEADER);
    let mut totals = Totals::default();
    let t0 = Instant::now();
    let n = folder.keep.len();
    for (k, &i) in folder.keep.iter().enumerate() {
        let name = &folder.names[i];
        let path = args.data.join("images").join(name);
        let row = measure_photo(smirk, idx, &path, name, &folder.points(i))?;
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
    let report = summary(args, smirk, n, idx.len(), &totals);
    print_summary(&report, n, args, totals.ours.len());
    println!("{report}");
    Ok(())
}

/// The JSON summary: means, the NME's median, and Spearman correlations (with 95% bootstrap
/// intervals for the headline ones) of the measures against the blendshape scores.
fn summary(
    args: &EvaluateArgs,
    smirk: &Smirk,
    photos: usize,
    landmarks: usize,
    t: &Totals,
) -> serde_json::Value {
    let mean = |v: &[f64]| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
    let pairs = |a: usize, b: usize| -> (Vec<f64>, Vec<f64>) {
        t.ours
            .iter()
            .zip(&t.theirs)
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
    let mut sorted = t.nmes.clone();
    sorted.sort_by(f64::total_cmp);
    serde_json::json!({
        "data": args.data.display().to_string(),
        "photos": photos,
        "landmarks": landmarks,
        "mirror_average": smirk.mirror_average(),
        "views": smirk.views().len(),
        "nme_mean": mean(&t.nmes),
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
        "blendshape_photos": t.ours.len(),
        "rerender_l1_face": mean(&t.l1s),
    })
}

/// The summary for a person, on stderr.
fn print_summary(report: &serde_json::Value, photos: usize, args: &EvaluateArgs, scored: usize) {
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
    let detected = &report["detected_landmarks"];
    eprintln!(
        "\n{} photos of {}:\n  NME (landmarks / inter-ocular): mean {} median {}\n  mouth opening (lip gap) vs jawOpen (Spearman [95% bootstrap interval]): {}\n  jaw opening (nose base to lower lip) vs jawOpen: {}\n  jaw parameter (opening) vs jawOpen: {}\n  eyelids vs eyeBlinkLeft/Right (Spearman): {} / {} ({} photos with scores)\n  mesh eye closure (left / right eye) vs eyeBlinkLeft/Right (Spearman): {} / {}\n  the same on the detected landmarks (the ceiling of landmark geometry): mouth {}, jaw {}, eyes {} / {}\n  unedited re-render L1 inside the face: {}",
        photos,
        args.data.display(),
        show(&report["nme_mean"]),
        show(&report["nme_median"]),
        show_ci("mouth_vs_jawOpen_spearman"),
        show_ci("jaw_opening_vs_jawOpen_spearman"),
        show_ci("jaw_param_vs_jawOpen_spearman"),
        show_ci("eyelid_left_vs_eyeBlinkLeft_spearman"),
        show_ci("eyelid_right_vs_eyeBlinkRight_spearman"),
        scored,
        show_ci("eye_closure_left_vs_eyeBlinkLeft_spearman"),
        show_ci("eye_closure_right_vs_eyeBlinkRight_spearman"),
        show(&detected["mouth_vs_jawOpen_spearman"]),
        show(&detected["jaw_opening_vs_jawOpen_spearman"]),
        show(&detected["eye_closure_left_vs_eyeBlinkLeft_spearman"]),
        show(&detected["eye_closure_right_vs_eyeBlinkRight_spearman"]),
        show(&report["rerender_l1_face"]),
    );
}

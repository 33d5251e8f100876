//! `smirk blendshapes`: fit the map from a bundle's parameters to ARKit's 52 blendshape scores
//! on folders of photos that MediaPipe scored, and write the bundle with it.

use std::path::{Path, PathBuf};

use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use smirk::device::parse_device;
use smirk::error::{Result, SmirkError};
use smirk::eval::{BlendshapeTable, pearson, spearman};
use smirk::io::fs;
use smirk::io::image::{self as image_io, Pixels};
use smirk::model::arkit::{ARKIT_NAMES, ArkitMap, Features};
use smirk::model::bundle::Bundle;
use smirk::params::FaceParams;
use smirk::pipeline::{FaceHint, MaskOptions, Smirk};

use crate::evaluate::npz_table;
use crate::{DeviceArg, ReadArgs, bundle_or_default};

/// Fit the map from the parameters to ARKit's 52 blendshape scores on folders with MediaPipe's
/// scores (`landmarks.npz`, `images/`, `blendshapes.npz`) and write the bundle with it (every
/// other array unchanged). Candidates (`--features` x `--ridge`) are compared by k-fold
/// cross-validation on the same photos; the best is refitted on all of them.
#[derive(Args)]
pub struct BlendshapesArgs {
    /// The bundle to read photos with (default: the open model in assets/).
    #[arg(long)]
    pub bundle: Option<PathBuf>,
    /// A training folder with `landmarks.npz`, `images/` and `blendshapes.npz`; repeatable.
    #[arg(long, required = true)]
    pub data: Vec<PathBuf>,
    /// MediaPipe's scores of each `--data` folder in turn (`open-model/blendshapes.py`'s
    /// .npz: names, categories, scores), for folders without a `blendshapes.npz`: none, or one
    /// per `--data`.
    #[arg(long)]
    pub blendshapes: Vec<PathBuf>,
    /// The bundle to write (the input's arrays and networks, with the map).
    #[arg(long)]
    pub out: PathBuf,
    /// Ridge on the standardised features' covariance; repeatable (cross-validation picks).
    #[arg(long, default_values_t = [0.0, 0.001, 0.01, 0.1])]
    pub ridge: Vec<f64>,
    /// Features: linear (expression, jaw, eyelid, bias) or parts (each expression and jaw
    /// value's positive and negative part); repeatable (cross-validation picks).
    #[arg(long, default_values_t = ["linear".to_string()])]
    pub features: Vec<String>,
    /// Cross-validation folds (contiguous blocks of the name-sorted photos, so that one
    /// person's photos mostly stay together; 0 or 1: none).
    #[arg(long, default_value_t = 5)]
    pub folds: usize,
    /// At most this many photos per folder (in name order).
    #[arg(long)]
    pub limit: Option<usize>,
    /// Per-name training and cross-validated correlations as CSV.
    #[arg(long)]
    pub report: Option<PathBuf>,
    #[command(flatten)]
    pub read: ReadArgs,
    #[command(flatten)]
    pub device: DeviceArg,
}

/// One name's agreement with MediaPipe's scores over a set of photos.
pub(crate) struct Agreement {
    pub(crate) name: String,
    pub(crate) pearson: Option<f64>,
    pub(crate) spearman: Option<f64>,
    pub(crate) mae: f64,
    /// MediaPipe's highest score for the name: near 0, there was nothing to read.
    pub(crate) max_reference: f64,
}

impl Agreement {
    /// Whether the map reads the name: Pearson ≥ 0.3 where MediaPipe's score exceeds 0.1.
    pub(crate) fn readable(&self) -> bool {
        self.max_reference > 0.1 && self.pearson.is_some_and(|r| r >= 0.3)
    }
}

/// Per name (column), how `ours` agrees with `theirs` (rows: photos).
pub(crate) fn agreement(
    names: &[String],
    ours: &[Vec<f32>],
    theirs: &[Vec<f32>],
) -> Vec<Agreement> {
    names
        .iter()
        .enumerate()
        .map(|(c, name)| {
            let a: Vec<f64> = ours.iter().map(|r| r[c] as f64).collect();
            let b: Vec<f64> = theirs.iter().map(|r| r[c] as f64).collect();
            let n = a.len().max(1) as f64;
            Agreement {
                name: name.clone(),
                pearson: pearson(&a, &b),
                spearman: spearman(&a, &b),
                mae: a.iter().zip(&b).map(|(x, y)| (x - y).abs()).sum::<f64>() / n,
                max_reference: b.iter().copied().fold(0.0, f64::max),
            }
        })
        .collect()
}

fn opt(v: Option<f64>) -> String {
    v.map_or("n/a".into(), |x| format!("{x:.3}"))
}

/// The per-name table on stderr, and the names it cannot read.
pub(crate) fn print_agreement(title: &str, rows: &[Agreement]) {
    eprintln!(
        "{title}\n  {:<22} {:>7} {:>8} {:>6} {:>6}",
        "name", "pearson", "spearman", "mae", "max"
    );
    for r in rows {
        eprintln!(
            "  {:<22} {:>7} {:>8} {:>6.3} {:>6.3}{}",
            r.name,
            opt(r.pearson),
            opt(r.spearman),
            r.mae,
            r.max_reference,
            if r.readable() { "" } else { "  (not read)" }
        );
    }
    let finite: Vec<f64> = rows.iter().filter_map(|r| r.pearson).collect();
    let not: Vec<&str> = rows
        .iter()
        .filter(|r| !r.readable())
        .map(|r| r.name.as_str())
        .collect();
    eprintln!(
        "  mean pearson {:.3} over {} names; mean abs error {:.4}; not read ({}): {}",
        finite.iter().sum::<f64>() / finite.len().max(1) as f64,
        finite.len(),
        rows.iter().map(|r| r.mae).sum::<f64>() / rows.len().max(1) as f64,
        not.len(),
        not.join(", ")
    );
}

/// The photos of the training folders, read by `smirk`, and their scores in [`ARKIT_NAMES`]
/// order (`tongueOut`, which MediaPipe lacks, as 0).
struct Training {
    params: Vec<FaceParams>,
    scores: Vec<Vec<f32>>,
    /// Photos skipped (unreadable, no face), with the first reasons.
    skipped: Vec<String>,
}

fn refuse_held_out(dir: &Path) -> Result<()> {
    let name = std::fs::canonicalize(dir).unwrap_or_else(|_| dir.to_path_buf());
    if name.file_name().is_some_and(|n| n == "wild") {
        return Err(SmirkError::Invalid(format!(
            "{}: the wild photos are held out for evaluation; fit on training folders only",
            dir.display()
        )));
    }
    Ok(())
}

fn read_training(smirk: &Smirk, args: &BlendshapesArgs) -> Result<Training> {
    if !args.blendshapes.is_empty() && args.blendshapes.len() != args.data.len() {
        return Err(SmirkError::Invalid(format!(
            "{} --blendshapes for {} --data folders: give none or one per folder",
            args.blendshapes.len(),
            args.data.len()
        )));
    }
    let mut jobs = Vec::new();
    for (k, dir) in args.data.iter().enumerate() {
        refuse_held_out(dir)?;
        let what = args
            .blendshapes
            .get(k)
            .cloned()
            .unwrap_or_else(|| dir.join("blendshapes.npz"));
        refuse_held_out(what.parent().unwrap_or(&what))?;
        let table = BlendshapeTable::read(&fs::read(&what)?, &what.display().to_string())?;
        let cols: Vec<Option<usize>> = ARKIT_NAMES
            .iter()
            .map(|n| table.categories.iter().position(|c| c == n))
            .collect();
        if let Some(k) =
            (0..ARKIT_NAMES.len()).find(|&k| cols[k].is_none() && ARKIT_NAMES[k] != "tongueOut")
        {
            return Err(SmirkError::missing(
                format!("{} categories", what.display()),
                vec![ARKIT_NAMES[k].into()],
            ));
        }
        let (names, shape, lm) = npz_table(&dir.join("landmarks.npz"), "landmarks")?;
        if shape.len() != 3 || shape[1] != 478 || !(2..=3).contains(&shape[2]) {
            return Err(SmirkError::shape(
                "landmarks.npz landmarks",
                "[N, 478, 2 or 3]",
                format!("{shape:?}"),
            ));
        }
        let d = shape[2];
        let mut taken = 0;
        for (i, name) in names.iter().enumerate() {
            let Some(row) = table.rows.get(name) else {
                continue;
            };
            if args.limit.is_some_and(|l| taken >= l) {
                break;
            }
            taken += 1;
            let pts: Vec<[f32; 2]> = (0..478)
                .map(|j| [lm[(i * 478 + j) * d], lm[(i * 478 + j) * d + 1]])
                .collect();
            let scores: Vec<f32> = cols.iter().map(|c| c.map_or(0.0, |c| row[c])).collect();
            jobs.push((dir.join("images").join(name), pts, scores));
        }
    }
    let pb = ProgressBar::new(jobs.len() as u64);
    pb.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} photos {per_sec} eta {eta}")
            .map_err(|e| SmirkError::Invalid(e.to_string()))?,
    );
    let mut t = Training {
        params: vec![],
        scores: vec![],
        skipped: vec![],
    };
    for (path, pts, scores) in jobs {
        match read_photo(smirk, &path, pts) {
            Ok(p) => {
                t.params.push(p);
                t.scores.push(scores);
            }
            Err(e) => t.skipped.push(format!("{}: {e}", path.display())),
        }
        pb.inc(1);
    }
    pb.finish_and_clear();
    Ok(t)
}

/// The parameters `smirk` reads from the photo at `path` with MediaPipe's landmarks.
fn read_photo(smirk: &Smirk, path: &Path, pts: Vec<[f32; 2]>) -> Result<FaceParams> {
    let (bytes, w, h) = image_io::decode_rgba8(&fs::read(path)?)?;
    let hint = FaceHint {
        landmarks: Some(pts),
        bbox: None,
    };
    Ok(smirk
        .reconstruct(Pixels::new(&bytes, w, h)?, &hint, MaskOptions::default())?
        .params)
}

fn parse_features(s: &str) -> Result<Features> {
    match s {
        "linear" => Ok(Features::Linear),
        "parts" => Ok(Features::Parts),
        other => Err(SmirkError::Invalid(format!(
            "--features {other:?}: use linear or parts"
        ))),
    }
}

/// Cross-validated predictions: each contiguous block of photos scored by a map fitted on
/// the others.
fn cross_validate(
    t: &Training,
    names: &[String],
    f: Features,
    ridge: f64,
    folds: usize,
) -> Result<Vec<Vec<f32>>> {
    let n = t.params.len();
    let mut out = vec![Vec::new(); n];
    for k in 0..folds {
        let (lo, hi) = (k * n / folds, (k + 1) * n / folds);
        let map = ArkitMap::fit(
            &outside(&t.params, lo, hi),
            &outside(&t.scores, lo, hi),
            names,
            f,
            ridge,
        )?;
        for (o, p) in out[lo..hi].iter_mut().zip(&t.params[lo..hi]) {
            *o = map.scores(p)?;
        }
    }
    Ok(out)
}

/// The rows of `v` outside `lo..hi`.
fn outside<T: Clone>(v: &[T], lo: usize, hi: usize) -> Vec<T> {
    v[..lo].iter().chain(&v[hi..]).cloned().collect()
}

fn mean_pearson(rows: &[Agreement]) -> f64 {
    let v: Vec<f64> = rows.iter().filter_map(|r| r.pearson).collect();
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

pub fn run(args: BlendshapesArgs) -> Result<()> {
    let device = parse_device(&args.device.device)?;
    let path = bundle_or_default(args.bundle.clone())?;
    let bytes = fs::read(&path)?;
    let mut bundle = Bundle::from_bytes(&bytes)
        .map_err(|e| SmirkError::format(path.display().to_string(), e.to_string()))?;
    let smirk = Smirk::from_bundle(&bundle, &device)?;
    args.read.apply(&smirk)?;
    let features: Vec<Features> = args
        .features
        .iter()
        .map(|s| parse_features(s))
        .collect::<Result<_>>()?;
    let t = read_training(&smirk, &args)?;
    for s in t.skipped.iter().take(5) {
        eprintln!("skipped {s}");
    }
    let n = t.params.len();
    eprintln!("{n} photos read ({} skipped)", t.skipped.len());
    let names: Vec<String> = ARKIT_NAMES.iter().map(|s| s.to_string()).collect();
    let folds = if args.folds > 1 && n >= 2 * args.folds {
        args.folds
    } else {
        0
    };
    let mut best = (features[0], args.ridge[0], f64::NEG_INFINITY, None);
    for &f in &features {
        for &ridge in &args.ridge {
            if folds == 0 {
                break;
            }
            let cv = agreement(
                &names,
                &cross_validate(&t, &names, f, ridge, folds)?,
                &t.scores,
            );
            let m = mean_pearson(&cv);
            eprintln!("  {f:?}, ridge {ridge}: cross-validated mean pearson {m:.4}");
            if m > best.2 {
                best = (f, ridge, m, Some(cv));
            }
        }
    }
    let (f, ridge, _, cv) = best;
    let r = &args.read;
    let map = ArkitMap::fit(&t.params, &t.scores, &names, f, ridge)?.with_notes(format!(
        "ridge least squares on {n} photos of {} (MediaPipe face_landmarker.task scores; tongueOut has none: 0), read with mirror {}, {} views, {} landmark-fit steps",
        args.data
            .iter()
            .map(|d| d.file_name().unwrap_or(d.as_os_str()).to_string_lossy())
            .collect::<Vec<_>>()
            .join(", "),
        if r.mirror { "on" } else { "off" },
        r.views,
        r.fit
    ));
    let fitted: Vec<Vec<f32>> = t
        .params
        .iter()
        .map(|p| map.scores(p))
        .collect::<Result<_>>()?;
    let train = agreement(&names, &fitted, &t.scores);
    print_agreement(
        &format!("training fit ({f:?}, ridge {ridge}, {n} photos):"),
        &train,
    );
    if let Some(cv) = &cv {
        print_agreement(&format!("{folds}-fold cross-validation:"), cv);
    }
    if let Some(p) = &args.report {
        let mut csv = String::from(
            "name,pearson_train,spearman_train,mae_train,pearson_cv,spearman_cv,mae_cv,max_reference\n",
        );
        for (k, a) in train.iter().enumerate() {
            let c = cv.as_ref().map(|c| &c[k]);
            csv.push_str(&format!(
                "{},{},{},{:.5},{},{},{},{:.5}\n",
                a.name,
                opt(a.pearson),
                opt(a.spearman),
                a.mae,
                opt(c.and_then(|c| c.pearson)),
                opt(c.and_then(|c| c.spearman)),
                c.map_or("n/a".into(), |c| format!("{:.5}", c.mae)),
                a.max_reference
            ));
        }
        fs::write(p, csv.as_bytes())?;
    }
    bundle.manifest.arkit = Some(map);
    let out = bundle.to_bytes()?;
    same_arrays(&bytes, &out)?;
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|source| SmirkError::Io {
            path: dir.display().to_string(),
            source,
        })?;
    }
    fs::write(&args.out, &out)?;
    eprintln!(
        "wrote {} (arrays and networks as in {})",
        args.out.display(),
        path.display()
    );
    Ok(())
}

/// Whether the bundle written holds the same tensors, byte for byte, as the one read.
fn same_arrays(a: &[u8], b: &[u8]) -> Result<()> {
    use safetensors::SafeTensors;
    let bad = |e: safetensors::SafeTensorError| SmirkError::format("bundle", e.to_string());
    let (x, y) = (
        SafeTensors::deserialize(a).map_err(bad)?,
        SafeTensors::deserialize(b).map_err(bad)?,
    );
    let (mut nx, mut ny) = (x.names(), y.names());
    nx.sort();
    ny.sort();
    if nx != ny {
        return Err(SmirkError::Invalid(
            "the bundle written has other tensors than the one read".into(),
        ));
    }
    for name in nx {
        let (p, q) = (x.tensor(name).map_err(bad)?, y.tensor(name).map_err(bad)?);
        if p.dtype() != q.dtype() || p.shape() != q.shape() || p.data() != q.data() {
            return Err(SmirkError::Invalid(format!(
                "bundle tensor {name} changed when written back"
            )));
        }
    }
    Ok(())
}

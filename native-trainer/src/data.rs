//! The trainer's data pipeline: datasets of photos with MediaPipe (and optionally FAN-68)
//! landmarks, mixed by percentages, cropped, masked and augmented into host-side batches — the
//! official `datasets/base_dataset.py` + `mixed_dataset_sampler.py`, on the core's crop
//! ([`CropTransform`]), hull mask ([`hull_mask`]), image decoding and `.npy`/`.npz` readers.
//!
//! Two layouts are read:
//! - *npz*: a folder with `landmarks.npz` (`names`, `landmarks` `N x P x 2|3` in pixels) and
//!   `images/<name>` — the layout of `../shared/data/`;
//! - *per-image* (the official one): an image folder (searched recursively) and a MediaPipe folder
//!   with `<stem>.npy` (`478 x 3` or `478 x 2`) for each image `<stem>.<ext>`.
//!
//! Either may add FAN-68 landmarks: a folder of `<stem>.npy` (`68 x 2|3`, or the official
//! `[faces][68][2]`, of which the first face is taken), or for the npz layout an `.npz` with
//! `names` and `landmarks` `N x 68 x 2|3`.
//!
//! Batches are a pure function of `(seed, iteration)`: a `ChaCha8Rng` keyed by both draws one
//! seed per sample, and each sample's own RNG then picks its dataset and item, its crop scale and
//! its augmentations. Resuming at iteration `k` therefore reproduces the batches without any saved
//! RNG state, and the result does not depend on how samples are spread over threads.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};

use rand_chacha::ChaCha8Rng;
use rand_core::{RngCore, SeedableRng};
use serde::{Deserialize, Serialize};
use smirk::camera::pixel_to_ndc;
use smirk::error::{Result, SmirkError};
use smirk::eval::read_blendshapes;
use smirk::image::crop::{CropTransform, crop_photo};
use smirk::image::mask::hull_mask;
use smirk::io::image::{self as image_io, Pixels};
use smirk::io::{ArrayData, NdArray, fs, read_npy, read_npz, to_ndarray};

use crate::augment::{AugmentConfig, augment, uniform};

/// Number of FAN landmarks.
pub const FAN_POINTS: usize = 68;

/// How many items one batch slot tries before the batch fails (bad files are skipped, not
/// retried forever).
pub const MAX_ATTEMPTS: usize = 16;

/// Warnings kept for [`Loader::drain_warnings`] between drains; more are only counted.
const MAX_PENDING_WARNINGS: usize = 64;

/// Extensions of the images listed in the per-image layout.
const IMAGE_EXTENSIONS: [&str; 5] = ["png", "jpg", "jpeg", "webp", "bmp"];

/// One dataset as configured: its folders, which names to keep, and its share of the batches.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetConfig {
    /// The npz layout's folder (`landmarks.npz` + `images/`), or the per-image layout's image
    /// folder when `mediapipe_dir` is set.
    pub path: PathBuf,
    /// The per-image layout's MediaPipe folder (`<stem>.npy`).
    #[serde(default)]
    pub mediapipe_dir: Option<PathBuf>,
    /// FAN-68 landmarks: a folder of `<stem>.npy`, or (npz layout) an `.npz` with `names` and
    /// `landmarks`. Items without them have `fan_valid = false`.
    #[serde(default)]
    pub fan_dir: Option<PathBuf>,
    /// Names to keep (all when empty): a pattern with `*` / `?` matches the whole name, any other
    /// string is a prefix (e.g. `["neutral_front_", "canada_*"]`).
    #[serde(default)]
    pub include: Vec<String>,
    /// Names to drop, same patterns (applied after `include`).
    #[serde(default)]
    pub exclude: Vec<String>,
    /// Share of the training samples drawn from this dataset, relative to the others' (the
    /// official `dataset_ratios`, normalised by their sum).
    #[serde(default = "one")]
    pub percentage: f64,
    /// MediaPipe's blendshape scores of the items (`open-model/blendshapes.py`'s .npz, rows
    /// matched by name), the teacher of `train.loss_weights.teacher` ([`TeacherMap`]); items
    /// without a row have no teacher target.
    #[serde(default)]
    pub blendshapes: Option<PathBuf>,
}

fn one() -> f64 {
    1.0
}

impl DatasetConfig {
    /// The npz layout at `path`, every name, percentage 1.
    pub fn npz(path: impl Into<PathBuf>) -> Self {
        DatasetConfig {
            path: path.into(),
            mediapipe_dir: None,
            fan_dir: None,
            include: vec![],
            exclude: vec![],
            percentage: 1.0,
            blendshapes: None,
        }
    }

    /// The per-image layout: images under `images`, MediaPipe `<stem>.npy` under `mediapipe`.
    pub fn per_image(images: impl Into<PathBuf>, mediapipe: impl Into<PathBuf>) -> Self {
        DatasetConfig {
            mediapipe_dir: Some(mediapipe.into()),
            ..Self::npz(images)
        }
    }

    /// With FAN-68 landmarks from `fan` (folder of `.npy`, or an `.npz` for the npz layout).
    pub fn with_fan(mut self, fan: impl Into<PathBuf>) -> Self {
        self.fan_dir = Some(fan.into());
        self
    }

    /// Keeping only names that match one of `patterns`.
    pub fn include<S: Into<String>>(mut self, patterns: impl IntoIterator<Item = S>) -> Self {
        self.include = patterns.into_iter().map(Into::into).collect();
        self
    }

    /// Dropping names that match one of `patterns`.
    pub fn exclude<S: Into<String>>(mut self, patterns: impl IntoIterator<Item = S>) -> Self {
        self.exclude = patterns.into_iter().map(Into::into).collect();
        self
    }

    /// With this share of the batches.
    pub fn percentage(mut self, percentage: f64) -> Self {
        self.percentage = percentage;
        self
    }

    /// With the items' blendshape scores from `file`.
    pub fn with_blendshapes(mut self, file: impl Into<PathBuf>) -> Self {
        self.blendshapes = Some(file.into());
        self
    }
}

/// Whether `name` matches `pattern`: with `*` (any run) or `?` (one character) the pattern must
/// match the whole name; without them it is a prefix.
pub fn name_matches(pattern: &str, name: &str) -> bool {
    if !pattern.contains(['*', '?']) {
        return name.starts_with(pattern);
    }
    let (p, n): (Vec<char>, Vec<char>) = (pattern.chars().collect(), name.chars().collect());
    // Iterative wildcard match with backtracking to the last `*`.
    let (mut i, mut j, mut star, mut mark) = (0, 0, None, 0);
    while j < n.len() {
        if i < p.len() && (p[i] == '?' || p[i] == n[j]) {
            i += 1;
            j += 1;
        } else if i < p.len() && p[i] == '*' {
            star = Some(i);
            mark = j;
            i += 1;
        } else if let Some(s) = star {
            i = s + 1;
            mark += 1;
            j = mark;
        } else {
            return false;
        }
    }
    p[i..].iter().all(|&c| c == '*')
}

/// Where an item's landmarks come from: read at open (npz) or on use (per-image `.npy`).
#[derive(Debug, Clone)]
enum Points {
    Loaded(Vec<[f32; 2]>),
    File(PathBuf),
}

#[derive(Debug, Clone)]
struct Item {
    name: String,
    image: PathBuf,
    mediapipe: Points,
    fan: Option<Points>,
    /// [`smirk::eval::BLENDSHAPE_COLUMNS`] scores, when the dataset's blendshape table has
    /// this name.
    scores: Option<[f32; 3]>,
}

/// An opened dataset: its usable items in a fixed (sorted or file) order.
#[derive(Debug, Clone)]
pub struct Dataset {
    name: String,
    path: PathBuf,
    percentage: f64,
    items: Vec<Item>,
    warnings: Vec<String>,
}

impl Dataset {
    /// Lists a dataset's items, skipping (with a warning each kind) names filtered out, missing
    /// images or landmark files, and non-finite landmarks.
    ///
    /// Errors (naming the folder): a missing folder or `landmarks.npz`, unreadable or misshapen
    /// `landmarks.npz`, a bad percentage, or no usable item at all.
    pub fn open(cfg: &DatasetConfig) -> Result<Self> {
        let path = cfg.path.clone();
        let here = |msg: String| SmirkError::Invalid(format!("dataset {}: {msg}", path.display()));
        if !(cfg.percentage.is_finite() && cfg.percentage >= 0.0) {
            return Err(here(format!(
                "percentage {} must be finite and ≥ 0",
                cfg.percentage
            )));
        }
        if !path.is_dir() {
            return Err(here("not a folder".into()));
        }
        let keep = |name: &str| {
            (cfg.include.is_empty() || cfg.include.iter().any(|p| name_matches(p, name)))
                && !cfg.exclude.iter().any(|p| name_matches(p, name))
        };
        let mut skipped: BTreeMap<&str, (usize, String)> = BTreeMap::new();
        let mut skip = |why: &'static str, name: &str| {
            let e = skipped.entry(why).or_insert((0, name.to_string()));
            e.0 += 1;
        };
        let (mut listed, mut filtered) = (0usize, 0usize);
        let (mut skip_scores, mut first_unscored) = (0usize, None);
        let mut items = Vec::new();
        match &cfg.mediapipe_dir {
            None => {
                let file = path.join("landmarks.npz");
                if !file.is_file() {
                    return Err(here(
                        "no landmarks.npz (expected landmarks.npz + images/, or set \
                         mediapipe_dir for the per-image layout)"
                            .into(),
                    ));
                }
                let table = read_table(&file, None).map_err(|e| here(e.to_string()))?;
                let fan = match &cfg.fan_dir {
                    Some(f) if f.is_file() => Some(
                        read_table(f, Some(FAN_POINTS))
                            .map_err(|e| here(format!("FAN landmarks: {e}")))?
                            .into_iter()
                            .collect::<BTreeMap<_, _>>(),
                    ),
                    _ => None,
                };
                for (name, points) in table {
                    listed += 1;
                    if !keep(&name) {
                        filtered += 1;
                        continue;
                    }
                    if points.iter().flatten().any(|v| !v.is_finite()) {
                        skip("non-finite landmarks", &name);
                        continue;
                    }
                    let image = path.join("images").join(&name);
                    if !image.is_file() {
                        skip("image missing", &name);
                        continue;
                    }
                    let fan = match (&fan, &cfg.fan_dir) {
                        (Some(table), _) => table.get(&name).cloned().map(Points::Loaded),
                        (None, Some(dir)) => Some(Points::File(npy_path(dir, &name))),
                        (None, None) => None,
                    };
                    items.push(Item {
                        name,
                        image,
                        mediapipe: Points::Loaded(points),
                        fan,
                        scores: None,
                    });
                }
            }
            Some(mp_dir) => {
                if !mp_dir.is_dir() {
                    return Err(here(format!(
                        "MediaPipe folder {} is not a folder",
                        mp_dir.display()
                    )));
                }
                let mut images = Vec::new();
                list_images(&path, &path, &mut images).map_err(|e| here(e.to_string()))?;
                images.sort();
                for name in images {
                    listed += 1;
                    if !keep(&name) {
                        filtered += 1;
                        continue;
                    }
                    let mp = npy_path(mp_dir, &name);
                    if !mp.is_file() {
                        skip("MediaPipe landmarks missing", &name);
                        continue;
                    }
                    items.push(Item {
                        image: path.join(&name),
                        mediapipe: Points::File(mp),
                        fan: cfg
                            .fan_dir
                            .as_ref()
                            .map(|dir| Points::File(npy_path(dir, &name))),
                        name,
                        scores: None,
                    });
                }
            }
        }
        if let Some(file) = &cfg.blendshapes {
            let table = read_blendshapes(
                &fs::read(file).map_err(|e| in_file(file, e))?,
                &file.display().to_string(),
            )
            .map_err(|e| here(format!("blendshapes: {e}")))?;
            for it in &mut items {
                it.scores = table.get(&it.name).copied();
                if it.scores.is_none() {
                    skip_scores += 1;
                    first_unscored.get_or_insert_with(|| it.name.clone());
                }
            }
        }
        let mut warnings: Vec<String> = skipped
            .iter()
            .map(|(why, (count, first))| {
                format!(
                    "dataset {}: skipped {count} item(s): {why} (first: {first})",
                    path.display()
                )
            })
            .collect();
        if let Some(first) = first_unscored {
            warnings.push(format!(
                "dataset {}: {skip_scores} item(s) have no blendshape scores, so no teacher \
                 target (first: {first})",
                path.display()
            ));
        }
        if items.is_empty() {
            return Err(here(format!(
                "no usable items ({listed} listed, {filtered} filtered out by include/exclude{})",
                warnings
                    .iter()
                    .map(|w| format!("; {}", w.split_once(": ").map_or(w.as_str(), |x| x.1)))
                    .collect::<String>()
            )));
        }
        let name = path.file_name().map_or_else(
            || path.display().to_string(),
            |n| n.to_string_lossy().into(),
        );
        Ok(Dataset {
            name,
            path,
            percentage: cfg.percentage,
            items,
            warnings,
        })
    }

    /// The folder's name, for logs.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The folder it was opened from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Its configured share of the batches.
    pub fn percentage(&self) -> f64 {
        self.percentage
    }

    /// Number of usable items.
    pub fn len(&self) -> usize {
        self.items.len()
    }

    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }

    /// Item names in the dataset's order (relative image paths).
    pub fn item_names(&self) -> impl Iterator<Item = &str> {
        self.items.iter().map(|i| i.name.as_str())
    }

    /// What [`Dataset::open`] skipped, one line per reason.
    pub fn warnings(&self) -> &[String] {
        &self.warnings
    }

    /// Each item's detected expression, `[eye closure, mouth opening]` ([`expression_measure`]),
    /// or `None` where its landmarks cannot be read or lack the points.
    pub fn expression_measures(&self) -> Vec<Option<[f32; 2]>> {
        self.items
            .iter()
            .map(|it| match &it.mediapipe {
                Points::Loaded(p) => expression_measure(p),
                Points::File(f) => read_points_npy(f, None)
                    .ok()
                    .and_then(|p| expression_measure(&p)),
            })
            .collect()
    }

    /// Each item's blendshape scores and detected [`teacher_measure`], where it has both.
    pub fn teacher_pairs(&self) -> Vec<Option<([f32; 3], [f32; 4])>> {
        self.items
            .iter()
            .map(|it| {
                let scores = it.scores?;
                let m = match &it.mediapipe {
                    Points::Loaded(p) => teacher_measure(p),
                    Points::File(f) => read_points_npy(f, None)
                        .ok()
                        .and_then(|p| teacher_measure(&p)),
                }?;
                Some((scores, m))
            })
            .collect()
    }
}

/// The expression measures the blendshape teacher supervises, of MediaPipe's 478 points:
/// `[inner-lip gap / inter-ocular distance, left eye's closure, right eye's closure, nose base
/// to lower inner lip / inter-ocular distance]` (`smirk evaluate`'s mouth opening, mesh eye
/// closures and jaw opening), each taught from the score [`TEACHER_SCORE`] names.
pub fn teacher_measure(points: &[[f32; 2]]) -> Option<[f32; 4]> {
    use smirk::eval::{EYES, INNER_LIP_MIDPOINTS, JAW_POINTS, OUTER_EYE_CORNERS, landmark_ratio};
    let all: Vec<u32> = (0..points.len() as u32).collect();
    let ratio = |g, n| landmark_ratio(points, &all, g, n).ok();
    let m = [
        ratio(INNER_LIP_MIDPOINTS, OUTER_EYE_CORNERS)?,
        1.0 - ratio(EYES[1].0, EYES[1].1)?,
        1.0 - ratio(EYES[0].0, EYES[0].1)?,
        ratio(JAW_POINTS, OUTER_EYE_CORNERS)?,
    ];
    m.iter().all(|v| v.is_finite()).then_some(m)
}

/// The blendshape teacher: each score mapped to the detected measure at the same quantile over
/// the training items (`target = Q_measure(F_score(s))`, per column). The targets keep the
/// detected measures' distribution (so they ask for no larger or smaller mouths and eyes than
/// the landmarks do) but order the photos as MediaPipe's blendshape model does, which sees the
/// whole face rather than four landmarks.
#[derive(Debug, Clone, PartialEq)]
pub struct TeacherMap {
    /// Per measure column, the training items' scores (of its [`TEACHER_SCORE`] column) and
    /// measures, each sorted.
    scores: [Vec<f32>; 4],
    measures: [Vec<f32>; 4],
}

/// For each [`teacher_measure`] column, the [`smirk::eval::BLENDSHAPE_COLUMNS`] score
/// that orders it: `jawOpen` for the lip gap and the jaw opening, `eyeBlinkLeft/Right` for
/// the eyes.
pub const TEACHER_SCORE: [usize; 4] = [0, 1, 2, 0];

impl TeacherMap {
    /// From (scores, detected measures) pairs; `None` with fewer than 2.
    pub fn new(pairs: &[([f32; 3], [f32; 4])]) -> Option<Self> {
        if pairs.len() < 2 {
            return None;
        }
        let sorted = |mut v: Vec<f32>| {
            v.sort_by(f32::total_cmp);
            v
        };
        Some(TeacherMap {
            scores: [0, 1, 2, 3]
                .map(|c| sorted(pairs.iter().map(|(s, _)| s[TEACHER_SCORE[c]]).collect())),
            measures: [0, 1, 2, 3].map(|c| sorted(pairs.iter().map(|(_, m)| m[c]).collect())),
        })
    }

    /// How many training items it was built from.
    pub fn len(&self) -> usize {
        self.scores[0].len()
    }

    pub fn is_empty(&self) -> bool {
        self.scores[0].is_empty()
    }

    /// The target measures of an item with these scores: a score's rank among the training
    /// scores as a fraction (ties share their mean rank; between two scores, halfway), then the
    /// measures' quantile there (linear between order statistics).
    pub fn target(&self, scores: [f32; 3]) -> [f32; 4] {
        [0, 1, 2, 3].map(|c| {
            let m = &self.measures[c];
            let frac = self.rank(c, scores[TEACHER_SCORE[c]]);
            let pos = frac * (m.len() - 1) as f64;
            let (lo, t) = (pos.floor() as usize, pos.fract() as f32);
            let hi = (lo + 1).min(m.len() - 1);
            m[lo] + (m[hi] - m[lo]) * t
        })
    }

    /// A score's rank among column `c`'s training scores as a fraction in [0, 1] (ties share
    /// their mean rank; between two scores, halfway).
    fn rank(&self, c: usize, score: f32) -> f64 {
        let s = &self.scores[c];
        let below = s.partition_point(|&x| x < score);
        let upto = s.partition_point(|&x| x <= score);
        // a training score's own order statistic; between two, halfway
        let rank = (below + upto) as f64 / 2.0 - 0.5;
        (rank / (s.len() - 1) as f64).clamp(0.0, 1.0)
    }

    /// The scores' ranks among the training scores (`jawOpen`, `eyeBlinkLeft`,
    /// `eyeBlinkRight`), as fractions: what `losses::teacher_rank_loss` orders the parameters by.
    pub fn ranks(&self, scores: [f32; 3]) -> [f32; 3] {
        // columns 0, 1, 2 hold the jawOpen, eyeBlinkLeft and eyeBlinkRight scores, sorted
        [0, 1, 2].map(|c| self.rank(c, scores[TEACHER_SCORE[c]]) as f32)
    }
}

/// Detected expression of MediaPipe's 478 points, measured as `smirk evaluate` measures a
/// reconstruction: `[mean eye closure of both eyes, inner-lip gap / inter-ocular distance]`.
pub fn expression_measure(points: &[[f32; 2]]) -> Option<[f32; 2]> {
    use smirk::eval::{EYES, INNER_LIP_MIDPOINTS, OUTER_EYE_CORNERS, landmark_ratio};
    let all: Vec<u32> = (0..points.len() as u32).collect();
    let ratio = |g, n| landmark_ratio(points, &all, g, n).ok();
    let eyes = EYES
        .iter()
        .map(|&(gap, norm)| ratio(gap, norm).map(|r| 1.0 - r))
        .sum::<Option<f32>>()?
        / EYES.len() as f32;
    let mouth = ratio(INNER_LIP_MIDPOINTS, OUTER_EYE_CORNERS)?;
    (eyes.is_finite() && mouth.is_finite()).then_some([eyes, mouth])
}

/// Bins of each measure in [`expression_weights`].
pub const BALANCE_BINS: usize = 10;

/// Draw weights that favour rare expressions (closed eyes, wide-open mouths are a few percent
/// of face photos, so a uniform draw hardly teaches them): each measure is cut into
/// [`BALANCE_BINS`] equal-width bins over its range, an item's weight per measure is
/// `(mean bin count / its bin's count)^strength`, and the two multiply. `strength` 0 is
/// uniform; at 1 each occupied bin of one measure alone would be drawn equally often. Items
/// without a measure get weight 1. (Per-image datasets read every landmark file once for it.)
pub fn expression_weights(measures: &[Option<[f32; 2]>], strength: f64) -> Vec<f64> {
    let mut w = vec![1.0f64; measures.len()];
    if strength <= 0.0 {
        return w;
    }
    for m in 0..2 {
        let vals: Vec<(usize, f32)> = measures
            .iter()
            .enumerate()
            .filter_map(|(i, x)| x.map(|x| (i, x[m])))
            .collect();
        let (lo, hi) = vals
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &(_, v)| {
                (lo.min(v), hi.max(v))
            });
        if vals.is_empty() || hi <= lo {
            continue;
        }
        let bin =
            |v: f32| (((v - lo) / (hi - lo) * BALANCE_BINS as f32) as usize).min(BALANCE_BINS - 1);
        let mut count = [0usize; BALANCE_BINS];
        for &(_, v) in &vals {
            count[bin(v)] += 1;
        }
        let occupied = count.iter().filter(|&&c| c > 0).count();
        let mean = vals.len() as f64 / occupied as f64;
        for &(i, v) in &vals {
            w[i] *= (mean / count[bin(v)] as f64).powf(strength);
        }
    }
    w
}

/// `dir/<name without extension>.npy`.
fn npy_path(dir: &Path, name: &str) -> PathBuf {
    dir.join(Path::new(name).with_extension("npy"))
}

/// Image files under `dir`, as `/`-separated paths relative to `root`.
fn list_images(root: &Path, dir: &Path, out: &mut Vec<String>) -> Result<()> {
    let io = |e: std::io::Error| SmirkError::Io {
        path: dir.display().to_string(),
        source: e,
    };
    for entry in std::fs::read_dir(dir).map_err(io)? {
        let p = entry.map_err(io)?.path();
        if p.is_dir() {
            list_images(root, &p, out)?;
        } else if p
            .extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
        {
            let rel = p.strip_prefix(root).unwrap_or(&p);
            let parts: Vec<String> = rel
                .components()
                .map(|c| c.as_os_str().to_string_lossy().into_owned())
                .collect();
            out.push(parts.join("/"));
        }
    }
    Ok(())
}

/// `names` and `landmarks` (`N x P x 2|3`) of a `landmarks.npz`-style file, first two columns.
/// With `points`, `P` must be that number.
fn read_table(file: &Path, points: Option<usize>) -> Result<Vec<(String, Vec<[f32; 2]>)>> {
    let arrays = read_npz(&fs::read(file)?).map_err(|e| in_file(file, e))?;
    let get = |k: &str| {
        arrays
            .get(k)
            .ok_or_else(|| SmirkError::missing(file.display().to_string(), vec![k.into()]))
    };
    let names = get("names")?.to_strings().map_err(|e| in_file(file, e))?;
    let lm = get("landmarks")?;
    let ok = lm.shape.len() == 3
        && lm.shape[0] == names.len()
        && (lm.shape[2] == 2 || lm.shape[2] == 3)
        && points.is_none_or(|p| lm.shape[1] == p);
    if !ok {
        return Err(SmirkError::shape(
            format!("{} landmarks", file.display()),
            format!(
                "[{}, {}, 2 or 3]",
                names.len(),
                points.map_or("P".into(), |p| p.to_string())
            ),
            format!("{:?}", lm.shape),
        ));
    }
    let (p, d) = (lm.shape[1], lm.shape[2]);
    let v = lm.to_f32().map_err(|e| in_file(file, e))?;
    Ok(names
        .into_iter()
        .enumerate()
        .map(|(i, name)| {
            let pts = (0..p)
                .map(|k| [v[(i * p + k) * d], v[(i * p + k) * d + 1]])
                .collect();
            (name, pts)
        })
        .collect())
}

fn in_file(file: &Path, e: SmirkError) -> SmirkError {
    SmirkError::Invalid(format!("{}: {e}", file.display()))
}

/// Points of one `.npy`: `P x 2|3`, or `F x P x 2|3` (first of `F` faces; the official FAN
/// output), or an object array holding such arrays (first one). With `points`, `P` must be
/// that number; values must be finite.
fn read_points_npy(file: &Path, points: Option<usize>) -> Result<Vec<[f32; 2]>> {
    let a = read_npy(&fs::read(file)?).map_err(|e| in_file(file, e))?;
    points_of(&a, points).map_err(|e| in_file(file, e))
}

fn points_of(a: &NdArray, points: Option<usize>) -> Result<Vec<[f32; 2]>> {
    if let ArrayData::Object(items) = &a.data {
        let first = items
            .first()
            .ok_or_else(|| SmirkError::Invalid("empty object array (no face)".into()))?;
        return points_of(&to_ndarray(first)?, points);
    }
    let s = &a.shape;
    let ok = match s.len() {
        2 => true,
        3 => s[0] >= 1,
        _ => false,
    } && matches!(s[s.len() - 1], 2 | 3)
        && points.is_none_or(|p| s[s.len() - 2] == p);
    if !ok {
        return Err(SmirkError::shape(
            "landmarks",
            format!(
                "[{}, 2 or 3] or [faces, {0}, 2 or 3]",
                points.map_or("P".into(), |p| p.to_string())
            ),
            format!("{s:?}"),
        ));
    }
    let (p, d) = (s[s.len() - 2], s[s.len() - 1]);
    let v = a.to_f32()?;
    let pts: Vec<[f32; 2]> = (0..p).map(|k| [v[k * d], v[k * d + 1]]).collect();
    if let Some(k) = pts
        .iter()
        .position(|q| !(q[0].is_finite() && q[1].is_finite()))
    {
        return Err(SmirkError::Invalid(format!("landmark {k} is {:?}", pts[k])));
    }
    Ok(pts)
}

/// How batches are made: crop size and scales, augmentations, seed, threads, and the MediaPipe
/// points kept for the landmark loss.
#[derive(Debug, Clone, PartialEq)]
pub struct LoaderConfig {
    /// Side of the crop in pixels (224 in the paper; 112 or 128 for CPU runs).
    pub size: usize,
    /// Training crops take a box scale `~ U(scale_min, scale_max)` (1.2–1.8).
    pub scale_min: f64,
    pub scale_max: f64,
    /// Validation crops' fixed box scale (1.6).
    pub test_scale: f64,
    /// Training augmentations ([`AugmentConfig::none`] turns them off).
    pub augment: AugmentConfig,
    pub seed: u64,
    /// Decoding threads (each sample is independent, so the count never changes a batch).
    pub threads: usize,
    /// Indices into the 478 MediaPipe points of the ones SMIRK's landmark loss uses, in order
    /// (`SmirkAssets::mediapipe_indices`, 105 of them).
    pub mediapipe_indices: Vec<u32>,
    /// How much training draws favour rare expressions (0: items uniformly; see
    /// [`expression_weights`]).
    pub expression_balance: f64,
    /// Probability of mirroring a training crop left to right (0 in the paper): image, mask
    /// and landmarks, each landmark taking its partner's mirrored place ([`Self::flip_partners`])
    /// and the blendshape scores their eyes swapped; FAN landmarks are dropped for the sample.
    pub flip: f64,
    /// For each of [`Self::mediapipe_indices`], the one it becomes when mirrored (needed when
    /// `flip > 0`; `smirk-trainer` takes it from the face model's template).
    pub flip_partners: Vec<usize>,
}

impl LoaderConfig {
    /// The paper's settings (224, 1.2–1.8, 1.6, the official augmentations, seed 0, 2 threads).
    pub fn new(mediapipe_indices: Vec<u32>) -> Self {
        LoaderConfig {
            size: smirk::camera::CROP_SIZE,
            scale_min: 1.2,
            scale_max: 1.8,
            test_scale: 1.6,
            augment: AugmentConfig::default(),
            seed: 0,
            threads: 2,
            mediapipe_indices,
            expression_balance: 0.0,
            flip: 0.0,
            flip_partners: vec![],
        }
    }

    fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(SmirkError::Invalid(format!("data loader: {m}")));
        if self.size < 8 {
            return bad(format!("crop size {} is below 8 pixels", self.size));
        }
        if !(self.scale_min.is_finite()
            && self.scale_min > 0.0
            && self.scale_max.is_finite()
            && self.scale_min <= self.scale_max)
        {
            return bad(format!(
                "crop scales [{}, {}] must be positive and ordered",
                self.scale_min, self.scale_max
            ));
        }
        if !(self.test_scale.is_finite() && self.test_scale > 0.0) {
            return bad(format!("test scale {} must be positive", self.test_scale));
        }
        if self.mediapipe_indices.is_empty() {
            return bad("no MediaPipe landmark indices".into());
        }
        if !(self.expression_balance.is_finite() && (0.0..=1.0).contains(&self.expression_balance))
        {
            return bad(format!(
                "expression balance {} must be in [0, 1]",
                self.expression_balance
            ));
        }
        if !(self.flip.is_finite() && (0.0..=1.0).contains(&self.flip)) {
            return bad(format!("flip probability {} must be in [0, 1]", self.flip));
        }
        let n = self.mediapipe_indices.len();
        if self.flip > 0.0
            && (self.flip_partners.len() != n || self.flip_partners.iter().any(|&k| k >= n))
        {
            return bad(format!(
                "flipping needs a partner for each of the {n} landmarks, got {:?}",
                self.flip_partners.len()
            ));
        }
        self.augment.validate()
    }
}

/// Mirrors a training crop left to right in place: the image (`3 x size x size`) and mask
/// (`size x size`) by columns; the landmarks (crop pixels, in the loader's order) each take
/// its partner's mirrored position. A crop at `scale` crop pixels per photo pixel mirrors
/// its landmark frame about [`smirk::camera::crop_mirror_axis`], not the centre.
pub fn mirror_crop(
    image: &mut Vec<f32>,
    mask: &mut Vec<f32>,
    landmarks: &mut Vec<[f32; 2]>,
    partners: &[usize],
    scale: f64,
    size: usize,
) {
    use smirk::camera::{crop_mirror_axis, ndc_to_pixel};
    *image = smirk::model::flame::mirror::flip_chw(image, size);
    *mask = smirk::model::flame::mirror::flip_chw(mask, size);
    let axis = crop_mirror_axis(scale, size);
    let x = |p: f32| ndc_to_pixel(2.0 * axis - pixel_to_ndc(p, size), size);
    *landmarks = partners
        .iter()
        .map(|&k| [x(landmarks[k][0]), landmarks[k][1]])
        .collect();
}

/// A batch, host side, row-major, ready to become tensors.
#[derive(Debug, Clone, PartialEq)]
pub struct Batch {
    /// `len x 3 x size x size`, RGB in [0, 1].
    pub images: Vec<f32>,
    /// `len x K x 2` (K = number of MediaPipe indices, 105), `pixel / size · 2 − 1`.
    pub landmarks_mp: Vec<f32>,
    /// `len x 68 x 2`, normalised likewise; zeros where `fan_valid` is false.
    pub landmarks_fan: Vec<f32>,
    pub fan_valid: Vec<bool>,
    /// `len x size x size`: 1 outside the convex hull of the 478 MediaPipe points, 0 inside.
    pub hull_masks: Vec<f32>,
    pub size: usize,
    pub len: usize,
    /// Item names (relative image paths), for logs and grids.
    pub names: Vec<String>,
    /// Index of the dataset each sample came from.
    pub datasets: Vec<usize>,
    /// `len x 4`: the blendshape teacher's target measures ([`teacher_measure`],
    /// [`TeacherMap`]); zeros where `teacher_valid` is false.
    pub teacher: Vec<f32>,
    pub teacher_valid: Vec<bool>,
    /// `len x 3`: the scores' training ranks ([`TeacherMap::ranks`]); zeros where
    /// `teacher_valid` is false.
    pub teacher_ranks: Vec<f32>,
    /// `len x 3`: the scores themselves (`jawOpen`, `eyeBlinkLeft`, `eyeBlinkRight`, swapped
    /// with the crop's mirroring); zeros where `teacher_valid` is false.
    pub teacher_scores: Vec<f32>,
}

/// One processed sample.
struct Sample {
    image: Vec<f32>,
    mp: Vec<[f32; 2]>,
    fan: Option<Vec<[f32; 2]>>,
    mask: Vec<f32>,
    /// Targets, ranks and the scores themselves (`jawOpen`, `eyeBlinkLeft`, `eyeBlinkRight`).
    teacher: Option<([f32; 4], [f32; 3], [f32; 3])>,
    name: String,
    dataset: usize,
}

/// Makes batches from datasets mixed by percentage (training) or in order (validation).
#[derive(Debug)]
pub struct Loader {
    datasets: Vec<Dataset>,
    /// Cumulative normalised percentages.
    cdf: Vec<f64>,
    /// Per dataset, the cumulative normalised item weights ([`expression_weights`]); `None`:
    /// items uniformly.
    item_cdf: Vec<Option<Vec<f64>>>,
    /// Over the training items with blendshape scores; `None` when none has them.
    teacher: Option<TeacherMap>,
    cfg: LoaderConfig,
    skipped: AtomicU64,
    warnings: Mutex<Vec<String>>,
}

impl Loader {
    /// A loader over the training `datasets`, each drawn with probability its percentage over
    /// their sum.
    ///
    /// Errors: no datasets, percentages summing to 0, a bad config, or landmark indices beyond an
    /// item's points.
    pub fn new(datasets: Vec<Dataset>, cfg: LoaderConfig) -> Result<Self> {
        cfg.validate()?;
        if datasets.is_empty() {
            return Err(SmirkError::Invalid(
                "data loader: no training datasets".into(),
            ));
        }
        let total: f64 = datasets.iter().map(|d| d.percentage).sum();
        if !(total.is_finite() && total > 0.0) {
            return Err(SmirkError::Invalid(format!(
                "data loader: dataset percentages sum to {total}"
            )));
        }
        let mut acc = 0.0;
        let cdf = datasets
            .iter()
            .map(|d| {
                acc += d.percentage / total;
                acc
            })
            .collect();
        let item_cdf = datasets
            .iter()
            .map(|d| {
                (cfg.expression_balance > 0.0).then(|| {
                    let w = expression_weights(&d.expression_measures(), cfg.expression_balance);
                    let total: f64 = w.iter().sum();
                    let mut acc = 0.0;
                    w.iter()
                        .map(|x| {
                            acc += x / total;
                            acc
                        })
                        .collect()
                })
            })
            .collect();
        let pairs: Vec<_> = datasets
            .iter()
            .flat_map(|d| d.teacher_pairs())
            .flatten()
            .collect();
        let teacher = TeacherMap::new(&pairs);
        let loader = Loader {
            datasets,
            cdf,
            item_cdf,
            teacher,
            cfg,
            skipped: AtomicU64::new(0),
            warnings: Mutex::new(Vec::new()),
        };
        for d in &loader.datasets {
            loader.check_indices(d)?;
        }
        Ok(loader)
    }

    /// Checks the MediaPipe indices against a dataset's loaded landmarks (files are checked when
    /// read).
    fn check_indices(&self, d: &Dataset) -> Result<()> {
        let max = *self.cfg.mediapipe_indices.iter().max().expect("validated");
        if let Some(Item {
            name,
            mediapipe: Points::Loaded(p),
            ..
        }) = d.items.first()
            && max as usize >= p.len()
        {
            return Err(SmirkError::Invalid(format!(
                "dataset {}: {name} has {} landmarks but MediaPipe index {max} is used",
                d.path.display(),
                p.len()
            )));
        }
        Ok(())
    }

    pub fn config(&self) -> &LoaderConfig {
        &self.cfg
    }

    pub fn datasets(&self) -> &[Dataset] {
        &self.datasets
    }

    /// The blendshape teacher built from the training items, if any has scores.
    pub fn teacher(&self) -> Option<&TeacherMap> {
        self.teacher.as_ref()
    }

    /// Items skipped so far because their files could not be used.
    pub fn skipped(&self) -> u64 {
        self.skipped.load(Ordering::Relaxed)
    }

    /// The skip warnings since the last call (at most 64 are kept in between; all are counted in
    /// [`Loader::skipped`]).
    pub fn drain_warnings(&self) -> Vec<String> {
        std::mem::take(&mut *self.warnings.lock().unwrap_or_else(|e| e.into_inner()))
    }

    /// The RNG of one batch: ChaCha8 keyed by the seed and the iteration (distinct pairs give
    /// distinct keys).
    fn batch_rng(&self, iteration: u64) -> ChaCha8Rng {
        let mut key = [0u8; 32];
        key[..8].copy_from_slice(&self.cfg.seed.to_le_bytes());
        key[8..16].copy_from_slice(&iteration.to_le_bytes());
        key[16..].copy_from_slice(b"smirk-trainer-da");
        ChaCha8Rng::from_seed(key)
    }

    /// One (dataset, item) draw: dataset by percentage, then an item uniformly (or by its
    /// expression weight, [`LoaderConfig::expression_balance`]).
    fn draw(&self, rng: &mut ChaCha8Rng) -> (usize, usize) {
        let u = uniform(rng);
        let d = self
            .cdf
            .partition_point(|&c| c <= u)
            .min(self.datasets.len() - 1);
        let n = self.datasets[d].items.len();
        let i = match &self.item_cdf[d] {
            Some(cdf) => {
                let u = uniform(rng);
                cdf.partition_point(|&c| c <= u).min(n - 1)
            }
            None => ((rng.next_u64() as u128 * n as u128) >> 64) as usize,
        };
        (d, i)
    }

    /// Each dataset's share of draws per item (uniform `1 / len` without expression balance),
    /// in item order.
    pub fn draw_probabilities(&self) -> Vec<Vec<f64>> {
        self.datasets
            .iter()
            .zip(&self.item_cdf)
            .map(|(d, cdf)| match cdf {
                Some(c) => c
                    .iter()
                    .scan(0.0, |prev, &x| {
                        let p = x - *prev;
                        *prev = x;
                        Some(p)
                    })
                    .collect(),
                None => vec![1.0 / d.len() as f64; d.len()],
            })
            .collect()
    }

    /// The first (dataset, item) choice of each of a batch's slots, without loading anything
    /// (a slot moves on to further draws only when its item cannot be used).
    pub fn plan(&self, iteration: u64, batch_size: usize) -> Vec<(usize, usize)> {
        let mut rng = self.batch_rng(iteration);
        (0..batch_size)
            .map(|_| self.draw(&mut ChaCha8Rng::seed_from_u64(rng.next_u64())))
            .collect()
    }

    /// Training batch `iteration`: `batch_size` samples drawn by percentage, cropped at a random
    /// scale, augmented. A pure function of (seed, iteration) and the datasets.
    ///
    /// Unusable items are skipped (counted, with a warning) and the slot draws again, up to
    /// [`MAX_ATTEMPTS`] times; then the batch fails with the last error.
    pub fn batch(&self, iteration: u64, batch_size: usize) -> Result<Batch> {
        if batch_size == 0 {
            return Err(SmirkError::Invalid("batch size 0".into()));
        }
        let mut rng = self.batch_rng(iteration);
        let seeds: Vec<u64> = (0..batch_size).map(|_| rng.next_u64()).collect();
        let samples = self.parallel(&seeds, |&seed| {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut last = None;
            for _ in 0..MAX_ATTEMPTS {
                let (d, i) = self.draw(&mut rng);
                match self.load(d, i, true, &mut rng) {
                    Ok(s) => return Ok(s),
                    Err(e) => {
                        self.warn(&e);
                        last = Some(e);
                    }
                }
            }
            Err(SmirkError::Invalid(format!(
                "no usable item in {MAX_ATTEMPTS} draws; last: {}",
                last.expect("at least one attempt")
            )))
        });
        self.assemble(samples.into_iter().collect::<Result<Vec<_>>>()?)
    }

    /// Validation batches over `datasets` in their order (dataset by dataset, items in order):
    /// fixed scale [`LoaderConfig::test_scale`], no augmentation, the last batch possibly short.
    /// Unusable items are skipped (counted, with a warning).
    pub fn validation_batches<'a>(
        &'a self,
        datasets: &'a [Dataset],
        batch_size: usize,
    ) -> impl Iterator<Item = Result<Batch>> + 'a {
        let order: Vec<(usize, usize)> = datasets
            .iter()
            .enumerate()
            .flat_map(|(d, ds)| (0..ds.len()).map(move |i| (d, i)))
            .collect();
        let mut pos = 0;
        std::iter::from_fn(move || {
            if batch_size == 0 {
                return None;
            }
            while pos < order.len() {
                let chunk = &order[pos..(pos + batch_size).min(order.len())];
                pos += chunk.len();
                let samples = self.parallel(chunk, |&(d, i)| {
                    let mut rng = ChaCha8Rng::seed_from_u64(0);
                    self.load_from(&datasets[d], d, i, false, &mut rng)
                });
                let ok: Vec<Sample> = samples
                    .into_iter()
                    .filter_map(|s| s.map_err(|e| self.warn(&e)).ok())
                    .collect();
                if !ok.is_empty() {
                    return Some(self.assemble(ok));
                }
            }
            None
        })
    }

    /// Runs `f` over `jobs` on up to `cfg.threads` scoped threads, results in job order.
    fn parallel<J: Sync, T: Send>(&self, jobs: &[J], f: impl Fn(&J) -> T + Sync) -> Vec<T> {
        let threads = self.cfg.threads.clamp(1, jobs.len().max(1));
        if threads == 1 {
            return jobs.iter().map(&f).collect();
        }
        let per = jobs.len().div_ceil(threads);
        std::thread::scope(|s| {
            let handles: Vec<_> = jobs
                .chunks(per)
                .map(|chunk| {
                    let f = &f;
                    s.spawn(move || chunk.iter().map(f).collect::<Vec<T>>())
                })
                .collect();
            handles
                .into_iter()
                .flat_map(|h| h.join().expect("data loader thread panicked"))
                .collect()
        })
    }

    fn warn(&self, e: &SmirkError) {
        self.skipped.fetch_add(1, Ordering::Relaxed);
        let mut w = self.warnings.lock().unwrap_or_else(|e| e.into_inner());
        if w.len() < MAX_PENDING_WARNINGS {
            w.push(format!("skipped: {e}"));
        }
    }

    fn load(&self, d: usize, i: usize, train: bool, rng: &mut ChaCha8Rng) -> Result<Sample> {
        self.load_from(&self.datasets[d], d, i, train, rng)
    }

    /// Reads, crops, masks and (training) augments one item.
    fn load_from(
        &self,
        ds: &Dataset,
        d: usize,
        i: usize,
        train: bool,
        rng: &mut ChaCha8Rng,
    ) -> Result<Sample> {
        let item = &ds.items[i];
        let size = self.cfg.size;
        let ctx = |e: SmirkError| {
            SmirkError::Invalid(format!("{} ({}): {e}", item.image.display(), ds.name))
        };
        let all = match &item.mediapipe {
            Points::Loaded(p) => p.clone(),
            Points::File(f) => read_points_npy(f, None)?,
        };
        if let Some(&k) = self
            .cfg
            .mediapipe_indices
            .iter()
            .find(|&&k| k as usize >= all.len())
        {
            return Err(ctx(SmirkError::Invalid(format!(
                "{} MediaPipe landmarks, index {k} needed",
                all.len()
            ))));
        }
        let fan = match &item.fan {
            None => None,
            Some(Points::Loaded(p)) => Some(p.clone()),
            Some(Points::File(f)) if !f.is_file() => None,
            // A bad FAN file costs the FAN loss, not the sample.
            Some(Points::File(f)) => match read_points_npy(f, Some(FAN_POINTS)) {
                Ok(p) => Some(p),
                Err(e) => {
                    self.warn(&e);
                    None
                }
            },
        };
        // As bytes, cropped where sampled (not the whole photo to floats and back to bytes).
        let (bytes, width, height) =
            image_io::decode_rgba8(&fs::read(&item.image)?).map_err(ctx)?;
        let photo = Pixels::new(&bytes, width, height).map_err(ctx)?;
        let scale = if train {
            self.cfg.scale_min + (self.cfg.scale_max - self.cfg.scale_min) * uniform(rng)
        } else {
            self.cfg.test_scale
        };
        let tform = CropTransform::from_landmarks(&all, scale, size).map_err(ctx)?;
        let mut image = crop_photo(photo, &tform, size).map_err(ctx)?;
        let cropped = tform.points_to_crop(&all);
        let mut mask = hull_mask(&cropped, size).map_err(ctx)?;
        let mut mp: Vec<[f32; 2]> = self
            .cfg
            .mediapipe_indices
            .iter()
            .map(|&k| cropped[k as usize])
            .collect();
        let mut fan = fan.map(|f| tform.points_to_crop(&f));
        // Drawn only when flipping is on, so that runs without it keep their random streams.
        let flipped = train && self.cfg.flip > 0.0 && uniform(rng) < self.cfg.flip;
        if flipped {
            let (partners, scale) = (&self.cfg.flip_partners, tform.scale());
            mirror_crop(&mut image, &mut mask, &mut mp, partners, scale, size);
            fan = None;
        }
        if train {
            let mut sets: Vec<&mut [[f32; 2]]> = vec![&mut mp];
            if let Some(f) = fan.as_mut() {
                sets.push(f);
            }
            augment(
                &self.cfg.augment,
                size,
                &mut image,
                &mut mask,
                &mut sets,
                rng,
            )?;
        }
        // The measures are ratios of landmark distances, which the crop and the augmentation's
        // shift, scale and rotation leave unchanged: the targets of the photo hold for the crop.
        // Mirrored, the left eye's score is the right one's.
        let scores = item
            .scores
            .map(|s| if flipped { [s[0], s[2], s[1]] } else { s });
        let teacher = scores
            .zip(self.teacher.as_ref())
            .map(|(s, t)| (t.target(s), t.ranks(s), s));
        Ok(Sample {
            image,
            mp,
            fan,
            mask,
            teacher,
            name: item.name.clone(),
            dataset: d,
        })
    }

    /// Stacks samples into a batch, normalising the landmarks (`pixel / size · 2 − 1`).
    fn assemble(&self, samples: Vec<Sample>) -> Result<Batch> {
        let size = self.cfg.size;
        let n = samples.len();
        let k = self.cfg.mediapipe_indices.len();
        let norm = |p: &[f32; 2]| [pixel_to_ndc(p[0], size), pixel_to_ndc(p[1], size)];
        let mut b = Batch {
            images: Vec::with_capacity(n * 3 * size * size),
            landmarks_mp: Vec::with_capacity(n * k * 2),
            landmarks_fan: Vec::with_capacity(n * FAN_POINTS * 2),
            fan_valid: Vec::with_capacity(n),
            hull_masks: Vec::with_capacity(n * size * size),
            size,
            len: n,
            names: Vec::with_capacity(n),
            datasets: Vec::with_capacity(n),
            teacher: Vec::with_capacity(n * 4),
            teacher_valid: Vec::with_capacity(n),
            teacher_ranks: Vec::with_capacity(n * 3),
            teacher_scores: Vec::with_capacity(n * 3),
        };
        for s in samples {
            b.images.extend_from_slice(&s.image);
            b.landmarks_mp.extend(s.mp.iter().flat_map(norm));
            match &s.fan {
                Some(f) => b.landmarks_fan.extend(f.iter().flat_map(norm)),
                None => b.landmarks_fan.extend([0.0; 2 * FAN_POINTS]),
            }
            b.fan_valid.push(s.fan.is_some());
            b.hull_masks.extend_from_slice(&s.mask);
            let (targets, ranks, scores) = s.teacher.unwrap_or_default();
            b.teacher.extend(targets);
            b.teacher_ranks.extend(ranks);
            b.teacher_scores.extend(scores);
            b.teacher_valid.push(s.teacher.is_some());
            b.names.push(s.name);
            b.datasets.push(s.dataset);
        }
        Ok(b)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_mirrored_crop_moves_content_and_landmarks_together() {
        // One bright pixel at column 2, row 1 of a 6 x 6 crop taken at scale 0.5: its
        // landmark (MediaPipe's pixel centre) sits at 2 + 0.5·0.5; mirrored, the pixel is at
        // column 3 and the landmark at 3.25, and the two landmarks trade places.
        let size = 6;
        let mut image = vec![0.0; 3 * size * size];
        image[size + 2] = 1.0;
        let mut mask = image[..size * size].to_vec();
        let mut lm = vec![[2.25, 1.0], [0.5, 4.0]];
        mirror_crop(&mut image, &mut mask, &mut lm, &[1, 0], 0.5, size);
        assert_eq!(image[size + 3], 1.0);
        assert_eq!(mask[size + 3], 1.0);
        assert!((lm[1][0] - 3.25).abs() < 1e-5 && lm[1][1] == 1.0, "{lm:?}");
        assert!((lm[0][0] - 5.0).abs() < 1e-5 && lm[0][1] == 4.0, "{lm:?}");
        // Twice is where it started.
        mirror_crop(&mut image, &mut mask, &mut lm, &[1, 0], 0.5, size);
        assert_eq!(image[size + 2], 1.0);
        assert!(
            (lm[0][0] - 2.25).abs() < 1e-5 && (lm[1][0] - 0.5).abs() < 1e-5,
            "{lm:?}"
        );
    }

    #[test]
    fn teacher_targets_are_the_measures_at_the_scores_quantile() {
        // scores and measures are sorted separately: only their ranks pair up
        let pairs: Vec<([f32; 3], [f32; 4])> = (0..5)
            .map(|i| {
                let s = (i + 1) as f32;
                (
                    [s, 10.0 - s, s],
                    [(5 - i) as f32, i as f32, 10.0 * i as f32, 100.0 - i as f32],
                )
            })
            .collect();
        let t = TeacherMap::new(&pairs).unwrap();
        assert_eq!(t.len(), 5);
        // 3 is the middle score of columns 0 and 2 → their middle measures 3 and 20; column 1's
        // scores are 5..9, and 8 its fourth → its fourth measure, 3; the jaw (column 3) is
        // ordered by column 0's score → its middle measure, 98
        assert_eq!(t.target([3.0, 8.0, 3.0]), [3.0, 3.0, 20.0, 98.0]);
        // beyond the range: the extremes; between two scores: halfway between their measures
        assert_eq!(t.target([-1.0, 99.0, 99.0]), [1.0, 4.0, 40.0, 96.0]);
        assert_eq!(t.target([2.5, 5.5, 4.5]), [2.5, 0.5, 35.0, 97.5]);
        // the ranks: jawOpen's, eyeBlinkLeft's, eyeBlinkRight's, as fractions of the 4 steps
        assert_eq!(t.ranks([3.0, 8.0, 3.0]), [0.5, 0.75, 0.5]);
        assert_eq!(t.ranks([-1.0, 99.0, 2.5]), [0.0, 1.0, 0.375]);
        // ties share their mean rank
        let tied = TeacherMap::new(&[([0.0; 3], [0.0; 4]), ([0.0; 3], [1.0; 4])]).unwrap();
        assert_eq!(tied.target([0.0; 3]), [0.5; 4]);
        assert_eq!(tied.ranks([0.0; 3]), [0.5; 3]);
        assert!(TeacherMap::new(&pairs[..1]).is_none());
    }

    #[test]
    fn patterns_are_prefixes_or_globs() {
        assert!(name_matches("neutral_front_", "neutral_front_001.jpg"));
        assert!(!name_matches("neutral_front_", "smiling_front_001.jpg"));
        assert!(name_matches("canada_*", "canada_003f.jpg"));
        assert!(name_matches("*_front_*.jpg", "smiling_front_001.jpg"));
        assert!(!name_matches("*_front_*.png", "smiling_front_001.jpg"));
        assert!(name_matches("a?c", "abc"));
        assert!(!name_matches("a?c", "abcd"));
        assert!(name_matches("", "anything"));
        assert!(name_matches("*", ""));
        assert!(name_matches("a*b*c", "aXbYbZc"));
    }

    #[test]
    fn points_from_all_official_shapes() {
        let arr = |shape: Vec<usize>, v: Vec<f32>| NdArray::new(shape, ArrayData::F32(v)).unwrap();
        let three = arr(vec![2, 3], vec![1.0, 2.0, 9.0, 3.0, 4.0, 9.0]);
        assert_eq!(points_of(&three, None).unwrap(), [[1.0, 2.0], [3.0, 4.0]]);
        let faces = arr(vec![2, 2, 2], vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]);
        assert_eq!(
            points_of(&faces, Some(2)).unwrap(),
            [[1.0, 2.0], [3.0, 4.0]]
        );
        assert!(points_of(&faces, Some(68)).is_err());
        let nan = arr(vec![1, 2], vec![f32::NAN, 0.0]);
        assert!(points_of(&nan, None).is_err());
        let flat = arr(vec![4], vec![0.0; 4]);
        assert!(points_of(&flat, None).is_err());
    }
}

//! Opening a dataset: its folder's items, by layout, filtered by name, checked for their files.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use smirk::error::{Result, SmirkError};
use smirk::eval::read_blendshapes;
use smirk::io::fs;

use super::FAN_POINTS;
use super::files::{in_file, read_points_npy, read_table};
use super::{expression_measure, teacher_measure};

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
    /// matched by name), the teacher of `train.loss_weights.teacher` ([`TeacherMap`](super::TeacherMap)); items
    /// without a row have no teacher target.
    #[serde(default)]
    pub blendshapes: Option<PathBuf>,
    /// MediaPipe's landmarks with their depth (`landmarks3d.npz`: names, N x 478 x 3, rows
    /// matched by name): what face profiling (`data.profile`) turns; items without a row are
    /// never turned.
    #[serde(default)]
    pub depth: Option<PathBuf>,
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
            depth: None,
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

    /// With the items' 3D MediaPipe landmarks from `file` (a `landmarks3d.npz`).
    pub fn with_depth(mut self, file: impl Into<PathBuf>) -> Self {
        self.depth = Some(file.into());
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
pub(super) enum Points {
    Loaded(Vec<[f32; 2]>),
    File(PathBuf),
}

/// One usable item: its name, image and landmarks.
#[derive(Debug, Clone)]
pub(super) struct Item {
    pub name: String,
    pub image: PathBuf,
    pub mediapipe: Points,
    pub fan: Option<Points>,
    /// [`smirk::eval::BLENDSHAPE_COLUMNS`] scores, when the dataset's blendshape table has
    /// this name.
    pub scores: Option<[f32; 3]>,
    /// MediaPipe's 478 points with their depth (photo pixels), when the dataset's `depth`
    /// table has this name: what face profiling turns.
    pub depth: Option<Vec<[f32; 3]>>,
    /// MediaPipe's head pose (yaw, pitch, roll in degrees; `head_pose_deg` of the `depth`
    /// file): the head-pose teacher's target.
    pub head_pose: Option<[f32; 3]>,
}

/// An opened dataset: its usable items in a fixed (sorted or file) order.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub(super) name: String,
    pub(super) path: PathBuf,
    pub(super) percentage: f64,
    pub(super) items: Vec<Item>,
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
        let here = |msg: String| in_dataset(&path, msg);
        if !(cfg.percentage.is_finite() && cfg.percentage >= 0.0) {
            return Err(here(format!(
                "percentage {} must be finite and ≥ 0",
                cfg.percentage
            )));
        }
        if !path.is_dir() {
            return Err(here("not a folder".into()));
        }
        let mut listing = match &cfg.mediapipe_dir {
            None => Listing::npz(cfg)?,
            Some(mp_dir) => Listing::per_image(cfg, mp_dir)?,
        };
        let unscored = match &cfg.blendshapes {
            Some(file) => listing.score(file, &path)?,
            None => None,
        };
        let mut warnings = listing.warnings(&path, unscored);
        if let Some(file) = &cfg.depth {
            let missing = listing.add_depth(file, &path)?;
            if let Some((count, first)) = missing {
                warnings.push(format!(
                    "dataset {}: {count} item(s) have no 3D landmarks, so are never profiled \
                     (first: {first})",
                    path.display()
                ));
            }
        }
        if listing.items.is_empty() {
            return Err(here(format!(
                "no usable items ({} listed, {} filtered out by include/exclude{})",
                listing.listed,
                listing.filtered,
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
            items: listing.items,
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

/// An error about the dataset at `path`.
fn in_dataset(path: &Path, msg: String) -> SmirkError {
    SmirkError::Invalid(format!("dataset {}: {msg}", path.display()))
}

/// What listing a dataset's folder found: the usable items, and what was left out.
#[derive(Default)]
struct Listing {
    items: Vec<Item>,
    listed: usize,
    filtered: usize,
    /// Per reason for skipping: how many items, and the first one's name.
    skipped: BTreeMap<&'static str, (usize, String)>,
}

impl Listing {
    /// Counts a listed name; whether `include` and `exclude` keep it.
    fn keeps(&mut self, cfg: &DatasetConfig, name: &str) -> bool {
        self.listed += 1;
        let keep = (cfg.include.is_empty() || cfg.include.iter().any(|p| name_matches(p, name)))
            && !cfg.exclude.iter().any(|p| name_matches(p, name));
        if !keep {
            self.filtered += 1;
        }
        keep
    }

    fn skip(&mut self, why: &'static str, name: &str) {
        let e = self.skipped.entry(why).or_insert((0, name.to_string()));
        e.0 += 1;
    }

    /// The npz layout: `landmarks.npz`'s names whose image exists and landmarks are finite,
    /// with FAN landmarks from a table or a folder when configured.
    fn npz(cfg: &DatasetConfig) -> Result<Self> {
        let path = &cfg.path;
        let here = |msg: String| in_dataset(path, msg);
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
        let mut l = Listing::default();
        for (name, points) in table {
            if !l.keeps(cfg, &name) {
                continue;
            }
            if points.iter().flatten().any(|v| !v.is_finite()) {
                l.skip("non-finite landmarks", &name);
                continue;
            }
            let image = path.join("images").join(&name);
            if !image.is_file() {
                l.skip("image missing", &name);
                continue;
            }
            let fan = match (&fan, &cfg.fan_dir) {
                (Some(table), _) => table.get(&name).cloned().map(Points::Loaded),
                (None, Some(dir)) => Some(Points::File(npy_path(dir, &name))),
                (None, None) => None,
            };
            l.items.push(Item {
                name,
                image,
                mediapipe: Points::Loaded(points),
                fan,
                scores: None,
                depth: None,
                head_pose: None,
            });
        }
        Ok(l)
    }

    /// The per-image layout: the images under the folder (sorted) that have a MediaPipe
    /// `.npy` in `mp_dir`, with FAN `.npy` files when configured.
    fn per_image(cfg: &DatasetConfig, mp_dir: &Path) -> Result<Self> {
        let path = &cfg.path;
        let here = |msg: String| in_dataset(path, msg);
        if !mp_dir.is_dir() {
            return Err(here(format!(
                "MediaPipe folder {} is not a folder",
                mp_dir.display()
            )));
        }
        let mut images = Vec::new();
        list_images(path, path, &mut images).map_err(|e| here(e.to_string()))?;
        images.sort();
        let mut l = Listing::default();
        for name in images {
            if !l.keeps(cfg, &name) {
                continue;
            }
            let mp = npy_path(mp_dir, &name);
            if !mp.is_file() {
                l.skip("MediaPipe landmarks missing", &name);
                continue;
            }
            l.items.push(Item {
                image: path.join(&name),
                mediapipe: Points::File(mp),
                fan: cfg
                    .fan_dir
                    .as_ref()
                    .map(|dir| Points::File(npy_path(dir, &name))),
                name,
                scores: None,
                depth: None,
                head_pose: None,
            });
        }
        Ok(l)
    }

    /// Gives the items their rows of the blendshape table `file`; returns how many have none
    /// and the first of them.
    fn score(&mut self, file: &Path, path: &Path) -> Result<Option<(usize, String)>> {
        let table = read_blendshapes(
            &fs::read(file).map_err(|e| in_file(file, e))?,
            &file.display().to_string(),
        )
        .map_err(|e| in_dataset(path, format!("blendshapes: {e}")))?;
        let (mut count, mut first) = (0usize, None);
        for it in &mut self.items {
            it.scores = table.get(&it.name).copied();
            if it.scores.is_none() {
                count += 1;
                first.get_or_insert_with(|| it.name.clone());
            }
        }
        Ok(first.map(|f| (count, f)))
    }

    /// Attaches each item's 3D landmarks from `file` (names, N x 478 x 3); the count and first
    /// name of the items it has none for.
    fn add_depth(&mut self, file: &Path, path: &Path) -> Result<Option<(usize, String)>> {
        let table: BTreeMap<String, Vec<[f32; 3]>> = super::files::read_table3(file)
            .map_err(|e| in_dataset(path, format!("depth: {e}")))?
            .into_iter()
            .collect();
        let poses = smirk::eval::read_head_poses(
            &fs::read(file).map_err(|e| in_file(file, e))?,
            &file.display().to_string(),
        )
        .map_err(|e| in_dataset(path, format!("depth: {e}")))?
        .unwrap_or_default();
        let (mut count, mut first) = (0usize, None);
        for it in &mut self.items {
            it.head_pose = poses.get(&it.name).copied();
            it.depth = table.get(&it.name).cloned();
            if it.depth.is_none() {
                count += 1;
                first.get_or_insert_with(|| it.name.clone());
            }
        }
        Ok(first.map(|f| (count, f)))
    }

    /// One warning per reason for skipping, and one for the items without scores.
    fn warnings(&self, path: &Path, unscored: Option<(usize, String)>) -> Vec<String> {
        let mut warnings: Vec<String> = self
            .skipped
            .iter()
            .map(|(why, (count, first))| {
                format!(
                    "dataset {}: skipped {count} item(s): {why} (first: {first})",
                    path.display()
                )
            })
            .collect();
        if let Some((count, first)) = unscored {
            warnings.push(format!(
                "dataset {}: {count} item(s) have no blendshape scores, so no teacher \
                 target (first: {first})",
                path.display()
            ));
        }
        warnings
    }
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

#[cfg(test)]
mod tests {
    use super::*;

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
}

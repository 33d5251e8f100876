//! The loader: training batches drawn from datasets mixed by percentage, validation batches
//! in order, decoded on a few threads.

use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};

use rand_chacha::ChaCha8Rng;
use rand_core::{RngCore, SeedableRng};
use smirk::error::{Result, SmirkError};

use super::{Batch, Dataset, Item, MAX_ATTEMPTS, Points, Sample, TeacherMap, expression_weights};
use crate::augment::{AugmentConfig, uniform};

/// Warnings kept for [`Loader::drain_warnings`] between drains; more are only counted.
const MAX_PENDING_WARNINGS: usize = 64;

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
    /// Face profiling ([`smirk::image::profile`]): the probability of turning a training photo
    /// whose item has 3D landmarks by a yaw `~ U(−profile_yaw, profile_yaw)` and a pitch
    /// `~ U(−profile_pitch, profile_pitch)` degrees before it is cropped (0, off, by default).
    pub profile: f64,
    pub profile_yaw: f32,
    pub profile_pitch: f32,
    /// MediaPipe's tessellation of its 468 mesh points (needed when `profile > 0`;
    /// `smirk-trainer` takes the open model's mesh).
    pub profile_faces: Vec<[u32; 3]>,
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
            profile: 0.0,
            profile_yaw: 75.0,
            profile_pitch: 30.0,
            profile_faces: vec![],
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
        if !(self.profile.is_finite() && (0.0..=1.0).contains(&self.profile)) {
            return bad(format!(
                "profile probability {} must be in [0, 1]",
                self.profile
            ));
        }
        let turns = [self.profile_yaw, self.profile_pitch];
        if turns
            .iter()
            .any(|t| !(t.is_finite() && (0.0..=90.0).contains(t)))
        {
            return bad(format!(
                "profile turns {turns:?} must be in [0, 90] degrees"
            ));
        }
        if self.profile > 0.0 && self.profile_faces.is_empty() {
            return bad("profile > 0 needs MediaPipe's tessellation (profile_faces)".into());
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

/// Makes batches from datasets mixed by percentage (training) or in order (validation).
#[derive(Debug)]
pub struct Loader {
    pub(super) datasets: Vec<Dataset>,
    /// Cumulative normalised percentages.
    cdf: Vec<f64>,
    /// Per dataset, the cumulative normalised item weights ([`expression_weights`]); `None`:
    /// items uniformly.
    item_cdf: Vec<Option<Vec<f64>>>,
    /// Over the training items with blendshape scores; `None` when none has them.
    pub(super) teacher: Option<TeacherMap>,
    pub(super) cfg: LoaderConfig,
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

    pub(super) fn warn(&self, e: &SmirkError) {
        self.skipped.fetch_add(1, Ordering::Relaxed);
        let mut w = self.warnings.lock().unwrap_or_else(|e| e.into_inner());
        if w.len() < MAX_PENDING_WARNINGS {
            w.push(format!("skipped: {e}"));
        }
    }
}

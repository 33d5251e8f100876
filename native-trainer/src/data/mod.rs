//! The trainer's data pipeline: datasets of photos with MediaPipe (and optionally FAN-68)
//! landmarks, mixed by percentages, cropped, masked and augmented into host-side batches — the
//! official `datasets/base_dataset.py` + `mixed_dataset_sampler.py`, on the core's crop
//! ([`CropTransform`](smirk::image::crop::CropTransform)), hull mask
//! ([`hull_mask`](smirk::image::mask::hull_mask)), image decoding and `.npy`/`.npz` readers.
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

mod balance;
mod batch;
mod dataset;
mod files;
mod loader;
mod pose;
mod sample;
mod teacher;

pub use balance::{BALANCE_BINS, expression_measure, expression_weights};
pub use batch::Batch;
pub use dataset::{Dataset, DatasetConfig, name_matches};
pub use loader::{Loader, LoaderConfig};
pub use pose::{forward_target, head_rotation};
pub use sample::mirror_crop;
pub use teacher::{TEACHER_SCORE, TeacherMap, teacher_measure};

use dataset::{Item, Points};
use sample::Sample;

/// Number of FAN landmarks.
pub const FAN_POINTS: usize = 68;

/// How many items one batch slot tries before the batch fails (bad files are skipped, not
/// retried forever).
pub const MAX_ATTEMPTS: usize = 16;

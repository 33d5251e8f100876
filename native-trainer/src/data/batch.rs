//! The batch: samples stacked host side, row-major, ready to become tensors.

use smirk::camera::pixel_to_ndc;
use smirk::error::Result;

use super::{FAN_POINTS, Loader, Sample};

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
    /// `len x 4`: the blendshape teacher's target measures
    /// ([`teacher_measure`](super::teacher_measure), [`TeacherMap`](super::TeacherMap)); zeros
    /// where `teacher_valid` is false.
    pub teacher: Vec<f32>,
    pub teacher_valid: Vec<bool>,
    /// `len x 3`: the scores' training ranks ([`TeacherMap::ranks`](super::TeacherMap::ranks));
    /// zeros where `teacher_valid` is false.
    pub teacher_ranks: Vec<f32>,
    /// `len x 3`: the scores themselves (`jawOpen`, `eyeBlinkLeft`, `eyeBlinkRight`, swapped
    /// with the crop's mirroring); zeros where `teacher_valid` is false.
    pub teacher_scores: Vec<f32>,
    /// `len x 3`: the head-pose teacher's forward directions ([`super::forward_target`]);
    /// zeros where `pose_valid` is false.
    pub pose_forward: Vec<f32>,
    pub pose_valid: Vec<bool>,
}

impl Loader {
    /// Stacks samples into a batch, normalising the landmarks (`pixel / size · 2 − 1`).
    pub(super) fn assemble(&self, samples: Vec<Sample>) -> Result<Batch> {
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
            pose_forward: Vec::with_capacity(n * 3),
            pose_valid: Vec::with_capacity(n),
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
            b.pose_forward.extend(s.pose_forward.unwrap_or_default());
            b.pose_valid.push(s.pose_forward.is_some());
            b.names.push(s.name);
            b.datasets.push(s.dataset);
        }
        Ok(b)
    }
}

//! A confidence score from SMIRK's own cycle: the unedited neural re-render is read by the
//! encoder again, and how far that read's face lands from the reconstruction's says how well
//! the parameters explain the photo (the cycle consistency of the official
//! `src/smirk_trainer.py`, `step`'s cycle path, per result instead of as a loss).

use super::Smirk;
use crate::error::{Result, SmirkError};

/// The landmark movement (mean over the 105 projected MediaPipe points, as a fraction of the
/// crop's side) at which the confidence is 1/e: about a quarter of the movement between a
/// good read and a bad one (see docs/usage.md, "Confidence").
pub const CYCLE_SCALE: f32 = 0.02;

/// What the cycle found for one reconstruction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Cycle {
    /// Mean movement of the projected landmarks between the reconstruction and the re-read of
    /// its re-render, as a fraction of the crop's side.
    pub movement: f32,
    /// `exp(−movement / CYCLE_SCALE)`, in (0, 1]: higher is better.
    pub confidence: f32,
}

impl Cycle {
    pub fn from_movement(movement: f32) -> Cycle {
        Cycle {
            movement,
            confidence: (-movement / CYCLE_SCALE).exp(),
        }
    }
}

impl Smirk {
    /// The cycle of a reconstruction whose projected landmarks (crop pixels) are
    /// `landmarks_crop` and whose re-render is `synth` (CHW, the crop's size): one encoder
    /// read of the re-render, its face placed by FLAME, the landmarks compared.
    pub(super) async fn cycle(&self, synth: &[f32], landmarks_crop: &[[f32; 2]]) -> Result<Cycle> {
        let read = self
            .encode_batch(synth.to_vec())
            .await?
            .pop()
            .ok_or_else(|| SmirkError::Invalid("cycle: the re-render is empty".into()))?;
        let again = self.place(&read).await?;
        if again.landmarks_mp_crop.len() != landmarks_crop.len() || landmarks_crop.is_empty() {
            return Err(SmirkError::shape(
                "cycle landmarks",
                format!("{} points", landmarks_crop.len()),
                format!("{}", again.landmarks_mp_crop.len()),
            ));
        }
        let sum: f32 = again
            .landmarks_mp_crop
            .iter()
            .zip(landmarks_crop)
            .map(|(a, b)| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt())
            .sum();
        let movement = sum / landmarks_crop.len() as f32 / self.size as f32;
        if !movement.is_finite() {
            return Err(SmirkError::Invalid(format!(
                "cycle: the re-read's landmarks moved by {movement}"
            )));
        }
        Ok(Cycle::from_movement(movement))
    }
}

//! Test-time landmark fitting in the pipeline: when MediaPipe's landmarks are given, the
//! encoder's parameters refined on them ([`crate::model::fit`]) before the render.

use super::*;
use crate::model::fit::{Fit, Priors, fit_landmarks};

/// The most steps a fit may take.
pub const MAX_FIT_STEPS: usize = 200;

/// How reconstructions fit the face model to MediaPipe's landmarks (off by default).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FitOptions {
    /// Levenberg-Marquardt steps; 0 turns fitting off (the network's answer as is).
    pub steps: usize,
    /// MediaPipe indices (of the 478) left out of the fit, to measure it on points it did not
    /// see ([`crate::eval::held_out_points`]).
    pub held_out: Vec<u32>,
    pub priors: Priors,
}

impl FitOptions {
    /// `steps` steps on every landmark with the default priors.
    pub fn steps(steps: usize) -> Self {
        FitOptions {
            steps,
            ..Self::default()
        }
    }
}

impl Smirk {
    /// Test-time fitting for the reconstructions that have MediaPipe's landmarks: `steps`
    /// Levenberg-Marquardt steps from the encoder's answer (a few milliseconds; see
    /// docs/usage.md). Reconstructions from a box only are not fitted (and say so).
    ///
    /// Errors: more than [`MAX_FIT_STEPS`] steps, or a held-out index that is not one of
    /// MediaPipe's 478.
    pub fn set_fit(&self, options: FitOptions) -> Result<()> {
        if options.steps > MAX_FIT_STEPS {
            return Err(SmirkError::Invalid(format!(
                "fit: {} steps asked for, at most {MAX_FIT_STEPS}",
                options.steps
            )));
        }
        if let Some(i) = options
            .held_out
            .iter()
            .find(|&&i| i as usize >= MEDIAPIPE_POINTS)
        {
            return Err(SmirkError::Invalid(format!(
                "fit: held-out point {i} is not a MediaPipe index (0..{MEDIAPIPE_POINTS})"
            )));
        }
        *self.fit.write().unwrap_or_else(|e| e.into_inner()) = options;
        Ok(())
    }

    /// How reconstructions fit ([`Self::set_fit`]).
    pub fn fit_options(&self) -> FitOptions {
        self.fit.read().unwrap_or_else(|e| e.into_inner()).clone()
    }

    /// `params` (in crop `tform`) fitted to MediaPipe's 478 `landmarks` (photo pixels).
    pub fn fit_params(
        &self,
        params: &FaceParams,
        landmarks: &[[f32; 2]],
        tform: &CropTransform,
        options: &FitOptions,
    ) -> Result<Fit> {
        let model = self.flame.host_landmarks();
        if self.mediapipe_indices.len() != model.len() {
            return Err(SmirkError::Invalid(format!(
                "fit: the bundle names {} MediaPipe points for its {} landmarks",
                self.mediapipe_indices.len(),
                model.len()
            )));
        }
        if landmarks.len() != MEDIAPIPE_POINTS {
            return Err(SmirkError::shape(
                "fit landmarks",
                format!("{MEDIAPIPE_POINTS} points"),
                landmarks.len().to_string(),
            ));
        }
        let targets: Vec<Option<[f32; 2]>> = self
            .mediapipe_indices
            .iter()
            .map(|&i| {
                (!options.held_out.contains(&i)).then(|| {
                    let p = landmarks[i as usize];
                    let c = tform.to_crop([p[0] as f64, p[1] as f64]);
                    [c[0] as f32, c[1] as f32]
                })
            })
            .collect();
        fit_landmarks(
            model,
            params,
            &targets,
            self.size,
            options.steps,
            &options.priors,
        )
    }

    /// The reconstruction's fit, when one is asked for: `params` and `placed` replaced by the
    /// fitted ones where it stands, and a warning where it was skipped or dropped.
    pub(super) async fn fit_reconstruction(
        &self,
        landmarks: Option<&[[f32; 2]]>,
        tform: &CropTransform,
        params: &mut FaceParams,
        placed: &mut reconstruct::Placed,
        warnings: &mut Vec<String>,
    ) -> Result<Option<Fit>> {
        let options = self.fit_options();
        if options.steps == 0 {
            return Ok(None);
        }
        let Some(landmarks) = landmarks else {
            warnings.push(
                "fit skipped: it needs MediaPipe's landmarks (a box gives none); the network's result stands"
                    .into(),
            );
            return Ok(None);
        };
        let fit = match self.fit_params(params, landmarks, tform, &options) {
            Ok(f) => f,
            Err(e) => {
                warnings.push(format!("fit skipped ({e}); the network's result stands"));
                return Ok(None);
            }
        };
        if fit.kept {
            *params = fit.params.clone();
            *placed = self.place(params).await?;
        } else {
            warnings.push(format!(
                "fit dropped: it ended with a larger landmark error ({:.2} px, from {:.2} px); the network's result stands",
                fit.error_after_px, fit.error_before_px
            ));
        }
        Ok(Some(fit))
    }
}

//! `params.json`: what a reconstruction is summed up to, and a reconstruction rebuilt from
//! that summary without running the encoder again.

use super::*;

/// What `params.json` holds: the parameters and enough of the reconstruction to edit it later
/// without running the encoder again.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Summary {
    #[serde(flatten)]
    pub params: FaceParams,
    /// Photo → crop similarity, a 3x3 matrix on (x, y, 1) pixel coordinates.
    pub crop_transform: [[f64; 3]; 3],
    /// [width, height] of the photo.
    pub image_size: [usize; 2],
    /// The 105 MediaPipe landmarks projected into the photo's pixels.
    pub landmarks_mp_image: Vec<[f32; 2]>,
    /// Which of MediaPipe's 478 points those are.
    pub landmarks_mp_indices: Vec<u32>,
    /// Hull-mask points in crop pixels.
    pub hull_points: Vec<[f32; 2]>,
    /// ARKit's blendshape scores of `params` (name → [0, 1]), when the bundle has a map
    /// ([`Smirk::blendshapes`]); absent from older files.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub blendshapes: Option<crate::model::arkit::Blendshapes>,
    /// The cycle's confidence in (0, 1], higher is better ([`super::Cycle`]), when the model
    /// has a translator; absent from older files.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub confidence: Option<f32>,
}

impl Reconstruction {
    /// The parts of it an edit reads.
    pub fn edit_base(&self) -> EditBase<'_> {
        EditBase {
            crop_image: &self.crop_image,
            hull_points: &self.hull_points,
            screen_vertices: &self.posed.screen_vertices,
        }
    }

    pub fn summary<'a>(&self, image: impl Into<Photo<'a>>, mediapipe_indices: &[u32]) -> Summary {
        let image = image.into();
        Summary {
            params: self.params.clone(),
            crop_transform: self.crop.matrix,
            image_size: [image.width(), image.height()],
            landmarks_mp_image: self.landmarks_mp_image.clone(),
            landmarks_mp_indices: mediapipe_indices.to_vec(),
            hull_points: self.hull_points.clone(),
            blendshapes: None,
            confidence: self.cycle.map(|c| c.confidence),
        }
    }
}

impl Smirk {
    /// Rebuild a reconstruction of `image` from its summary (no encoder run).
    pub fn restore<'a>(&self, image: impl Into<Photo<'a>>, s: &Summary) -> Result<Reconstruction> {
        let image = image.into();
        let (w, h) = (image.width(), image.height());
        if s.image_size != [w, h] {
            return Err(SmirkError::shape(
                "photo for these parameters",
                format!("{}x{}", s.image_size[0], s.image_size[1]),
                format!("{w}x{h}"),
            ));
        }
        let crop = CropTransform {
            matrix: s.crop_transform,
        };
        let crop_image = crop::crop_photo(image, &crop, self.size)?;
        self.restore_crop(crop_image, s)
    }

    /// Rebuild a reconstruction from its summary and the 224 crop (CHW in [0, 1]) alone —
    /// what a caller that kept the crop but not the photo can do.
    pub fn restore_crop(&self, crop_image: Vec<f32>, s: &Summary) -> Result<Reconstruction> {
        if crop_image.len() != 3 * self.size * self.size {
            return Err(SmirkError::shape(
                "crop image",
                format!("3x{0}x{0}", self.size),
                format!("{} values", crop_image.len()),
            ));
        }
        if s.crop_transform.iter().flatten().any(|v| !v.is_finite()) {
            return Err(SmirkError::Invalid("crop_transform is not finite".into()));
        }
        if s.hull_points.len() < 3 || s.hull_points.iter().flatten().any(|v| !v.is_finite()) {
            return Err(SmirkError::Invalid(format!(
                "hull_points: need at least 3 finite points, got {}",
                s.hull_points.len()
            )));
        }
        let crop = CropTransform {
            matrix: s.crop_transform,
        };
        let posed = self.pose(&s.params)?;
        Ok(Reconstruction {
            params: s.params.clone(),
            landmarks_mp_image: crop.points_to_image(&posed.landmarks_mp_crop),
            crop,
            crop_image,
            posed,
            hull_points: s.hull_points.clone(),
            masked: None,
            synth: None,
            warnings: Vec::new(),
            timings: Timings::default(),
            fit: None,
            cycle: None,
            network_params: None,
        })
    }
}

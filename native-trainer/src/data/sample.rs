//! One sample: an item's photo read, cropped at a scale, masked, mirrored and augmented.

use rand_chacha::ChaCha8Rng;
use smirk::camera::pixel_to_ndc;
use smirk::error::{Result, SmirkError};
use smirk::image::crop::{CropTransform, crop_photo};
use smirk::image::mask::hull_mask;
use smirk::io::fs;
use smirk::io::image::{self as image_io, Pixels};

use super::files::read_points_npy;
use super::{Dataset, FAN_POINTS, Item, Loader, Points};
use crate::augment::{augment, uniform};

/// Landmarks in pixels, `[x, y]` each.
type Landmarks = Vec<[f32; 2]>;

/// A crop before the training-time changes: image `3 x S x S`, hull mask `S x S` and
/// landmarks in crop pixels.
struct Crop {
    image: Vec<f32>,
    mask: Vec<f32>,
    mp: Vec<[f32; 2]>,
    fan: Option<Vec<[f32; 2]>>,
}

/// One processed sample.
pub(super) struct Sample {
    pub image: Vec<f32>,
    pub mp: Vec<[f32; 2]>,
    pub fan: Option<Vec<[f32; 2]>>,
    pub mask: Vec<f32>,
    /// Targets, ranks and the scores themselves (`jawOpen`, `eyeBlinkLeft`, `eyeBlinkRight`).
    pub teacher: Option<([f32; 4], [f32; 3], [f32; 3])>,
    /// The head-pose teacher's target ([`super::forward_target`]), when the item has a pose.
    pub pose_forward: Option<[f32; 3]>,
    pub name: String,
    pub dataset: usize,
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

impl Loader {
    pub(super) fn load(
        &self,
        d: usize,
        i: usize,
        train: bool,
        rng: &mut ChaCha8Rng,
    ) -> Result<Sample> {
        self.load_from(&self.datasets[d], d, i, train, rng)
    }

    /// Reads, crops, masks and (training) augments one item.
    pub(super) fn load_from(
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
        let (mut all, mut fan) = self.item_points(item, &ctx)?;
        // As bytes, cropped where sampled (not the whole photo to floats and back to bytes).
        let (bytes, width, height) =
            image_io::decode_rgba8(&fs::read(&item.image)?).map_err(ctx)?;
        let photo = Pixels::new(&bytes, width, height).map_err(ctx)?;
        let turned = self.maybe_profile(item, photo, train, rng).map_err(ctx)?;
        let turn = turned.as_ref().map(|t| t.1);
        let profiled = turned.map(|t| t.0);
        if let Some(p) = &profiled {
            all = p.landmarks.iter().map(|q| [q[0], q[1]]).collect();
            fan = None; // FAN's points have no depth to turn
        }
        let scale = if train {
            self.cfg.scale_min + (self.cfg.scale_max - self.cfg.scale_min) * uniform(rng)
        } else {
            self.cfg.test_scale
        };
        let tform = CropTransform::from_landmarks(&all, scale, size).map_err(ctx)?;
        let image = match &profiled {
            Some(p) => crop_photo(&p.image, &tform, size),
            None => crop_photo(photo, &tform, size),
        }
        .map_err(ctx)?;
        let cropped = tform.points_to_crop(&all);
        let mask = hull_mask(&cropped, size).map_err(ctx)?;
        let mp: Vec<[f32; 2]> = self
            .cfg
            .mediapipe_indices
            .iter()
            .map(|&k| cropped[k as usize])
            .collect();
        let mut crop = Crop {
            image,
            mask,
            mp,
            fan: fan.map(|f| tform.points_to_crop(&f)),
        };
        let flipped = self.training_changes(&mut crop, tform.scale(), train, rng)?;
        // The measures are ratios of landmark distances, which the crop and the augmentation's
        // shift, scale and rotation leave unchanged: the targets of the photo hold for the crop.
        // Mirrored, the left eye's score is the right one's.
        let scores = item
            .scores
            .map(|s| if flipped { [s[0], s[2], s[1]] } else { s });
        let teacher = scores
            .zip(self.teacher.as_ref())
            .map(|(s, t)| (t.target(s), t.ranks(s), s));
        let pose_forward = item
            .head_pose
            .map(|p| super::forward_target(p, turn, flipped));
        Ok(Sample {
            pose_forward,
            image: crop.image,
            mp: crop.mp,
            fan: crop.fan,
            mask: crop.mask,
            teacher,
            name: item.name.clone(),
            dataset: d,
        })
    }

    /// Training only, with probability `profile` for an item with 3D landmarks: the photo
    /// with its face turned ([`smirk::image::profile`]) by a random yaw and pitch (returned). Drawn only
    /// when profiling is on, so that runs without it keep their random streams.
    fn maybe_profile(
        &self,
        item: &Item,
        photo: Pixels,
        train: bool,
        rng: &mut ChaCha8Rng,
    ) -> Result<Option<(smirk::image::profile::Profiled, (f32, f32))>> {
        let c = &self.cfg;
        let Some(depth) = item.depth.as_ref().filter(|_| train && c.profile > 0.0) else {
            return Ok(None);
        };
        if uniform(rng) >= c.profile {
            return Ok(None);
        }
        let yaw = (2.0 * uniform(rng) - 1.0) as f32 * c.profile_yaw;
        let pitch = (2.0 * uniform(rng) - 1.0) as f32 * c.profile_pitch;
        let image = photo.to_rgb_image();
        let p = smirk::image::profile::profile(&image, depth, &c.profile_faces, yaw, pitch)?;
        Ok(Some((p, (yaw, pitch))))
    }

    /// An item's MediaPipe landmarks (all of them, photo pixels), checked against the indices
    /// the loss uses, and its FAN landmarks when it has a usable file.
    fn item_points(
        &self,
        item: &Item,
        ctx: &dyn Fn(SmirkError) -> SmirkError,
    ) -> Result<(Landmarks, Option<Landmarks>)> {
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
        Ok((all, fan))
    }

    /// Training only: the random mirroring (`scale`: crop pixels per photo pixel), then the
    /// augmentations. Returns whether the crop was mirrored.
    fn training_changes(
        &self,
        crop: &mut Crop,
        scale: f64,
        train: bool,
        rng: &mut ChaCha8Rng,
    ) -> Result<bool> {
        // Drawn only when flipping is on, so that runs without it keep their random streams.
        let flipped = train && self.cfg.flip > 0.0 && uniform(rng) < self.cfg.flip;
        if flipped {
            let (partners, size) = (&self.cfg.flip_partners, self.cfg.size);
            mirror_crop(
                &mut crop.image,
                &mut crop.mask,
                &mut crop.mp,
                partners,
                scale,
                size,
            );
            crop.fan = None;
        }
        if train {
            let mut sets: Vec<&mut [[f32; 2]]> = vec![&mut crop.mp];
            if let Some(f) = crop.fan.as_mut() {
                sets.push(f);
            }
            augment(
                &self.cfg.augment,
                self.cfg.size,
                &mut crop.image,
                &mut crop.mask,
                &mut sets,
                rng,
            )?;
        }
        Ok(flipped)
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
}

//! Faces through a video: each frame read by the pipeline, cropped where the previous frame's
//! face was when there are no landmarks, and its parameters smoothed over time
//! ([`filter`]: the one-euro filter per scalar and on SO(3)).
//!
//! The camera `(s, tx, ty)` is relative to the frame's crop, and the crop moves with the face;
//! so each read's camera is re-expressed in one fixed crop of the photo (the first read's,
//! [`crate::image::views::reframe`]), smoothed there, and brought back into the frame's crop.
//! The next crop comes from the frame's own (raw) read, so the reads do not depend on the
//! smoothing: a smoothed run and a raw one read the same crops.

pub mod filter;
pub mod stats;

pub use filter::{OneEuro, OneEuroParams, ParamSmoother, So3OneEuro};

use crate::error::{Result, SmirkError};
use crate::image::crop::CropTransform;
use crate::image::views::reframe;
use crate::io::image::Photo;
use crate::params::FaceParams;
use crate::pipeline::{FaceHint, MaskOptions, Reconstruction, Smirk};
use web_time::Instant;

/// The cycle confidence below which a frame is flagged by default: `exp(−2)`, landmarks that
/// move by twice [`crate::pipeline::CYCLE_SCALE`] on the re-read (not tuned on any clip).
pub const MIN_CONFIDENCE: f32 = 0.135_335_28;

/// How a video is tracked.
#[derive(Debug, Clone)]
pub struct TrackOptions {
    /// The one-euro filter's knobs; `None` reports each frame's own read.
    pub smooth: Option<OneEuroParams>,
    pub mask: MaskOptions,
    /// A face box (x, y, w, h, photo pixels) for the first frame, and for finding the face
    /// again after it was lost, when there are no landmarks; else the whole frame.
    pub first_box: Option<[f32; 4]>,
    /// Run the translator on each frame (masked photo, re-render and its cycle confidence);
    /// off makes a frame about one encoder pass cheaper and leaves `confidence` out.
    pub rerender: bool,
    /// Warn on frames whose cycle confidence is below this (`None`: never).
    pub min_confidence: Option<f32>,
}

impl Default for TrackOptions {
    /// Smoothing on with [`OneEuroParams::default`], the re-render on, [`MIN_CONFIDENCE`].
    fn default() -> Self {
        TrackOptions {
            smooth: Some(OneEuroParams::default()),
            mask: MaskOptions::default(),
            first_box: None,
            rerender: true,
            min_confidence: Some(MIN_CONFIDENCE),
        }
    }
}

/// One tracked frame.
#[derive(Debug, Clone)]
pub struct TrackedFrame {
    /// Index since the start (or the last [`Tracker::reset`]), lost frames included.
    pub frame: usize,
    pub time_s: f64,
    /// The frame's own read (the previous good read's when the face was lost).
    pub raw: FaceParams,
    /// The raw read's projected MediaPipe landmarks (photo pixels): where the next crop is.
    pub raw_landmarks: Vec<[f32; 2]>,
    /// `params` smoothed (raw when smoothing is off), `posed` and `landmarks_mp_image` from
    /// them; the crop, masked photo and re-render are the frame's own.
    pub rec: Reconstruction,
    /// False when the face was lost: `rec` is then the previous frame's, held.
    pub found: bool,
    pub warnings: Vec<String>,
}

/// The state of one video: where the face was, the filter, the first frame's size. Holds no
/// model, so a caller may keep the model elsewhere (the wasm API does).
#[derive(Debug, Clone)]
pub struct Tracker {
    options: TrackOptions,
    smoother: Option<ParamSmoother>,
    frames: usize,
    /// [width, height] of the first frame.
    size: Option<[usize; 2]>,
    last_time: Option<f64>,
    /// The fixed crop cameras are smoothed in: the first read's.
    anchor: Option<CropTransform>,
    /// The last good read's projected landmarks (photo pixels): the next crop.
    last_points: Option<Vec<[f32; 2]>>,
    /// The last good frame's read and result, held while the face is lost.
    last: Option<(FaceParams, Reconstruction)>,
    /// Frames lost in a row.
    lost: usize,
}

impl Tracker {
    /// A tracker with these options; an error where the filter's knobs are out of range.
    pub fn new(options: TrackOptions) -> Result<Tracker> {
        let smoother = options.smooth.map(ParamSmoother::new).transpose()?;
        if let Some(c) = options.min_confidence
            && !c.is_finite()
        {
            return Err(SmirkError::Invalid(format!(
                "minimum confidence {c} is not finite"
            )));
        }
        Ok(Tracker {
            options,
            smoother,
            frames: 0,
            size: None,
            last_time: None,
            anchor: None,
            last_points: None,
            last: None,
            lost: 0,
        })
    }

    pub fn options(&self) -> &TrackOptions {
        &self.options
    }

    /// Frames tracked since the start or the last reset (lost ones included).
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Forget the video: the next frame is a first frame (a cut, another video).
    pub fn reset(&mut self) {
        *self = Tracker::new(self.options.clone()).expect("options validated at construction");
    }

    /// [`Self::track_async`], blocking (natively; in wasm on the CPU backend only).
    pub fn track<'a>(
        &mut self,
        smirk: &Smirk,
        image: impl Into<Photo<'a>>,
        time_s: f64,
        landmarks: Option<Vec<[f32; 2]>>,
    ) -> Result<TrackedFrame> {
        crate::pipeline::run(self.track_async(smirk, image, time_s, landmarks))
    }

    /// The next frame, at `time_s` seconds (increasing), with MediaPipe's 478 landmarks in
    /// pixels when the caller has them. A frame without a face (the crop left the photo) is
    /// not an error: it comes back `found: false`, the previous result held. Errors (the
    /// tracker then unchanged): a frame of another size than the first, a time that does not
    /// move forward, bad landmarks, a failing model.
    pub async fn track_async<'a>(
        &mut self,
        smirk: &Smirk,
        image: impl Into<Photo<'a>>,
        time_s: f64,
        landmarks: Option<Vec<[f32; 2]>>,
    ) -> Result<TrackedFrame> {
        let image = image.into();
        let size = [image.width(), image.height()];
        if let Some(first) = self.size
            && first != size
        {
            return Err(SmirkError::shape(
                format!("frame {}", self.frames),
                format!("{}x{} as the first frame", first[0], first[1]),
                format!("{}x{}", size[0], size[1]),
            ));
        }
        if !time_s.is_finite() {
            return Err(SmirkError::Invalid(format!(
                "frame {}: time {time_s} is not finite",
                self.frames
            )));
        }
        if let Some(t) = self.last_time
            && time_s <= t
        {
            return Err(SmirkError::Invalid(format!(
                "frame {}: time {time_s:.6} s does not follow the previous frame's {t:.6} s",
                self.frames
            )));
        }
        // After one lost frame the last good crop is tried again; after more, the whole frame.
        let projected = self.last_points.as_deref().filter(|_| self.lost <= 1);
        let hint = FaceHint {
            bbox: self.options.first_box.filter(|_| projected.is_none()),
            landmarks,
        };
        let read = smirk
            .reconstruct_tracked_async(
                image,
                &hint,
                projected,
                self.options.mask,
                self.options.rerender,
            )
            .await;
        let mut rec = match read {
            Ok(r) => r,
            Err(e) if is_no_face(&e) => return self.lose(time_s, size, e),
            Err(e) => return Err(e),
        };
        let raw = rec.params.clone();
        let raw_landmarks = rec.landmarks_mp_image.clone();
        let mut warnings = std::mem::take(&mut rec.warnings);
        if self.lost > 1 {
            // Found again from scratch: the filter starts over rather than sweep across.
            if let Some(s) = &mut self.smoother {
                s.reset();
            }
            self.anchor = None;
        }
        if let Some(smoother) = &mut self.smoother {
            let mut clock = Instant::now();
            let n = smirk.image_size();
            let anchor = *self.anchor.get_or_insert(rec.crop);
            let fixed = reframe(&raw, &rec.crop, &anchor, n)?;
            let smoothed = reframe(&smoother.filter(time_s, &fixed)?, &anchor, &rec.crop, n)?;
            rec.timings.lap("smooth", &mut clock);
            rec.posed = smirk.pose_async(&smoothed).await?;
            rec.timings.lap("pose smoothed", &mut clock);
            rec.landmarks_mp_image = rec.crop.points_to_image(&rec.posed.landmarks_mp_crop);
            rec.params = smoothed;
        }
        if let (Some(min), Some(c)) = (self.options.min_confidence, rec.cycle)
            && c.confidence < min
        {
            warnings.push(format!(
                "low confidence {:.3} (below {min:.3}): the re-render's read moved {:.1}% of the crop",
                c.confidence,
                100.0 * c.movement
            ));
        }
        self.last_points = Some(raw_landmarks.clone());
        let frame = TrackedFrame {
            frame: self.frames,
            time_s,
            raw: raw.clone(),
            raw_landmarks,
            rec: rec.clone(),
            found: true,
            warnings,
        };
        self.last = Some((raw, rec));
        self.lost = 0;
        self.advance(time_s, size);
        Ok(frame)
    }

    /// A frame without a face: the last good result held, or the error on a first frame.
    fn lose(&mut self, time_s: f64, size: [usize; 2], e: SmirkError) -> Result<TrackedFrame> {
        let Some((raw, rec)) = &self.last else {
            return Err(e);
        };
        let frame = TrackedFrame {
            frame: self.frames,
            time_s,
            raw: raw.clone(),
            raw_landmarks: self.last_points.clone().unwrap_or_default(),
            rec: rec.clone(),
            found: false,
            warnings: vec![format!(
                "face lost ({e}); the previous frame's result is held"
            )],
        };
        self.lost += 1;
        self.advance(time_s, size);
        Ok(frame)
    }

    fn advance(&mut self, time_s: f64, size: [usize; 2]) {
        self.frames += 1;
        self.last_time = Some(time_s);
        self.size = Some(size);
    }
}

/// The pipeline's "no face" failures (a crop or read that is no face in the photo).
fn is_no_face(e: &SmirkError) -> bool {
    matches!(e, SmirkError::Invalid(m) if m.starts_with("no face found"))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::image::RgbImage;
    use crate::model::bundle::Bundle;

    #[test]
    fn a_lost_face_holds_the_last_result_and_is_found_again() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/smirk-open.bundle");
        let b = Bundle::from_vec(std::fs::read(path).unwrap()).unwrap();
        let smirk = Smirk::from_bundle(&b, &burn::tensor::Device::default()).unwrap();
        // A smooth pattern: whatever face the model sees in it, it is inside the frame.
        let (w, h) = (160, 128);
        let data = (0..w * h * 3)
            .map(|i| 0.5 + 0.3 * ((i / 3 % w) as f32 * 0.07).sin())
            .collect();
        let img = RgbImage {
            width: w,
            height: h,
            data,
        };
        let mut t = Tracker::new(TrackOptions::default()).unwrap();
        let first = t.track(&smirk, &img, 0.0, None).unwrap();
        assert!(first.found);
        // The last face far outside the frame: the next crop is no face.
        t.last_points = Some(vec![[-900.0, -900.0], [-800.0, -800.0]]);
        for (i, time) in [0.1, 0.2].into_iter().enumerate() {
            let f = t.track(&smirk, &img, time, None).unwrap();
            assert!(!f.found && f.frame == 1 + i, "{:?}", f.warnings);
            assert!(f.warnings[0].contains("face lost"), "{:?}", f.warnings);
            assert_eq!(f.rec.params, first.rec.params, "held");
        }
        // Two lost in a row: the whole frame again, and the filter starts over.
        let f = t.track(&smirk, &img, 0.3, None).unwrap();
        assert!(f.found && t.frames() == 4);
        let d = f
            .rec
            .params
            .cam
            .iter()
            .chain(&f.rec.params.expression)
            .zip(f.raw.cam.iter().chain(&f.raw.expression))
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(d < 1e-5, "a first frame again passes the filter: {d}");
        assert!(is_no_face(&SmirkError::Invalid("no face found: x".into())));
        assert!(!is_no_face(&SmirkError::Invalid(
            "frame 3: no face found".into()
        )));
    }
}

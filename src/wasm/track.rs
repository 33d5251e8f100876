//! The tracker's JavaScript surface: `TrackerCore`, one video's state (the one-euro filters and
//! where the last face was) over [`crate::track::Tracker`], fed one frame at a time with the
//! model (`SmirkCore`) it runs on; `pkg/track.js` is the public API over it. Every frame of one
//! video has the first frame's size (another is that frame's Error; `reset()` starts a new
//! video), and a failed frame leaves the tracker as it was before it (the library's rule).

use std::cell::RefCell;
use std::rc::Rc;

use serde::Deserialize;
use wasm_bindgen::prelude::*;
use wasm_bindgen_futures::future_to_promise;

use super::{ReconstructionCore, SmirkCore, js, json, mask_options, reconstruction_core};
use crate::error::SmirkError;
use crate::io::image::Pixels;
use crate::pipeline::FaceHint;
use crate::track::{OneEuroParams, TrackOptions, Tracker};

/// `TrackerCore`'s options JSON: `smooth` is `"default"` (also when absent), `null` (off) or
/// `{minCutoff?, beta?, dCutoff?}` (each missing knob the default's); `seed` the masking seed;
/// `rerender` (true when absent) runs the translator and its cycle confidence on each frame.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Options {
    #[serde(default = "default_smooth")]
    smooth: Option<Smooth>,
    #[serde(default)]
    seed: u32,
    #[serde(default = "yes")]
    rerender: bool,
}

fn yes() -> bool {
    true
}

#[derive(Deserialize)]
#[serde(untagged)]
enum Smooth {
    Named(String),
    Knobs(Knobs),
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields, rename_all = "camelCase")]
struct Knobs {
    min_cutoff: Option<f32>,
    beta: Option<f32>,
    d_cutoff: Option<f32>,
}

fn default_smooth() -> Option<Smooth> {
    Some(Smooth::Named("default".into()))
}

/// The library's options from the JSON, the filter's knobs checked.
fn track_options(options_json: &str) -> Result<TrackOptions, SmirkError> {
    let o: Options = serde_json::from_str(options_json)
        .map_err(|e| SmirkError::Invalid(format!("track options: {e}")))?;
    let d = OneEuroParams::default();
    let smooth = match o.smooth {
        None => None,
        Some(Smooth::Named(n)) if n == "default" => Some(d),
        Some(Smooth::Named(n)) => {
            return Err(SmirkError::Invalid(format!(
                "track options: smooth {n:?}: expected \"default\", null or \
                 {{minCutoff, beta, dCutoff}}"
            )));
        }
        Some(Smooth::Knobs(k)) => Some(OneEuroParams {
            min_cutoff: k.min_cutoff.unwrap_or(d.min_cutoff),
            beta: k.beta.unwrap_or(d.beta),
            d_cutoff: k.d_cutoff.unwrap_or(d.d_cutoff),
        }),
    };
    if let Some(p) = &smooth {
        p.validate()?;
    }
    Ok(TrackOptions {
        smooth,
        mask: mask_options(o.seed),
        rerender: o.rerender,
        ..TrackOptions::default()
    })
}

/// One video's tracker.
#[wasm_bindgen]
pub struct TrackerCore {
    tracker: Rc<RefCell<Tracker>>,
}

#[wasm_bindgen]
impl TrackerCore {
    /// A tracker with `options_json` (see `pkg/track.js`); bad knobs (a negative beta, a
    /// cutoff that is not positive) are an Error naming them.
    #[wasm_bindgen(constructor)]
    pub fn new(options_json: &str) -> Result<TrackerCore, JsError> {
        let tracker = Tracker::new(track_options(options_json).map_err(js)?).map_err(js)?;
        Ok(TrackerCore {
            tracker: Rc::new(RefCell::new(tracker)),
        })
    }

    /// Track the next frame (RGBA or RGB `width x height`) at `time_s` seconds, on `core`'s
    /// model; `landmarks`: MediaPipe's 478 points (flattened) when the frame has them. A Promise
    /// of a `TrackedFrameCore`; one frame at a time (await each before the next).
    #[wasm_bindgen(js_name = trackAsync)]
    pub fn track_async(
        &self,
        core: &SmirkCore,
        pixels: Vec<u8>,
        width: usize,
        height: usize,
        time_s: f64,
        landmarks: Option<Vec<f32>>,
    ) -> Result<js_sys::Promise, JsError> {
        Pixels::new(&pixels, width, height).map_err(js)?;
        let landmarks = landmarks
            .map(|l| FaceHint::landmarks_from_flat(&l))
            .transpose()
            .map_err(js)?;
        let tracker = self.tracker.clone();
        let engine = core.engine.clone();
        Ok(future_to_promise(async move {
            let mut t = tracker.try_borrow_mut().map_err(|_| {
                JsError::new("track: the tracker is busy with a frame; await each frame first")
            })?;
            let image = Pixels::new(&pixels, width, height).map_err(js)?;
            let tracked = t
                .track_async(&engine.smirk, image, time_s, landmarks)
                .await
                .map_err(|e| engine.fail(e))?;
            drop(t);
            let raw_params = json(&tracked.raw)?;
            let confidence = tracked.rec.cycle.map(|c| c.confidence);
            let mut rec = tracked.rec;
            for w in tracked.warnings {
                if !rec.warnings.contains(&w) {
                    rec.warnings.push(w);
                }
            }
            Ok(TrackedFrameCore {
                frame: tracked.frame,
                time_s: tracked.time_s,
                found: tracked.found,
                raw_params,
                confidence,
                rec: Some(reconstruction_core(&engine.smirk, image, rec)?),
            }
            .into())
        }))
    }

    /// Forget the video: the next frame starts a new track (no smoothing across, any size).
    pub fn reset(&self) -> Result<(), JsError> {
        self.tracker
            .try_borrow_mut()
            .map_err(|_| JsError::new("track: reset() while a frame is being tracked"))?
            .reset();
        Ok(())
    }
}

/// One tracked frame: its index and time, whether the face was found, the frame's own
/// (unsmoothed) parameters, and the reconstruction of the smoothed ones.
#[wasm_bindgen]
pub struct TrackedFrameCore {
    frame: usize,
    time_s: f64,
    found: bool,
    raw_params: String,
    confidence: Option<f32>,
    rec: Option<ReconstructionCore>,
}

#[wasm_bindgen]
impl TrackedFrameCore {
    #[wasm_bindgen(getter)]
    pub fn frame(&self) -> usize {
        self.frame
    }

    #[wasm_bindgen(getter, js_name = timeS)]
    pub fn time_s(&self) -> f64 {
        self.time_s
    }

    /// Whether the frame's face was found (landmarks given, or the self-crop found one).
    #[wasm_bindgen(getter)]
    pub fn found(&self) -> bool {
        self.found
    }

    /// The frame's own parameters before smoothing, FaceParams JSON.
    #[wasm_bindgen(getter, js_name = rawParams)]
    pub fn raw_params(&self) -> String {
        self.raw_params.clone()
    }

    /// The frame's cycle confidence in (0, 1] (higher is better; `pipeline::Cycle`), when the
    /// re-render ran.
    #[wasm_bindgen(getter)]
    pub fn confidence(&self) -> Option<f32> {
        self.confidence
    }

    /// The reconstruction of the smoothed parameters, moved out (once; then an Error).
    #[wasm_bindgen(js_name = takeReconstruction)]
    pub fn take_reconstruction(&mut self) -> Result<ReconstructionCore, JsError> {
        self.rec
            .take()
            .ok_or_else(|| JsError::new("track: this frame's reconstruction was taken already"))
    }
}

/// One keyframe of `exportGlbAnimation`'s JSON: the frame's time and its FaceParams.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct Keyframe {
    time: f32,
    params: crate::params::FaceParams,
}

#[wasm_bindgen]
impl SmirkCore {
    /// glTF 2.0 binary of a tracked video: `frames_json` is `[{time, params}, ...]` (seconds
    /// increasing, FaceParams JSON), written as one animation of the morph weights and the jaw
    /// (and, with `global_pose`, the head) rotations (`model::flame::rig::Rig::animated_glb`).
    #[wasm_bindgen(js_name = exportGlbAnimation)]
    pub fn export_glb_animation(
        &self,
        frames_json: &str,
        targets: Option<u32>,
        global_pose: bool,
    ) -> Result<Vec<u8>, JsError> {
        let frames: Vec<Keyframe> = serde_json::from_str(frames_json)
            .map_err(|e| JsError::new(&format!("animation frames: {e}")))?;
        let frames: Vec<(f32, crate::params::FaceParams)> =
            frames.into_iter().map(|k| (k.time, k.params)).collect();
        let rig = crate::model::flame::rig::Rig::new(self.smirk().flame()).map_err(js)?;
        let options = crate::model::flame::rig::GltfOptions {
            targets: targets.map(|n| n as usize),
            global_pose,
        };
        rig.animated_glb(&frames, &options).map_err(js)
    }
}

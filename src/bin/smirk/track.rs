//! `smirk track`: a video (or a folder of frames) in; one params.json-like line per frame
//! (`frames.jsonl`) and the run's options, timings and jitter/lag stats (`track.json`) out.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use clap::{Args, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;

use smirk::device::parse_device;
use smirk::error::{Result, SmirkError};
use smirk::io::{self, fs, image as image_io};
use smirk::pipeline::{MaskOptions, Smirk, Summary};
use smirk::track::stats::{Sample, TrackStats, track_stats};
use smirk::track::{OneEuroParams, TrackOptions, TrackedFrame, Tracker};

use crate::video::{self, Frame, VideoFrames};
use crate::{DeviceArg, ReadArgs, bundle_or_default, load_bundle, parse_box};

#[derive(Clone, Copy, PartialEq, Eq, ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum OnOff {
    On,
    Off,
}

/// Track the face through a video: frames.jsonl (one params.json-like object a frame) and
/// track.json (options, counts, timings, jitter and lag).
#[derive(Args)]
#[command(group = clap::ArgGroup::new("input").required(true).args(["video", "frames"]))]
pub struct TrackArgs {
    /// The bundle (default: $SMIRK_BUNDLE, else the open model in assets/).
    #[arg(long)]
    pub bundle: Option<PathBuf>,
    /// A video file (decoded by the system's ffmpeg).
    #[arg(long)]
    pub video: Option<PathBuf>,
    /// A folder of frames (png, jpg, bmp, webp), in file-name order.
    #[arg(long)]
    pub frames: Option<PathBuf>,
    /// Frame rate of --frames (their times are i / fps).
    #[arg(long, default_value_t = 30.0)]
    pub fps: f64,
    #[arg(long)]
    pub out: PathBuf,
    /// Per-frame MediaPipe landmarks (.npz): `landmarks` N x 478 x 2|3 in pixels, with `names`
    /// (the frames' file names) or in frame order.
    #[arg(long)]
    pub landmarks: Option<PathBuf>,
    /// Face box `x,y,w,h` for the first frame (and to find a lost face again) without
    /// landmarks; default the whole frame.
    #[arg(long = "box", value_parser = parse_box, allow_hyphen_values = true)]
    pub bbox: Option<[f32; 4]>,
    /// One-euro smoothing of the parameters (off: each frame's own read).
    #[arg(long, value_enum, default_value = "on")]
    pub smooth: OnOff,
    /// Smoothing at rest, Hz (default 1.5).
    #[arg(long)]
    pub min_cutoff: Option<f32>,
    /// How fast the cutoff rises with speed, Hz per unit a second (default 0.5).
    #[arg(long)]
    pub beta: Option<f32>,
    /// Cutoff of the speed estimate, Hz (default 1).
    #[arg(long)]
    pub d_cutoff: Option<f32>,
    /// Stop after this many tracked frames.
    #[arg(long)]
    pub max_frames: Option<usize>,
    /// Track every Nth frame only.
    #[arg(long, default_value_t = 1)]
    pub every: usize,
    /// Leave the translator out (no re-render, no confidence): a cheaper frame.
    #[arg(long)]
    pub no_rerender: bool,
    /// Warn on frames whose cycle confidence is below this (default exp(-2); 0: never).
    #[arg(long)]
    pub min_confidence: Option<f32>,
    /// Also write overlay/NNNNNN.png: the smoothed render on each frame.
    #[arg(long)]
    pub overlay: bool,
    /// Also write animation.glb: the found frames' parameters as a glTF animation (morph
    /// weights and joint rotations; see docs/usage.md, glTF export).
    #[arg(long)]
    pub glb: bool,
    /// Seed of the masking step's random mesh points.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub read: ReadArgs,
    #[command(flatten)]
    pub device: DeviceArg,
}

/// One line of frames.jsonl.
#[derive(Serialize)]
struct Line<'a> {
    frame: usize,
    time_s: f64,
    found: bool,
    warnings: &'a [String],
    #[serde(flatten)]
    summary: Summary,
}

#[derive(Serialize)]
struct Report {
    input: String,
    smooth: Option<OneEuroParams>,
    rerender: bool,
    every: usize,
    max_frames: Option<usize>,
    first_box: Option<[f32; 4]>,
    landmarks: Option<String>,
    min_confidence: Option<f32>,
    seed: u64,
    mirror: bool,
    views: usize,
    threads: usize,
    /// The input's frame rate, and tracked frames per second of wall time (decoding included).
    fps: f64,
    tracked_fps: f64,
    frames: usize,
    found: usize,
    lost: usize,
    low_confidence: usize,
    seconds: f64,
    /// Mean milliseconds per tracked frame, per stage (`smooth`: the filter and the camera's
    /// re-expression; `pose smoothed`: FLAME and render of the smoothed parameters; `decode`).
    ms_per_frame: BTreeMap<String, f64>,
    stats: TrackStats,
    /// Why the run stopped early, if it did.
    error: Option<String>,
}

/// Per-frame landmarks: by file name when the file has names, else by frame index.
struct Landmarks {
    names: Option<BTreeMap<String, usize>>,
    points: Vec<[f32; 2]>,
    count: usize,
}

impl Landmarks {
    fn read(path: &Path) -> Result<Self> {
        let what = path.display().to_string();
        let a =
            io::read_npz(&fs::read(path)?).map_err(|e| SmirkError::format(&what, e.to_string()))?;
        let t = a
            .get("landmarks")
            .ok_or_else(|| SmirkError::missing(&what, vec!["landmarks".into()]))?;
        let (count, dims) = match t.shape.as_slice() {
            [n, 478, d] if *d == 2 || *d == 3 => (*n, *d),
            s => {
                return Err(SmirkError::shape(
                    format!("{what} landmarks"),
                    "N x 478 x 2|3",
                    format!("{s:?}"),
                ));
            }
        };
        let names = a
            .get("names")
            .map(|n| n.to_strings())
            .transpose()?
            .map(|n| n.into_iter().enumerate().map(|(i, n)| (n, i)).collect());
        let points = t
            .to_f32()?
            .chunks_exact(dims)
            .map(|p| [p[0], p[1]])
            .collect();
        Ok(Landmarks {
            names,
            points,
            count,
        })
    }

    fn of(&self, index: usize, name: Option<&str>) -> Option<Vec<[f32; 2]>> {
        let row = match (&self.names, name) {
            (Some(names), Some(n)) => *names.get(n)?,
            _ => index,
        };
        (row < self.count).then(|| self.points[row * 478..(row + 1) * 478].to_vec())
    }
}

enum Source {
    Video(VideoFrames),
    Folder {
        files: Vec<PathBuf>,
        next: usize,
        fps: f64,
    },
}

impl Source {
    fn next(&mut self) -> Result<Option<Frame>> {
        match self {
            Source::Video(v) => v.next_frame(),
            Source::Folder { files, next, fps } => {
                let Some(p) = files.get(*next) else {
                    return Ok(None);
                };
                *next += 1;
                video::read_image_frame(p, *next - 1, *fps).map(Some)
            }
        }
    }
}

fn create(path: &Path) -> Result<std::fs::File> {
    std::fs::File::create(path).map_err(|source| SmirkError::Io {
        path: path.display().to_string(),
        source,
    })
}

pub fn run(args: TrackArgs, threads: usize) -> Result<()> {
    if args.every == 0 || !(args.fps.is_finite() && args.fps > 0.0) {
        return Err(SmirkError::Invalid(format!(
            "need --every ≥ 1 and --fps > 0, got {} and {}",
            args.every, args.fps
        )));
    }
    let defaults = OneEuroParams::default();
    let smooth = (args.smooth == OnOff::On).then(|| OneEuroParams {
        min_cutoff: args.min_cutoff.unwrap_or(defaults.min_cutoff),
        beta: args.beta.unwrap_or(defaults.beta),
        d_cutoff: args.d_cutoff.unwrap_or(defaults.d_cutoff),
    });
    let min_confidence = match args.min_confidence {
        Some(c) if c <= 0.0 => None,
        Some(c) => Some(c),
        None => Some(smirk::track::MIN_CONFIDENCE),
    };
    let options = TrackOptions {
        smooth,
        mask: MaskOptions {
            seed: args.seed,
            ..MaskOptions::default()
        },
        first_box: args.bbox,
        rerender: !args.no_rerender,
        min_confidence,
    };
    let mut tracker = Tracker::new(options)?;
    let (mut source, fps, total, input) = match (&args.video, &args.frames) {
        (Some(v), _) => {
            let frames = VideoFrames::open(v)?;
            let (fps, n) = (frames.probe.fps, frames.probe.times.len());
            (Source::Video(frames), fps, n, v.display().to_string())
        }
        (None, Some(d)) => {
            let files = video::list_frames(d)?;
            let n = files.len();
            (
                Source::Folder {
                    files,
                    next: 0,
                    fps: args.fps,
                },
                args.fps,
                n,
                d.display().to_string(),
            )
        }
        (None, None) => unreachable!("clap requires one"),
    };
    let landmarks = args.landmarks.as_deref().map(Landmarks::read).transpose()?;
    let device = parse_device(&args.device.device)?;
    let (b, smirk) = load_bundle(&bundle_or_default(args.bundle.clone())?, &device)?;
    args.read.apply(&smirk)?;
    std::fs::create_dir_all(&args.out).map_err(|source| SmirkError::Io {
        path: args.out.display().to_string(),
        source,
    })?;
    if args.overlay {
        let d = args.out.join("overlay");
        std::fs::create_dir_all(&d).map_err(|source| SmirkError::Io {
            path: d.display().to_string(),
            source,
        })?;
    }
    let lines_path = args.out.join("frames.jsonl");
    let mut lines = std::io::BufWriter::new(create(&lines_path)?);
    let want = total
        .div_ceil(args.every)
        .min(args.max_frames.unwrap_or(usize::MAX));
    let pb = ProgressBar::new(want as u64);
    pb.set_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} frames {per_sec} eta {eta}")
            .map_err(|e| SmirkError::Invalid(e.to_string()))?,
    );
    let start = Instant::now();
    let mut ms: BTreeMap<String, f64> = BTreeMap::new();
    let mut samples = Vec::new();
    let (mut low_confidence, mut index) = (0, 0usize);
    let mut error = None;
    loop {
        if args.max_frames.is_some_and(|m| samples.len() >= m) {
            break;
        }
        let clock = Instant::now();
        let frame = match source.next() {
            Ok(Some(f)) => f,
            Ok(None) => break,
            Err(e) => {
                error = Some(e);
                break;
            }
        };
        index += 1;
        if (index - 1) % args.every != 0 {
            continue;
        }
        *ms.entry("decode".into()).or_default() += clock.elapsed().as_secs_f64() * 1e3;
        match track_one(&smirk, &mut tracker, &frame, index - 1, landmarks.as_ref()) {
            Ok(t) => {
                for (s, v) in &t.rec.timings.stages {
                    *ms.entry(s.to_string()).or_default() += v;
                }
                low_confidence +=
                    t.warnings.iter().any(|w| w.starts_with("low confidence")) as usize;
                let photo = image_io::Pixels::new(&frame.data, frame.width, frame.height)?;
                let mut summary = t.rec.summary(photo, &b.assets.mediapipe_indices);
                summary.blendshapes = smirk.blendshapes(t.rec.read_params()).transpose()?;
                let line = Line {
                    frame: t.frame,
                    time_s: t.time_s,
                    found: t.found,
                    warnings: &t.warnings,
                    summary,
                };
                let json =
                    serde_json::to_string(&line).map_err(|e| SmirkError::Invalid(e.to_string()))?;
                writeln!(lines, "{json}")
                    .and_then(|()| lines.flush())
                    .map_err(|source| SmirkError::Io {
                        path: lines_path.display().to_string(),
                        source,
                    })?;
                if args.overlay {
                    let o = smirk.overlay_rgba8(photo, &t.rec.crop, &t.rec.posed.render)?;
                    let png = image_io::rgba8_to_rgb_png(&o, frame.width, frame.height)?;
                    fs::write(&args.out.join(format!("overlay/{:06}.png", t.frame)), &png)?;
                }
                samples.push(Sample {
                    time_s: t.time_s,
                    found: t.found,
                    raw_landmarks: t.raw_landmarks,
                    landmarks: t.rec.landmarks_mp_image,
                    raw: t.raw,
                    params: t.rec.params,
                });
            }
            Err(e) => {
                error = Some(e);
                break;
            }
        }
        pb.inc(1);
    }
    pb.finish_and_clear();
    let seconds = start.elapsed().as_secs_f64();
    let n = samples.len();
    ms.values_mut().for_each(|v| *v /= n.max(1) as f64);
    let found = samples.iter().filter(|s| s.found).count();
    let report = Report {
        input,
        smooth,
        rerender: !args.no_rerender,
        every: args.every,
        max_frames: args.max_frames,
        first_box: args.bbox,
        landmarks: args.landmarks.as_ref().map(|p| p.display().to_string()),
        min_confidence,
        seed: args.seed,
        mirror: args.read.mirror,
        views: args.read.views,
        threads,
        fps,
        tracked_fps: n as f64 / seconds.max(1e-9),
        frames: n,
        found,
        lost: n - found,
        low_confidence,
        seconds,
        ms_per_frame: ms,
        stats: track_stats(&samples),
        error: error.as_ref().map(|e| e.to_string()),
    };
    let json =
        serde_json::to_string_pretty(&report).map_err(|e| SmirkError::Invalid(e.to_string()))?;
    fs::write(&args.out.join("track.json"), json.as_bytes())?;
    if args.glb {
        // What was tracked is kept even when the run stopped on an error.
        let frames: Vec<(f32, _)> = samples
            .iter()
            .filter(|s| s.found)
            .map(|s| (s.time_s as f32, s.params.clone()))
            .collect();
        if frames.is_empty() {
            eprintln!("warning: no frame found a face; animation.glb not written");
        } else {
            let rig = smirk::model::flame::rig::Rig::new(smirk.flame())?;
            let options = smirk::model::flame::rig::GltfOptions::default();
            fs::write(
                &args.out.join("animation.glb"),
                &rig.animated_glb(&frames, &options)?,
            )?;
        }
    }
    if let Some(e) = error {
        eprintln!("stopped after {n} frames; wrote {}", args.out.display());
        return Err(e);
    }
    eprintln!(
        "tracked {n} frames ({found} found) in {seconds:.1} s ({:.2} frames/s); wrote {}",
        report.tracked_fps,
        args.out.display()
    );
    Ok(())
}

fn track_one(
    smirk: &Smirk,
    tracker: &mut Tracker,
    frame: &Frame,
    index: usize,
    landmarks: Option<&Landmarks>,
) -> Result<TrackedFrame> {
    let photo = image_io::Pixels::new(&frame.data, frame.width, frame.height)?;
    let lm = landmarks.and_then(|l| l.of(index, frame.name.as_deref()));
    tracker
        .track(smirk, photo, frame.time_s, lm)
        .map_err(|e| match frame.name.as_deref() {
            Some(n) => SmirkError::Invalid(format!("{n}: {e}")),
            None => SmirkError::Invalid(format!("frame {index} ({:.3} s): {e}", frame.time_s)),
        })
}

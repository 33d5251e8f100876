//! Tracking: the `Tracker` on the open model (constant input, a moving face, errors) and
//! `smirk track` end to end (frames.jsonl, track.json, video errors). The video tests need the
//! system's ffmpeg; they skip without it, except under `CI=true`, where they fail.

#![cfg(not(target_arch = "wasm32"))]

mod common;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use common::*;
use smirk::io::image::RgbImage;
use smirk::model::bundle::Bundle;
use smirk::params::FaceParams;
use smirk::pipeline::{Smirk, Summary};
use smirk::track::{OneEuroParams, TrackOptions, Tracker};

const OPEN: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/smirk-open.bundle");

fn open() -> Smirk {
    let b = Bundle::from_vec(std::fs::read(OPEN).unwrap()).unwrap();
    Smirk::from_bundle(&b, &device()).unwrap()
}

fn photo() -> RgbImage {
    let bytes = read(&shared("assets/smirk/samples/test_image2.png"));
    RgbImage::decode(&bytes).unwrap()
}

/// `img` pasted at (`dx`, `dy`) onto a grey canvas of `w x h`.
fn shifted(img: &RgbImage, w: usize, h: usize, dx: usize, dy: usize) -> RgbImage {
    let mut data = vec![0.5; w * h * 3];
    for y in 0..img.height.min(h - dy) {
        for x in 0..img.width.min(w - dx) {
            for c in 0..3 {
                data[((y + dy) * w + x + dx) * 3 + c] = img.data[(y * img.width + x) * 3 + c];
            }
        }
    }
    RgbImage {
        width: w,
        height: h,
        data,
    }
}

fn flat(p: &FaceParams) -> Vec<f32> {
    [&p.shape, &p.expression, &p.pose, &p.jaw, &p.eyelid, &p.cam]
        .into_iter()
        .flatten()
        .copied()
        .collect()
}

fn max_diff(a: &FaceParams, b: &FaceParams) -> f32 {
    flat(a)
        .iter()
        .zip(flat(b))
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// A synthetic 478-point "face" (an ellipse), so the crop is the same every frame.
fn ellipse() -> Vec<[f32; 2]> {
    (0..478)
        .map(|i| {
            let t = i as f32 / 478.0 * std::f32::consts::TAU;
            [128.0 + 60.0 * t.cos(), 120.0 + 80.0 * t.sin()]
        })
        .collect()
}

#[test]
fn a_constant_input_smooths_to_itself_and_a_repeated_photo_converges() {
    let smirk = open();
    let img = photo();
    // Landmarks fix the crop: every read is the same, and so is the smoothed result.
    let mut t = Tracker::new(TrackOptions::default()).unwrap();
    for i in 0..8 {
        let f = t
            .track(&smirk, &img, i as f64 / 30.0, Some(ellipse()))
            .unwrap();
        assert!(f.found && f.frame == i);
        let d = max_diff(&f.rec.params, &f.raw);
        assert!(d < 1e-5, "frame {i}: smoothed vs raw {d}");
    }
    assert_eq!(t.frames(), 8);
    // Without landmarks the crop follows the last read: the reads settle, and the smoothed
    // parameters come to the raw ones.
    let mut t = Tracker::new(TrackOptions::default()).unwrap();
    let frames: Vec<_> = (0..20)
        .map(|i| t.track(&smirk, &img, i as f64 / 30.0, None).unwrap())
        .collect();
    // The same photo: the crop stays put (within a few pixels), and the smoothed
    // parameters move less from frame to frame than the reads.
    let centre = |f: &smirk::track::TrackedFrame| {
        let n = f.raw_landmarks.len() as f32;
        let c = f
            .raw_landmarks
            .iter()
            .fold([0.0; 2], |c, p| [c[0] + p[0], c[1] + p[1]]);
        [c[0] / n, c[1] / n]
    };
    let mean_centre = |fs: &[smirk::track::TrackedFrame]| {
        let c = fs
            .iter()
            .map(centre)
            .fold([0.0; 2], |a, c| [a[0] + c[0], a[1] + c[1]]);
        [c[0] / fs.len() as f32, c[1] / fs.len() as f32]
    };
    let (early, late) = (mean_centre(&frames[2..11]), mean_centre(&frames[11..]));
    assert!(
        (early[0] - late[0]).hypot(early[1] - late[1]) < 8.0,
        "the crop drifts: {early:?} then {late:?}"
    );
    let mean_step = |p: &dyn Fn(&smirk::track::TrackedFrame) -> &FaceParams| {
        frames
            .windows(2)
            .map(|w| max_diff(p(&w[0]), p(&w[1])))
            .sum::<f32>()
            / 19.0
    };
    let (raw_step, smooth_step) = (mean_step(&|f| &f.raw), mean_step(&|f| &f.rec.params));
    assert!(
        smooth_step < 0.7 * raw_step,
        "smoothed {smooth_step} vs raw {raw_step}"
    );
    // Off: the reads themselves, and the same reads (the crops do not depend on smoothing).
    let mut raw = Tracker::new(TrackOptions {
        smooth: None,
        ..TrackOptions::default()
    })
    .unwrap();
    for (i, f) in frames.iter().enumerate().take(5) {
        let r = raw.track(&smirk, &img, i as f64 / 30.0, None).unwrap();
        assert_eq!(flat(&r.rec.params), flat(&r.raw));
        assert_eq!(flat(&r.raw), flat(&f.raw), "frame {i}");
    }
}

#[test]
fn the_crop_follows_a_moving_face_and_errors_keep_the_track() {
    let smirk = open();
    let img = photo();
    let mut t = Tracker::new(TrackOptions::default()).unwrap();
    let (step, n) = (6usize, 10usize);
    let (mut crop_x, mut face_x) = (Vec::new(), Vec::new());
    for i in 0..n {
        let frame = shifted(&img, 400, 300, 20 + step * i, 10);
        let f = t.track(&smirk, &frame, i as f64 / 30.0, None).unwrap();
        assert!(f.found, "frame {i}: {:?}", f.warnings);
        // Where the crop's centre is in the frame, and the raw read's face.
        let half = smirk.image_size() as f64 / 2.0;
        crop_x.push(f.rec.crop.inverse().to_crop([half, half])[0]);
        let k = f.raw_landmarks.len() as f64;
        face_x.push(f.raw_landmarks.iter().map(|p| p[0] as f64).sum::<f64>() / k);
    }
    // The crop of frame i is where frame i − 1's face was read (the box centre of the
    // projected points, their mean here: within a few pixels), and the reads follow the
    // face's known motion (the open model's read moves by a little less than the face).
    for i in 1..n {
        let off = crop_x[i] - face_x[i - 1];
        assert!(
            off.abs() < 4.0,
            "frame {i}: crop {off} px from the last face: {crop_x:?} {face_x:?}"
        );
    }
    let speed = (face_x[n - 1] - face_x[0]) / (n - 1) as f64;
    assert!(
        speed > 0.6 * step as f64 && speed < 1.2 * step as f64,
        "read moves {speed} px a frame: {face_x:?}"
    );
    // A frame of another size: an error naming both, and the track goes on.
    let e = t.track(&smirk, &img, 1.0, None).unwrap_err().to_string();
    assert!(e.contains("400x300") && e.contains("256x256"), "{e}");
    // A time that does not move forward.
    let frame = shifted(&img, 400, 300, 20 + step * n, 10);
    let e = t.track(&smirk, &frame, 0.1, None).unwrap_err().to_string();
    assert!(e.contains("does not follow"), "{e}");
    assert_eq!(t.frames(), n);
    t.reset();
    assert_eq!(t.frames(), 0);
    assert!(
        Tracker::new(TrackOptions {
            smooth: Some(OneEuroParams {
                beta: -1.0,
                ..OneEuroParams::default()
            }),
            ..TrackOptions::default()
        })
        .is_err()
    );
}

fn smirk_cli(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_smirk"))
        .args(args)
        .output()
        .expect("run smirk")
}

fn ok(args: &[&str]) -> String {
    let o = smirk_cli(args);
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(o.status.success(), "smirk {args:?} failed: {err}");
    err
}

fn fails(args: &[&str]) -> String {
    let o = smirk_cli(args);
    let err = String::from_utf8_lossy(&o.stderr).into_owned();
    assert!(!o.status.success(), "smirk {args:?} succeeded");
    assert!(
        err.contains("error: ") && !err.contains("panicked"),
        "{err}"
    );
    err
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Whether ffmpeg is here; under CI=true its absence is a failure, not a skip.
fn have_ffmpeg() -> bool {
    let here = Command::new("ffmpeg").arg("-version").output().is_ok()
        && Command::new("ffprobe").arg("-version").output().is_ok();
    if !here {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "ffmpeg/ffprobe missing under CI=true (.ci/run installs them)"
        );
        eprintln!("skipped: no ffmpeg");
    }
    here
}

/// A folder of frames: the photo moving right, then (with `odd`) one frame of another size.
fn frames_dir(name: &str, n: usize, odd: bool) -> PathBuf {
    let d = scratch::dir(name);
    let img = photo();
    for i in 0..n {
        let f = shifted(&img, 320, 288, 10 + 4 * i, 8);
        std::fs::write(d.join(format!("f{i:03}.png")), f.to_png().unwrap()).unwrap();
    }
    if odd {
        std::fs::write(d.join(format!("f{n:03}.png")), img.to_png().unwrap()).unwrap();
    }
    d
}

fn lines(out: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(out.join("frames.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect()
}

#[test]
fn track_writes_a_line_a_frame_and_stops_cleanly_at_a_size_change() {
    let dir = frames_dir("track-frames", 4, true);
    let out = scratch::dir("track-out");
    let err = fails(&[
        "track",
        "--frames",
        s(&dir),
        "--out",
        s(&out),
        "--overlay",
        "--glb",
    ]);
    assert!(
        err.contains("f004.png") && err.contains("320x288") && err.contains("256x256"),
        "{err}"
    );
    let l = lines(&out);
    assert_eq!(l.len(), 4, "the frames before the change are kept");
    for (i, v) in l.iter().enumerate() {
        assert_eq!(v["frame"], i);
        assert_eq!(v["found"], true);
        assert!((v["time_s"].as_f64().unwrap() - i as f64 / 30.0).abs() < 1e-9);
        assert!(v["warnings"].is_array());
        let summary: Summary = serde_json::from_value(v.clone()).unwrap();
        assert_eq!(summary.image_size, [320, 288]);
        assert_eq!(
            summary.landmarks_mp_image.len(),
            summary.landmarks_mp_indices.len()
        );
    }
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("track.json")).unwrap()).unwrap();
    assert_eq!(report["frames"], 4);
    assert!(report["error"].as_str().unwrap().contains("256x256"));
    assert!(out.join("overlay/000003.png").is_file());
    // The frames tracked before the error, as a glTF animation of four keyframes.
    let glb = std::fs::read(out.join("animation.glb")).unwrap();
    let gltf = gltf::Gltf::from_slice(&glb).unwrap();
    let animation = gltf.animations().next().expect("one animation");
    let times = animation.samplers().next().unwrap().input();
    assert_eq!(times.count(), 4);
}

#[test]
fn smooth_off_is_the_raw_read_and_the_first_frame_is_reconstruct() {
    let dir = frames_dir("track-raw", 3, false);
    let (on, off, rec) = (
        scratch::dir("track-on"),
        scratch::dir("track-off"),
        scratch::dir("track-rec"),
    );
    ok(&["track", "--frames", s(&dir), "--out", s(&on), "--fps", "10"]);
    ok(&[
        "track",
        "--frames",
        s(&dir),
        "--out",
        s(&off),
        "--smooth",
        "off",
    ]);
    ok(&[
        "reconstruct",
        "--image",
        s(&dir.join("f000.png")),
        "--out",
        s(&rec),
    ]);
    let rec: Summary =
        serde_json::from_str(&std::fs::read_to_string(rec.join("params.json")).unwrap()).unwrap();
    let (on, off) = (lines(&on), lines(&off));
    let first: Summary = serde_json::from_value(off[0].clone()).unwrap();
    assert_eq!(
        first.params, rec.params,
        "frame 0 without a hint is `reconstruct`'s read"
    );
    assert_eq!(first.crop_transform, rec.crop_transform);
    // The first frame passes the filter unchanged; later ones differ from the raw reads.
    assert_eq!(on[0]["expression"], off[0]["expression"]);
    assert_ne!(on[2]["expression"], off[2]["expression"]);
    assert!((on[2]["time_s"].as_f64().unwrap() - 0.2).abs() < 1e-9);
}

#[test]
fn video_errors_are_clear() {
    if !have_ffmpeg() {
        return;
    }
    let out = scratch::dir("track-bad");
    let empty = scratch::file("empty.mp4");
    std::fs::write(&empty, b"").unwrap();
    let e = fails(&["track", "--video", s(&empty), "--out", s(&out)]);
    assert!(e.contains("empty file"), "{e}");
    let text = scratch::file("text.mp4");
    std::fs::write(&text, b"not a video at all").unwrap();
    let e = fails(&["track", "--video", s(&text), "--out", s(&out)]);
    assert!(e.contains("not a video"), "{e}");
    let e = fails(&["track", "--video", "/nonexistent.mp4", "--out", s(&out)]);
    assert!(e.contains("/nonexistent.mp4"), "{e}");
}

#[test]
fn a_video_is_tracked_with_its_own_frame_times() {
    if !have_ffmpeg() {
        return;
    }
    // Five frames of the moving photo at 25 fps, made by ffmpeg from a frames folder.
    let dir = frames_dir("track-video-frames", 5, false);
    let video = scratch::file("moving.mp4");
    let made = Command::new("ffmpeg")
        .args(["-v", "error", "-y", "-framerate", "25", "-i"])
        .arg(dir.join("f%03d.png"))
        .args(["-c:v", "mpeg4", "-q:v", "2"])
        .arg(&video)
        .status()
        .unwrap();
    assert!(made.success());
    let out = scratch::dir("track-video");
    ok(&[
        "track",
        "--video",
        s(&video),
        "--out",
        s(&out),
        "--no-rerender",
    ]);
    let l = lines(&out);
    assert_eq!(l.len(), 5);
    for (i, v) in l.iter().enumerate() {
        assert!(
            (v["time_s"].as_f64().unwrap() - i as f64 / 25.0).abs() < 1e-3,
            "{v}"
        );
        assert!(v.get("confidence").is_none(), "no re-render, no confidence");
    }
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("track.json")).unwrap()).unwrap();
    assert!((report["fps"].as_f64().unwrap() - 25.0).abs() < 1e-6);
    assert_eq!(report["rerender"], false);
}

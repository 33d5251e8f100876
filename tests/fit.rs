//! Test-time landmark fitting: the host landmarks against the official FLAME layer's
//! (`reference/flame_ref.npz`), their exact columns against finite differences, fits that
//! recover known parameters, bad input, and the pipeline's fit on the open default.

#![cfg(not(target_arch = "wasm32"))]

mod common;

use common::*;
use smirk::camera;
use smirk::eval::{held_out_points, nme, nme_on};
use smirk::io::image::RgbImage;
use smirk::model::bundle::Bundle;
use smirk::model::fit::{Priors, fit_landmarks};
use smirk::model::flame::landmarks::HostLandmarks;
use smirk::params::FaceParams;
use smirk::pipeline::{FaceHint, FitOptions, MaskOptions, Smirk};

/// Row `b` of the fixture as one face's parameters.
fn fixture_params(b: usize) -> FaceParams {
    let r = npz("flame_ref.npz");
    let row = |k: &str, w: usize| f32s(&r, k)[b * w..(b + 1) * w].to_vec();
    FaceParams {
        shape: row("shape_params", 300),
        expression: row("expression_params", 50),
        pose: row("pose_params", 3),
        jaw: row("jaw_params", 3),
        eyelid: row("eyelid_params", 2),
        cam: row("cam", 3),
    }
}

fn host_points(m: &HostLandmarks, p: &FaceParams) -> Vec<[f64; 3]> {
    let rest = m.rest(&p.shape, &p.expression).unwrap();
    let v = |x: &[f32]| [x[0] as f64, x[1] as f64, x[2] as f64];
    let skin = m.skinning(&rest, v(&p.pose), v(&p.jaw));
    m.landmarks(&rest, &skin, [p.eyelid[0] as f64, p.eyelid[1] as f64])
}

#[test]
fn host_landmarks_match_the_official_flame_layer() {
    let flame = flame(&device());
    let m = flame.host_landmarks();
    let r = npz("flame_ref.npz");
    let want = f32s(&r, "landmarks_mp");
    let mut ours = Vec::new();
    for b in 0..8 {
        ours.extend(
            host_points(m, &fixture_params(b))
                .iter()
                .flat_map(|p| p.map(|x| x as f32)),
        );
    }
    // Rows 0 and 1 are turned ±1.2 rad, row 2 is at rest: every part of the layer is used.
    assert_close("host landmarks_mp", &ours, &want, 2e-6);
}

#[test]
fn component_columns_are_the_layers_derivatives() {
    let flame = flame(&device());
    let m = flame.host_landmarks();
    let p = fixture_params(3);
    let rest = m.rest(&p.shape, &p.expression).unwrap();
    let v = |x: &[f32]| [x[0] as f64, x[1] as f64, x[2] as f64];
    let skin = m.skinning(&rest, v(&p.pose), v(&p.jaw));
    let lids = [p.eyelid[0] as f64, p.eyelid[1] as f64];
    let base = m.landmarks(&rest, &skin, lids);
    // Central differences of the whole layer (rest, joints, skinning) in f64.
    let h = 1e-3f32;
    for k in [0, 7, 299, 300, 311, 349] {
        let column = m.component_column(&rest, &skin, lids, k, &base);
        let at = |d: f32| {
            let mut q = p.clone();
            if k < 300 {
                q.shape[k] += d;
            } else {
                q.expression[k - 300] += d;
            }
            host_points(m, &q)
        };
        let (a, b) = (at(h), at(-h));
        let mut worst = 0f64;
        let mut scale = 0f64;
        for l in 0..m.len() {
            for c in 0..3 {
                let fd = (a[l][c] - b[l][c]) / (2.0 * h as f64);
                worst = worst.max((fd - column[l][c]).abs());
                scale = scale.max(column[l][c].abs());
            }
        }
        assert!(scale > 0.0, "component {k} moves no landmark");
        assert!(
            worst <= 1e-4 * scale,
            "component {k}: column vs finite differences off by {worst:e} (scale {scale:e})"
        );
    }
}

/// Targets in crop pixels: `p`'s landmarks projected into a `size` crop.
fn targets_of(m: &HostLandmarks, p: &FaceParams, size: usize) -> Vec<Option<[f32; 2]>> {
    host_points(m, p)
        .iter()
        .map(|q| {
            let s = camera::project_point(q.map(|x| x as f32), p.cam3());
            Some([
                camera::ndc_to_pixel(s[0], size),
                camera::ndc_to_pixel(s[1], size),
            ])
        })
        .collect()
}

/// The fixture's face turned by 0.25 rad, its expression and jaw off, the camera shifted.
fn perturbed(p: &FaceParams) -> FaceParams {
    let mut q = p.clone();
    q.pose[1] += 0.25;
    q.pose[0] -= 0.1;
    for (i, e) in q.expression.iter_mut().enumerate().take(10) {
        *e += if i % 2 == 0 { 0.6 } else { -0.4 };
    }
    q.jaw[0] = (q.jaw[0] + 0.08).max(0.0);
    q.cam[1] += 0.02;
    q.cam[0] *= 1.05;
    q
}

#[test]
fn a_fit_without_priors_recovers_the_landmarks_of_known_parameters() {
    let flame = flame(&device());
    let m = flame.host_landmarks();
    let truth = fixture_params(3);
    let targets = targets_of(m, &truth, 224);
    let none = Priors {
        expression: 0.0,
        shape: 0.0,
        jaw: 0.0,
        eyelid: 0.0,
    };
    let start = perturbed(&truth);
    let f = fit_landmarks(m, &start, &targets, 224, 30, &none).unwrap();
    assert!(f.kept);
    assert!(
        f.error_before_px > 5.0 && f.error_after_px < 0.02,
        "{} -> {} px",
        f.error_before_px,
        f.error_after_px
    );
    // The rotation comes back (shape and expression could trade a little, not 0.25 rad).
    assert!(
        (f.params.pose[1] - truth.pose[1]).abs() < 0.02,
        "{:?}",
        f.params.pose
    );
    // The default priors hold the face near the network's answer and still close most of it.
    let g = fit_landmarks(m, &start, &targets, 224, 8, &Priors::default()).unwrap();
    assert!(
        g.kept && g.error_after_px < g.error_before_px / 5.0,
        "{g:?}"
    );
    assert!(g.steps <= 8);
}

#[test]
fn points_left_out_are_not_fitted_and_bounds_hold() {
    let flame = flame(&device());
    let m = flame.host_landmarks();
    let truth = fixture_params(3);
    let mut targets = targets_of(m, &truth, 224);
    // Send every other point far away, then leave those out: the fit must not see them.
    for t in targets.iter_mut().step_by(2) {
        *t = Some([5000.0, -5000.0]);
    }
    let left_out: Vec<Option<[f32; 2]>> = targets
        .iter()
        .enumerate()
        .map(|(i, t)| if i % 2 == 0 { None } else { *t })
        .collect();
    let start = perturbed(&truth);
    let f = fit_landmarks(m, &start, &left_out, 224, 10, &Priors::default()).unwrap();
    assert!(f.kept && f.error_after_px < 1.0, "{f:?}");
    let p = &f.params;
    assert!(p.jaw[0] >= 0.0 && p.jaw[1].abs() <= 0.2 && p.jaw[2].abs() <= 0.2);
    assert!(p.eyelid.iter().all(|e| (0.0..=1.0).contains(e)));
    // Shape components past the fitted ones keep the start's values exactly.
    assert_eq!(p.shape[20..], start.shape[20..]);
}

#[test]
fn bad_fit_input_is_an_error() {
    let flame = flame(&device());
    let m = flame.host_landmarks();
    let p = fixture_params(3);
    let targets = targets_of(m, &p, 224);
    let pri = Priors::default();
    let e = fit_landmarks(m, &p, &targets[..10], 224, 5, &pri).unwrap_err();
    assert!(e.to_string().contains("105 points"), "{e}");
    let mut few = vec![None; m.len()];
    few[..5].copy_from_slice(&targets[..5]);
    let e = fit_landmarks(m, &p, &few, 224, 5, &pri).unwrap_err();
    assert!(e.to_string().contains("5 usable landmarks"), "{e}");
    let mut nan = targets.clone();
    nan.iter_mut().for_each(|t| *t = Some([f32::NAN, 0.0]));
    assert!(fit_landmarks(m, &p, &nan, 224, 5, &pri).is_err());
    let mut q = p.clone();
    q.expression[3] = f32::NAN;
    let e = fit_landmarks(m, &q, &targets, 224, 5, &pri).unwrap_err();
    assert!(e.to_string().contains("expression.3"), "{e}");
    let mut q = p.clone();
    q.jaw.pop();
    assert!(fit_landmarks(m, &q, &targets, 224, 5, &pri).is_err());
    // Zero steps: the start as is.
    let f = fit_landmarks(m, &p, &targets, 224, 0, &pri).unwrap();
    assert_eq!(f.params, p);
}

#[test]
fn held_out_points_interleave_the_contours() {
    let h = held_out_points();
    assert!(h.iter().all(|&i| i < 478));
    let mut d = h.clone();
    d.sort();
    d.dedup();
    assert_eq!(d.len(), h.len(), "no point twice");
    // 18 of the oval's 36, 10 of the inner lips' 20, 8 of each eye's 16; the corners stay in.
    assert_eq!(h.len(), 18 + 10 + 8 + 8);
    for corner in [33, 133, 263, 362, 78, 308] {
        assert!(!h.contains(&corner), "{corner}");
    }
}

fn open() -> (Bundle, Smirk) {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/smirk-open.bundle");
    let b = Bundle::from_vec(std::fs::read(path).unwrap()).unwrap();
    let s = Smirk::from_bundle(&b, &device()).unwrap();
    (b, s)
}

/// A training photo of `data/expressions` with its MediaPipe landmarks.
fn expressive_photo(k: usize) -> (RgbImage, Vec<[f32; 2]>) {
    let dir = shared("data/expressions");
    let a = smirk::io::read_npz(&read(&dir.join("landmarks.npz"))).unwrap();
    let names = a["names"].to_strings().unwrap();
    let lm = a["landmarks"].to_f32().unwrap();
    let pts = (0..478)
        .map(|j| [lm[(k * 478 + j) * 2], lm[(k * 478 + j) * 2 + 1]])
        .collect();
    let bytes = read(&dir.join("images").join(&names[k]));
    (RgbImage::decode(&bytes).unwrap(), pts)
}

#[test]
fn the_pipelines_fit_lowers_the_error_on_points_it_never_saw() {
    let (b, smirk) = open();
    let idx = &b.assets.mediapipe_indices;
    let held = held_out_points();
    let hint = |pts: &Vec<[f32; 2]>| FaceHint {
        landmarks: Some(pts.clone()),
        bbox: None,
    };
    let (mut net, mut fitted) = (0f32, 0f32);
    for k in [0, 40, 80] {
        let (img, pts) = expressive_photo(k);
        smirk.set_fit(FitOptions::default()).unwrap();
        let a = smirk
            .reconstruct(&img, &hint(&pts), MaskOptions::default())
            .unwrap();
        assert!(a.fit.is_none());
        smirk
            .set_fit(FitOptions {
                steps: 5,
                held_out: held.clone(),
                ..FitOptions::default()
            })
            .unwrap();
        let f = smirk
            .reconstruct(&img, &hint(&pts), MaskOptions::default())
            .unwrap();
        let fit = f.fit.as_ref().expect("a fit ran");
        assert!(
            fit.kept && fit.error_after_px < fit.error_before_px,
            "{fit:?}"
        );
        assert!(f.timings.stages.iter().any(|(s, _)| *s == "fit"));
        // The networks' read is kept beside the fit: the same as without the fit, and what the
        // ARKit map scores.
        assert_eq!(a.network_params, None);
        assert_eq!(f.network_params.as_ref(), Some(&a.params));
        assert_eq!(f.read_params(), &a.params);
        assert_ne!(f.params, a.params);
        net += nme_on(&a.landmarks_mp_image, &pts, idx, &held)
            .unwrap()
            .unwrap();
        fitted += nme_on(&f.landmarks_mp_image, &pts, idx, &held)
            .unwrap()
            .unwrap();
        assert!(
            nme(&f.landmarks_mp_image, &pts, idx).unwrap()
                < nme(&a.landmarks_mp_image, &pts, idx).unwrap()
        );
    }
    assert!(
        fitted < net / 2.0,
        "held-out NME {net} -> {fitted} (sums of 3)"
    );

    // A box gives no landmarks: the network's result stands, and the caller is told.
    let (img, pts) = expressive_photo(0);
    let (x0, y0) = pts
        .iter()
        .fold((f32::MAX, f32::MAX), |m, p| (m.0.min(p[0]), m.1.min(p[1])));
    let boxed = FaceHint {
        landmarks: None,
        bbox: Some([x0, y0, 120.0, 140.0]),
    };
    smirk.set_fit(FitOptions::steps(5)).unwrap();
    let r = smirk
        .reconstruct(&img, &boxed, MaskOptions::default())
        .unwrap();
    assert!(r.fit.is_none());
    assert!(
        r.warnings.iter().any(|w| w.contains("fit skipped")),
        "{:?}",
        r.warnings
    );
    assert!(smirk.set_fit(FitOptions::steps(10_000)).is_err());
    let bad = FitOptions {
        steps: 3,
        held_out: vec![478],
        ..FitOptions::default()
    };
    assert!(smirk.set_fit(bad).unwrap_err().to_string().contains("478"));
}

//! The inference pipeline on a bundle made from the fixtures (random weights): shapes,
//! determinism, the render/landmark conventions shared with FLAME and the renderer, edits, and
//! bad hints.

#![cfg(not(target_arch = "wasm32"))]

mod common;

use std::sync::OnceLock;

use common::*;
use smirk::camera::CROP_SIZE;
use smirk::image::views::View;
use smirk::io::image::{Pixels, RgbImage};
use smirk::model::bundle::{Bundle, Provenance, Storage};
use smirk::model::flame::FlameConfig;
use smirk::model::weights::checkpoint;
use smirk::params::FaceParams;
use smirk::pipeline::{FaceHint, MaskOptions, Smirk};

fn bundle() -> &'static Bundle {
    static B: OnceLock<Bundle> = OnceLock::new();
    B.get_or_init(|| {
        let net = checkpoint::load(&shared("reference/smirk_random.pt"), &device()).unwrap();
        let p = Provenance::default();
        Bundle::new(
            flame_data().clone(),
            assets().clone(),
            Some(&net),
            Storage::F32,
            (p.clone(), p, None),
            FlameConfig::default(),
        )
        .unwrap()
    })
}

fn smirk() -> &'static Smirk {
    static S: OnceLock<Smirk> = OnceLock::new();
    S.get_or_init(|| Smirk::from_bundle(bundle(), &device()).unwrap())
}

fn photo() -> RgbImage {
    RgbImage::decode(&std::fs::read(shared("assets/smirk/samples/test_image2.png")).unwrap())
        .unwrap()
}

#[test]
fn reconstruct_gives_every_output_and_is_deterministic() {
    let img = photo();
    let hint = FaceHint {
        landmarks: None,
        bbox: Some([40.0, 30.0, 180.0, 190.0]),
    };
    let a = smirk()
        .reconstruct(&img, &hint, MaskOptions::default())
        .unwrap();
    let n = CROP_SIZE * CROP_SIZE;
    assert_eq!(a.crop_image.len(), 3 * n);
    assert_eq!(a.posed.render.image.len(), 3 * n);
    assert_eq!(a.masked.as_ref().unwrap().len(), 3 * n);
    let synth = a.synth.as_ref().unwrap();
    assert!(synth.iter().all(|v| (0.0..=1.0).contains(v)));
    assert_eq!(a.landmarks_mp_image.len(), 105);
    assert_eq!(a.params.expression.len(), 50);
    let b = smirk()
        .reconstruct(&img, &hint, MaskOptions::default())
        .unwrap();
    assert_eq!(a.synth, b.synth);
    // The summary restores the same mesh and crop without the encoder.
    let s = a.summary(&img, &assets().mediapipe_indices);
    let r = smirk().restore(&img, &s).unwrap();
    assert_eq!(r.posed.vertices, a.posed.vertices);
    assert_eq!(r.crop_image, a.crop_image);
    // The photo's bytes, read in place (the wasm package's path), give the same reconstruction
    // and overlay as its floats.
    let rgba = img.to_rgba8();
    let px = Pixels::new(&rgba, img.width, img.height).unwrap();
    let c = smirk()
        .reconstruct(px, &hint, MaskOptions::default())
        .unwrap();
    assert_eq!(
        (&c.crop_image, &c.params, &c.synth),
        (&a.crop_image, &a.params, &a.synth)
    );
    let render = &a.posed.render;
    assert_eq!(
        smirk().overlay_rgba8(px, &a.crop, render).unwrap(),
        smirk().overlay(&img, &a.crop, render).unwrap().to_rgba8()
    );
}

#[test]
fn loading_by_taking_the_weights_gives_the_same_model() {
    // The wasm loader's path: bytes taken, weights moved, the translator converted layer by
    // layer as it is consumed.
    let mut b = Bundle::from_vec(bundle().to_bytes().unwrap()).unwrap();
    let device = device();
    let taken = Smirk::from_bundle_taking_weights(&mut b, &device, &device).unwrap();
    assert!(b.weights.is_none());
    let hint = FaceHint {
        landmarks: None,
        bbox: Some([40.0, 30.0, 180.0, 190.0]),
    };
    let (img, mask) = (photo(), MaskOptions::default());
    let a = smirk().reconstruct(&img, &hint, mask).unwrap();
    let t = taken.reconstruct(&img, &hint, mask).unwrap();
    assert_eq!(t.params, a.params);
    assert_eq!(t.synth, a.synth);
    assert!(a.synth.is_some());
}

#[test]
fn landmarks_drive_the_crop_and_the_hull() {
    let img = photo();
    // A synthetic 478-point "face": an ellipse in the photo.
    let l: Vec<[f32; 2]> = (0..478)
        .map(|i| {
            let t = i as f32 / 478.0 * std::f32::consts::TAU;
            [128.0 + 60.0 * t.cos(), 120.0 + 80.0 * t.sin()]
        })
        .collect();
    let r = smirk()
        .reconstruct(
            &img,
            &FaceHint {
                landmarks: Some(l.clone()),
                bbox: None,
            },
            MaskOptions::default(),
        )
        .unwrap();
    // The crop maps the landmark box centre to the crop centre.
    let c = r.crop.points_to_crop(&[[128.0, 120.0]])[0];
    assert!(
        (c[0] - 111.5).abs() < 0.6 && (c[1] - 111.5).abs() < 0.6,
        "{c:?}"
    );
    assert_eq!(r.hull_points.len(), 478);
    assert!(r.warnings.is_empty());
}

#[test]
fn views_read_as_one_batch_average_the_reads_of_each_view() {
    // Its own pipeline: views are a setting of the instance, and the other tests share one.
    let s = Smirk::from_bundle(bundle(), &device()).unwrap();
    let img = photo();
    let hint = FaceHint {
        landmarks: Some(
            (0..478)
                .map(|i| {
                    let t = i as f32 / 478.0 * std::f32::consts::TAU;
                    [128.0 + 60.0 * t.cos(), 120.0 + 80.0 * t.sin()]
                })
                .collect(),
        ),
        bbox: None,
    };
    let moved = View {
        zoom: 1.07,
        dx: 0.02,
        dy: -0.02,
    };
    let params = |views: &[View]| {
        s.set_views(views).unwrap();
        s.reconstruct(&img, &hint, MaskOptions::default())
            .unwrap()
            .params
    };
    let (centre, alone, both) = (
        params(&[View::CENTRE]),
        params(&[moved]),
        params(&[View::CENTRE, moved]),
    );
    assert_eq!(
        centre,
        smirk()
            .reconstruct(&img, &hint, MaskOptions::default())
            .unwrap()
            .params
    );
    assert_ne!(alone.cam, centre.cam);
    // Two crops in one encoder batch: the mean of each read alone (to float noise).
    let mean = FaceParams::mean(&[centre, alone]).unwrap();
    let close = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .all(|(x, y)| (x - y).abs() <= 1e-4 * (1.0 + x.abs()))
    };
    for (name, a, b) in [
        ("shape", &both.shape, &mean.shape),
        ("expression", &both.expression, &mean.expression),
        ("pose", &both.pose, &mean.pose),
        ("jaw", &both.jaw, &mean.jaw),
        ("eyelid", &both.eyelid, &mean.eyelid),
        ("cam", &both.cam, &mean.cam),
    ] {
        assert!(close(a, b), "{name}: {a:?} vs {b:?}");
    }
}

#[test]
fn edit_changes_the_render() {
    let img = photo();
    let hint = FaceHint {
        landmarks: None,
        bbox: Some([0.0, 0.0, 256.0, 256.0]),
    };
    let rec = smirk()
        .reconstruct(&img, &hint, MaskOptions::default())
        .unwrap();
    let mut p = rec.params.clone();
    p.apply_edits("jaw=0.4,expression.0=3").unwrap();
    let e = smirk().edit(&rec, &p, MaskOptions::default()).unwrap();
    assert_ne!(e.posed.render.image, rec.posed.render.image);
    assert_eq!(e.synth.len(), 3 * CROP_SIZE * CROP_SIZE);
    // From the parts a caller keeps (the npm package's path): the same edit; wrong parts named.
    let base = rec.edit_base();
    let again = smirk().edit_base(base, &p, MaskOptions::default()).unwrap();
    assert_eq!(again.synth, e.synth);
    let wrong = |b: smirk::pipeline::EditBase| {
        smirk()
            .edit_base(b, &p, MaskOptions::default())
            .unwrap_err()
            .to_string()
    };
    let crop = &base.crop_image[1..];
    let e = wrong(smirk::pipeline::EditBase {
        crop_image: crop,
        ..base
    });
    assert!(
        e.contains("reconstruction crop") && e.contains("3x224x224"),
        "{e}"
    );
    let screen = &base.screen_vertices[..9];
    let e = wrong(smirk::pipeline::EditBase {
        screen_vertices: screen,
        ..base
    });
    assert!(
        e.contains("screen vertices") && e.contains("9 values"),
        "{e}"
    );
    let hull = &base.hull_points[..2];
    let e = wrong(smirk::pipeline::EditBase {
        hull_points: hull,
        ..base
    });
    assert!(e.contains("hull points") && e.contains("2 points"), "{e}");
}

#[test]
fn an_edited_photo_changes_the_face_and_nothing_else() {
    let img = photo();
    let hint = FaceHint {
        landmarks: None,
        bbox: Some([0.0, 0.0, 256.0, 256.0]),
    };
    let rec = smirk()
        .reconstruct(&img, &hint, MaskOptions::default())
        .unwrap();
    let mut p = rec.params.clone();
    p.apply_edits("jaw=0.4,expression.0=3").unwrap();
    let e = smirk().edit(&rec, &p, MaskOptions::default()).unwrap();
    let out = smirk()
        .edit_photo_rgba8(&img, &rec.crop, rec.edit_base(), &rec.params, &e)
        .unwrap();
    assert_eq!(out.len(), 256 * 256 * 4);
    // Where the mask reaches, in photo pixels: its box in the crop mapped back, plus a pixel
    // for the bilinear taps.
    let alpha = smirk::image::compose::edit_alpha(
        &rec.hull_points,
        &rec.posed.render,
        &e.posed.render,
        CROP_SIZE,
    )
    .unwrap();
    let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
    for (k, _) in alpha.iter().enumerate().filter(|(_, a)| **a > 0.0) {
        for (dx, dy) in [(-1.0, -1.0), (1.0, 1.0)] {
            let q = rec
                .crop
                .to_image([(k % CROP_SIZE) as f64 + dx, (k / CROP_SIZE) as f64 + dy]);
            for d in 0..2 {
                lo[d] = lo[d].min(q[d] - 1.0);
                hi[d] = hi[d].max(q[d] + 1.0);
            }
        }
    }
    let before = img.to_rgba8();
    let mut changed = 0;
    for y in 0..256 {
        for x in 0..256 {
            let k = y * 256 + x;
            let same = (0..3).all(|c| out[4 * k + c] == before[4 * k + c]);
            if !same {
                changed += 1;
                let (fx, fy) = (x as f64, y as f64);
                assert!(
                    fx >= lo[0] && fx <= hi[0] && fy >= lo[1] && fy <= hi[1],
                    "pixel ({x}, {y}) changed outside the mask's reach {lo:?}..{hi:?}"
                );
            }
        }
    }
    assert!(changed > 500, "only {changed} pixels changed");
    assert!(out.chunks_exact(4).all(|px| px[3] == 255));
}

#[test]
fn bad_hints_are_clear_errors() {
    let img = photo();
    let opts = MaskOptions::default();
    let few = FaceHint {
        landmarks: Some(vec![[10.0, 10.0]; 68]),
        bbox: None,
    };
    let e = smirk()
        .reconstruct(&img, &few, opts)
        .unwrap_err()
        .to_string();
    assert!(e.contains("478"), "{e}");
    let mut nan = vec![[100.0, 100.0]; 478];
    nan[7] = [f32::NAN, 3.0];
    let e = smirk()
        .reconstruct(
            &img,
            &FaceHint {
                landmarks: Some(nan),
                bbox: None,
            },
            opts,
        )
        .unwrap_err()
        .to_string();
    assert!(e.contains("landmark 7"), "{e}");
    let outside = FaceHint {
        landmarks: Some(vec![[-5000.0, -5000.0]; 478]),
        bbox: None,
    };
    let e = smirk()
        .reconstruct(&img, &outside, opts)
        .unwrap_err()
        .to_string();
    assert!(e.contains("no face"), "{e}");
    let tiny = FaceHint {
        landmarks: None,
        bbox: Some([10.0, 10.0, 1.0, 1.0]),
    };
    assert!(smirk().reconstruct(&img, &tiny, opts).is_err());
    let far = FaceHint {
        landmarks: None,
        bbox: Some([9000.0, 9000.0, 50.0, 50.0]),
    };
    assert!(smirk().reconstruct(&img, &far, opts).is_err());
}

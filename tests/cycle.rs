//! The cycle confidence on the open default: present with a translator, in (0, 1], and the
//! movement it reports equal to reading the re-render again through the public pipeline.

#![cfg(not(target_arch = "wasm32"))]

mod common;

use common::*;
use smirk::io::image::RgbImage;
use smirk::model::bundle::Bundle;
use smirk::pipeline::{CYCLE_SCALE, Cycle, FaceHint, MaskOptions, Smirk};

fn open_default() -> Smirk {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/smirk-open.bundle");
    let b = Bundle::from_vec(std::fs::read(path).unwrap()).unwrap();
    Smirk::from_bundle(&b, &device()).unwrap()
}

/// Mean distance of two point sets, as a fraction of the crop's side.
fn movement(a: &[[f32; 2]], b: &[[f32; 2]], side: usize) -> f32 {
    let s: f32 = a
        .iter()
        .zip(b)
        .map(|(p, q)| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt())
        .sum();
    s / a.len() as f32 / side as f32
}

#[test]
fn the_cycle_is_the_re_render_read_again() {
    let smirk = open_default();
    let photo = RgbImage::decode(&read(&shared("assets/smirk/samples/test_image1.png"))).unwrap();
    let rec = smirk
        .reconstruct(&photo, &FaceHint::default(), MaskOptions::default())
        .unwrap();
    let cycle = rec.cycle.expect("the open default has a translator");
    assert!(
        cycle.confidence > 0.0 && cycle.confidence <= 1.0,
        "{cycle:?}"
    );
    assert!((cycle.confidence - (-cycle.movement / CYCLE_SCALE).exp()).abs() < 1e-6);
    assert_eq!(Cycle::from_movement(0.0).confidence, 1.0);

    // Independently: the re-render as a photo of the crop's size, read with landmarks whose
    // crop is that whole picture (the crop maps its box, 1.4 times enlarged, onto pixel
    // centres 0 … side − 1), then posed, moves the
    // landmarks as far as the cycle says (to the 8-bit rounding of the picture).
    let side = smirk.image_size();
    let synth = RgbImage::from_chw(rec.synth.as_ref().unwrap(), side, side).unwrap();
    let (centre, half) = ((side as f32 - 1.0) / 2.0, (side as f32 - 1.0) / 2.8);
    let (lo, hi) = (centre - half, centre + half);
    let box_points: Vec<[f32; 2]> = (0..478)
        .map(|i| if i % 2 == 0 { [lo, lo] } else { [hi, hi] })
        .collect();
    let hint = FaceHint {
        landmarks: Some(box_points),
        bbox: None,
    };
    let again = smirk
        .reconstruct(&synth, &hint, MaskOptions::default())
        .unwrap();
    let identity = again.crop.matrix;
    for (r, row) in identity.iter().enumerate() {
        for (c, v) in row.iter().enumerate() {
            let want = if r == c { 1.0 } else { 0.0 };
            assert!(
                (v - want).abs() < 1e-4,
                "crop of the re-render: {identity:?}"
            );
        }
    }
    let posed = smirk.pose(&again.params).unwrap();
    let m = movement(&posed.landmarks_mp_crop, &rec.posed.landmarks_mp_crop, side);
    assert!(
        (m - cycle.movement).abs() < 0.05 * cycle.movement + 2e-4,
        "re-read moves {m}, the cycle says {}",
        cycle.movement
    );
    // The summary carries it, and an old params.json without it still parses.
    let s = rec.summary(&photo, &[]);
    assert_eq!(s.confidence, Some(cycle.confidence));
    let mut v = serde_json::to_value(&s).unwrap();
    v.as_object_mut().unwrap().remove("confidence");
    let back: smirk::pipeline::Summary = serde_json::from_value(v).unwrap();
    assert_eq!(back.confidence, None);
}

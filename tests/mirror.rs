//! Read averaging on the open default model. Mirror averaging: its parameters mirrored give
//! the mirrored mesh on screen (through the whole FLAME layer: joints, skinning, eyelids, pose
//! and camera), and with averaging on, a reconstruction of a mirrored photo is the mirror
//! image of the photo's. Test-time views: a read of a moved or zoomed crop, brought back into
//! the main crop's frame, lands on the face as the main read does.

#![cfg(not(target_arch = "wasm32"))]

mod common;

use common::*;
use smirk::image::views::View;
use smirk::io::image::RgbImage;
use smirk::model::bundle::Bundle;
use smirk::model::flame::mirror::Symmetry;
use smirk::params::FaceParams;
use smirk::pipeline::{FaceHint, MaskOptions, Smirk};

fn open() -> (Bundle, Smirk) {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/assets/smirk-open.bundle");
    let b = Bundle::from_vec(std::fs::read(path).unwrap()).unwrap();
    let s = Smirk::from_bundle(&b, &device()).unwrap();
    (b, s)
}

/// Distances, over the mesh's screen width, between vertex `i` of `b` and the mirror image
/// (`X → −X`) of its partner `map[i]` in `a` (screen `x, y`; depth is not drawn).
fn mirror_distances(a: &[f32], b: &[f32], map: &[usize]) -> (f32, f32) {
    let xs = a.chunks_exact(3).map(|v| v[0]);
    let (lo, hi) = xs.fold((f32::MAX, f32::MIN), |(l, h), x| (l.min(x), h.max(x)));
    let d: Vec<f32> = (0..map.len())
        .map(|i| {
            let j = map[i];
            let (dx, dy) = (b[i * 3] + a[j * 3], b[i * 3 + 1] - a[j * 3 + 1]);
            (dx * dx + dy * dy).sqrt() / (hi - lo)
        })
        .collect();
    let mean = d.iter().sum::<f32>() / d.len() as f32;
    (mean, d.iter().fold(0f32, |m, &x| m.max(x)))
}

#[test]
fn the_open_models_mirrored_parameters_give_the_mirrored_mesh() {
    let (b, smirk) = open();
    let sym = Symmetry::of(&b.flame.v_template);
    let map = &sym.map;
    // MediaPipe's topology is symmetric: the map pairs vertices both ways (but for a few
    // near the midline, where the mean face is not quite symmetric).
    let unpaired = (0..map.len()).filter(|&v| map[map[v]] != v).count();
    eprintln!(
        "symmetry plane normal {:?}; {unpaired} unpaired, worst distance {:.4} of the width",
        sym.normal, sym.worst
    );
    assert!(
        unpaired <= map.len() / 40 && sym.worst < 0.02,
        "{unpaired} unpaired, worst {}",
        sym.worst
    );
    let m = smirk.flame().mirror().unwrap();
    eprintln!(
        "least-squares residual identity / expression: {:?}",
        m.residual
    );
    assert!(
        m.residual[0] < 0.2 && m.residual[1] < 0.6,
        "{:?}",
        m.residual
    );
    let c = smirk.flame().config();
    let wave = |n: usize, a: f32| (0..n).map(|i| a * ((i as f32 * 1.7).sin())).collect();
    let p = FaceParams {
        shape: wave(c.n_shape, 0.8),
        expression: wave(c.n_exp, 0.6),
        pose: vec![0.05, 0.3, -0.1],
        jaw: vec![0.2, 0.04, -0.03],
        eyelid: vec![0.1, 0.7],
        cam: vec![8.0, 0.01, 0.02],
    };
    let screen = |p: &FaceParams| smirk.pose(p).unwrap().screen_vertices;
    let q = m.apply(&p, 0.0).unwrap();
    let (mean, max) = mirror_distances(&screen(&p), &screen(&q), map);
    eprintln!(
        "mesh of the mirrored parameters vs the mirrored mesh: mean {mean:.4}, max {max:.4} of the width"
    );
    assert!(mean < 0.01 && max < 0.05, "mean {mean}, max {max}");
    // Twice is the same face again (the coefficients may differ where the fits lose them).
    let back = screen(&m.apply(&q, 0.0).unwrap());
    let identity: Vec<usize> = (0..map.len()).collect();
    let flipped: Vec<f32> = screen(&p)
        .chunks_exact(3)
        .flat_map(|v| [-v[0], v[1], v[2]])
        .collect();
    let (mean, max) = mirror_distances(&flipped, &back, &identity);
    eprintln!("mirrored twice: mean {mean:.4}, max {max:.4} of the width");
    assert!(mean < 0.01 && max < 0.05, "mean {mean}, max {max}");
}

#[test]
fn with_mirror_averaging_a_mirrored_photo_gives_the_mirrored_face() {
    let (b, smirk) = open();
    let (photo, pts) = london("neutral_front_001_03.jpg");
    let (w, h) = (photo.width, photo.height);
    let mut flipped = photo.clone();
    for y in 0..h {
        for x in 0..w {
            for c in 0..3 {
                flipped.data[(y * w + x) * 3 + c] = photo.data[(y * w + w - 1 - x) * 3 + c];
            }
        }
    }
    // The hint mirrored in the crop's convention (pixel i at i: x → w − 1 − x), so that the
    // crop of the mirrored photo is exactly the mirrored crop; the crop and the hull use the
    // landmarks as a set, so their order can stay. The results are in MediaPipe's convention
    // (pixel i spans [i, i + 1)), where the mirror is x → w − x (`camera::crop_mirror_axis`).
    let hint = |p: &[[f32; 2]]| FaceHint {
        landmarks: Some(p.to_vec()),
        bbox: None,
    };
    let mirrored_pts: Vec<[f32; 2]> = pts.iter().map(|p| [w as f32 - 1.0 - p[0], p[1]]).collect();
    // The 105 landmarks' partners, through the open model's vertex map (its vertices are
    // MediaPipe's points).
    let sym = Symmetry::of(&b.flame.v_template);
    let idx = &b.assets.mediapipe_indices;
    let partner: Vec<Option<usize>> = idx
        .iter()
        .map(|&v| idx.iter().position(|&u| u as usize == sym.map[v as usize]))
        .collect();
    let asymmetry = |on: bool| {
        smirk.set_mirror_average(on).unwrap();
        let a = smirk
            .reconstruct(&photo, &hint(&pts), MaskOptions::default())
            .unwrap();
        let f = smirk
            .reconstruct(&flipped, &hint(&mirrored_pts), MaskOptions::default())
            .unwrap();
        let fc = smirk::model::flame::mirror::flip_chw(&a.crop_image, smirk.image_size());
        assert_eq!(fc, f.crop_image, "the crops mirror each other");
        let d: Vec<f32> = partner
            .iter()
            .enumerate()
            .filter_map(|(k, p)| {
                let (q, r) = (a.landmarks_mp_image[(*p)?], f.landmarks_mp_image[k]);
                Some(((w as f32 - q[0] - r[0]).powi(2) + (q[1] - r[1]).powi(2)).sqrt())
            })
            .collect();
        d.iter().sum::<f32>() / d.len() as f32
    };
    let iod = ((pts[33][0] - pts[263][0]).powi(2) + (pts[33][1] - pts[263][1]).powi(2)).sqrt();
    let (off, on) = (asymmetry(false) / iod, asymmetry(true) / iod);
    eprintln!(
        "mean landmark distance, photo vs mirrored photo mirrored back, over the inter-ocular \
         distance: {off:.4} without, {on:.4} with averaging"
    );
    assert!(partner.iter().filter(|p| p.is_some()).count() > 90);
    // What is left (~0.1%): the expression coefficients the bases cannot mirror.
    assert!(
        on < 0.1 * off && on < 0.005,
        "{on} with averaging, {off} without"
    );
}

#[test]
fn the_fixture_flames_mirror_builds_and_turns_on_and_off() {
    // FLAME's size (5,023 vertices, 300 + 50 rows): how long building the mirror takes.
    let f = flame(&device());
    let s = std::time::Instant::now();
    let m = f.mirror().unwrap();
    eprintln!(
        "mirror of the fixture FLAME: {:.0} ms, residual {:?}",
        s.elapsed().as_secs_f64() * 1e3,
        m.residual
    );
    assert!(m.residual.iter().all(|r| r.is_finite()));
    let (_, smirk) = open();
    assert!(!smirk.mirror_average());
    smirk.set_mirror_average(true).unwrap();
    assert!(smirk.mirror_average());
    smirk.set_mirror_average(false).unwrap();
    assert!(!smirk.mirror_average());
}

/// A London photo and MediaPipe's 478 landmarks of it (photo pixels).
fn london(name: &str) -> (RgbImage, Vec<[f32; 2]>) {
    let data = shared("data/london");
    let npz = smirk::io::read_npz(&read(&data.join("landmarks.npz"))).unwrap();
    let names = npz["names"].to_strings().unwrap();
    let i = names.iter().position(|n| n == name).unwrap();
    let d = npz["landmarks"].shape[2];
    let lm = npz["landmarks"].to_f32().unwrap();
    let pts = (0..478)
        .map(|j| [lm[(i * 478 + j) * d], lm[(i * 478 + j) * d + 1]])
        .collect();
    let photo = RgbImage::decode(&read(&data.join("images").join(name))).unwrap();
    (photo, pts)
}

#[test]
fn a_moved_or_zoomed_view_read_back_lands_on_the_face() {
    let (b, smirk) = open();
    let idx = &b.assets.mediapipe_indices;
    let hint = |p: &[[f32; 2]]| FaceHint {
        landmarks: Some(p.to_vec()),
        bbox: None,
    };
    for name in ["smiling_front_002_08.jpg", "neutral_front_010_03.jpg"] {
        let (photo, pts) = london(name);
        let fit = |views: &[View]| {
            smirk.set_views(views).unwrap();
            smirk
                .reconstruct(&photo, &hint(&pts), MaskOptions::default())
                .unwrap()
        };
        let plain = fit(&[View::CENTRE]);
        let nme = |r: &smirk::pipeline::Reconstruction| {
            smirk::eval::nme(&r.landmarks_mp_image, &pts, idx).unwrap()
        };
        let base = nme(&plain);
        // One view alone, off the main crop: its read, re-framed, fits about as well (+0.01
        // on average here; with the moves' re-framing the wrong way round, +0.034).
        let at = |zoom, dx, dy| View { zoom, dx, dy };
        let mut sum = 0.0;
        for v in [
            at(0.93, 0.0, 0.0),
            at(1.07, 0.0, 0.0),
            at(1.0, 0.02, 0.0),
            at(1.0, 0.0, -0.02),
        ] {
            let r = fit(&[v]);
            assert_eq!(r.crop, plain.crop, "the main crop is reported");
            let e = nme(&r);
            eprintln!("{name}: NME {base:.4} of the crop, {e:.4} of the view {v:?} alone");
            assert!(e < base + 0.05 && e < 0.1, "{v:?}: {e} vs {base}");
            sum += e;
        }
        assert!(sum / 4.0 < base + 0.02, "mean NME {} vs {base}", sum / 4.0);
        // The preset of five: the mean of those reads; the centre alone is the plain read.
        let five = fit(&View::preset(5).unwrap());
        let e5 = nme(&five);
        eprintln!("{name}: NME {e5:.4} with five views");
        assert!(e5 < 0.1 && five.params != plain.params);
        assert_eq!(fit(&[View::CENTRE]).params, plain.params);
    }
    // Without landmarks the views are read for the self-crop's last read.
    let (photo, _) = london("smiling_front_002_08.jpg");
    smirk.set_views(&View::preset(5).unwrap()).unwrap();
    let r = smirk
        .reconstruct(&photo, &FaceHint::default(), MaskOptions::default())
        .unwrap();
    assert!(r.params.cam.iter().all(|c| c.is_finite()));
    assert!(smirk.set_views(&[]).is_err());
    assert_eq!(smirk.views().len(), 5, "a refused set keeps the views");
}

//! Renderer, masking and pixel transfer against the official SMIRK fixtures
//! (`shared/reference/render_ref.npz`, see `render_ref.md` for what each array is and the
//! tolerances used here).
//!
//! Shared files are found under `$SMIRK_SHARED`, else `CARGO_MANIFEST_DIR/../shared`.

#![cfg(not(target_arch = "wasm32"))]

mod common;

use std::collections::BTreeMap;
use std::sync::OnceLock;
use std::time::Instant;

use burn::tensor::{Device, Tensor, TensorData};
use common::{assets, f32s, flame, flame_data, npz, params, to_vec};
use rand_chacha::ChaCha8Rng;
use rand_core::SeedableRng;
use smirk::camera::{self, CROP_SIZE};
use smirk::image::mask::{self, MaskingNoise, MeshSamples, PixelPoint};
use smirk::io::NdArray;
use smirk::params::FlameParams;
use smirk::render;

// ---------------------------------------------------------------------------------------------
// Test data. Everything the tests read from files goes through this section.
// ---------------------------------------------------------------------------------------------

/// Mesh topology and SMIRK masks the fixtures were made with.
struct TestInputs {
    faces: Vec<[u32; 3]>,
    face_vertex_mask: Vec<u32>,
    triangle_masks: BTreeMap<String, Vec<u32>>,
    /// FLAME mesh of each row's second expression (8 x V x 3): render_ref.npz stores only its
    /// render and points, so it is recomputed (our FLAME layer, validated against `vertices`).
    vertices_2: Vec<f32>,
}

/// Topology from the synthetic FLAME model, masks from the SMIRK assets (both through the
/// library's own loaders), and the second-expression mesh from our FLAME layer with
/// render_ref's shape / pose / eyelid parameters and `expression_params_2` / `jaw_params_2`.
/// Loaded once per test binary.
fn test_inputs() -> &'static TestInputs {
    static INPUTS: OnceLock<TestInputs> = OnceLock::new();
    INPUTS.get_or_init(|| {
        let device = Device::default();
        let r = render_ref();
        let t2 = |k: &str| {
            let s = &r[k].shape;
            Tensor::<2>::from_data(TensorData::new(f32s(&r, k), [s[0], s[1]]), &device)
        };
        let model = flame(&device);
        let p1 = params(&r, &device);
        // Our FLAME must reproduce the fixture's first-expression mesh before its second
        // expression is trusted.
        let v1 = to_vec(model.forward(&p1).unwrap().vertices);
        let err = v1
            .iter()
            .zip(f32s(&r, "vertices"))
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(
            err < 1e-5,
            "FLAME disagrees with render_ref vertices by {err}"
        );
        let p2 = FlameParams {
            expression: t2("expression_params_2"),
            jaw: t2("jaw_params_2"),
            ..p1
        };
        let vertices_2 = to_vec(model.forward(&p2).unwrap().vertices);
        let a = assets();
        TestInputs {
            faces: flame_data().faces.clone(),
            face_vertex_mask: a.vertex_masks["face"].clone(),
            triangle_masks: a.triangle_masks.clone(),
            vertices_2,
        }
    })
}

/// The official fixtures.
fn render_ref() -> BTreeMap<String, NdArray> {
    npz("render_ref.npz")
}

fn i64s(a: &BTreeMap<String, NdArray>, k: &str) -> Vec<i64> {
    a.get(k)
        .unwrap_or_else(|| panic!("fixture has no {k}"))
        .to_i64()
        .unwrap()
}

// ---------------------------------------------------------------------------------------------

const V: usize = 5023;
const ROWS: usize = 8;
const N_PIX: usize = CROP_SIZE * CROP_SIZE;
const N_SAMPLES: usize = 501;

fn row<T: Clone>(a: &[T], r: usize, len: usize) -> &[T] {
    &a[r * len..(r + 1) * len]
}

/// The render comparison of `reference/render_ref.md`: coverage on ≥ 99.5% of the union, interior values within 2e-3 on ≥ 99.5%.
fn compare_render(name: &str, ours: &render::Render, ref_img: &[f32], ref_mask: &[f32]) {
    let (mut union, mut agree, mut both, mut close) = (0usize, 0usize, 0usize, 0usize);
    let mut worst = 0.0f32;
    for k in 0..N_PIX {
        let (a, b) = (ours.mask[k] > 0.5, ref_mask[k] > 0.5);
        if a || b {
            union += 1;
            agree += (a == b) as usize;
        }
        if a && b {
            both += 1;
            let d = (0..3)
                .map(|c| (ours.image[c * N_PIX + k] - ref_img[c * N_PIX + k]).abs())
                .fold(0.0, f32::max);
            worst = worst.max(d);
            close += (d <= 2e-3) as usize;
        }
    }
    let cov = agree as f64 / union as f64;
    let int = close as f64 / both as f64;
    println!(
        "{name}: coverage {cov:.5} of {union} px, interior {int:.5} of {both} px, max |diff| {worst:.2e}"
    );
    assert!(union > 1000, "{name}: nearly empty render");
    assert!(cov >= 0.995, "{name}: coverage agreement {cov}");
    assert!(int >= 0.995, "{name}: interior agreement {int}");
}

#[test]
fn projection_matches_transformed_vertices() {
    let r = render_ref();
    let (verts, tv, cam) = (
        f32s(&r, "vertices"),
        f32s(&r, "transformed_vertices"),
        f32s(&r, "cam"),
    );
    for i in 0..ROWS {
        let c = [cam[3 * i], cam[3 * i + 1], cam[3 * i + 2]];
        let ours = camera::project_vertices(row(&verts, i, 3 * V), c).unwrap();
        let max_ref = row(&tv, i, 3 * V)
            .iter()
            .fold(1.0f32, |m, v| m.max(v.abs()));
        let err = ours
            .iter()
            .zip(row(&tv, i, 3 * V))
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(err <= 1e-5 * max_ref, "row {i}: {err}");
    }
}

#[test]
fn render_matches_official() {
    let inputs = test_inputs();
    let r = render_ref();
    let (verts, tv) = (f32s(&r, "vertices"), f32s(&r, "transformed_vertices"));
    let (img, mask) = (f32s(&r, "rendered_img"), f32s(&r, "rendered_mask"));
    let tris = render::face_region_triangles(&inputs.faces, &inputs.face_vertex_mask);
    println!("face region: {} triangles", tris.len());
    for i in 0..ROWS {
        let t0 = Instant::now();
        let out = render::render(
            row(&tv, i, 3 * V),
            row(&verts, i, 3 * V),
            &inputs.faces,
            &tris,
            CROP_SIZE,
        )
        .unwrap();
        let dt = t0.elapsed();
        assert_eq!(out.image.len(), 3 * N_PIX);
        compare_render(
            &format!("row {i} ({dt:.1?})"),
            &out,
            row(&img, i, 3 * N_PIX),
            row(&mask, i, N_PIX),
        );
        // Consistency of the outputs among themselves.
        let drawn: std::collections::HashSet<u32> = tris.iter().copied().collect();
        for k in 0..N_PIX {
            if out.mask[k] > 0.0 {
                assert!(out.pix_to_face[k] >= 0 && drawn.contains(&(out.pix_to_face[k] as u32)));
                // Σb = area / (area + 1e-8): just under 1, visibly so on tiny triangles.
                let sum: f32 = out.bary[k].iter().sum();
                assert!(
                    out.bary[k].iter().all(|&b| b > 0.0) && sum <= 1.0 + 1e-3 && sum > 0.5,
                    "{sum}"
                );
            }
        }
    }
}

#[test]
fn second_expression_render_matches_official() {
    let inputs = test_inputs();
    let r = render_ref();
    let (cam, img) = (f32s(&r, "cam"), f32s(&r, "rendered_img_2"));
    let tris = render::face_region_triangles(&inputs.faces, &inputs.face_vertex_mask);
    for i in 0..ROWS {
        let c = [cam[3 * i], cam[3 * i + 1], cam[3 * i + 2]];
        let model = row(&inputs.vertices_2, i, 3 * V);
        let screen = camera::project_vertices(model, c).unwrap();
        let out = render::render(&screen, model, &inputs.faces, &tris, CROP_SIZE).unwrap();
        let ref_mask: Vec<f32> = (0..N_PIX)
            .map(|k| {
                if (0..3).any(|ch| img[(i * 3 + ch) * N_PIX + k] != 0.0) {
                    1.0
                } else {
                    0.0
                }
            })
            .collect();
        compare_render(
            &format!("row {i}, 2nd expression"),
            &out,
            row(&img, i, 3 * N_PIX),
            &ref_mask,
        );
    }
}

#[test]
fn sampling_weights_match_official() {
    let inputs = test_inputs();
    let r = render_ref();
    let (tv, ref_w) = (
        f32s(&r, "transformed_vertices"),
        f32s(&r, "sampling_weights"),
    );
    let nf = inputs.faces.len();
    let region = mask::region_weights(&inputs.triangle_masks, nf).unwrap();
    for i in 0..ROWS {
        let w = mask::sampling_weights(row(&tv, i, 3 * V), &inputs.faces, &region).unwrap();
        let rw = row(&ref_w, i, nf);
        let scale = rw.iter().fold(0.0f32, |m, v| m.max(v.abs()));
        let mut bad = 0;
        for (k, (a, b)) in w.iter().zip(rw).enumerate() {
            if (a - b).abs() > 1e-5 * b.abs().max(1e-3 * scale) {
                bad += 1;
                println!(
                    "row {i} face {k}: ours {a:e} ref {b:e} region {}",
                    region[k]
                );
            }
        }
        assert_eq!(bad, 0, "row {i}: {bad} weights differ");
    }
}

/// Continuous pixel coordinates of samples, to excuse truncation right at an integer.
fn continuous_points(screen: &[f32], faces: &[[u32; 3]], s: &MeshSamples) -> Vec<[f32; 3]> {
    s.faces
        .iter()
        .zip(&s.bary)
        .map(|(&t, b)| {
            let f = faces[t as usize];
            let mut p = [0.0f32; 3];
            for c in 0..3 {
                for d in 0..3 {
                    p[d] += screen[3 * f[c] as usize + d] * b[c];
                }
            }
            p.map(|u| camera::ndc_to_pixel(u, CROP_SIZE))
        })
        .collect()
}

fn compare_points(name: &str, ours: &[PixelPoint], refp: &[i64], cont: &[[f32; 3]]) {
    for (k, p) in ours.iter().enumerate() {
        let got = [p.x as i64, p.y as i64, p.z];
        for d in 0..3 {
            let want = refp[3 * k + d];
            if got[d] != want {
                let c = cont[k][d];
                assert!(
                    (c - c.round()).abs() < 1e-4 && (got[d] - want).abs() == 1,
                    "{name} point {k}[{d}]: ours {} ref {want} (continuous {c})",
                    got[d]
                );
            }
        }
    }
}

fn samples(r: &BTreeMap<String, NdArray>, i: usize) -> MeshSamples {
    let (idx, bary) = (
        i64s(r, "sampled_faces_indices"),
        f32s(r, "barycentric_coords"),
    );
    MeshSamples {
        faces: row(&idx, i, N_SAMPLES).iter().map(|&f| f as u32).collect(),
        bary: row(&bary, i, 3 * N_SAMPLES)
            .chunks_exact(3)
            .map(|b| [b[0], b[1], b[2]])
            .collect(),
    }
}

#[test]
fn points_and_transfer_match_official() {
    let inputs = test_inputs();
    let r = render_ref();
    let (tv, cam, image) = (
        f32s(&r, "transformed_vertices"),
        f32s(&r, "cam"),
        f32s(&r, "image"),
    );
    let (np1, np2, transferred) = (
        i64s(&r, "npoints"),
        i64s(&r, "npoints_2"),
        f32s(&r, "transferred"),
    );
    for i in 0..ROWS {
        let s = samples(&r, i);
        let screen = row(&tv, i, 3 * V);
        let p1 = mask::locate_points(screen, &inputs.faces, &s, CROP_SIZE).unwrap();
        compare_points(
            &format!("row {i} npoints"),
            &p1,
            row(&np1, i, 3 * N_SAMPLES),
            &continuous_points(screen, &inputs.faces, &s),
        );

        let c = [cam[3 * i], cam[3 * i + 1], cam[3 * i + 2]];
        let screen2 = camera::project_vertices(row(&inputs.vertices_2, i, 3 * V), c).unwrap();
        let p2 = mask::locate_points(&screen2, &inputs.faces, &s, CROP_SIZE).unwrap();
        compare_points(
            &format!("row {i} npoints_2"),
            &p2,
            row(&np2, i, 3 * N_SAMPLES),
            &continuous_points(&screen2, &inputs.faces, &s),
        );

        // Transfer with the official points: exact at every target point, zero elsewhere.
        let to_points = |a: &[i64]| -> Vec<PixelPoint> {
            a.chunks_exact(3)
                .map(|p| PixelPoint {
                    x: p[0] as usize,
                    y: p[1] as usize,
                    z: p[2],
                })
                .collect()
        };
        let (f, t) = (
            to_points(row(&np1, i, 3 * N_SAMPLES)),
            to_points(row(&np2, i, 3 * N_SAMPLES)),
        );
        let out = mask::transfer_pixels(&image, CROP_SIZE, &f, &t).unwrap();
        let refimg = row(&transferred, i, 3 * N_PIX);
        let differ = out.iter().zip(refimg).filter(|(a, b)| a != b).count();
        assert_eq!(differ, 0, "row {i}: transferred differs in {differ} values");
    }
}

#[test]
fn hull_mask_matches_official() {
    let r = render_ref();
    let (lm, hull) = (f32s(&r, "landmarks_mp_px"), f32s(&r, "hull_mask"));
    for i in 0..ROWS {
        let pts: Vec<[f32; 2]> = row(&lm, i, 2 * 105)
            .chunks_exact(2)
            .map(|p| [p[0], p[1]])
            .collect();
        let ours = mask::hull_mask(&pts, CROP_SIZE).unwrap();
        let refm = row(&hull, i, N_PIX);
        let differ = ours.iter().zip(refm).filter(|(a, b)| a != b).count();
        let frac = 1.0 - differ as f64 / N_PIX as f64;
        println!("row {i}: hull mask equal on {frac:.5} ({differ} px differ)");
        assert!(frac >= 0.995, "row {i}: {frac}");
    }
}

#[test]
fn masked_image_matches_official() {
    let inputs = test_inputs();
    let r = render_ref();
    let (image, hull, rmask, tv) = (
        f32s(&r, "image"),
        f32s(&r, "hull_mask"),
        f32s(&r, "rendered_mask"),
        f32s(&r, "transformed_vertices"),
    );
    let (lm, verts, masked, np1) = (
        f32s(&r, "landmarks_mp_px"),
        f32s(&r, "vertices"),
        f32s(&r, "masked_img"),
        i64s(&r, "npoints"),
    );
    let tris = render::face_region_triangles(&inputs.faces, &inputs.face_vertex_mask);
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    for i in 0..ROWS {
        let pts: Vec<PixelPoint> = row(&np1, i, 3 * N_SAMPLES)
            .chunks_exact(3)
            .map(|p| PixelPoint {
                x: p[0] as usize,
                y: p[1] as usize,
                z: p[2],
            })
            .collect();
        let extra = mask::transfer_pixels(&image, CROP_SIZE, &pts, &pts).unwrap();
        let refimg = row(&masked, i, 3 * N_PIX);
        // (a) From the official hull and render masks: isolates dilation and compositing.
        let mask = mask::face_hole_mask(
            row(&hull, i, N_PIX),
            row(&rmask, i, N_PIX),
            CROP_SIZE,
            mask::DILATION_RADIUS,
        )
        .unwrap();
        let ours = mask::masked_image(
            &image,
            &mask,
            &extra,
            CROP_SIZE,
            MaskingNoise::NONE,
            &mut rng,
        )
        .unwrap();
        let differ = ours.iter().zip(refimg).filter(|(a, b)| a != b).count();
        assert_eq!(
            differ, 0,
            "row {i}: masked image from the official masks differs in {differ} values"
        );
        // (b) End to end from our own hull mask and render.
        let lmk: Vec<[f32; 2]> = row(&lm, i, 2 * 105)
            .chunks_exact(2)
            .map(|p| [p[0], p[1]])
            .collect();
        let hull_ours = mask::hull_mask(&lmk, CROP_SIZE).unwrap();
        let rend = render::render(
            row(&tv, i, 3 * V),
            row(&verts, i, 3 * V),
            &inputs.faces,
            &tris,
            CROP_SIZE,
        )
        .unwrap();
        let mask =
            mask::face_hole_mask(&hull_ours, &rend.mask, CROP_SIZE, mask::DILATION_RADIUS).unwrap();
        let ours = mask::masked_image(
            &image,
            &mask,
            &extra,
            CROP_SIZE,
            MaskingNoise::NONE,
            &mut rng,
        )
        .unwrap();
        let equal_px = (0..N_PIX)
            .filter(|&k| (0..3).all(|c| ours[c * N_PIX + k] == refimg[c * N_PIX + k]))
            .count();
        let frac = equal_px as f64 / N_PIX as f64;
        println!("row {i}: end-to-end masked image equal on {frac:.5}");
        assert!(frac >= 0.995, "row {i}: {frac}");
    }
}

#[test]
fn sampled_points_land_on_weighted_triangles() {
    let inputs = test_inputs();
    let r = render_ref();
    let tv = f32s(&r, "transformed_vertices");
    let region = mask::region_weights(&inputs.triangle_masks, inputs.faces.len()).unwrap();
    let w = mask::sampling_weights(row(&tv, 3, 3 * V), &inputs.faces, &region).unwrap();
    let n = mask::num_sample_points(mask::MASK_RATIO, CROP_SIZE);
    let mut rng = ChaCha8Rng::seed_from_u64(42);
    let s = mask::sample_mesh_points(&w, n, &mut rng).unwrap();
    assert_eq!(s.faces.len(), N_SAMPLES);
    assert!(s.faces.iter().all(|&f| w[f as usize] > 0.0));
    let p = mask::locate_points(row(&tv, 3, 3 * V), &inputs.faces, &s, CROP_SIZE).unwrap();
    assert!(p.iter().all(|q| q.x < CROP_SIZE && q.y < CROP_SIZE));
}

#[test]
fn render_speed() {
    let inputs = test_inputs();
    let r = render_ref();
    let (verts, tv) = (f32s(&r, "vertices"), f32s(&r, "transformed_vertices"));
    let all: Vec<u32> = (0..inputs.faces.len() as u32).collect();
    let t0 = Instant::now();
    let reps = 5;
    for _ in 0..reps {
        render::render(
            row(&tv, 3, 3 * V),
            row(&verts, 3, 3 * V),
            &inputs.faces,
            &all,
            CROP_SIZE,
        )
        .unwrap();
    }
    let per = t0.elapsed() / reps;
    println!(
        "full mesh ({} triangles) at {CROP_SIZE}²: {per:.2?} per render",
        all.len()
    );
    // Loose bound so that unoptimised test builds pass too; release builds take a few ms.
    assert!(per.as_secs_f64() < 2.0);
}

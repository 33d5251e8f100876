//! The GPU rasterizer (`src/render/gpu/`, feature `wgpu`) against the CPU rasterizer and the
//! official render fixtures (`render_ref.npz`), with the tolerances of `render_ref.md`: coverage
//! agreeing on ≥ 99.5% of the union of covered pixels, and on pixels covered by both, values
//! within 2e-3 on ≥ 99.5% of them. Natively on burn's own wgpu device (lavapipe in CI:
//! `scripts/test-wgpu.sh`).

#![cfg(all(feature = "wgpu", not(target_arch = "wasm32")))]

mod common;

use std::sync::OnceLock;
use std::time::Instant;

use burn::tensor::Device;
use common::{assets, f32s, flame_data, npz, shared};

use burn::tensor::wgpu::wgpu;
use smirk::camera::CROP_SIZE;
use smirk::io::image::RgbImage;
use smirk::model::bundle::{Bundle, Provenance, Storage};
use smirk::model::flame::FlameConfig;
use smirk::model::weights::checkpoint;
use smirk::pipeline::{FaceHint, MaskOptions, Smirk};
use smirk::render::gpu::GpuRenderer;
use smirk::render::{self, Render};

const V: usize = 5023;
const ROWS: usize = 8;
const N_PIX: usize = CROP_SIZE * CROP_SIZE;

/// burn's wgpu runtime and one renderer on its device and queue, shared as in the browser.
fn gpu_runtime() -> &'static (Device, GpuRenderer) {
    &gpu_setup().0
}

/// [`gpu_runtime`] and the adapter its device came from.
fn gpu_setup() -> &'static ((Device, GpuRenderer), wgpu::Adapter) {
    static R: OnceLock<((Device, GpuRenderer), wgpu::Adapter)> = OnceLock::new();
    R.get_or_init(|| {
        let (device, setup) = Device::wgpu_options()
            .init_with_setup()
            .expect("a wgpu adapter (lavapipe: mesa-vulkan-drivers)");
        println!("adapter: {:?}", setup.adapter.get_info());
        let r = block(GpuRenderer::new(setup.device, setup.queue)).unwrap();
        ((device, r), setup.adapter)
    })
}

fn renderer() -> &'static GpuRenderer {
    &gpu_runtime().1
}

fn block<T>(f: impl std::future::Future<Output = T>) -> T {
    burn::tensor::try_read_sync(f).expect("native futures complete")
}

fn gpu(screen: &[f32], model: &[f32], tris: &[u32], size: usize) -> Render {
    block(renderer().render(screen, model, &flame_data().faces, tris, size)).unwrap()
}

fn row<T>(a: &[T], r: usize, len: usize) -> &[T] {
    &a[r * len..(r + 1) * len]
}

/// (coverage agreement over the union, interior agreement within 2e-3, max interior diff).
fn agreement(a_img: &[f32], a_mask: &[f32], b_img: &[f32], b_mask: &[f32]) -> (f64, f64, f32) {
    let (mut union, mut agree, mut both, mut close) = (0usize, 0usize, 0usize, 0usize);
    let mut worst = 0.0f32;
    for k in 0..N_PIX {
        let (a, b) = (a_mask[k] > 0.5, b_mask[k] > 0.5);
        if a || b {
            union += 1;
            agree += (a == b) as usize;
        }
        if a && b {
            both += 1;
            let d = (0..3)
                .map(|c| (a_img[c * N_PIX + k] - b_img[c * N_PIX + k]).abs())
                .fold(0.0, f32::max);
            worst = worst.max(d);
            close += (d <= 2e-3) as usize;
        }
    }
    assert!(union > 1000, "nearly empty render");
    (
        agree as f64 / union as f64,
        close as f64 / both as f64,
        worst,
    )
}

fn face_triangles() -> Vec<u32> {
    render::face_region_triangles(&flame_data().faces, &assets().vertex_masks["face"])
}

#[test]
fn gpu_render_matches_cpu_render_and_official() {
    let r = npz("render_ref.npz");
    let (verts, tv) = (f32s(&r, "vertices"), f32s(&r, "transformed_vertices"));
    let (img, mask) = (f32s(&r, "rendered_img"), f32s(&r, "rendered_mask"));
    let tris = face_triangles();
    for i in 0..ROWS {
        let (screen, model) = (row(&tv, i, 3 * V), row(&verts, i, 3 * V));
        let t0 = Instant::now();
        let g = gpu(screen, model, &tris, CROP_SIZE);
        let dt = t0.elapsed();
        let c = render::render(screen, model, &flame_data().faces, &tris, CROP_SIZE).unwrap();
        let (cov, int, worst) = agreement(&g.image, &g.mask, &c.image, &c.mask);
        println!(
            "row {i} ({dt:.1?}): vs CPU coverage {cov:.5}, interior {int:.5}, max {worst:.2e}"
        );
        assert!(cov >= 0.995 && int >= 0.995, "row {i} vs CPU");
        let (cov, int, worst) = agreement(
            &g.image,
            &g.mask,
            row(&img, i, 3 * N_PIX),
            row(&mask, i, N_PIX),
        );
        println!("row {i}: vs official coverage {cov:.5}, interior {int:.5}, max {worst:.2e}");
        assert!(cov >= 0.995 && int >= 0.995, "row {i} vs official");
        // Where both cover a pixel they see the same triangle, nearly always, with the same
        // barycentrics to the hardware's sub-pixel vertex snapping (1e-3 on ≥ 99.5%).
        let (mut both, mut same, mut near) = (0usize, 0usize, 0usize);
        for k in 0..N_PIX {
            if g.pix_to_face[k] >= 0 && c.pix_to_face[k] >= 0 {
                both += 1;
                if g.pix_to_face[k] == c.pix_to_face[k] {
                    same += 1;
                    let d = (0..3)
                        .map(|m| (g.bary[k][m] - c.bary[k][m]).abs())
                        .fold(0.0f32, f32::max);
                    near += (d < 1e-3) as usize;
                }
            }
            assert_eq!(g.mask[k] > 0.0, g.pix_to_face[k] >= 0 && g.image[k] != 0.0);
        }
        println!("row {i}: same triangle on {same} of {both}, barycentrics within 1e-3 on {near}");
        assert!(
            near as f64 >= 0.995 * same as f64,
            "row {i}: {near} of {same}"
        );
        assert!(
            same as f64 >= 0.995 * both as f64,
            "row {i}: {same} of {both}"
        );
    }
}

#[test]
fn gpu_render_of_odd_sizes_and_empty_meshes() {
    let r = npz("render_ref.npz");
    let (verts, tv) = (f32s(&r, "vertices"), f32s(&r, "transformed_vertices"));
    let (screen, model) = (row(&tv, 3, 3 * V), row(&verts, 3, 3 * V));
    let tris = face_triangles();
    // 100 px: rows of 400 and 1600 bytes, padded to 512 and 1792 in the readback.
    let g = gpu(screen, model, &tris, 100);
    let c = render::render(screen, model, &flame_data().faces, &tris, 100).unwrap();
    let covered_g = g.mask.iter().filter(|&&m| m > 0.0).count();
    let covered_c = c.mask.iter().filter(|&&m| m > 0.0).count();
    let differ = g.mask.iter().zip(&c.mask).filter(|(a, b)| a != b).count();
    println!("100 px: {covered_g} vs {covered_c} covered, {differ} differ");
    assert!(
        covered_c > 500 && differ * 100 <= covered_c,
        "{differ} of {covered_c}"
    );
    let empty = gpu(screen, model, &[], CROP_SIZE);
    assert!(empty.mask.iter().all(|&m| m == 0.0) && empty.pix_to_face.iter().all(|&f| f < 0));
    // Bad input is an error, as on the CPU.
    let faces = &flame_data().faces;
    assert!(block(renderer().render(&screen[..9], model, faces, &tris, 64)).is_err());
    assert!(block(renderer().render(screen, model, faces, &[u32::MAX], 64)).is_err());
    assert!(block(renderer().render(screen, model, faces, &tris, 0)).is_err());
}

/// The render handed to burn on the GPU (`render_to_tensor`: a GPU copy into a burn-wgpu
/// tensor's buffer, rows padded) holds exactly the value the readback gives, at 224 (rows of
/// 3584 bytes, no padding), at 100 (1600 padded to 1792) and with nothing drawn.
#[test]
fn gpu_render_to_a_burn_tensor_is_the_read_back_render() {
    let (device, r) = gpu_runtime();
    let rr = npz("render_ref.npz");
    let (verts, tv) = (f32s(&rr, "vertices"), f32s(&rr, "transformed_vertices"));
    let (screen, model) = (row(&tv, 5, 3 * V), row(&verts, 5, 3 * V));
    let faces = &flame_data().faces;
    let tris = face_triangles();
    for (size, tris) in [(CROP_SIZE, &tris[..]), (100, &tris[..]), (64, &[][..])] {
        let (value, drawn) =
            block(r.render_to_tensor(screen, model, faces, tris, size, device)).unwrap();
        assert_eq!(value.dims(), [1, 1, size, size]);
        // A burn op on it before anything is read: the tensor is usable on the device.
        let doubled: Vec<f32> = (value.clone() * 2.0).into_data().try_to_vec().unwrap();
        let value: Vec<f32> = value.into_data().try_to_vec().unwrap();
        let read = block(drawn.read()).unwrap();
        let plain = gpu(screen, model, tris, size);
        assert_eq!(read.image, plain.image, "{size} px: the draw's readback");
        assert_eq!(value, read.image[..size * size], "{size} px: the tensor");
        assert!(doubled.iter().zip(&value).all(|(d, v)| *d == 2.0 * v));
        let covered = read.mask.iter().filter(|&&m| m > 0.0).count();
        println!("{size} px: the tensor matches the readback ({covered} covered)");
        assert_eq!(covered > 0, !tris.is_empty());
    }
}

/// Largest |a − b|, and the number of elements that differ at all.
fn diff(a: &[f32], b: &[f32]) -> (f32, usize) {
    assert_eq!(a.len(), b.len());
    let worst = a
        .iter()
        .zip(b)
        .map(|(p, q)| (p - q).abs())
        .fold(0.0, f32::max);
    (worst, a.iter().zip(b).filter(|(p, q)| p != q).count())
}

fn mean_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(p, q)| (p - q).abs()).sum::<f32>() / a.len() as f32
}

/// The browser's WebGPU arrangement natively: networks on burn-wgpu, FLAME on the CPU, the GPU
/// rasterizer on burn's device, the render handed to the translator on the GPU — against the
/// same rasterizer with the networks on the CPU (the render read back, masked on the host,
/// uploaded: the same translator input exactly) and against the whole pipeline on the CPU.
#[test]
fn pipeline_with_the_gpu_rasterizer_matches_the_cpu_pipeline() {
    let cpu = Device::flex();
    let (wgpu, r) = gpu_runtime();
    let net = checkpoint::load(&shared("reference/smirk_random.pt"), &cpu).unwrap();
    let p = Provenance::default();
    let b = Bundle::new(
        flame_data().clone(),
        assets().clone(),
        Some(&net),
        Storage::F32,
        (p.clone(), p, None),
        FlameConfig::default(),
    )
    .unwrap();
    let on_cpu = Smirk::from_bundle(&b, &cpu).unwrap();
    let on_host = Smirk::from_bundle(&b, &cpu)
        .unwrap()
        .with_gpu_render(r.clone());
    let on_gpu = Smirk::from_bundle_split(&b, wgpu, &cpu)
        .unwrap()
        .with_gpu_render(r.clone());
    let img =
        RgbImage::decode(&std::fs::read(shared("assets/smirk/samples/test_image2.png")).unwrap())
            .unwrap();
    // Landmarks (a synthetic 478-point ellipse, as tests/pipeline.rs uses): one crop, no
    // self-crop to amplify backend rounding.
    let landmarks = (0..478)
        .map(|i| {
            let t = i as f32 / 478.0 * std::f32::consts::TAU;
            [128.0 + 60.0 * t.cos(), 120.0 + 80.0 * t.sin()]
        })
        .collect();
    let hint = FaceHint {
        landmarks: Some(landmarks),
        bbox: None,
    };
    let a = on_cpu
        .reconstruct(&img, &hint, MaskOptions::default())
        .unwrap();
    let t0 = Instant::now();
    let g = block(on_gpu.reconstruct_async(&img, &hint, MaskOptions::default())).unwrap();
    println!(
        "GPU pipeline: {:.1?} ({:?})",
        t0.elapsed(),
        g.timings.stages
    );
    // burn-wgpu against flex: the encoder parity tests' 2e-4.
    for (what, x, y) in [
        ("expression", &g.params.expression, &a.params.expression),
        ("cam", &g.params.cam, &a.params.cam),
        ("pose", &g.params.pose, &a.params.pose),
    ] {
        common::assert_close(what, x, y, 2e-4);
    }
    let (cov, int, worst) = agreement(
        &g.posed.render.image,
        &g.posed.render.mask,
        &a.posed.render.image,
        &a.posed.render.mask,
    );
    println!(
        "reconstruction render vs the CPU pipeline's: coverage {cov:.5}, interior {int:.5}, max {worst:.2e}"
    );
    // The rasterizers on the same mesh: the render_ref tolerances.
    let c = render::render(
        &g.posed.screen_vertices,
        &g.posed.vertices,
        &flame_data().faces,
        &face_triangles(),
        CROP_SIZE,
    )
    .unwrap();
    let (cov, int, worst) = agreement(
        &g.posed.render.image,
        &g.posed.render.mask,
        &c.image,
        &c.mask,
    );
    println!(
        "reconstruction render vs the CPU rasterizer on its mesh: coverage {cov:.5}, interior {int:.5}, max {worst:.2e}"
    );
    assert!(cov >= 0.995 && int >= 0.995);
    // The translator input against the CPU's: the masked photos differ only where the two
    // rasterizers' silhouettes do (and where sampled points moved with the encoder's rounding).
    let (gm, am) = (g.masked.as_ref().unwrap(), a.masked.as_ref().unwrap());
    let (worst, differ) = diff(gm, am);
    println!(
        "masked photo vs CPU: {differ} of {} values differ (max {worst:.2e})",
        gm.len()
    );
    assert!(differ * 200 <= gm.len(), "{differ}");
    let (ga, aa) = (g.synth.as_ref().unwrap(), a.synth.as_ref().unwrap());
    let (worst, _) = diff(ga, aa);
    let mean = mean_abs_diff(ga, aa);
    println!("re-render vs CPU: max |diff| {worst:.2e}, mean {mean:.2e}");
    assert!(mean < 1e-2, "{mean}");

    // The same rasterizer with the host handoff: the same parameters (the CPU encoder's), so
    // compare on its own parameters — restore from the GPU run's summary on both.
    let s = g.summary(&img, &[]);
    let gr = on_gpu.restore(&img, &s).unwrap();
    let hr = on_host.restore(&img, &s).unwrap();
    let cr = on_cpu.restore(&img, &s).unwrap();
    for changes in [0.0f32, 1.5] {
        let mut params = s.params.clone();
        params.jaw[0] += 0.1 * changes;
        params.expression[0] += changes;
        let ge = block(on_gpu.edit_async(&gr, &params, MaskOptions::default())).unwrap();
        let he = on_host.edit(&hr, &params, MaskOptions::default()).unwrap();
        assert_eq!(ge.posed.render.image, he.posed.render.image);
        assert_eq!(ge.posed.render.mask, he.posed.render.mask);
        let (worst, differ) = diff(&ge.masked, &he.masked);
        println!(
            "edit {changes}: masked photo on the device vs the host: {differ} differ (max {worst:.1e})"
        );
        assert_eq!(differ, 0, "the translator's masked input");
        common::assert_close(
            "edit re-render, device vs host handoff",
            &ge.synth,
            &he.synth,
            2e-4,
        );
        println!("edit {changes}: {:?}", ge.timings.stages);
        // Against the CPU path on the same parameters: the render within render_ref's
        // tolerances, and the masked photo differing only where the silhouettes do.
        let ce = on_cpu.edit(&cr, &params, MaskOptions::default()).unwrap();
        let (gp, cp) = (&ge.posed.render, &ce.posed.render);
        let (cov, int, _) = agreement(&gp.image, &gp.mask, &cp.image, &cp.mask);
        let n = CROP_SIZE * CROP_SIZE;
        let off_silhouette = (0..3 * n)
            .filter(|&i| ge.masked[i] != ce.masked[i] && gp.mask[i % n] == cp.mask[i % n])
            .count();
        let (worst, differ) = diff(&ge.masked, &ce.masked);
        let mean = mean_abs_diff(&ge.synth, &ce.synth);
        println!(
            "edit {changes} vs CPU: render coverage {cov:.5}, interior {int:.5}; masked photo {differ} values differ (max {worst:.2e}), {off_silhouette} off the silhouette difference; re-render mean |diff| {mean:.2e}"
        );
        assert!(cov >= 0.995 && int >= 0.995);
        assert_eq!(off_silhouette, 0);
        assert!(mean < 1e-2, "{mean}");
    }
}

/// A call that fails on the GPU while the device stays healthy is a `SmirkError::Backend` (what
/// the wasm API records as `gpuFailure` before the package moves to the CPU); bad input is
/// not; and the device and the renderer work on afterwards. Natively, on lavapipe — the wasm
/// side (`Engine::fail`, the package's fallback) needs a WebGPU device, which Node lacks.
#[test]
fn a_failed_gpu_call_is_a_backend_failure_and_the_device_works_on() {
    let (device, r) = gpu_runtime();
    let rr = npz("render_ref.npz");
    let (verts, tv) = (f32s(&rr, "vertices"), f32s(&rr, "transformed_vertices"));
    let (screen, model) = (row(&tv, 2, 3 * V), row(&verts, 2, 3 * V));
    let faces = &flame_data().faces;
    let tris = face_triangles();
    // A renderer on a wgpu device of its own drawing into a tensor of burn's: wgpu refuses
    // the copy (the buffer belongs to another device), the error scope reports it.
    // (A second device of the same adapter, so of the same wgpu instance.)
    let other = block(async {
        let (d, q) = gpu_setup()
            .1
            .request_device(&Default::default())
            .await
            .expect("a second device");
        GpuRenderer::new(d, q).await.unwrap()
    });
    let e = block(other.render_to_tensor(screen, model, faces, &tris, 64, device)).unwrap_err();
    println!("a renderer on another device: {e}");
    assert!(e.backend_failure().is_some(), "{e:?}");
    // Not a wgpu tensor at all.
    let e =
        block(r.render_to_tensor(screen, model, faces, &tris, 64, &Device::flex())).unwrap_err();
    assert!(e.backend_failure().is_some(), "{e:?}");
    // Bad input is not a GPU failure.
    let e = block(r.render_to_tensor(screen, model, faces, &tris, 0, device)).unwrap_err();
    assert!(e.backend_failure().is_none(), "{e:?}");
    let e = block(r.render(&screen[..9], model, faces, &tris, 64)).unwrap_err();
    assert!(e.backend_failure().is_none(), "{e:?}");
    // burn's device and the shared renderer are fine.
    let (value, drawn) =
        block(r.render_to_tensor(screen, model, faces, &tris, CROP_SIZE, device)).unwrap();
    let value: Vec<f32> = value.into_data().try_to_vec().unwrap();
    let read = block(drawn.read()).unwrap();
    assert_eq!(value, read.image[..N_PIX]);
    assert!(read.mask.iter().any(|&m| m > 0.0));
}

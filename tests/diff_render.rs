//! The differentiable renderer (`smirk::render::diff`): its forward pass against the exact CPU
//! render on the official fixture's meshes, its gradients against central finite differences
//! (screen-space positions through the barycentrics, model-space vertices through the normals),
//! and the gradient from an image loss back to FLAME's expression coefficients.
//!
//! Finite differences only make sense where visibility does not change: pixels whose
//! `pix_to_face` differs under any of the perturbations are left out of the loss (weight 0) for
//! both the analytic and the numerical gradient.

mod common;

use std::time::Instant;

use burn::tensor::{Device, Tensor, TensorData};
use common::{assets, f32s, flame, flame_data, npz, params, to_vec};
use smirk::camera::{self, CROP_SIZE};
use smirk::params::FlameParams;
use smirk::render;
use smirk::render::diff::{self, DiffRenderer};

const V: usize = 5023;
const ROWS: usize = 8;

/// Deterministic weights in [−1, 1): the random linear functional the losses use.
fn weights(len: usize, seed: u64) -> Vec<f32> {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..len)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
        })
        .collect()
}

fn t3(v: Vec<f32>, shape: [usize; 3], device: &Device) -> Tensor<3> {
    Tensor::from_data(TensorData::new(v, shape), device)
}

/// One mesh, one batch item: topology and both vertex sets (host, row-major V x 3).
struct Scene {
    faces: Vec<[u32; 3]>,
    tris: Vec<u32>,
    size: usize,
    screen: Vec<f32>,
    model: Vec<f32>,
}

impl Scene {
    fn nv(&self) -> usize {
        self.screen.len() / 3
    }

    /// Forward on the plain device: (image 3·S·S, pix_to_face).
    fn forward(&self, screen: &[f32], model: &[f32]) -> (Vec<f32>, Vec<i32>) {
        let device = Device::default();
        let nv = self.nv();
        let out = diff::render(
            t3(screen.to_vec(), [1, nv, 3], &device),
            t3(model.to_vec(), [1, nv, 3], &device),
            &self.faces,
            &self.tris,
            self.size,
        )
        .unwrap();
        (to_vec(out.image), out.pix_to_face)
    }

    /// Σ w · image in f64.
    fn loss(&self, screen: &[f32], model: &[f32], w: &[f32]) -> f64 {
        let (img, _) = self.forward(screen, model);
        img.iter().zip(w).map(|(&a, &b)| a as f64 * b as f64).sum()
    }

    /// d(Σ w · image) / d(screen, model) by autodiff.
    fn gradients(&self, w: &[f32]) -> (Vec<f32>, Vec<f32>) {
        let device = Device::default().autodiff();
        let nv = self.nv();
        let s = t3(self.screen.clone(), [1, nv, 3], &device).require_grad();
        let m = t3(self.model.clone(), [1, nv, 3], &device).require_grad();
        let out = diff::render(s.clone(), m.clone(), &self.faces, &self.tris, self.size).unwrap();
        let w = Tensor::<4>::from_data(
            TensorData::new(w.to_vec(), [1, 3, self.size, self.size]),
            &device,
        );
        let grads = (out.image * w).sum().backward();
        (
            to_vec(s.grad(&grads).unwrap()),
            to_vec(m.grad(&grads).unwrap()),
        )
    }

    /// Central differences of `Σ w · image` against autodiff for the given flat coordinates of
    /// the screen and model vertices; returns the worst relative error of each group.
    fn check(
        &self,
        screen_coords: &[usize],
        model_coords: &[usize],
        h_screen: f32,
        h_model: f32,
        seed: u64,
    ) -> (f32, f32) {
        let npix = self.size * self.size;
        let mut w = weights(3 * npix, seed);
        let (_, base) = self.forward(&self.screen, &self.model);
        let perturbed = |v: &[f32], k: usize, h: f32| {
            let (mut p, mut m) = (v.to_vec(), v.to_vec());
            p[k] += h;
            m[k] -= h;
            (p, m)
        };
        // Leave out every pixel whose visibility any screen perturbation changes.
        let mut excluded = vec![false; npix];
        for &k in screen_coords {
            let (p, m) = perturbed(&self.screen, k, h_screen);
            for s in [p, m] {
                let (_, f) = self.forward(&s, &self.model);
                for (e, (a, b)) in excluded.iter_mut().zip(f.iter().zip(&base)) {
                    *e |= a != b;
                }
            }
        }
        let covered = base.iter().filter(|&&t| t >= 0).count();
        let n_ex = excluded.iter().filter(|&&e| e).count();
        println!("{covered} px covered, {n_ex} left out (visibility changes)");
        assert!(n_ex * 20 < covered, "too many pixels change visibility");
        for c in 0..3 {
            for (k, &e) in excluded.iter().enumerate() {
                if e {
                    w[c * npix + k] = 0.0;
                }
            }
        }
        let (gs, gm) = self.gradients(&w);
        let mut worst = [0f32; 2];
        for (group, (coords, v, g, h)) in [
            (screen_coords, &self.screen, &gs, h_screen),
            (model_coords, &self.model, &gm, h_model),
        ]
        .into_iter()
        .enumerate()
        {
            let fd: Vec<f64> = coords
                .iter()
                .map(|&k| {
                    let (p, m) = perturbed(v, k, h);
                    let (lp, lm) = if group == 0 {
                        (
                            self.loss(&p, &self.model, &w),
                            self.loss(&m, &self.model, &w),
                        )
                    } else {
                        (
                            self.loss(&self.screen, &p, &w),
                            self.loss(&self.screen, &m, &w),
                        )
                    };
                    // The step actually taken in f32.
                    (lp - lm) / (p[k] as f64 - m[k] as f64)
                })
                .collect();
            let scale = fd.iter().fold(0f64, |a, b| a.max(b.abs()));
            assert!(scale > 0.0, "all finite differences are zero");
            for (&k, &f) in coords.iter().zip(&fd) {
                let a = g[k] as f64;
                let rel = (a - f).abs() / f.abs().max(0.05 * scale);
                let name = if group == 0 { "screen" } else { "model" };
                println!(
                    "{name} vertex {} [{}]: autodiff {a:+.6e} finite diff {f:+.6e} rel err {rel:.2e}",
                    k / 3,
                    k % 3
                );
                worst[group] = worst[group].max(rel as f32);
            }
        }
        worst
            .iter()
            .for_each(|e| assert!(*e <= 2e-2, "relative error {e:.3e} > 2e-2"));
        (worst[0], worst[1])
    }
}

/// A bumpy 4 x 4 grid (18 triangles) seen by an orthographic camera, at 48 x 48.
fn grid_scene() -> Scene {
    let n = 4;
    let mut model = Vec::new();
    for j in 0..n {
        for i in 0..n {
            let (x, y) = (
                -0.5 + i as f32 / 3.0 + 0.03 * ((i * 7 + j * 3) % 5) as f32,
                -0.5 + j as f32 / 3.0 + 0.02 * ((i * 5 + j) % 3) as f32,
            );
            model.extend_from_slice(&[x, y, 0.2 * (2.0 * x).cos() * (3.0 * y).cos()]);
        }
    }
    let mut faces = Vec::new();
    for j in 0..n - 1 {
        for i in 0..n - 1 {
            let v = |a: usize, b: usize| ((j + b) * n + i + a) as u32;
            faces.push([v(0, 0), v(1, 0), v(1, 1)]);
            faces.push([v(0, 0), v(1, 1), v(0, 1)]);
        }
    }
    let screen = camera::project_vertices(&model, [1.3, 0.04, -0.03]).unwrap();
    Scene {
        tris: (0..faces.len() as u32).collect(),
        faces,
        size: 48,
        screen,
        model,
    }
}

fn face_triangles() -> Vec<u32> {
    render::face_region_triangles(&flame_data().faces, &assets().vertex_masks["face"])
}

/// Row `i` of render_ref as a scene: FLAME vertices and their projection.
fn flame_scene(i: usize) -> Scene {
    let r = npz("render_ref.npz");
    let model = f32s(&r, "vertices")[i * 3 * V..(i + 1) * 3 * V].to_vec();
    let cam = f32s(&r, "cam");
    let screen =
        camera::project_vertices(&model, [cam[3 * i], cam[3 * i + 1], cam[3 * i + 2]]).unwrap();
    Scene {
        faces: flame_data().faces.clone(),
        tris: face_triangles(),
        size: CROP_SIZE,
        screen,
        model,
    }
}

#[test]
fn forward_matches_cpu_render() {
    let device = Device::default();
    let r = npz("render_ref.npz");
    let out = flame(&device).forward(&params(&r, &device)).unwrap();
    let cam = Tensor::<2>::from_data(TensorData::new(f32s(&r, "cam"), [ROWS, 3]), &device);
    let screen = camera::project_tensor(out.vertices.clone(), cam);
    let (sv, mv) = (to_vec(screen.clone()), to_vec(out.vertices.clone()));
    let (faces, tris) = (&flame_data().faces, face_triangles());
    let t0 = Instant::now();
    let d = diff::render(screen, out.vertices, faces, &tris, CROP_SIZE).unwrap();
    let (img, mask) = (to_vec(d.image), to_vec(d.mask));
    println!("8 x 224² forward: {:.1?}", t0.elapsed());
    let cams = f32s(&r, "cam");
    let n = CROP_SIZE * CROP_SIZE;
    let mut worst = 0f32;
    for i in 0..ROWS {
        let (s, m) = (
            &sv[i * 3 * V..(i + 1) * 3 * V],
            &mv[i * 3 * V..(i + 1) * 3 * V],
        );
        // project_tensor is project_vertices, bit for bit.
        let c = [cams[3 * i], cams[3 * i + 1], cams[3 * i + 2]];
        assert_eq!(s, &camera::project_vertices(m, c).unwrap()[..], "row {i}");
        let want = render::render(s, m, faces, &tris, CROP_SIZE).unwrap();
        assert_eq!(&d.pix_to_face[i * n..(i + 1) * n], &want.pix_to_face[..]);
        assert_eq!(&mask[i * n..(i + 1) * n], &want.mask[..], "row {i} mask");
        let covered = want.pix_to_face.iter().filter(|&&t| t >= 0).count();
        assert!(covered > 5000, "row {i}: {covered} px");
        let mut row_worst = 0f32;
        for ch in 0..3 {
            for k in 0..n {
                let (a, b) = (img[(i * 3 + ch) * n + k], want.image[ch * n + k]);
                if want.pix_to_face[k] < 0 {
                    assert_eq!(a, 0.0, "row {i} background pixel {k}");
                } else {
                    row_worst = row_worst.max((a - b).abs());
                }
            }
        }
        println!("row {i}: {covered} px covered, max |diff| {row_worst:.2e}");
        worst = worst.max(row_worst);
    }
    assert!(worst <= 1e-5, "max |diff| {worst:e}");
}

#[test]
fn gradients_on_a_small_mesh() {
    let scene = grid_scene();
    // Interior vertices 5, 6, 9, 10: x and y in screen space; z has no effect on barycentrics.
    let screen: Vec<usize> = [5, 6, 9, 10]
        .iter()
        .flat_map(|&v| [3 * v, 3 * v + 1])
        .collect();
    let model: Vec<usize> = [0usize, 5, 10]
        .iter()
        .flat_map(|&v| [3 * v, 3 * v + 1, 3 * v + 2])
        .collect();
    let (es, em) = scene.check(&screen, &model, 1e-3, 1e-3, 1);
    println!("small mesh: worst relative error screen {es:.2e}, model {em:.2e}");
    let w = weights(3 * 48 * 48, 2);
    let (gs, _) = scene.gradients(&w);
    assert!(
        (0..16).all(|v| gs[3 * v + 2] == 0.0),
        "screen depth has a gradient"
    );
}

#[test]
fn gradients_on_the_flame_mesh() {
    let scene = flame_scene(0);
    let (_, p2f) = scene.forward(&scene.screen, &scene.model);
    // Corners of the triangles seen at a few pixels across the face.
    let mut verts: Vec<usize> = [(112, 112), (95, 80), (130, 140), (150, 100)]
        .iter()
        .map(|&(i, j)| {
            let t = p2f[i * CROP_SIZE + j];
            assert!(t >= 0, "pixel ({i}, {j}) is background");
            scene.faces[t as usize][0] as usize
        })
        .collect();
    verts.dedup();
    let screen: Vec<usize> = verts.iter().flat_map(|&v| [3 * v, 3 * v + 1]).collect();
    let model: Vec<usize> = verts
        .iter()
        .flat_map(|&v| [3 * v, 3 * v + 1, 3 * v + 2])
        .collect();
    let (es, em) = scene.check(&screen, &model, 1e-3, 1e-4, 3);
    println!("FLAME mesh: worst relative error screen {es:.2e}, model {em:.2e}");
}

#[test]
fn gradient_reaches_the_expression() {
    let r = npz("render_ref.npz");
    let plain = Device::default();
    let ad = plain.clone().autodiff();
    let (faces, tris) = (&flame_data().faces, face_triangles());
    let cam = f32s(&r, "cam")[..3].to_vec();
    let exp0 = f32s(&r, "expression_params")[..50].to_vec();
    let first = |k: &str, device: &Device| {
        let s = &r[k].shape;
        Tensor::<2>::from_data(
            TensorData::new(f32s(&r, k)[..s[1]].to_vec(), [1, s[1]]),
            device,
        )
    };
    let params_with = |exp: Tensor<2>, device: &Device| FlameParams {
        shape: first("shape_params", device),
        expression: exp,
        pose: first("pose_params", device),
        jaw: first("jaw_params", device),
        eyelid: first("eyelid_params", device),
        neck: None,
        eyes: None,
    };
    let models = (flame(&plain), flame(&ad));
    let renderer = DiffRenderer::new(faces, &tris, V, &plain).unwrap();
    let renderer_ad = DiffRenderer::new(faces, &tris, V, &ad).unwrap();
    // Plain forward at an expression: (image, pix_to_face).
    let forward = |exp: &[f32]| {
        let e = Tensor::<2>::from_data(TensorData::new(exp.to_vec(), [1, 50]), &plain);
        let v = models.0.forward(&params_with(e, &plain)).unwrap().vertices;
        let c = Tensor::<2>::from_data(TensorData::new(cam.clone(), [1, 3]), &plain);
        let d = renderer
            .render(camera::project_tensor(v.clone(), c), v, CROP_SIZE)
            .unwrap();
        (to_vec(d.image), d.pix_to_face)
    };
    let npix = CROP_SIZE * CROP_SIZE;
    // Small steps: slivers at the silhouette make the render strongly non-linear in the vertices
    // (1e-2 already gives errors of several per cent there).
    let (coeffs, h) = ([0usize, 1, 2], 1e-3f32);
    let (_, base) = forward(&exp0);
    let steps: Vec<(Vec<f32>, Vec<f32>)> = coeffs
        .iter()
        .map(|&k| {
            let (mut p, mut m) = (exp0.clone(), exp0.clone());
            p[k] += h;
            m[k] -= h;
            (p, m)
        })
        .collect();
    let renders: Vec<_> = steps
        .iter()
        .map(|(p, m)| (forward(p), forward(m)))
        .collect();
    let mut w = weights(3 * npix, 5);
    let mut n_ex = 0;
    for q in 0..npix {
        if renders
            .iter()
            .any(|((_, fp), (_, fm))| fp[q] != base[q] || fm[q] != base[q])
        {
            n_ex += 1;
            for c in 0..3 {
                w[c * npix + q] = 0.0;
            }
        }
    }
    let covered = base.iter().filter(|&&t| t >= 0).count();
    println!("{covered} px covered, {n_ex} left out (visibility changes)");
    assert!(n_ex * 20 < covered);
    let dot = |img: &[f32]| -> f64 { img.iter().zip(&w).map(|(&a, &b)| a as f64 * b as f64).sum() };
    let fd: Vec<f64> = renders
        .iter()
        .zip(&steps)
        .zip(&coeffs)
        .map(|((((ip, _), (im, _)), (p, m)), &k)| (dot(ip) - dot(im)) / (p[k] as f64 - m[k] as f64))
        .collect();

    // Autodiff from the image loss to the expression coefficients, through FLAME and the camera.
    let exp = Tensor::<2>::from_data(TensorData::new(exp0, [1, 50]), &ad).require_grad();
    let t0 = Instant::now();
    let v = models
        .1
        .forward(&params_with(exp.clone(), &ad))
        .unwrap()
        .vertices;
    let c = Tensor::<2>::from_data(TensorData::new(cam.clone(), [1, 3]), &ad);
    let d = renderer_ad
        .render(camera::project_tensor(v.clone(), c), v, CROP_SIZE)
        .unwrap();
    let wt = Tensor::<4>::from_data(TensorData::new(w, [1, 3, CROP_SIZE, CROP_SIZE]), &ad);
    let grads = (d.image * wt).sum().backward();
    let g = to_vec(exp.grad(&grads).unwrap());
    println!("FLAME + render + backward: {:.1?}", t0.elapsed());
    let nonzero = g.iter().filter(|x| **x != 0.0).count();
    assert!(g.iter().all(|x| x.is_finite()));
    assert!(
        nonzero >= 40,
        "only {nonzero} of 50 coefficients get a gradient"
    );
    for (&k, &f) in coeffs.iter().zip(&fd) {
        let rel = (g[k] as f64 - f).abs() / f.abs();
        println!(
            "d loss / d expression[{k}]: autodiff {:+.6e} finite diff {f:+.6e} rel err {rel:.2e}",
            g[k]
        );
        assert!(rel <= 2e-2, "expression[{k}]: relative error {rel}");
    }
}

#[test]
fn speed_of_forward_and_backward() {
    let scene = flame_scene(3);
    let device = Device::default().autodiff();
    let renderer = DiffRenderer::new(&scene.faces, &scene.tris, V, &device).unwrap();
    let w = Tensor::<4>::from_data(
        TensorData::new(
            weights(3 * CROP_SIZE * CROP_SIZE, 9),
            [1, 3, CROP_SIZE, CROP_SIZE],
        ),
        &device,
    );
    let reps = 5;
    let mut best = f64::INFINITY;
    for _ in 0..reps {
        let s = t3(scene.screen.clone(), [1, V, 3], &device).require_grad();
        let m = t3(scene.model.clone(), [1, V, 3], &device).require_grad();
        let t0 = Instant::now();
        let d = renderer.render(s.clone(), m.clone(), CROP_SIZE).unwrap();
        let grads = (d.image * w.clone()).sum().backward();
        let gs = to_vec(s.grad(&grads).unwrap());
        let gm = to_vec(m.grad(&grads).unwrap());
        best = best.min(t0.elapsed().as_secs_f64());
        assert!(gs.iter().chain(&gm).any(|x| *x != 0.0));
    }
    println!(
        "one FLAME face at {CROP_SIZE}²: forward + backward {:.1} ms (best of {reps})",
        best * 1e3
    );
    assert!(best < 5.0);
}

#[test]
fn bad_input_is_an_error() {
    let device = Device::default();
    let faces = [[0u32, 1, 2]];
    let v = t3(vec![0.0; 9], [1, 3, 3], &device);
    assert!(
        diff::render(
            v.clone(),
            t3(vec![0.0; 6], [1, 2, 3], &device),
            &faces,
            &[0],
            8
        )
        .is_err()
    );
    assert!(diff::render(v.clone(), v.clone(), &faces, &[1], 8).is_err());
    assert!(diff::render(v.clone(), v.clone(), &faces, &[0], 0).is_err());
    let nan = t3(vec![f32::NAN; 9], [1, 3, 3], &device);
    assert!(diff::render(nan, v.clone(), &faces, &[0], 8).is_err());
    // A degenerate triangle draws nothing: zero image and mask, no error.
    let d = diff::render(v.clone(), v, &faces, &[0], 8).unwrap();
    assert!(to_vec(d.image).iter().all(|&x| x == 0.0));
    assert!(d.pix_to_face.iter().all(|&t| t < 0));
}

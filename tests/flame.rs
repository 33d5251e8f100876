//! FLAME layer against the official implementation (`reference/flame_ref.npz`) and against
//! independent checks (zero parameters give the template; the npz model gives the same mesh).

#![cfg(not(target_arch = "wasm32"))]

mod common;

use burn::tensor::Tensor;
use common::*;
use smirk::camera;
use smirk::io::{fs, load_flame};
use smirk::model::flame::{Flame, FlameConfig};
use smirk::params::FlameParams;

#[test]
fn matches_official_flame_layer() {
    let device = device();
    let r = npz("flame_ref.npz");
    let out = flame(&device).forward(&params(&r, &device)).unwrap();
    assert_close(
        "vertices",
        &to_vec(out.vertices.clone()),
        &f32s(&r, "vertices"),
        2e-6,
    );
    assert_close(
        "landmarks_fan",
        &to_vec(out.landmarks_fan),
        &f32s(&r, "landmarks_fan"),
        2e-6,
    );
    assert_close(
        "landmarks_fan_3d",
        &to_vec(out.landmarks_fan_3d),
        &f32s(&r, "landmarks_fan_3d"),
        2e-6,
    );
    assert_close(
        "landmarks_mp",
        &to_vec(out.landmarks_mp.clone()),
        &f32s(&r, "landmarks_mp"),
        2e-6,
    );

    // Screen-space projection with each row's camera (smirk::camera).
    let cam = f32s(&r, "cam");
    let verts = to_vec(out.vertices);
    let lmk = to_vec(out.landmarks_mp);
    let (v, l) = (5023 * 3, 105 * 3);
    let mut tv = Vec::new();
    let mut l2 = Vec::new();
    for b in 0..8 {
        let c = [cam[3 * b], cam[3 * b + 1], cam[3 * b + 2]];
        tv.extend(camera::project_vertices(&verts[b * v..(b + 1) * v], c).unwrap());
        let p = camera::project_vertices(&lmk[b * l..(b + 1) * l], c).unwrap();
        l2.extend(p.chunks(3).flat_map(|q| [q[0], q[1]]));
    }
    assert_close(
        "transformed_vertices",
        &tv,
        &f32s(&r, "transformed_vertices"),
        1e-5,
    );
    assert_close("landmarks_mp_2d", &l2, &f32s(&r, "landmarks_mp_2d"), 1e-5);
}

#[test]
fn zero_parameters_give_the_template() {
    let device = device();
    let z = |k| Tensor::<2>::zeros([1, k], &device);
    let p = FlameParams {
        shape: z(300),
        expression: z(50),
        pose: z(3),
        jaw: z(3),
        eyelid: z(2),
        neck: None,
        eyes: None,
    };
    let out = flame(&device).forward(&p).unwrap();
    let d = flame_data();
    // Rodrigues of 0 is I up to the 1e-8 offset: the mesh is the template to float precision.
    assert_close("template", &to_vec(out.vertices), &d.v_template, 1e-6);
}

#[test]
fn npz_model_gives_the_same_mesh() {
    let device = device();
    let r = npz("flame_ref.npz");
    let npz_model =
        load_flame(&fs::read(&shared("reference/flame_synthetic.npz")).unwrap()).unwrap();
    let a = Flame::new(&npz_model, assets(), FlameConfig::default(), &device).unwrap();
    let out = a.forward(&params(&r, &device)).unwrap();
    assert_close(
        "vertices from npz",
        &to_vec(out.vertices),
        &f32s(&r, "vertices"),
        2e-6,
    );
}

#[test]
fn bad_parameters_are_errors() {
    let device = device();
    let f = flame(&device);
    let z = |k| Tensor::<2>::zeros([2, k], &device);
    let good = FlameParams {
        shape: z(300),
        expression: z(50),
        pose: z(3),
        jaw: z(3),
        eyelid: z(2),
        neck: None,
        eyes: None,
    };
    // Fewer coefficients are zero-padded; more are refused.
    assert!(
        f.forward(&FlameParams {
            shape: z(10),
            expression: z(5),
            ..good.clone()
        })
        .is_ok()
    );
    let e = f
        .forward(&FlameParams {
            expression: z(51),
            ..good.clone()
        })
        .unwrap_err()
        .to_string();
    assert!(e.contains("expression_params"), "{e}");
    let e = f
        .forward(&FlameParams {
            jaw: z(2),
            ..good.clone()
        })
        .unwrap_err()
        .to_string();
    assert!(e.contains("jaw_params"), "{e}");
    // A model with fewer components than asked.
    let e = Flame::new(
        flame_data(),
        assets(),
        FlameConfig {
            n_shape: 301,
            n_exp: 50,
        },
        &device,
    )
    .unwrap_err();
    assert!(e.to_string().contains("301"), "{e}");
}

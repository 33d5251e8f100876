//! `smirk profile`: a folder's faces turned to large poses, with the landmarks and head poses
//! moved exactly, in the layout `smirk evaluate` reads.

#![cfg(not(target_arch = "wasm32"))]

mod common;

use std::path::Path;
use std::process::{Command, Output};

use common::*;
use smirk::io::{fs, read_npz};

fn smirk(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_smirk"))
        .args(args)
        .output()
        .expect("run smirk")
}

fn run(args: &[&str]) {
    let o = smirk(args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn profile_turns_a_folder_with_exact_landmarks_and_poses() {
    let data = shared("data/utkface");
    let out = scratch::dir("profile");
    run(&[
        "profile",
        "--data",
        s(&data),
        "--limit",
        "1",
        "--yaw=-30,0,30",
        "--out",
        s(&out),
    ]);
    let src = read_npz(&fs::read(&data.join("landmarks3d.npz")).unwrap()).unwrap();
    let got = read_npz(&fs::read(&out.join("landmarks3d.npz")).unwrap()).unwrap();
    let names = got["names"].to_strings().unwrap();
    assert_eq!(names.len(), 3);
    let (a, b) = (
        src["landmarks"].to_f32().unwrap(),
        got["landmarks"].to_f32().unwrap(),
    );
    // The unturned copy keeps the landmarks; turned ones move, and the yaw follows the turn.
    for j in 0..478 * 3 {
        assert!((b[478 * 3 + j] - a[j]).abs() < 1e-3, "value {j}");
    }
    assert!((0..478 * 3).any(|j| (b[j] - a[j]).abs() > 5.0));
    let (p0, p) = (
        src["head_pose_deg"].to_f32().unwrap(),
        got["head_pose_deg"].to_f32().unwrap(),
    );
    assert!((p[0] - (p0[0] + 30.0)).abs() < 1e-4 && (p[6] - (p0[0] - 30.0)).abs() < 1e-4);
    let flat = read_npz(&fs::read(&out.join("landmarks.npz")).unwrap()).unwrap();
    assert_eq!(flat["landmarks"].shape, [3, 478, 2]);
    for n in &names {
        let img =
            smirk::io::image::RgbImage::decode(&fs::read(&out.join("images").join(n)).unwrap())
                .unwrap();
        assert_eq!((img.width, img.height), (200, 200));
    }
    // A folder without 3D landmarks is an error naming the file.
    let o = smirk(&[
        "profile",
        "--data",
        s(&shared("data/wild")),
        "--out",
        s(&out),
    ]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && e.starts_with("error: ") && !e.contains("panicked"),
        "{e}"
    );
    assert!(e.contains("landmarks3d.npz"), "{e}");
}

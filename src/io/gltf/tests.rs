//! The GLB container and the checks on bad input, on one triangle.

use super::*;

fn triangle() -> (Vec<f32>, Vec<[u32; 3]>) {
    (
        vec![0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.5],
        vec![[0, 1, 2]],
    )
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(b[at..at + 4].try_into().unwrap())
}

#[test]
fn container_header_chunks_and_bounds() {
    let (p, t) = triangle();
    let targets = [MorphTarget {
        name: "up".into(),
        positions: vec![0.0, 0.0, 1.0, 0.0, 0.0, 2.0, 0.0, 0.0, -1.0],
    }];
    let mesh = Mesh {
        positions: &p,
        normals: None,
        triangles: &t,
        targets: &targets,
        weights: &[0.5],
    };
    let glb = to_glb(&Scene {
        name: "t",
        mesh,
        skin: None,
        animation: None,
    })
    .unwrap();
    assert_eq!(&glb[0..4], b"glTF");
    assert_eq!(u32_at(&glb, 4), 2);
    assert_eq!(u32_at(&glb, 8) as usize, glb.len());
    let json_len = u32_at(&glb, 12) as usize;
    assert_eq!(&glb[16..20], b"JSON");
    assert!(json_len.is_multiple_of(4));
    let json: serde_json::Value = serde_json::from_slice(&glb[20..20 + json_len]).unwrap();
    let bin_at = 20 + json_len;
    assert_eq!(&glb[bin_at + 4..bin_at + 8], b"BIN\0");
    assert_eq!(u32_at(&glb, bin_at) as usize, glb.len() - bin_at - 8);
    // 3 positions (36 bytes) + 3 indices (12) + 3 offsets (36).
    assert_eq!(json["buffers"][0]["byteLength"], 84);
    assert_eq!(
        json["accessors"][0]["min"],
        serde_json::json!([0.0, 0.0, 0.0])
    );
    assert_eq!(
        json["accessors"][0]["max"],
        serde_json::json!([1.0, 1.0, 0.5])
    );
    assert_eq!(
        json["accessors"][2]["min"],
        serde_json::json!([0.0, 0.0, -1.0])
    );
    assert_eq!(json["meshes"][0]["extras"]["targetNames"][0], "up");
    assert_eq!(json["meshes"][0]["weights"], serde_json::json!([0.5]));
}

#[test]
fn bad_input_is_an_error() {
    let (p, t) = triangle();
    let mesh = Mesh {
        positions: &p,
        normals: None,
        triangles: &t,
        targets: &[],
        weights: &[],
    };
    let ok = Scene {
        name: "t",
        mesh,
        skin: None,
        animation: None,
    };
    assert!(to_glb(&ok).is_ok());
    let nan = [f32::NAN; 9];
    let e = to_glb(&Scene {
        mesh: Mesh {
            positions: &nan,
            ..mesh
        },
        ..ok
    })
    .unwrap_err();
    assert!(e.to_string().contains("not finite"), "{e}");
    let far = [[0, 1, 3]];
    let e = to_glb(&Scene {
        mesh: Mesh {
            triangles: &far,
            ..mesh
        },
        ..ok
    })
    .unwrap_err();
    assert!(e.to_string().contains("out of range"), "{e}");
    let e = to_glb(&Scene {
        mesh: Mesh {
            weights: &[1.0],
            ..mesh
        },
        ..ok
    })
    .unwrap_err();
    assert!(e.to_string().contains("morph weights"), "{e}");
    let anim = Animation {
        times: vec![0.0, 0.0],
        ..Default::default()
    };
    let e = to_glb(&Scene {
        animation: Some(&anim),
        ..ok
    })
    .unwrap_err();
    assert!(e.to_string().contains("increasing"), "{e}");
    let skin = Skin {
        joints: vec![Joint {
            name: "a".into(),
            parent: Some(0),
            translation: [0.0; 3],
            rotation: [0.0, 0.0, 0.0, 1.0],
        }],
        inverse_bind: vec![[0.0; 16]],
        influences: vec![[0; 4]; 3],
        influence_weights: vec![[1.0, 0.0, 0.0, 0.0]; 3],
    };
    let e = to_glb(&Scene {
        skin: Some(&skin),
        ..ok
    })
    .unwrap_err();
    assert!(e.to_string().contains("parent"), "{e}");
}

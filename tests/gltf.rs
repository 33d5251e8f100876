//! The glTF export read back with the `gltf` crate's reader, posed with glTF's own semantics
//! (base + Σ wᵢ·targetᵢ, then linear blend skinning with the node transforms and inverse bind
//! matrices) and compared with the FLAME layer's forward pass: exact at rest, within a
//! derived bound with one joint rotated. On the synthetic FLAME fixture and the open default.
//!
//! With `SMIRK_GLTF_OUT` set, the open default's static and animated exports are written there
//! for the Khronos validator (`scripts/test-gltf.sh`).

mod common;

use smirk::io::model_data::{FlameData, SmirkAssets};
use smirk::model::bundle::Bundle;
use smirk::model::flame::rig::{GltfOptions, Rig};
use smirk::model::flame::{Flame, FlameConfig};
use smirk::params::FaceParams;

/// What a reader sees in the file.
struct Read {
    base: Vec<[f32; 3]>,
    targets: Vec<Vec<[f32; 3]>>,
    names: Vec<String>,
    weights: Vec<f32>,
    joints: Vec<[u16; 4]>,
    joint_weights: Vec<[f32; 4]>,
    /// Per joint node: parent, translation, rotation `[x, y, z, w]`; inverse bind matrix.
    nodes: Vec<(Option<usize>, [f32; 3], [f32; 4])>,
    ibm: Vec<[[f32; 4]; 4]>,
    /// Key times, morph weights per key, rotations per (joint, key).
    times: Vec<f32>,
    anim_weights: Vec<f32>,
    anim_rot: Vec<(usize, Vec<[f32; 4]>)>,
}

fn read(glb: &[u8]) -> Read {
    let g = gltf::Gltf::from_slice(glb).expect("the gltf crate parses and validates the file");
    let blob = g.blob.as_deref().expect("a BIN chunk");
    let mesh = g.meshes().next().unwrap();
    let prim = mesh.primitives().next().unwrap();
    let r = prim.reader(|_| Some(blob));
    let skin = g.skins().next().unwrap();
    let joint_nodes: Vec<usize> = skin.joints().map(|n| n.index()).collect();
    let mut nodes = vec![(None, [0.0; 3], [0.0, 0.0, 0.0, 1.0]); joint_nodes.len()];
    for n in g.nodes() {
        let (t, q, s) = n.transform().decomposed();
        assert_eq!(s, [1.0; 3]);
        if let Some(j) = joint_nodes.iter().position(|&x| x == n.index()) {
            nodes[j].1 = t;
            nodes[j].2 = q;
            for c in n.children() {
                let cj = joint_nodes.iter().position(|&x| x == c.index()).unwrap();
                nodes[cj].0 = Some(j);
            }
        }
    }
    let names: Vec<String> = mesh
        .extras()
        .as_ref()
        .map(|e| {
            let v: serde_json::Value = serde_json::from_str(e.get()).unwrap();
            serde_json::from_value(v["targetNames"].clone()).unwrap()
        })
        .unwrap_or_default();
    let (mut times, mut anim_weights, mut anim_rot) = (vec![], vec![], vec![]);
    if let Some(a) = g.animations().next() {
        for ch in a.channels() {
            let cr = ch.reader(|_| Some(blob));
            times = cr.read_inputs().unwrap().collect();
            match cr.read_outputs().unwrap() {
                gltf::animation::util::ReadOutputs::MorphTargetWeights(w) => {
                    anim_weights = w.into_f32().collect()
                }
                gltf::animation::util::ReadOutputs::Rotations(q) => {
                    let node = ch.target().node().index();
                    let j = joint_nodes.iter().position(|&x| x == node).unwrap();
                    anim_rot.push((j, q.into_f32().collect()));
                }
                _ => panic!("unexpected channel"),
            }
        }
    }
    Read {
        base: r.read_positions().unwrap().collect(),
        targets: r
            .read_morph_targets()
            .map(|(p, _, _)| p.unwrap().collect())
            .collect(),
        names,
        weights: mesh.weights().unwrap_or_default().to_vec(),
        joints: r.read_joints(0).unwrap().into_u16().collect(),
        joint_weights: r.read_weights(0).unwrap().into_f32().collect(),
        nodes,
        ibm: skin
            .reader(|_| Some(blob))
            .read_inverse_bind_matrices()
            .unwrap()
            .collect(),
        times,
        anim_weights,
        anim_rot,
    }
}

type M4 = [[f64; 4]; 4];

fn mul(a: &M4, b: &M4) -> M4 {
    std::array::from_fn(|i| std::array::from_fn(|j| (0..4).map(|k| a[i][k] * b[k][j]).sum()))
}

/// Row-major `T · R` of a node.
fn local(t: [f32; 3], q: [f32; 4]) -> M4 {
    let [x, y, z, w] = q.map(|v| v as f64);
    let mut m = [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - z * w),
            2.0 * (x * z + y * w),
            t[0] as f64,
        ],
        [
            2.0 * (x * y + z * w),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - x * w),
            t[1] as f64,
        ],
        [
            2.0 * (x * z - y * w),
            2.0 * (y * z + x * w),
            1.0 - 2.0 * (x * x + y * y),
            t[2] as f64,
        ],
        [0.0, 0.0, 0.0, 1.0],
    ];
    m[3][3] = 1.0;
    m
}

/// glTF's vertex positions for morph `weights` and joint `rotations`.
fn pose(r: &Read, weights: &[f32], rotations: &[[f32; 4]]) -> Vec<f32> {
    let mut global: Vec<M4> = Vec::new();
    for (j, (parent, t, _)) in r.nodes.iter().enumerate() {
        let l = local(*t, rotations[j]);
        global.push(match parent {
            Some(p) => mul(&global[*p], &l),
            None => l,
        });
    }
    // glTF stores the inverse bind matrices column-major: ibm[c][r].
    let joint_m: Vec<M4> = global
        .iter()
        .zip(&r.ibm)
        .map(|(g, ibm)| {
            mul(
                g,
                &std::array::from_fn(|i| std::array::from_fn(|j| ibm[j][i] as f64)),
            )
        })
        .collect();
    let mut out = Vec::with_capacity(r.base.len() * 3);
    for (v, b) in r.base.iter().enumerate() {
        let mut x: [f64; 3] = b.map(|c| c as f64);
        for (t, w) in r.targets.iter().zip(weights) {
            (0..3).for_each(|k| x[k] += *w as f64 * t[v][k] as f64);
        }
        let mut y = [0f64; 3];
        for (&j, &w) in r.joints[v].iter().zip(&r.joint_weights[v]) {
            let m = &joint_m[j as usize];
            for (i, yi) in y.iter_mut().enumerate() {
                *yi += w as f64 * (m[i][0] * x[0] + m[i][1] * x[1] + m[i][2] * x[2] + m[i][3]);
            }
        }
        out.extend(y.map(|c| c as f32));
    }
    out
}

fn flame_vertices(flame: &Flame, p: &FaceParams) -> Vec<f32> {
    let o = flame.forward(&p.to_flame(flame.device()).unwrap()).unwrap();
    common::to_vec(o.vertices)
}

/// Deterministic values in [−a, a].
fn noise(n: usize, a: f32, seed: u32) -> Vec<f32> {
    let mut s = seed.wrapping_mul(2654435761).wrapping_add(1);
    (0..n)
        .map(|_| {
            s = s.wrapping_mul(1664525).wrapping_add(1013904223);
            ((s >> 8) as f32 / (1 << 24) as f32 * 2.0 - 1.0) * a
        })
        .collect()
}

fn face(c: FlameConfig, seed: u32) -> FaceParams {
    FaceParams {
        shape: noise(c.n_shape, 1.5, seed),
        expression: noise(c.n_exp, 1.5, seed + 1),
        pose: vec![0.0; 3],
        jaw: vec![0.0; 3],
        eyelid: vec![0.7, 0.3],
        cam: vec![7.0, 0.0, 0.0],
    }
}

fn rodrigues(r: [f64; 3]) -> [[f64; 3]; 3] {
    let t = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
    if t == 0.0 {
        return [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    }
    let [x, y, z] = r.map(|v| v / t);
    let k = [[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]];
    let k2: [[f64; 3]; 3] =
        std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|m| k[i][m] * k[m][j]).sum()));
    std::array::from_fn(|i| {
        std::array::from_fn(|j| {
            (i == j) as u8 as f64 + t.sin() * k[i][j] + (1.0 - t.cos()) * k2[i][j]
        })
    })
}

/// Per-vertex bound on |glTF − FLAME| with joint `k` alone rotated by `r` (see the rig's
/// module doc): the pose-corrective offset p, plus 2 sin(θ/2) times what rotates differently
/// — the dropped skinning weight's share of the vertex's lever, the corrective, the eyelid
/// offset and the expression's shift of joint k — each weighted by the subtree's weight.
fn bound(
    data: &FlameData,
    a: &SmirkAssets,
    file: &Read,
    p: &FaceParams,
    k: usize,
    r: [f64; 3],
) -> Vec<f64> {
    let (v, j) = (data.num_vertices, data.num_joints);
    let kt = data.shape_total + data.exp_total;
    let np = 9 * (j - 1);
    let rot = rodrigues(r);
    let theta = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2]).sqrt();
    let lever = 2.0 * (theta / 2.0).sin();
    // Pose feature: (R_i − I) for joints 1.., row-major.
    let mut feat = vec![0f64; np];
    if k >= 1 {
        for a in 0..3 {
            for b in 0..3 {
                feat[(k - 1) * 9 + a * 3 + b] = rot[a][b] - (a == b) as u8 as f64;
            }
        }
    }
    let blend = |cols: &mut dyn Iterator<Item = (usize, f32)>| -> Vec<f64> {
        let mut x: Vec<f64> = data.v_template.iter().map(|&t| t as f64).collect();
        for (col, w) in cols {
            for (e, xe) in x.iter_mut().enumerate() {
                *xe += w as f64 * data.shapedirs[e * kt + col] as f64;
            }
        }
        x
    };
    let shaped = blend(&mut p.shape.iter().enumerate().map(|(i, &w)| (i, w)));
    let x = blend(
        &mut p.shape.iter().enumerate().map(|(i, &w)| (i, w)).chain(
            p.expression
                .iter()
                .enumerate()
                .map(|(i, &w)| (data.shape_total + i, w)),
        ),
    );
    let joint = |m: &[f64]| -> [f64; 3] {
        std::array::from_fn(|d| {
            (0..v)
                .map(|i| data.j_regressor[k * v + i] as f64 * m[i * 3 + d])
                .sum()
        })
    };
    let (jk, jk0) = (joint(&x), joint(&shaped));
    let shift =
        ((jk[0] - jk0[0]).powi(2) + (jk[1] - jk0[1]).powi(2) + (jk[2] - jk0[2]).powi(2)).sqrt();
    let in_sub = |mut i: usize| loop {
        if i == k {
            break true;
        }
        if i == 0 {
            break false;
        }
        i = data.parents[i] as usize;
    };
    let norm = |a: [f64; 3]| (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
    (0..v)
        .map(|i| {
            let pc: [f64; 3] = std::array::from_fn(|d| {
                (0..np)
                    .map(|q| feat[q] * data.posedirs[(i * 3 + d) * np + q] as f64)
                    .sum()
            });
            let lid: [f64; 3] = std::array::from_fn(|d| {
                p.eyelid[0] as f64 * a.l_eyelid[i * 3 + d] as f64
                    + p.eyelid[1] as f64 * a.r_eyelid[i * 3 + d] as f64
            });
            let w_flame: f64 = (0..j)
                .filter(|&q| in_sub(q))
                .map(|q| data.weights[i * j + q] as f64)
                .sum();
            let w_file: f64 = file.joints[i]
                .iter()
                .zip(&file.joint_weights[i])
                .filter(|(q, _)| in_sub(**q as usize))
                .map(|(_, w)| *w as f64)
                .sum();
            let arm = norm(std::array::from_fn(|d| x[i * 3 + d] - jk[d]));
            norm(pc)
                + lever
                    * ((w_flame - w_file).abs() * arm
                        + w_flame * norm(pc)
                        + w_file * (norm(lid) + shift))
        })
        .collect()
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs()))
}

/// The checks on one model: exact at rest, bounded with the jaw or the head turned.
fn check_model(data: &FlameData, assets: &SmirkAssets, c: FlameConfig, what: &str) {
    let device = burn::tensor::Device::default();
    let flame = Flame::new(data, assets, c, &device).unwrap();
    let rig = Rig::new(&flame).unwrap();
    let w_sums = data
        .weights
        .chunks_exact(data.num_joints)
        .map(|w| w.iter().sum::<f32>());
    assert!(
        w_sums.clone().all(|s| (s - 1.0).abs() < 1e-4),
        "{what}: LBS weights sum to one"
    );

    let p = face(c, 3);
    let file = read(&rig.glb(&p, &GltfOptions::default()).unwrap());
    assert_eq!(file.targets.len(), c.n_exp + 2);
    assert_eq!(file.names.last().unwrap(), "eyelid.1");
    let rest = vec![[0.0, 0.0, 0.0, 1.0]; file.nodes.len()];
    let ours = pose(&file, &file.weights, &rest);
    let want = flame_vertices(&flame, &p);
    let d = max_diff(&ours, &want);
    eprintln!("{what}: at rest, max |glTF − FLAME| = {d:.2e} m");
    assert!(d <= 1e-4, "{what}: at rest {d}");

    for (k, r, name) in [
        (2, [0.25, 0.04, -0.03], "jaw"),
        (0, [0.2, -0.3, 0.1], "global"),
    ] {
        let mut q = p.clone();
        let field = if k == 2 { &mut q.jaw } else { &mut q.pose };
        field.copy_from_slice(&r.map(|x| x as f32));
        let file = read(&rig.glb(&q, &GltfOptions::default()).unwrap());
        let rots: Vec<[f32; 4]> = file.nodes.iter().map(|n| n.2).collect();
        let ours = pose(&file, &file.weights, &rots);
        let want = flame_vertices(&flame, &q);
        let b = bound(data, assets, &file, &q, k, r);
        let (mut worst, mut ratio) = (0f64, 0f64);
        for i in 0..data.num_vertices {
            let e: f64 = (0..3)
                .map(|d| ((ours[i * 3 + d] - want[i * 3 + d]) as f64).powi(2))
                .sum::<f64>()
                .sqrt();
            worst = worst.max(e);
            ratio = ratio.max(e / (b[i] + 1e-4));
            assert!(
                e <= b[i] + 1e-4,
                "{what}, {name}: vertex {i} off by {e:.3e} > bound {:.3e}",
                b[i]
            );
        }
        let bmax = b.iter().cloned().fold(0.0, f64::max);
        eprintln!(
            "{what}, {name} turned: max |glTF − FLAME| = {worst:.2e} m, bound max {bmax:.2e} m, worst error/bound {ratio:.2}"
        );
    }

    // The strongest N targets, and the global pose left out.
    let opts = GltfOptions {
        targets: Some(5),
        global_pose: false,
    };
    let mut q = p.clone();
    q.pose = vec![0.3, 0.0, 0.0];
    let file = read(&rig.glb(&q, &opts).unwrap());
    assert_eq!(file.targets.len(), 7);
    assert_eq!(file.nodes[0].2, [0.0, 0.0, 0.0, 1.0]);
}

fn open_default() -> Bundle {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/smirk-open.bundle");
    Bundle::from_bytes(&common::read(&path)).unwrap()
}

#[test]
fn synthetic_flame_round_trips_through_gltf() {
    check_model(
        common::flame_data(),
        common::assets(),
        FlameConfig::default(),
        "synthetic FLAME",
    );
}

#[test]
fn open_default_round_trips_through_gltf() {
    let b = open_default();
    check_model(&b.flame, &b.assets, b.manifest.flame, "open default");
}

#[test]
fn animation_keys_pose_as_flame_at_rest() {
    let b = open_default();
    let c = b.manifest.flame;
    let flame = Flame::new(&b.flame, &b.assets, c, &burn::tensor::Device::default()).unwrap();
    let rig = Rig::new(&flame).unwrap();
    let base = face(c, 7);
    let frames: Vec<(f32, FaceParams)> = (0..4)
        .map(|k| {
            let mut p = base.clone();
            p.expression = noise(c.n_exp, 1.0, 20 + k);
            p.eyelid = vec![k as f32 / 4.0, 1.0 - k as f32 / 4.0];
            (k as f32 / 30.0, p)
        })
        .collect();
    let file = read(&rig.animated_glb(&frames, &GltfOptions::default()).unwrap());
    assert_eq!(file.times, [0.0, 1.0 / 30.0, 2.0 / 30.0, 3.0 / 30.0]);
    let n = file.targets.len();
    assert_eq!(file.anim_weights.len(), 4 * n);
    assert_eq!(
        file.anim_rot.iter().map(|r| r.0).collect::<Vec<_>>(),
        [0, 2]
    );
    let rest = vec![[0.0, 0.0, 0.0, 1.0]; file.nodes.len()];
    for (k, (_, p)) in frames.iter().enumerate() {
        let ours = pose(&file, &file.anim_weights[k * n..(k + 1) * n], &rest);
        let d = max_diff(&ours, &flame_vertices(&flame, p));
        assert!(d <= 1e-4, "key {k}: {d}");
    }

    // A video's rotations: each key's quaternion is the one of its axis-angle.
    let mut turned = frames.clone();
    turned[1].1.jaw = vec![0.2, 0.0, 0.0];
    let file = read(&rig.animated_glb(&turned, &GltfOptions::default()).unwrap());
    let jaw = &file.anim_rot.iter().find(|r| r.0 == 2).unwrap().1;
    assert!((jaw[1][0] - 0.1f32.sin()).abs() < 1e-6 && (jaw[1][3] - 0.1f32.cos()).abs() < 1e-6);
    assert_eq!(jaw[0], [0.0, 0.0, 0.0, 1.0]);

    if let Some(dir) = std::env::var_os("SMIRK_GLTF_OUT") {
        let dir = std::path::PathBuf::from(dir);
        std::fs::create_dir_all(&dir).unwrap();
        let anim = rig.animated_glb(&turned, &GltfOptions::default()).unwrap();
        std::fs::write(dir.join("animated.glb"), anim).unwrap();
        let one = rig
            .glb(
                &turned[1].1,
                &GltfOptions {
                    targets: Some(10),
                    ..Default::default()
                },
            )
            .unwrap();
        std::fs::write(dir.join("strongest10.glb"), one).unwrap();
    }
}

#[test]
fn bad_parameters_are_errors() {
    let b = open_default();
    let c = b.manifest.flame;
    let flame = Flame::new(&b.flame, &b.assets, c, &burn::tensor::Device::default()).unwrap();
    let rig = Rig::new(&flame).unwrap();
    let o = GltfOptions::default();
    let mut p = face(c, 1);
    p.expression.push(0.0);
    let e = rig.glb(&p, &o).unwrap_err().to_string();
    assert!(e.contains("expression"), "{e}");
    let mut p = face(c, 1);
    p.jaw = vec![0.0; 2];
    assert!(rig.glb(&p, &o).unwrap_err().to_string().contains("jaw"));
    let mut p = face(c, 1);
    p.expression[3] = f32::NAN;
    assert!(rig.glb(&p, &o).unwrap_err().to_string().contains("NaN"));
    assert!(rig.animated_glb(&[], &o).is_err());
    let p = face(c, 1);
    let e = rig
        .animated_glb(&[(0.1, p.clone()), (0.1, p.clone())], &o)
        .unwrap_err()
        .to_string();
    assert!(e.contains("increasing"), "{e}");
    let e = rig
        .animated_glb(&[(f32::NAN, p)], &o)
        .unwrap_err()
        .to_string();
    assert!(e.contains("finite"), "{e}");
}

/// The export's time on the open default (printed, not asserted: the budget is 5 ms).
#[test]
fn export_time_on_the_open_default() {
    let b = open_default();
    let flame = Flame::new(
        &b.flame,
        &b.assets,
        b.manifest.flame,
        &burn::tensor::Device::default(),
    )
    .unwrap();
    let t = std::time::Instant::now();
    let rig = Rig::new(&flame).unwrap();
    let built = t.elapsed();
    let p = face(b.manifest.flame, 2);
    let n = 50;
    let t = std::time::Instant::now();
    let mut bytes = 0;
    for _ in 0..n {
        bytes = rig.glb(&p, &GltfOptions::default()).unwrap().len();
    }
    let each = t.elapsed().as_secs_f64() * 1e3 / n as f64;
    eprintln!(
        "open default: Rig::new {:.2} ms, export {each:.3} ms each ({bytes} bytes)",
        built.as_secs_f64() * 1e3
    );
}

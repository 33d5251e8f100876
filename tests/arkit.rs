//! The ARKit blendshape map: the fit against known linear maps and a one-feature closed form,
//! the clamp, input checks, the bundle and params.json round trips.

mod common;

use rand_chacha::ChaCha8Rng;
use rand_core::{RngCore, SeedableRng};

use smirk::model::arkit::{ARKIT_NAMES, ArkitMap, Blendshapes, Features};
use smirk::model::bundle::Bundle;
use smirk::params::FaceParams;
use smirk::pipeline::{Smirk, Summary};

fn uniform(rng: &mut ChaCha8Rng, lo: f32, hi: f32) -> f32 {
    lo + (hi - lo) * (rng.next_u32() as f32 / u32::MAX as f32)
}

fn random_params(rng: &mut ChaCha8Rng, n_exp: usize) -> FaceParams {
    FaceParams {
        shape: vec![0.0; 4],
        expression: (0..n_exp).map(|_| uniform(rng, -2.0, 2.0)).collect(),
        pose: vec![0.0; 3],
        jaw: vec![
            uniform(rng, -0.05, 0.3),
            uniform(rng, -0.1, 0.1),
            uniform(rng, -0.1, 0.1),
        ],
        eyelid: vec![uniform(rng, 0.0, 1.0), uniform(rng, 0.0, 1.0)],
        cam: vec![8.0, 0.0, 0.0],
    }
}

fn names(k: usize) -> Vec<String> {
    ARKIT_NAMES[..k].iter().map(|s| s.to_string()).collect()
}

/// `k` names' scores of `params` under weights `w` (names x features), unclamped.
fn apply(w: &[f64], f: Features, n_exp: usize, params: &[FaceParams], k: usize) -> Vec<Vec<f32>> {
    params
        .iter()
        .map(|p| {
            let x = f.of(n_exp, p).unwrap();
            (0..k)
                .map(|c| {
                    x.iter()
                        .zip(&w[c * x.len()..(c + 1) * x.len()])
                        .map(|(a, b)| a * b)
                        .sum::<f64>() as f32
                })
                .collect()
        })
        .collect()
}

#[test]
fn the_fit_recovers_a_known_linear_map_without_ridge() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let (n_exp, k) = (10, 6);
    for f in [Features::Linear, Features::Parts] {
        let d = f.len(n_exp);
        let w: Vec<f64> = (0..k * d)
            .map(|_| uniform(&mut rng, -0.2, 0.2) as f64)
            .collect();
        let params: Vec<FaceParams> = (0..400).map(|_| random_params(&mut rng, n_exp)).collect();
        let scores = apply(&w, f, n_exp, &params, k);
        let map = ArkitMap::fit(&params, &scores, &names(k), f, 0.0).unwrap();
        assert_eq!(map.names(), names(k).as_slice());
        for c in 0..k {
            for (j, (got, want)) in map.row(c).iter().zip(&w[c * d..(c + 1) * d]).enumerate() {
                assert!(
                    (*got as f64 - want).abs() < 1e-4,
                    "{f:?} name {c} feature {j}: {got} vs {want}"
                );
            }
        }
    }
}

#[test]
fn a_ridge_shrinks_one_feature_as_the_closed_form_says() {
    // Only expression[0] varies: the slope is cov(x, y) / (var(x) (1 + ridge)) and the
    // intercept puts the fit through the means.
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut params = Vec::new();
    let mut y = Vec::new();
    for _ in 0..200 {
        let mut p = random_params(&mut rng, 1);
        (p.jaw, p.eyelid) = (vec![0.1, 0.0, 0.0], vec![0.5, 0.5]);
        y.push(vec![
            0.3 * p.expression[0] + 0.2 + uniform(&mut rng, -0.05, 0.05),
        ]);
        params.push(p);
    }
    let x: Vec<f64> = params.iter().map(|p| p.expression[0] as f64).collect();
    let yy: Vec<f64> = y.iter().map(|r| r[0] as f64).collect();
    let n = x.len() as f64;
    let (mx, my) = (x.iter().sum::<f64>() / n, yy.iter().sum::<f64>() / n);
    let cov = x
        .iter()
        .zip(&yy)
        .map(|(a, b)| (a - mx) * (b - my))
        .sum::<f64>()
        / n;
    let var = x.iter().map(|a| (a - mx).powi(2)).sum::<f64>() / n;
    let ridge = 0.5;
    let slope = cov / (var * (1.0 + ridge));
    let map = ArkitMap::fit(&params, &y, &names(1), Features::Linear, ridge).unwrap();
    let row = map.row(0);
    assert!(
        (row[0] as f64 - slope).abs() < 1e-5,
        "{} vs {slope}",
        row[0]
    );
    // jaw and eyelid were constant: no weight; the bias last.
    assert!(row[1..6].iter().all(|&v| v == 0.0), "{row:?}");
    assert!((row[6] as f64 - (my - slope * mx)).abs() < 1e-5);
}

#[test]
fn scores_are_clamped_to_the_unit_interval() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let (n_exp, k) = (4, 3);
    let d = Features::Linear.len(n_exp);
    // Steep maps that leave [0, 1] for most faces.
    let w: Vec<f64> = (0..k * d)
        .map(|_| uniform(&mut rng, -3.0, 3.0) as f64)
        .collect();
    let params: Vec<FaceParams> = (0..100).map(|_| random_params(&mut rng, n_exp)).collect();
    let raw = apply(&w, Features::Linear, n_exp, &params, k);
    let map = ArkitMap::fit(&params, &raw, &names(k), Features::Linear, 0.0).unwrap();
    let (mut below, mut above) = (0, 0);
    for (p, r) in params.iter().zip(&raw) {
        let s = map.scores(p).unwrap();
        for (got, want) in s.iter().zip(r) {
            assert!((0.0..=1.0).contains(got));
            assert!((got - want.clamp(0.0, 1.0)).abs() < 1e-3, "{got} vs {want}");
            below += (*want < 0.0) as usize;
            above += (*want > 1.0) as usize;
        }
    }
    assert!(
        below > 0 && above > 0,
        "the test should leave the interval both ways"
    );
}

#[test]
fn wrong_input_lengths_and_bad_fits_are_clear_errors() {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let params: Vec<FaceParams> = (0..50).map(|_| random_params(&mut rng, 5)).collect();
    let y: Vec<Vec<f32>> = params.iter().map(|p| vec![p.expression[0]]).collect();
    let map = ArkitMap::fit(&params, &y, &names(1), Features::Linear, 0.01).unwrap();
    let mut p = params[0].clone();
    p.expression.push(0.0);
    let e = map.scores(&p).unwrap_err().to_string();
    assert!(
        e.contains("expression") && e.contains("5 values") && e.contains("6"),
        "{e}"
    );
    let mut p = params[0].clone();
    p.jaw.pop();
    let e = map.scores(&p).unwrap_err().to_string();
    assert!(e.contains("jaw") && e.contains("3 values"), "{e}");
    let mut p = params[0].clone();
    p.eyelid = vec![];
    assert!(map.scores(&p).unwrap_err().to_string().contains("eyelid"));
    let mut p = params[0].clone();
    p.expression[1] = f32::NAN;
    assert!(map.scores(&p).unwrap_err().to_string().contains("finite"));
    // The fit's own checks.
    assert!(ArkitMap::fit(&[], &[], &names(1), Features::Linear, 0.0).is_err());
    let e = ArkitMap::fit(&params, &y[..10], &names(1), Features::Linear, 0.0).unwrap_err();
    assert!(e.to_string().contains("50 rows"), "{e}");
    let e = ArkitMap::fit(&params, &y, &names(2), Features::Linear, 0.0).unwrap_err();
    assert!(e.to_string().contains("photo 0"), "{e}");
    assert!(ArkitMap::fit(&params, &y, &names(1), Features::Linear, -1.0).is_err());
    // Fewer photos than features and no ridge: collinear.
    let e = ArkitMap::fit(&params[..4], &y[..4], &names(1), Features::Linear, 0.0).unwrap_err();
    assert!(e.to_string().contains("collinear"), "{e}");
    assert!(ArkitMap::fit(&params[..4], &y[..4], &names(1), Features::Linear, 0.1).is_ok());
}

fn open_bundle_bytes() -> Vec<u8> {
    std::fs::read(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/assets/smirk-open.bundle"
    ))
    .unwrap()
}

/// A map for the open bundle's parameters (its expression length), from random faces.
fn map_for(n_exp: usize) -> ArkitMap {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let params: Vec<FaceParams> = (0..300).map(|_| random_params(&mut rng, n_exp)).collect();
    let y: Vec<Vec<f32>> = params
        .iter()
        .map(|p| {
            (0..52)
                .map(|c| 0.5 + 0.1 * p.expression[c % n_exp])
                .collect()
        })
        .collect();
    ArkitMap::fit(&params, &y, &names(52), Features::Linear, 0.01)
        .unwrap()
        .with_notes("test")
}

#[test]
fn the_bundle_keeps_the_map_and_old_bundles_have_none() {
    let bytes = open_bundle_bytes();
    let mut b = Bundle::from_bytes(&bytes).unwrap();
    let device = burn::tensor::Device::default();
    let n_exp = b.manifest.flame.n_exp;
    // A bundle written without the map has no `arkit` key, as those of older versions.
    b.manifest.arkit = None;
    let old_bytes = b.to_bytes().unwrap();
    let header_len = u64::from_le_bytes(old_bytes[..8].try_into().unwrap()) as usize;
    let header = String::from_utf8_lossy(&old_bytes[8..8 + header_len]);
    assert!(header.contains("smirk.manifest") && !header.contains("arkit"));
    let plain = Bundle::from_bytes(&old_bytes).unwrap();
    assert!(plain.manifest.arkit.is_none());
    let old = Smirk::from_bundle(&plain, &device).unwrap();
    assert!(old.blendshapes(&map_for(n_exp).example()).is_none());
    let map = map_for(n_exp);
    b.manifest.arkit = Some(map.clone());
    let again = Bundle::from_bytes(&b.to_bytes().unwrap()).unwrap();
    assert_eq!(again.manifest.arkit.as_ref(), Some(&map));
    assert_eq!(again.manifest.arkit.as_ref().unwrap().notes(), "test");
    assert_eq!(again.weights, b.weights);
    let smirk = Smirk::from_bundle(&again, &device).unwrap();
    let p = map.example();
    let named = smirk.blendshapes(&p).unwrap().unwrap();
    assert_eq!(named.0.len(), 52);
    assert_eq!(named.0[24].0, "jawOpen");
    assert_eq!(named.get("jawOpen"), Some(map.scores(&p).unwrap()[24]));
    // A map whose weights do not match its names is refused on reading.
    let mut manifest = serde_json::to_value(&again.manifest).unwrap();
    manifest["arkit"]["weights"].as_array_mut().unwrap().pop();
    b.manifest = serde_json::from_value(manifest).unwrap();
    let e = Bundle::from_bytes(&b.to_bytes().unwrap()).unwrap_err();
    assert!(e.to_string().contains("arkit"), "{e}");
}

trait Example {
    /// A face with the map's input lengths.
    fn example(&self) -> FaceParams;
}

impl Example for ArkitMap {
    fn example(&self) -> FaceParams {
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        random_params(&mut rng, self.n_exp())
    }
}

#[test]
fn scores_take_well_under_five_milliseconds() {
    let map = map_for(50);
    let p = map.example();
    let t = std::time::Instant::now();
    let runs = 2000;
    for _ in 0..runs {
        std::hint::black_box(map.scores(std::hint::black_box(&p)).unwrap());
    }
    let each = t.elapsed().as_secs_f64() / runs as f64;
    eprintln!("scores: {:.2} µs each", each * 1e6);
    assert!(each < 5e-3, "{each} s");
}

fn summary(blendshapes: Option<Blendshapes>) -> Summary {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let mut s: Summary = serde_json::from_str(&minimal_json()).unwrap();
    s.params = random_params(&mut rng, 3);
    s.landmarks_mp_image = vec![[1.0, 2.0]; 3];
    s.landmarks_mp_indices = vec![1, 2, 3];
    s.hull_points = vec![[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]];
    s.blendshapes = blendshapes;
    s
}

/// A params.json as older versions wrote it: no `blendshapes`.
fn minimal_json() -> String {
    serde_json::json!({
        "shape": [0.0], "expression": [0.0], "pose": [0.0, 0.0, 0.0], "jaw": [0.0, 0.0, 0.0],
        "eyelid": [0.0, 0.0], "cam": [8.0, 0.0, 0.0],
        "crop_transform": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        "image_size": [64, 48], "landmarks_mp_image": [], "landmarks_mp_indices": [],
        "hull_points": [],
    })
    .to_string()
}

#[test]
fn params_json_round_trips_with_and_without_blendshapes() {
    let old: Summary = serde_json::from_str(&minimal_json()).unwrap();
    assert!(old.blendshapes.is_none());
    let without = summary(None);
    let json = serde_json::to_string(&without).unwrap();
    assert!(!json.contains("blendshapes"), "{json}");
    assert_eq!(serde_json::from_str::<Summary>(&json).unwrap(), without);
    // Out of alphabetical order on purpose: the order written is the order read.
    let scores = Blendshapes(vec![
        ("jawOpen".into(), 0.25),
        ("browDownLeft".into(), 0.0),
        ("eyeBlinkRight".into(), 1.0),
    ]);
    let with = summary(Some(scores.clone()));
    let json = serde_json::to_string_pretty(&with).unwrap();
    let v: serde_json::Value = serde_json::from_str(&json).unwrap();
    assert_eq!(v["blendshapes"]["jawOpen"], 0.25);
    let back: Summary = serde_json::from_str(&json).unwrap();
    assert_eq!(back, with);
    assert_eq!(back.blendshapes.unwrap().0, scores.0);
    assert!(serde_json::from_str::<Summary>(&json.replace("0.25", "\"x\"")).is_err());
}

fn smirk_cli(args: &[&str]) -> std::process::Output {
    std::process::Command::new(env!("CARGO_BIN_EXE_smirk"))
        .args(args)
        .output()
        .unwrap()
}

#[test]
fn the_command_fits_a_bundle_that_reconstruct_reports_and_refuses_the_held_out_set() {
    let dir = smirk_test_support::dir("arkit-cli");
    let out = dir.join("fitted.bundle");
    let data = shared_path("data/expressions");
    let o = smirk_cli(&[
        "blendshapes",
        "--data",
        &data,
        "--limit",
        "40",
        "--folds",
        "2",
        "--ridge",
        "0.1",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let log = String::from_utf8_lossy(&o.stderr);
    assert!(
        log.contains("40 photos read") && log.contains("jawOpen"),
        "{log}"
    );
    let b = Bundle::from_bytes(&std::fs::read(&out).unwrap()).unwrap();
    let map = b.manifest.arkit.as_ref().expect("a map");
    assert_eq!(map.names().len(), 52);
    let rec = dir.join("rec");
    let o = smirk_cli(&[
        "reconstruct",
        "--bundle",
        out.to_str().unwrap(),
        "--image",
        &shared_path("assets/smirk/samples/test_image2.png"),
        "--out",
        rec.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s: Summary =
        serde_json::from_slice(&std::fs::read(rec.join("params.json")).unwrap()).unwrap();
    let scores = s.blendshapes.expect("blendshapes in params.json");
    assert_eq!(scores.0.len(), 52);
    assert!(scores.0.iter().all(|(_, v)| (0.0..=1.0).contains(v)));
    assert_eq!(
        scores.0.iter().map(|(n, _)| n.as_str()).collect::<Vec<_>>(),
        ARKIT_NAMES
    );
    let o = smirk_cli(&[
        "blendshapes",
        "--data",
        &shared_path("data/wild"),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("held out"));
}

/// A path under `../shared` (or `$SMIRK_SHARED`) as a command-line argument.
fn shared_path(p: &str) -> String {
    common::shared(p).display().to_string()
}

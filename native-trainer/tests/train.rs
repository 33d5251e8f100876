//! The trainer end to end on a handful of `../shared/data` photos at 64 px: losses fall, a
//! resumed run follows the uninterrupted one exactly, and the exported bundle loads in the
//! library and reconstructs a photo. Plus gradient flow of the losses.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use burn::tensor::Device;
use smirk::io::fs;
use smirk::io::image::RgbImage;
use smirk::model::bundle::{Bundle, Provenance, Storage};
use smirk::pipeline::{FaceHint, MaskOptions, Smirk};
use smirk_trainer::config::Config;
use smirk_trainer::run::Run;

mod common;
use common::{shared, write_model_bundle};

fn tmp(name: &str) -> PathBuf {
    common::tmp("train", name)
}

/// A bundle of the synthetic FLAME model and SMIRK's assets, no weights; one per test (the
/// tests run in parallel threads, and one writing the file while another reads it fails).
fn model_bundle() -> PathBuf {
    let test = std::thread::current()
        .name()
        .unwrap_or("main")
        .replace(':', "_");
    let p = tmp(&format!("model-{test}")).join("model.bundle");
    write_model_bundle(&p);
    p
}

fn config(model: &Path, out: &Path, iterations: u64) -> Config {
    let text =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/tiny.toml"))
            .unwrap();
    let london = shared("data/london").display().to_string();
    Config::from_toml(&text)
        .unwrap()
        .with_overrides(&[
            format!("model={:?}", model.display().to_string()),
            format!("output_dir={:?}", out.display().to_string()),
            format!("train.iterations={iterations}"),
            "train.save_every=0".into(),
            "train.validate_every=0".into(),
        ])
        .map(|mut c| {
            c.data.train[0].path = london.clone().into();
            c.data.validation[0].path = london.into();
            c
        })
        .unwrap()
}

fn losses(out: &Path) -> Vec<serde_json::Value> {
    std::fs::read_to_string(out.join("losses.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .filter(|v: &serde_json::Value| v.get("total_first_path").is_some())
        .collect()
}

#[test]
fn tiny_run_learns_resumes_exactly_and_exports() {
    let device = Device::default();
    let model = model_bundle();

    // 24 iterations straight.
    let out_a = tmp("a");
    let mut a = Run::open(config(&model, &out_a, 24), None, &device).unwrap();
    a.train(Arc::new(AtomicBool::new(false))).unwrap();
    let la = losses(&out_a);
    assert_eq!(la.len(), 24);
    let mean = |v: &[serde_json::Value], k: &str| {
        v.iter().map(|x| x[k].as_f64().unwrap()).sum::<f64>() / v.len() as f64
    };
    let (first, last) = (&la[..6], &la[18..]);
    for k in ["total_first_path", "perceptual_msssim_loss"] {
        assert!(
            mean(last, k) < mean(first, k),
            "{k}: {} -> {}",
            mean(first, k),
            mean(last, k)
        );
    }
    assert!(out_a.join("grids/iter_000000.png").is_file());

    // 12 of the 24 iterations, a checkpoint, then the rest from it: the same losses, bit for bit.
    let out_b = tmp("b");
    let mut b = Run::open(config(&model, &out_b, 24), None, &device).unwrap();
    b.train_until(Arc::new(AtomicBool::new(false)), 12).unwrap();
    drop(b);
    let mut b2 = Run::open(config(&model, &out_b, 24), Some(&out_b), &device).unwrap();
    assert_eq!(b2.trainer.iteration, 12);
    b2.train(Arc::new(AtomicBool::new(false))).unwrap();
    let lb = losses(&out_b);
    assert_eq!(lb.len(), 24);
    for (x, y) in la.iter().zip(&lb) {
        assert_eq!(x, y, "resumed run diverged");
    }
    // Opened from the older checkpoint at 12 without training (as `export` does): the run's
    // directory is left alone.
    drop(Run::open(
        config(&model, &out_b, 24),
        Some(&out_b.join("checkpoints/iter_000012")),
        &device,
    ));
    assert_eq!(losses(&out_b), la);
    // Resumed again from it: the log's lines from 12 on are replaced, not appended to, so it
    // still reads as the uninterrupted run.
    let mut b3 = Run::open(
        config(&model, &out_b, 24),
        Some(&out_b.join("checkpoints/iter_000012")),
        &device,
    )
    .unwrap();
    assert_eq!(b3.trainer.iteration, 12);
    b3.train_until(Arc::new(AtomicBool::new(false)), 12)
        .unwrap();
    assert_eq!(losses(&out_b).len(), 12);
    b3.train(Arc::new(AtomicBool::new(false))).unwrap();
    assert_eq!(losses(&out_b), la);
    // A fresh run into a used output_dir is refused, naming it, and leaves the log alone.
    let mut again = Run::open(config(&model, &out_a, 24), None, &device).unwrap();
    let e = again
        .train(Arc::new(AtomicBool::new(false)))
        .expect_err("refused")
        .to_string();
    assert!(
        e.contains("already holds a run") && e.contains(&out_a.display().to_string()),
        "{e}"
    );
    assert_eq!(losses(&out_a), la);

    // The export loads in the library and reconstructs a photo.
    let bundle = a
        .export(
            Storage::F16,
            Provenance {
                name: "tiny".into(),
                ..Default::default()
            },
        )
        .unwrap();
    let back = Bundle::from_bytes(&bundle.to_bytes().unwrap()).unwrap();
    let smirk = Smirk::from_bundle(&back, &device).unwrap();
    assert!(smirk.has_translator());
    let photo =
        RgbImage::decode(&fs::read(&shared("assets/smirk/samples/test_image2.png")).unwrap())
            .unwrap();
    let r = smirk
        .reconstruct(
            &photo,
            &FaceHint {
                landmarks: None,
                bbox: Some([20.0, 20.0, 216.0, 216.0]),
            },
            MaskOptions::default(),
        )
        .unwrap();
    assert!(r.synth.is_some() && r.params.expression.iter().all(|v| v.is_finite()));
}

#[test]
fn bad_configs_are_refused_before_training() {
    let device = Device::default();
    let model = model_bundle();
    let out = tmp("bad");
    let mut c = config(&model, &out, 1);
    c.data.train[0].path = "/nonexistent/photos".into();
    let e = Run::open(c, None, &device).err().unwrap().to_string();
    assert!(e.contains("/nonexistent/photos"), "{e}");
    let mut c = config(&model, &out, 1);
    c.model = "/nonexistent/model.bundle".into();
    let e = Run::open(c, None, &device).err().unwrap().to_string();
    assert!(e.contains("model.bundle"), "{e}");
}

#[test]
fn emotion_loss_from_a_network_file_trains_and_is_logged() {
    let device = Device::default();
    let model = model_bundle();
    let out = tmp("emotion");
    // A narrow network in the official checkpoint layout (the real one has width 64).
    let net = out.join("emotion.ckpt");
    smirk_trainer::emotion::EmotionLoss::random(4, &device, None)
        .save_checkpoint(&net, &[])
        .unwrap();
    let c = config(&model, &out, 2)
        .with_overrides(&[
            format!("emotion_network={:?}", net.display().to_string()),
            "train.loss_weights.emotion_loss=1.0".into(),
            "train.batch_size=2".into(),
        ])
        .unwrap();
    let mut run = Run::open(c, None, &device).unwrap();
    let d = run.trainer.emotion_description();
    assert!(d.starts_with("on") && d.contains("emotion.ckpt"), "{d}");
    run.train(Arc::new(AtomicBool::new(false))).unwrap();
    let l = losses(&out);
    assert_eq!(l.len(), 2);
    for x in &l {
        let e = x["emotion_loss"].as_f64().unwrap();
        assert!(e.is_finite() && e > 0.0, "{x}");
    }
}

#[test]
fn eye_closure_and_lip_gap_terms_train_and_are_logged() {
    let device = Device::default();
    let model = model_bundle();
    let out = tmp("gaps");
    let c = config(&model, &out, 2)
        .with_overrides(&[
            "train.loss_weights.eye_closure=10.0".into(),
            "train.loss_weights.lip_gap=10.0".into(),
            "train.batch_size=2".into(),
        ])
        .unwrap();
    let mut run = Run::open(c, None, &device).unwrap();
    run.train(Arc::new(AtomicBool::new(false))).unwrap();
    let l = losses(&out);
    assert_eq!(l.len(), 2);
    for x in &l {
        for k in ["eye_closure_loss", "lip_gap_loss"] {
            let v = x[k]
                .as_f64()
                .unwrap_or_else(|| panic!("{k} not logged: {x}"));
            assert!(v.is_finite() && v >= 0.0, "{x}");
        }
    }
}

/// A blendshape table at `path`: `names`, the categories `cats`, one row of scores per name.
fn write_blendshapes(path: &Path, names: Vec<String>, cats: &[&str], scores: Vec<f32>) {
    use smirk::io::{ArrayData, NdArray, write_npz};
    let (n, k) = (names.len(), cats.len());
    let arr = |shape, data| NdArray::new(shape, data).unwrap();
    let cats = cats.iter().map(|c| c.to_string()).collect();
    let bytes = write_npz(&[
        ("names", &arr(vec![n], ArrayData::Str(names))),
        ("categories", &arr(vec![k], ArrayData::Str(cats))),
        ("scores", &arr(vec![n, k], ArrayData::F32(scores))),
    ])
    .unwrap();
    fs::write(path, &bytes).unwrap();
}

/// A blendshape table for `../shared/data/london`'s photos (every other one), with scores that
/// rise with the name's position.
fn london_blendshapes(path: &Path) {
    let lm = smirk::io::read_npz(&fs::read(&shared("data/london/landmarks.npz")).unwrap()).unwrap();
    let names: Vec<String> = lm["names"]
        .to_strings()
        .unwrap()
        .into_iter()
        .step_by(2)
        .collect();
    let n = names.len();
    let scores: Vec<f32> = (0..n * 3).map(|i| (i / 3) as f32 / n as f32).collect();
    write_blendshapes(
        path,
        names,
        &["eyeBlinkLeft", "jawOpen", "eyeBlinkRight"],
        scores,
    );
}

#[test]
fn blendshape_teacher_trains_is_logged_and_needs_matching_scores() {
    let device = Device::default();
    let model = model_bundle();
    let out = tmp("teacher");
    let table = out.join("bs.npz");
    london_blendshapes(&table);
    let base = config(&model, &out, 2).with_overrides(&[
        "train.loss_weights.teacher=10.0".into(),
        "train.batch_size=2".into(),
    ]);
    // no blendshapes on any training dataset: refused by the config check, naming the key
    let e = base.clone().unwrap_err();
    assert!(e.contains("blendshapes"), "{e}");
    let mut c = config(&model, &out, 2);
    c.data.train[0].blendshapes = Some(table.clone());
    // with the rank term too: a batch of 6 so that some hold the 3 scored photos it needs
    let c = c
        .with_overrides(&[
            "train.loss_weights.teacher=10.0".into(),
            "train.loss_weights.teacher_rank=1.0".into(),
            "train.loss_weights.teacher_jaw_param=1.0".into(),
            "train.batch_size=6".into(),
        ])
        .unwrap();
    let mut run = Run::open(c.clone(), None, &device).unwrap();
    let t = run
        .loader
        .teacher()
        .expect("a teacher from the scored items");
    assert!(t.len() > 10 && t.len() < 200, "{}", t.len());
    // each scored photo's own scores in the batch (this table gives a photo three equal
    // scores, its place in the table over its length), zeros for the others
    let b = run.loader.batch(0, 6).unwrap();
    for (j, s) in b.teacher_scores.chunks_exact(3).enumerate() {
        if b.teacher_valid[j] {
            assert!(
                (0.0..1.0).contains(&s[0]) && s[1] == s[0] && s[2] == s[0],
                "{s:?}"
            );
        } else {
            assert_eq!(s, [0.0; 3]);
        }
    }
    assert!(
        b.teacher_scores.iter().any(|&v| v > 0.0),
        "{:?}",
        b.teacher_scores
    );
    run.train(Arc::new(AtomicBool::new(false))).unwrap();
    let (mut ranked, mut jawed) = (0, 0);
    for x in losses(&out) {
        let v = x["teacher_loss"]
            .as_f64()
            .unwrap_or_else(|| panic!("not logged: {x}"));
        assert!(v.is_finite() && v >= 0.0, "{x}");
        // 1 − a correlation
        if let Some(r) = x["teacher_rank_loss"].as_f64() {
            assert!((0.0..=2.0).contains(&r), "{x}");
            ranked += 1;
        }
        // mean |jaw − jawOpen| (radians)
        if let Some(j) = x["jaw_score_loss"].as_f64() {
            assert!(j.is_finite() && j >= 0.0, "{x}");
            jawed += 1;
        }
    }
    assert!(ranked > 0, "teacher_rank_loss never logged");
    assert!(jawed > 0, "jaw_score_loss never logged");
    // a table whose names match none of the training photos
    let mut other = c.clone();
    other.data.train[0].include = vec!["smiling_front_".into()];
    let odd = out.join("odd.npz");
    write_blendshapes(
        &odd,
        vec!["nobody.jpg".into()],
        &["jawOpen", "eyeBlinkLeft", "eyeBlinkRight"],
        vec![0.5; 3],
    );
    other.data.train[0].blendshapes = Some(odd);
    let e = Run::open(other.clone(), None, &device)
        .err()
        .expect("refused")
        .to_string();
    assert!(e.contains("no training item has both"), "{e}");
    // a file that is not a table: the error names it
    other.data.train[0].blendshapes = Some(model.clone());
    let e = Run::open(other, None, &device)
        .err()
        .expect("refused")
        .to_string();
    assert!(
        e.contains("blendshapes") && e.contains("model.bundle"),
        "{e}"
    );
}

#[test]
fn pose_shape_image_size_comes_from_the_starting_bundle_unless_set() {
    let device = Device::default();
    let model = model_bundle();
    let mut b = Bundle::from_bytes(&fs::read(&model).unwrap()).unwrap();
    b.manifest.image_size = 64;
    b.manifest.pose_shape_image_size = Some(32);
    fs::write(&model, &b.to_bytes().unwrap()).unwrap();
    let out = tmp("pose-shape");
    let run = Run::open(config(&model, &out, 1), None, &device).unwrap();
    assert_eq!(run.cfg.data.pose_shape_image_size, Some(32));
    let c = config(&model, &out, 1)
        .with_overrides(&["data.pose_shape_image_size=64".into()])
        .unwrap();
    let run = Run::open(c, None, &device).unwrap();
    assert_eq!(run.cfg.data.pose_shape_image_size, Some(64));
}

/// A timed run (`train.seconds`, for a machine lent for minutes) stops inside its budget with a
/// checkpoint, never runs past `iterations`, and a budget that is no number of seconds is
/// refused.
#[test]
fn a_timed_run_stops_in_its_budget_with_a_checkpoint() {
    let device = Device::default();
    let model = model_bundle();
    let latest = |out: &Path| std::fs::read_to_string(out.join("checkpoints/latest")).unwrap();

    let out = tmp("timed-most");
    let _ = std::fs::remove_dir_all(&out);
    let mut c = config(&model, &out, 20);
    c.train.seconds = Some(1000.0);
    Run::open(c, None, &device)
        .unwrap()
        .train(Arc::new(AtomicBool::new(false)))
        .unwrap();
    assert_eq!(losses(&out).len(), 20);
    assert_eq!(latest(&out).trim(), "iter_000020");

    let out = tmp("timed");
    let _ = std::fs::remove_dir_all(&out);
    let mut c = config(&model, &out, 1_000_000);
    c.train.seconds = Some(3.0);
    let started = std::time::Instant::now();
    Run::open(c, None, &device)
        .unwrap()
        .train(Arc::new(AtomicBool::new(false)))
        .unwrap();
    // Generous: the stop comes at the first iteration boundary past the budget (or the fitted
    // end before it); without it this run would take days.
    assert!(started.elapsed().as_secs_f64() < 60.0);
    let n = losses(&out).len();
    assert!((1..1_000_000).contains(&n), "{n} iterations");
    assert_eq!(latest(&out).trim(), format!("iter_{n:06}"));

    for bad in ["0", "-1.0", "nan"] {
        let e = config(&model, &tmp("timed-bad"), 1)
            .with_overrides(&[format!("train.seconds={bad}")])
            .err()
            .unwrap();
        assert!(e.contains("train.seconds"), "{bad}: {e}");
    }
}

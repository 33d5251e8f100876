//! Data-parallel training over two (flex) devices against one, and the VGG16 weights check at
//! run start. Its own test binary: burn's flex RNG is one global, and these runs must not
//! interleave with the other end-to-end tests' initialisation.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use burn::tensor::Device;
use smirk_trainer::config::Config;
use smirk_trainer::run::Run;

mod common;
use common::{shared, write_model_bundle};

/// One test at a time in this binary (the global RNG again).
static SERIAL: Mutex<()> = Mutex::new(());

fn tmp(name: &str) -> PathBuf {
    common::tmp("dp", name)
}

fn model_bundle(name: &str) -> PathBuf {
    let p = tmp(name).join("model.bundle");
    write_model_bundle(&p);
    p
}

/// configs/tiny.toml on `../shared/data/london`, 64 px, batch 2.
fn config(model: &Path, out: &Path, iterations: u64) -> Config {
    let text =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/tiny.toml"))
            .unwrap();
    let london = shared("data/london").display().to_string();
    let mut c = Config::from_toml(&text).unwrap();
    c.model = model.display().to_string();
    c.output_dir = out.display().to_string();
    c.train.iterations = iterations;
    c.train.batch_size = 2;
    c.train.save_every = 0;
    c.train.validate_every = 0;
    c.data.train[0].path = london.clone().into();
    c.data.validation[0].path = london.into();
    c
}

/// `batch` twice over, `[A, B] -> [A, B, A, B]`: each half of it has the batch-norm statistics
/// of the whole, so a two-device step (one half per device) must equal a one-device step.
fn doubled(b: &smirk_trainer::data::Batch) -> smirk_trainer::data::Batch {
    let twice = |v: &Vec<f32>| [v.clone(), v.clone()].concat();
    smirk_trainer::data::Batch {
        images: twice(&b.images),
        landmarks_mp: twice(&b.landmarks_mp),
        landmarks_fan: twice(&b.landmarks_fan),
        fan_valid: [b.fan_valid.clone(), b.fan_valid.clone()].concat(),
        hull_masks: twice(&b.hull_masks),
        size: b.size,
        len: 2 * b.len,
        names: [b.names.clone(), b.names.clone()].concat(),
        datasets: [b.datasets.clone(), b.datasets.clone()].concat(),
        teacher: twice(&b.teacher),
        teacher_valid: [b.teacher_valid.clone(), b.teacher_valid.clone()].concat(),
        teacher_ranks: twice(&b.teacher_ranks),
        teacher_scores: twice(&b.teacher_scores),
        pose_forward: twice(&b.pose_forward),
        pose_valid: [b.pose_valid.clone(), b.pose_valid.clone()].concat(),
    }
}

fn close(a: f64, b: f64, tol: f64, what: &str) {
    assert!(
        (a - b).abs() <= tol * a.abs().max(b.abs()) + 1e-9,
        "{what}: one device {a}, two devices {b}"
    );
}

#[test]
fn two_devices_step_like_one_and_resume_on_one() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let model = model_bundle("dp-model");
    let out = tmp("dp");
    let mut cfg = config(&model, &out, 4);
    cfg.train.stage = smirk_trainer::config::Stage::Pretrain;
    let one = [Device::default()];
    let two = [Device::flex(), Device::flex()];
    // `whole`: one device, the whole doubled batch. `half`: one device, [A, B] alone, whose
    // gradient the two-device average (½·g + ½·g) reproduces bit for bit. `split`: two devices.
    let mut whole = Run::open_multi(cfg.clone(), None, &one).unwrap();
    let mut half = Run::open_multi(cfg.clone(), None, &one).unwrap();
    let mut split = Run::open_multi(cfg.clone(), None, &two).unwrap();
    assert_eq!(
        (whole.trainer.num_devices(), split.trainer.num_devices()),
        (1, 2)
    );
    for it in 0..2 {
        let ab = whole.loader.batch(it, 2).unwrap();
        let batch = doubled(&ab);
        let (lw, _) = whole.trainer.step(&batch, false).unwrap();
        let (lh, _) = half.trainer.step(&ab, false).unwrap();
        let (ls, _) = split.trainer.step(&batch, false).unwrap();
        assert_eq!(lw.keys().collect::<Vec<_>>(), ls.keys().collect::<Vec<_>>());
        assert_eq!(
            lh, ls,
            "iteration {it}: the averaged gradient is not the shards' one"
        );
        // Against the whole batch on one device: the same up to float rounding in the forward;
        // after a step, up to that rounding amplified by Adam's first steps (≈ lr·sign(g)).
        if it == 0 {
            for (k, v) in &lw {
                close(*v, ls[k], 1e-5, &format!("iteration {it} {k}"));
            }
        } else {
            for k in ["landmark_loss_mp", "total_first_path"] {
                close(lw[k], ls[k], 1e-2, &format!("iteration {it} {k}"));
            }
        }
    }
    // The networks after two averaged steps are those of the one-shard run, exactly.
    let (nh, ns) = (half.trainer.networks(), split.trainer.networks());
    let batch = whole.loader.batch(7, 2).unwrap();
    let imgs = |d: &Device| {
        burn::tensor::Tensor::<4>::from_data(
            burn::tensor::TensorData::new(batch.images.clone(), [2, 3, 64, 64]),
            d,
        )
    };
    let host = |t: burn::tensor::Tensor<2>| -> Vec<f32> {
        t.into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .unwrap()
    };
    let oh = nh.smirk_encoder.unwrap().forward(imgs(&one[0])).unwrap();
    let os = ns.smirk_encoder.unwrap().forward(imgs(&two[0])).unwrap();
    assert_eq!(host(oh.expression_params), host(os.expression_params));
    assert_eq!(host(oh.cam), host(os.cam));

    // The core stage (translator, cycle path on even and odd iterations) runs split too; a
    // two-device run's checkpoint resumes on one device.
    let cfg = config(&model, &out, 2);
    let mut c1 = Run::open_multi(cfg.clone(), None, &one).unwrap();
    let mut c2 = Run::open_multi(cfg.clone(), None, &two).unwrap();
    for it in 0..2 {
        let batch = doubled(&c1.loader.batch(it, 2).unwrap());
        let (l1, _) = c1.trainer.step(&batch, false).unwrap();
        let (l2, v2) = c2.trainer.step(&batch, true).unwrap();
        // Before any update the encoder side agrees; after one, the translator's batch norm
        // (per-shard statistics of inputs that differ by their masking noise) has made the
        // gradients differ, as in DDP without SyncBatchNorm.
        if it == 0 {
            close(
                l1["landmark_loss_mp"],
                l2["landmark_loss_mp"],
                1e-5,
                "core landmark loss",
            );
        }
        assert!(l2.values().all(|v| v.is_finite()), "{l2:?}");
        assert!(l2.contains_key("cycle_loss") && l2.contains_key("perceptual_msssim_loss"));
        let v2 = v2.unwrap();
        assert_eq!(v2.reconstructions.len(), 4 * 3 * 64 * 64);
        assert_eq!(v2.cycle_outputs.len(), 4 * 3 * 64 * 64);
    }
    let dir = c2.save_checkpoint().unwrap();
    let back = Run::open(cfg, Some(&dir), &one[0]).unwrap();
    assert_eq!(back.trainer.iteration, 2);
}

#[test]
fn vgg_weights_that_are_not_there_are_refused_with_the_path() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let model = model_bundle("vgg-model");
    let out = tmp("vgg");
    let mut c = config(&model, &out, 1);
    c.vgg16_weights = Some("/nonexistent/vgg16-397923af.pth".into());
    let e = Run::open(c, None, &Device::default())
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("vgg16-397923af.pth"), "{e}");
}

#[test]
fn the_gpu_example_config_parses() {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/gpu-ffhq-celeba-mead.toml");
    let c = Config::from_toml(&std::fs::read_to_string(p).unwrap()).unwrap();
    assert_eq!(c.data.train.len(), 3);
    assert_eq!((c.data.image_size, c.train.batch_size), (224, 32));
    assert!(c.vgg16_weights.is_some());
}

//! One TOML file for a training run, mirroring the official `configs/config_train.yaml` and
//! `config_pretrain.yaml` (every weight, ratio, radius, learning rate, batch and scale); the
//! defaults are `config_train.yaml`'s, the paper's core stage. Unknown keys are errors, so a
//! typo never silently falls back to a default.

use serde::{Deserialize, Serialize};

pub use crate::data::DatasetConfig as DataSource;

/// Which stage of the official recipe runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Stage {
    /// All three encoders with the landmark loss (and shape regularisation); no translator.
    Pretrain,
    /// Expression encoder + translator with both paths; pose and shape frozen.
    Core,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DataConfig {
    /// Training datasets (`[[data.train]]`: path, mediapipe_dir, fan_dir, include, exclude,
    /// percentage — see [`DataSource`]).
    pub train: Vec<DataSource>,
    pub validation: Vec<DataSource>,
    /// Crop side in pixels (224 in the paper; smaller for CPU runs).
    pub image_size: usize,
    /// The side the pose and shape encoders see, when smaller than `image_size`: the crop
    /// resized for them (the expression encoder sees the whole crop). Unset: all three see it.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub pose_shape_image_size: Option<usize>,
    pub train_scale_min: f64,
    pub train_scale_max: f64,
    pub test_scale: f64,
    /// The official photometric + affine augmentations.
    pub augment: bool,
    /// How much training draws favour rare expressions (closed eyes, open mouths) by their
    /// detected landmarks: 0 (the paper) draws items uniformly, 1 each expression bin equally
    /// often (`data::expression_weights`).
    pub expression_balance: f64,
    /// Probability of mirroring a training crop left to right (0, the paper, by default):
    /// landmarks swap sides by the face model's symmetry, blendshape scores their eyes.
    pub flip: f64,
    /// Face profiling, as 300W-LP is made (not in the paper; 0, off, by default): the
    /// probability of turning a training photo whose dataset has `depth` (3D landmarks) by a
    /// yaw up to ±`profile_yaw` and a pitch up to ±`profile_pitch` degrees before it is
    /// cropped (`smirk::image::profile`). Needs the open face model (MediaPipe's mesh).
    pub profile: f64,
    pub profile_yaw: f32,
    pub profile_pitch: f32,
}

impl Default for DataConfig {
    fn default() -> Self {
        DataConfig {
            train: vec![],
            validation: vec![],
            image_size: 224,
            pose_shape_image_size: None,
            train_scale_min: 1.2,
            train_scale_max: 1.8,
            test_scale: 1.6,
            augment: true,
            expression_balance: 0.0,
            flip: 0.0,
            profile: 0.0,
            profile_yaw: 75.0,
            profile_pitch: 30.0,
        }
    }
}

/// Loss weights (`train.loss_weights` of the official config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LossWeights {
    pub landmark_loss: f64,
    pub perceptual_vgg_loss: f64,
    pub reconstruction_loss: f64,
    pub emotion_loss: f64,
    pub jaw_regularization: f64,
    pub expression_regularization: f64,
    pub shape_regularization: f64,
    pub cycle_loss: f64,
    /// Not in the official config: DECA-style eye-closure and lip-gap terms on the projected
    /// MediaPipe landmarks (`losses::gap_loss`), 0 (off) by default.
    pub eye_closure: f64,
    pub lip_gap: f64,
    /// Not in the official config: the blendshape teacher (`losses::teacher_loss`), pulling the
    /// projected mouth opening and eye closures towards `data::TeacherMap`'s targets from
    /// MediaPipe's blendshape scores; needs `blendshapes` on a training dataset. 0 (off) by
    /// default.
    pub teacher: f64,
    /// The teacher's columns' weights relative to `teacher`: the lip gap's, the two eyes' and
    /// the jaw opening's (nose base to lower lip, taught from `jawOpen` too; off by default),
    /// so that each can be taught harder or not at all.
    pub teacher_mouth_scale: f64,
    pub teacher_eye_scale: f64,
    pub teacher_jaw_scale: f64,
    /// Not in the official config: the teacher's *order* on the model's own jaw-opening and
    /// eyelid parameters (`losses::teacher_rank_loss`, 1 − their correlation within the batch
    /// with the blendshape scores' ranks); needs `blendshapes` like `teacher`. 0 (off) by
    /// default.
    pub teacher_rank: f64,
    /// Not in the official config: the jaw parameter pulled towards `teacher_jaw_gain ·
    /// jawOpen` per photo (`losses::jaw_score_loss`, L1 in radians), so that a smile's parted
    /// lips are not read as a dropped jaw; needs `blendshapes` like `teacher`. 0 (off) by
    /// default.
    pub teacher_jaw_param: f64,
    /// Radians of jaw opening per unit of `jawOpen` for `teacher_jaw_param` (1).
    pub teacher_jaw_gain: f64,
    /// Not in the official config: the head-pose teacher (`losses::pose_teacher_loss`), the
    /// pose encoder's forward direction held to MediaPipe's head pose (`head_pose_deg` of a
    /// training dataset's `depth` file, turned with `data.profile`); the pose encoder trains
    /// in the pretrain stage. 0 (off) by default.
    pub pose_teacher: f64,
}

impl LossWeights {
    /// The blendshape teacher's per-column weights relative to `teacher`, in
    /// `data::teacher_measure`'s order (lip gap, left eye, right eye, jaw).
    pub fn teacher_columns(&self) -> [f32; 4] {
        let (m, e, j) = (
            self.teacher_mouth_scale as f32,
            self.teacher_eye_scale as f32,
            self.teacher_jaw_scale as f32,
        );
        [m, e, e, j]
    }
}

impl Default for LossWeights {
    fn default() -> Self {
        LossWeights {
            landmark_loss: 100.0,
            perceptual_vgg_loss: 10.0,
            reconstruction_loss: 10.0,
            emotion_loss: 0.0,
            jaw_regularization: 1e-2,
            expression_regularization: 1e-3,
            shape_regularization: 100.0,
            cycle_loss: 1.0,
            eye_closure: 0.0,
            lip_gap: 0.0,
            teacher: 0.0,
            teacher_mouth_scale: 1.0,
            teacher_eye_scale: 1.0,
            teacher_jaw_scale: 0.0,
            teacher_rank: 0.0,
            teacher_jaw_param: 0.0,
            teacher_jaw_gain: 1.0,
            pose_teacher: 0.0,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    pub stage: Stage,
    /// Base learning rate: the translator uses it, the encoder 0.25 of it.
    pub lr: f64,
    pub encoder_lr_scale: f64,
    /// Cosine annealing to this fraction of each learning rate over the run.
    pub min_lr_fraction: f64,
    pub translator_betas: [f64; 2],
    pub batch_size: usize,
    pub iterations: u64,
    /// A wall-clock budget for one `train` call, in seconds (unset: none), for a machine lent
    /// for minutes: after a warm-up the schedule's length is set from the measured rate so that
    /// it ends in time (`iterations` stays the most), and the run checkpoints and stops when
    /// the budget is spent.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub seconds: Option<f64>,
    pub seed: u64,
    /// Share of face pixels kept as "extra points" in the reconstruction path.
    pub mask_ratio: f64,
    /// Hull dilation in pixels at 224 (scaled with `data.image_size`).
    pub mask_dilation_radius: usize,
    /// Random 11x11 patch removal probability in the cycle path.
    pub cycle_random_mask: f64,
    /// Gradient-norm clip of the translator in the cycle path.
    pub translator_grad_clip: f64,
    pub optimize_pose: bool,
    pub optimize_shape: bool,
    pub optimize_expression: bool,
    pub loss_weights: LossWeights,
    pub log_losses_every: u64,
    pub visualize_every: u64,
    pub validate_every: u64,
    pub save_every: u64,
}

impl Default for TrainConfig {
    fn default() -> Self {
        TrainConfig {
            stage: Stage::Core,
            lr: 1e-3,
            encoder_lr_scale: 0.25,
            min_lr_fraction: 0.01,
            translator_betas: [0.5, 0.999],
            batch_size: 32,
            iterations: 50 * 50_000 / 32,
            seconds: None,
            seed: 0,
            mask_ratio: 0.01,
            mask_dilation_radius: 10,
            cycle_random_mask: 0.005,
            translator_grad_clip: 0.1,
            optimize_pose: false,
            optimize_shape: false,
            optimize_expression: true,
            loss_weights: LossWeights::default(),
            log_losses_every: 10,
            visualize_every: 50,
            validate_every: 500,
            save_every: 1000,
        }
    }
}

/// Network sizes (`arch` of the official config).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ArchConfig {
    pub num_expression: usize,
    pub num_shape: usize,
    pub use_eyelids: bool,
    pub enable_fuse_generator: bool,
    pub translator_init_features: usize,
    pub translator_res_blocks: usize,
}

impl Default for ArchConfig {
    fn default() -> Self {
        ArchConfig {
            num_expression: 50,
            num_shape: 300,
            use_eyelids: true,
            enable_fuse_generator: true,
            translator_init_features: 32,
            translator_res_blocks: 5,
        }
    }
}

/// A whole run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// The face model + assets (a bundle; its weights, if any, initialise the networks).
    pub model: String,
    /// Where logs, grids and checkpoints go.
    pub output_dir: String,
    /// Folder of expression templates in the FaMoS-fit format (optional).
    pub templates: Option<String>,
    /// torchvision's ImageNet VGG16 weights (`vgg16-397923af.pth`, or the same tensors as
    /// .safetensors). When given, the perceptual term is the official VGG16 feature loss;
    /// otherwise the weight-free 1 − MS-SSIM substitute.
    pub vgg16_weights: Option<String>,
    /// EMOCA's frozen emotion-recognition ResNet-50, the checkpoint the official code loads
    /// (`ResNet50/checkpoints/deca-epoch=01-val_loss_total/dataloader_idx_0=1.27607644.ckpt`,
    /// a PyTorch-Lightning .ckpt). Needed by `train.loss_weights.emotion_loss > 0`.
    pub emotion_network: Option<String>,
    pub data: DataConfig,
    pub train: TrainConfig,
    pub arch: ArchConfig,
}

impl Config {
    /// Parse TOML, refusing unknown keys and invalid values.
    pub fn from_toml(text: &str) -> Result<Self, String> {
        let c: Config = toml::from_str(text).map_err(|e| format!("config: {e}"))?;
        c.validate()?;
        Ok(c)
    }

    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("config serialises")
    }

    /// Apply `section.key=value` overrides (values in TOML syntax), then validate.
    pub fn with_overrides(&self, overrides: &[String]) -> Result<Self, String> {
        let mut doc: toml::Table = toml::from_str(&self.to_toml()).map_err(|e| e.to_string())?;
        for o in overrides {
            let (path, value) = o
                .split_once('=')
                .ok_or_else(|| format!("override {o:?}: expected key=value"))?;
            let keys: Vec<&str> = path.trim().split('.').collect();
            let parsed: toml::Value = match format!("v = {}", value.trim()).parse::<toml::Table>() {
                Ok(mut t) => t.remove("v").expect("parsed key"),
                Err(_) => toml::Value::String(value.trim().to_string()),
            };
            let (last, parents) = keys
                .split_last()
                .ok_or_else(|| format!("override {o:?}: empty key"))?;
            let mut table = &mut doc;
            for k in parents {
                table = table
                    .entry(k.to_string())
                    .or_insert_with(|| toml::Value::Table(toml::Table::new()))
                    .as_table_mut()
                    .ok_or_else(|| format!("override {o:?}: {k} is not a section"))?;
            }
            table.insert(last.to_string(), parsed);
        }
        Self::from_toml(&toml::to_string(&doc).map_err(|e| e.to_string())?)
    }

    /// Checks the values a run needs to be sensible; the error says which key and why.
    pub fn validate(&self) -> Result<(), String> {
        self.validate_train()?;
        self.validate_data()?;
        check(
            self.arch.num_expression >= 1 && self.arch.num_shape >= 1,
            "arch sizes must be positive",
        )?;
        self.validate_loss_weights()?;
        check(
            self.emotion_network.as_ref().is_none_or(|p| !p.is_empty()),
            "emotion_network is an empty path",
        )?;
        check(
            self.vgg16_weights.as_ref().is_none_or(|p| !p.is_empty()),
            "vgg16_weights is an empty path",
        )
    }

    /// The optimiser's and the masking's settings.
    fn validate_train(&self) -> Result<(), String> {
        let t = &self.train;
        check(t.batch_size >= 1, "train.batch_size must be at least 1")?;
        check(t.lr > 0.0 && t.lr.is_finite(), "train.lr must be positive")?;
        check(
            t.seconds.is_none_or(|s| s > 0.0 && s.is_finite()),
            "train.seconds must be a positive number of seconds",
        )?;
        check(
            (0.0..=1.0).contains(&t.min_lr_fraction),
            "train.min_lr_fraction must be in [0, 1]",
        )?;
        check(
            t.translator_betas.iter().all(|b| (0.0..1.0).contains(b)),
            "train.translator_betas must be in [0, 1)",
        )?;
        check(
            (0.0..=1.0).contains(&t.mask_ratio),
            "train.mask_ratio must be in [0, 1]",
        )
    }

    /// The crop sizes and scales, and the datasets' percentages.
    fn validate_data(&self) -> Result<(), String> {
        let d = &self.data;
        check(
            d.image_size >= 32 && d.image_size.is_multiple_of(16),
            "data.image_size must be a multiple of 16, at least 32",
        )?;
        check(
            d.pose_shape_image_size
                .is_none_or(|p| (32..=d.image_size).contains(&p) && p.is_multiple_of(16)),
            "data.pose_shape_image_size must be a multiple of 16, at least 32, at most data.image_size",
        )?;
        check(
            0.0 < d.train_scale_min && d.train_scale_min <= d.train_scale_max,
            "data.train_scale_min must be positive and at most train_scale_max",
        )?;
        check(d.test_scale > 0.0, "data.test_scale must be positive")?;
        check(
            (0.0..=1.0).contains(&d.profile)
                && [d.profile_yaw, d.profile_pitch]
                    .iter()
                    .all(|t| (0.0..=90.0).contains(t)),
            "data.profile must be in [0, 1] and data.profile_yaw / profile_pitch in [0, 90]",
        )?;
        check(
            d.profile == 0.0 || d.train.iter().any(|s| s.depth.is_some()),
            "data.profile > 0 needs depth (a landmarks3d.npz) on a training dataset",
        )?;
        check(
            d.train
                .iter()
                .chain(&d.validation)
                .all(|s| s.percentage >= 0.0),
            "data percentages must be ≥ 0",
        )
    }

    /// Every weight finite and ≥ 0, and what the weighted terms need: an emotion network, a
    /// teacher column, blendshape scores.
    fn validate_loss_weights(&self) -> Result<(), String> {
        let w = &self.train.loss_weights;
        let weights = [
            w.landmark_loss,
            w.perceptual_vgg_loss,
            w.reconstruction_loss,
            w.emotion_loss,
            w.jaw_regularization,
            w.expression_regularization,
            w.shape_regularization,
            w.cycle_loss,
            w.eye_closure,
            w.lip_gap,
            w.teacher,
            w.teacher_mouth_scale,
            w.teacher_eye_scale,
            w.teacher_jaw_scale,
            w.teacher_rank,
            w.teacher_jaw_param,
            w.teacher_jaw_gain,
            w.pose_teacher,
        ];
        check(
            weights.iter().all(|x| x.is_finite() && *x >= 0.0),
            "loss weights must be finite and ≥ 0",
        )?;
        check(
            w.emotion_loss == 0.0 || self.emotion_network.is_some(),
            "train.loss_weights.emotion_loss > 0 needs a frozen emotion-recognition network: \
             set emotion_network to EMOCA's ResNet-50 emotion checkpoint (the .ckpt the \
             official code loads), or set emotion_loss = 0",
        )?;
        check(
            w.teacher == 0.0 || w.teacher_columns().iter().any(|&c| c > 0.0),
            "train.loss_weights.teacher > 0 but teacher_mouth_scale, teacher_eye_scale and \
             teacher_jaw_scale are all 0",
        )?;
        check(
            w.pose_teacher == 0.0 || self.data.train.iter().any(|s| s.depth.is_some()),
            "train.loss_weights.pose_teacher > 0 needs head poses: set depth (a landmarks3d.npz \
             with head_pose_deg) on a training dataset, or set pose_teacher = 0",
        )?;
        for (name, weight) in [
            ("teacher", w.teacher),
            ("teacher_rank", w.teacher_rank),
            ("teacher_jaw_param", w.teacher_jaw_param),
        ] {
            check(
                weight == 0.0 || self.data.train.iter().any(|s| s.blendshapes.is_some()),
                &format!(
                    "train.loss_weights.{name} > 0 needs blendshape scores: set blendshapes on \
                     a training dataset (an .npz from open-model/blendshapes.py), or set {name} \
                     = 0"
                ),
            )?;
        }
        Ok(())
    }
}

/// `Ok` when `ok`, else the config error `msg`.
fn check(ok: bool, msg: &str) -> Result<(), String> {
    if ok {
        Ok(())
    } else {
        Err(format!("config: {msg}"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_papers() {
        let c = Config::default();
        assert_eq!(c.train.batch_size, 32);
        assert_eq!(c.train.lr * c.train.encoder_lr_scale, 0.25e-3);
        assert_eq!(c.train.translator_betas, [0.5, 0.999]);
        assert_eq!(
            (
                c.data.train_scale_min,
                c.data.train_scale_max,
                c.data.test_scale
            ),
            (1.2, 1.8, 1.6)
        );
        assert_eq!(c.train.loss_weights.landmark_loss, 100.0);
        assert_eq!(c.train.translator_grad_clip, 0.1);
    }

    #[test]
    fn round_trip_and_overrides() {
        let c = Config {
            model: "m.bundle".into(),
            ..Config::default()
        };
        assert_eq!(Config::from_toml(&c.to_toml()).unwrap(), c);
        let o = c
            .with_overrides(&[
                "train.batch_size=4".into(),
                "data.image_size=128".into(),
                "output_dir=runs/x".into(),
            ])
            .unwrap();
        assert_eq!(
            (o.train.batch_size, o.data.image_size, o.output_dir.as_str()),
            (4, 128, "runs/x")
        );
        let o = c
            .with_overrides(&["train.loss_weights.cycle_loss=0.5".into()])
            .unwrap();
        assert_eq!(o.train.loss_weights.cycle_loss, 0.5);
    }

    #[test]
    fn bad_configs_are_errors_that_say_why() {
        let e = Config::from_toml("[train]\nbatchsize = 3\n").unwrap_err();
        assert!(e.contains("batchsize"), "{e}");
        let e = Config::from_toml("[train]\nbatch_size = 0\n").unwrap_err();
        assert!(e.contains("batch_size"), "{e}");
        let e = Config::from_toml("[data]\nimage_size = 100\n").unwrap_err();
        assert!(e.contains("image_size"), "{e}");
        let e = Config::from_toml("[data]\nimage_size = 96\npose_shape_image_size = 128\n")
            .unwrap_err();
        assert!(e.contains("pose_shape_image_size"), "{e}");
        let c = Config::from_toml("[data]\nimage_size = 128\npose_shape_image_size = 96\n");
        assert_eq!(c.unwrap().data.pose_shape_image_size, Some(96));
        let e = Config::default()
            .with_overrides(&["train.lr".into()])
            .unwrap_err();
        assert!(e.contains("key=value"), "{e}");
        assert!(Config::from_toml("[train]\nstage = \"finetune\"\n").is_err());
        let e = Config::from_toml("[train.loss_weights]\nemotion_loss = 1.0\n").unwrap_err();
        assert!(
            e.contains("emotion_loss") && e.contains("emotion-recognition network"),
            "{e}"
        );
        assert!(e.contains("emotion_network"), "{e}");
        let c = Config::from_toml(
            "emotion_network = \"emotion.ckpt\"\n[train.loss_weights]\nemotion_loss = 1.0\n",
        )
        .unwrap();
        assert_eq!(c.emotion_network.as_deref(), Some("emotion.ckpt"));
        assert!(Config::from_toml("emotion_network = \"\"\n").is_err());
        let e = Config::from_toml(
            "[train.loss_weights]\nteacher = 1.0\nteacher_mouth_scale = 0.0\nteacher_eye_scale = 0.0\n",
        )
        .unwrap_err();
        assert!(e.contains("all 0"), "{e}");
        for name in ["teacher_rank", "teacher_jaw_param"] {
            let e =
                Config::from_toml(&format!("[train.loss_weights]\n{name} = 1.0\n")).unwrap_err();
            assert!(e.contains(name) && e.contains("blendshapes"), "{e}");
        }
        let e = Config::from_toml("[train.loss_weights]\nteacher_jaw_gain = -1.0\n").unwrap_err();
        assert!(e.contains("≥ 0"), "{e}");
        let e = Config::from_toml("[train.loss_weights]\nteacher_jaw_scale = -1.0\n").unwrap_err();
        assert!(e.contains("≥ 0"), "{e}");
        let c = Config::from_toml("vgg16_weights = \"vgg16-397923af.pth\"\n").unwrap();
        assert_eq!(c.vgg16_weights.as_deref(), Some("vgg16-397923af.pth"));
    }
}

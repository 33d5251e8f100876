//! One SMIRK training iteration (the official `src/smirk_trainer.py`'s `step`, `step1` and
//! `step2`), on the core's encoder, FLAME layer, differentiable render, masking and translator.
//! Two passes per iteration, each with its own backward and optimiser step: the reconstruction
//! path (`reconstruction.rs`), then the augmented cycle path (`cycle_path.rs`) with alternating
//! freezing (even iterations train the translator through a frozen encoder, odd ones the encoder
//! on a frozen translator's output).

mod checkpoint;
mod cycle_path;
mod masked;
mod optim;
mod parallel;
mod reconstruction;
mod setup;

use std::collections::BTreeMap;
use std::ops::Range;

use burn::module::Module;
use burn::optim::ModuleOptimizer;
use burn::tensor::{Device, Tensor, TensorData};
use rand_chacha::ChaCha8Rng;
use rand_core::SeedableRng;

use smirk::camera;
use smirk::device::to_host as host;
use smirk::error::Result;
use smirk::model::encoder::{EncoderOutput, SmirkEncoder};
use smirk::model::flame::Flame;
use smirk::model::translator::Translator;
use smirk::model::weights::Networks;
use smirk::params::FlameParams;
use smirk::render::diff::DiffRenderer;

use crate::config::{Config, Stage};
use crate::cycle::TemplateBank;
use crate::data::Batch;
use crate::emotion::EmotionLoss;
use crate::losses;
use crate::vgg::VggPerceptual;

pub use checkpoint::load_checkpoint;
pub use optim::{clip_global_norm, cosine_lr};
pub use parallel::shard_ranges;

/// Host copies of what an iteration produced, for the PNG grid (all `len x 3 x S x S`).
#[derive(Debug, Clone, Default)]
pub struct Visuals {
    pub size: usize,
    pub len: usize,
    pub images: Vec<f32>,
    pub renders: Vec<f32>,
    pub masked: Vec<f32>,
    pub reconstructions: Vec<f32>,
    pub cycle_renders: Vec<f32>,
    pub cycle_masked: Vec<f32>,
    pub cycle_outputs: Vec<f32>,
}

/// The losses of one iteration, by official name (unweighted), plus `total_*` per path.
pub type Losses = BTreeMap<String, f64>;

/// What one device of a data-parallel run holds besides the networks: the FLAME layer, the
/// differentiable renderer, the frozen VGG16 and emotion network, on that device.
pub struct Replica {
    pub device: Device,
    flame: Flame,
    renderer: DiffRenderer,
    vgg: Option<VggPerceptual>,
    emotion: Option<EmotionLoss>,
}

/// Networks, optimisers and the fixed parts (FLAME, render topology) of a run.
pub struct Trainer {
    pub cfg: Config,
    /// The main device (autodiff): the networks and optimiser state live here.
    device: Device,
    /// One per device, the main one first.
    replicas: Vec<Replica>,
    /// The same layer on the plain device, for validation.
    flame_eval: Flame,
    faces: Vec<[u32; 3]>,
    render_triangles: Vec<u32>,
    region_weights: Vec<f32>,
    pub encoder: Option<SmirkEncoder>,
    pub translator: Option<Translator>,
    pub encoder_optim: ModuleOptimizer,
    pub translator_optim: ModuleOptimizer,
    pub bank: TemplateBank,
    /// Positions of `losses::EYE_PAIRS` / `LIP_PAIRS` in the model's landmarks.
    eye_pairs: Vec<[usize; 2]>,
    lip_pairs: Vec<[usize; 2]>,
    /// The blendshape teacher's points among the model's landmarks, per ratio (`None`: the
    /// model lacks one of its points).
    teacher_points: [Option<[usize; 4]>; 4],
    /// Iterations done.
    pub iteration: u64,
}

/// One iteration in progress: its batch, the batch's shards (one per device), the learning
/// rates, and what it reports so far.
struct Iteration<'a> {
    batch: &'a Batch,
    shards: Vec<Range<usize>>,
    lr_enc: f64,
    lr_gen: f64,
    losses: Losses,
    vis: Option<Visuals>,
}

impl Iteration<'_> {
    /// Shard `i`'s share of the batch.
    fn share(&self, i: usize) -> f64 {
        self.shards[i].len() as f64 / self.batch.len as f64
    }

    /// The factor of shard `i`'s gradients in their sum (`None` for a single shard).
    fn grad_weight(&self, i: usize) -> Option<f32> {
        (self.shards.len() > 1).then(|| self.share(i) as f32)
    }

    /// Adds shard `i`'s value of loss `key`, weighted by its share, to the batch's mean.
    fn add(&mut self, key: &str, value: f64, i: usize) {
        let share = self.share(i);
        *self.losses.entry(key.to_string()).or_insert(0.0) += value * share;
    }

    /// Shard `i`'s rows of a host `len x 3 x S x S` stack, as a tensor on `device`.
    fn images(&self, stack: &[f32], i: usize, device: &Device) -> Tensor<4> {
        let (r, s) = (&self.shards[i], self.batch.size);
        let img_len = 3 * s * s;
        let rows = stack[r.start * img_len..r.end * img_len].to_vec();
        Tensor::from_data(TensorData::new(rows, [r.len(), 3, s, s]), device)
    }
}

fn scalar(t: &Tensor<1>) -> Result<f64> {
    Ok(host(t.clone())?[0] as f64)
}

impl Trainer {
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// How many devices each batch is split across.
    pub fn num_devices(&self) -> usize {
        self.replicas.len()
    }

    /// What the perceptual term is, for the startup log.
    pub fn perceptual_description(&self) -> String {
        match &self.cfg.vgg16_weights {
            Some(p) => format!("VGG16 features (official VGGPerceptualLoss) from {p}"),
            None => "1 - MS-SSIM (no VGG16 weights given: set vgg16_weights)".into(),
        }
    }

    /// Whether the emotion term is on and from which network, for the startup log.
    pub fn emotion_description(&self) -> String {
        match (&self.cfg.emotion_network, &self.replicas[0].emotion) {
            (Some(p), Some(_)) => format!(
                "on (weight {}; frozen emotion ResNet-50 from {p}, translator frozen for it)",
                self.cfg.train.loss_weights.emotion_loss
            ),
            _ => "off".into(),
        }
    }

    /// The RNG of iteration `it` for one purpose: a pure function of (seed, it, purpose), so a
    /// resumed run draws exactly what the uninterrupted one did.
    fn rng(&self, purpose: u64) -> ChaCha8Rng {
        let s = self.cfg.train.seed
            ^ self.iteration.wrapping_mul(0x9E37_79B9_7F4A_7C15)
            ^ purpose.wrapping_mul(0xD1B5_4A32_D192_ED03);
        ChaCha8Rng::seed_from_u64(s)
    }

    /// Which encoder outputs carry gradient in this stage (frozen branches are detached).
    fn gate(&self, mut o: EncoderOutput) -> EncoderOutput {
        let t = &self.cfg.train;
        let pretrain = t.stage == Stage::Pretrain;
        if !(pretrain || t.optimize_pose) {
            o.pose_params = o.pose_params.detach();
            o.cam = o.cam.detach();
        }
        if !(pretrain || t.optimize_shape) {
            o.shape_params = o.shape_params.detach();
        }
        o
    }

    fn flame_params(o: &EncoderOutput) -> FlameParams {
        FlameParams {
            shape: o.shape_params.clone(),
            expression: o.expression_params.clone(),
            pose: o.pose_params.clone(),
            jaw: o.jaw_params.clone(),
            eyelid: o.eyelid_params.clone(),
            neck: None,
            eyes: None,
        }
    }

    /// One iteration on `batch`; returns the losses and, when asked, pictures.
    ///
    /// With several devices the batch is cut into contiguous shards, one per device; each
    /// device runs the forward and backward of its shard on its own copy of the networks
    /// (`Module::fork`), the gradients are brought to the main device
    /// (`GradientsParams::to_device`), weighted by the shard's share of the batch and summed
    /// (`GradientsAccumulator`), and one optimiser step is taken. The host-side steps that
    /// draw random numbers (masking, the cycle path's augmentation) run once over the whole
    /// batch, so they draw what a one-device run draws.
    pub fn step(&mut self, batch: &Batch, want_visuals: bool) -> Result<(Losses, Option<Visuals>)> {
        let (lr_enc, lr_gen) = self.lrs();
        let mut it = Iteration {
            batch,
            shards: shard_ranges(batch.len, self.replicas.len()),
            lr_enc,
            lr_gen,
            losses: Losses::new(),
            vis: want_visuals.then(|| Visuals {
                size: batch.size,
                len: batch.len,
                images: batch.images.clone(),
                ..Visuals::default()
            }),
        };
        let first = self.reconstruction_path(&mut it)?;
        // The translator is taken out here and put back only by the cycle path: with
        // `cycle_loss` 0 the iterations after this one run without a translator.
        if let (Some(g), true) = (
            self.translator.take(),
            self.cfg.train.loss_weights.cycle_loss > 0.0,
        ) {
            self.translator = Some(self.cycle_path(&mut it, &first, g)?);
        }
        self.iteration += 1;
        it.losses.insert("lr_encoder".into(), lr_enc);
        it.losses.insert("lr_translator".into(), lr_gen);
        Ok((it.losses, it.vis))
    }

    /// Validation losses (landmark NME-style MSE and, with a translator, L1) without updates.
    pub fn validate(&self, batch: &Batch) -> Result<Losses> {
        let (n, s) = (batch.len, batch.size);
        let enc = self.encoder.as_ref().expect("encoder").valid();
        let inner = self.flame_eval.device().clone();
        let imgs =
            Tensor::<4>::from_data(TensorData::new(batch.images.clone(), [n, 3, s, s]), &inner);
        let out = enc.forward(imgs)?;
        let f = self.flame_eval.forward(&Self::flame_params(&out))?;
        let k = batch.landmarks_mp.len() / (2 * n);
        let lmk = camera::project_tensor(f.landmarks_mp, out.cam).slice([0..n, 0..k, 0..2]);
        let gt = Tensor::<3>::from_data(
            TensorData::new(batch.landmarks_mp.clone(), [n, k, 2]),
            &inner,
        );
        let mut l = Losses::new();
        l.insert(
            "val_landmark_loss_mp".into(),
            scalar(&losses::mse(lmk, gt))?,
        );
        Ok(l)
    }

    /// The trained networks on a plain (non-autodiff) device, as the library loads them.
    pub fn networks(&self) -> Networks {
        Networks {
            smirk_encoder: self.encoder.as_ref().map(|e| e.valid()),
            smirk_generator: self.translator.as_ref().map(|g| g.valid()),
        }
    }
}

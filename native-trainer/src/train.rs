//! One SMIRK training iteration (SPEC §6; `step`, `step1`, `step2` of the official
//! `smirk_trainer.py`), on the core's encoder, FLAME layer, differentiable render, masking and
//! translator. Two passes per iteration, each with its own backward and optimiser step:
//! the reconstruction path, then the augmented cycle path with alternating freezing (even
//! iterations train the translator through a frozen encoder, odd ones the encoder on a frozen
//! translator's output).

use std::collections::BTreeMap;
use std::ops::Range;

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::{AdamConfig, GradientsAccumulator, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Gradients, Tensor, TensorData};
use rand_chacha::ChaCha8Rng;
use rand_core::SeedableRng;

use smirk::camera;
use smirk::device::to_host as host;
use smirk::error::{Result, SmirkError};
use smirk::image::mask::{self, MaskingNoise};
use smirk::model::bundle::Bundle;
use smirk::model::encoder::{EncoderConfig, EncoderOutput, SmirkEncoder};
use smirk::model::flame::{Flame, FlameConfig};
use smirk::model::translator::{Translator, TranslatorConfig};
use smirk::model::weights::Networks;
use smirk::params::FlameParams;
use smirk::render;
use smirk::render::diff::{DiffRender, DiffRenderer};

use crate::config::{Config, Stage};
use crate::cycle::{self, CycleParams, TemplateBank};
use crate::data::Batch;
use crate::emotion::EmotionLoss;
use crate::losses;
use crate::vgg::VggPerceptual;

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

fn scalar(t: &Tensor<1>) -> Result<f64> {
    Ok(host(t.clone())?[0] as f64)
}

/// Sum of squared gradients of a module's float parameters (for global-norm clipping).
struct SquaredNorm<'a> {
    grads: &'a GradientsParams,
    sum: Option<Tensor<1>>,
}

impl ModuleVisitor for SquaredNorm<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.get::<D>(param.id) {
            let s = g.powi_scalar(2).sum();
            self.sum = Some(match self.sum.take() {
                Some(t) => t + s,
                None => s,
            });
        }
    }
}

/// Touches every float parameter, which runs burn's deferred initialisation.
struct Materialise;

impl ModuleVisitor for Materialise {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let _ = param.val();
    }
}

/// Multiplies every gradient of a module's float parameters by `factor`.
struct Scale<'a> {
    grads: &'a mut GradientsParams,
    factor: f32,
}

impl ModuleVisitor for Scale<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.remove::<D>(param.id) {
            self.grads.register::<D>(param.id, g * self.factor);
        }
    }
}

/// `torch.nn.utils.clip_grad_norm_`: scale all of `module`'s gradients so their joint L2 norm is
/// at most `max_norm` (the official translator clip, 0.1). Returns the norm before clipping.
pub fn clip_global_norm<M: Module>(
    module: &M,
    grads: &mut GradientsParams,
    max_norm: f32,
) -> Result<f32> {
    let mut v = SquaredNorm { grads, sum: None };
    module.visit(&mut v);
    let norm = match v.sum {
        Some(t) => host(t)?[0].sqrt(),
        None => return Ok(0.0),
    };
    if norm > max_norm {
        module.visit(&mut Scale {
            grads,
            factor: max_norm / (norm + 1e-6),
        });
    }
    Ok(norm)
}

/// Split `n` samples over at most `k` devices: contiguous shards whose sizes differ by at most
/// one, none empty.
pub fn shard_ranges(n: usize, k: usize) -> Vec<Range<usize>> {
    let k = k.clamp(1, n.max(1));
    let (q, r) = (n / k, n % k);
    let mut start = 0;
    (0..k)
        .map(|i| {
            let len = q + usize::from(i < r);
            start += len;
            start - len..start
        })
        .collect()
}

/// The module for each of the first `count` replicas: the main one itself, then copies forked
/// onto the other devices (same parameter ids, so their gradients map back).
fn replicate<M: Module + Clone>(m: &M, replicas: &[Replica], count: usize) -> Vec<M> {
    replicas[..count]
        .iter()
        .enumerate()
        .map(|(i, r)| {
            if i == 0 {
                m.clone()
            } else {
                m.clone().fork(&r.device)
            }
        })
        .collect()
}

/// A network forward of replica `i`: on the calling thread for the main replica, on a thread
/// of its own for the others. Batch norm's running statistics (burn's `RunningState`) keep one
/// update per thread and average them when next read, so this gives one update per step with
/// the shards' statistics averaged — burn's multi-device semantics — instead of one
/// sequential update per shard.
fn replica_call<T: Send>(i: usize, f: impl FnOnce() -> T + Send) -> T {
    if i == 0 {
        f()
    } else {
        std::thread::scope(|s| s.spawn(f).join().expect("replica forward panicked"))
    }
}

/// One shard's gradients of `module`, moved to the main device and scaled by the shard's share
/// of the batch (`None`: a single shard, taken as is).
fn shard_grads<M: Module>(
    grads: &mut Gradients,
    module: &M,
    main: &Device,
    weight: Option<f32>,
) -> GradientsParams {
    let mut gp = GradientsParams::from_module(grads, module);
    if let Some(factor) = weight {
        gp = gp.to_device(main, module);
        module.visit(&mut Scale {
            grads: &mut gp,
            factor,
        });
    }
    gp
}

/// The sum of the shards' gradients (all on the main device).
fn merge<M: Module>(module: &M, parts: Vec<GradientsParams>) -> GradientsParams {
    if parts.len() == 1 {
        return parts.into_iter().next().expect("one part");
    }
    let mut acc = GradientsAccumulator::<M>::new();
    for p in parts {
        acc.accumulate(module, p);
    }
    acc.grads()
}

fn tensor(v: &[f32], shape: [usize; 4], device: &Device) -> Tensor<4> {
    Tensor::from_data(TensorData::new(v.to_vec(), shape), device)
}

/// Cosine annealing from `base` to `base · min_fraction` over `total` iterations.
pub fn cosine_lr(base: f64, min_fraction: f64, t: u64, total: u64) -> f64 {
    let min = base * min_fraction;
    let x = (t.min(total) as f64) / (total.max(1) as f64);
    min + (base - min) * 0.5 * (1.0 + (std::f64::consts::PI * x).cos())
}

/// Weight of the penalty on eyelid/jaw outputs outside their clamps (no gradient reaches them
/// through the clamp, so without it they can stay saturated for good).
const CLAMP_EXCESS_WEIGHT: f64 = 1.0;

impl Trainer {
    /// Networks from the bundle's weights when it has them (and the sizes match), else fresh.
    pub fn new(cfg: Config, bundle: &Bundle, bank: TemplateBank, device: &Device) -> Result<Self> {
        Self::new_multi(cfg, bundle, bank, std::slice::from_ref(device))
    }

    /// As [`Trainer::new`], data-parallel over `devices` (the first is the main one, where the
    /// networks and optimiser state live; each batch is split across all of them).
    pub fn new_multi(
        cfg: Config,
        bundle: &Bundle,
        bank: TemplateBank,
        devices: &[Device],
    ) -> Result<Self> {
        let first = devices
            .first()
            .ok_or_else(|| SmirkError::Invalid("no training device given".into()))?;
        let plain = first.clone();
        let device = first.clone().autodiff();
        let a = &cfg.arch;
        let flame_config = FlameConfig {
            n_shape: a.num_shape,
            n_exp: a.num_expression,
        };
        let flame_eval = Flame::new(&bundle.flame, &bundle.assets, flame_config, &plain)?;
        let faces = bundle.flame.faces.clone();
        let face = bundle
            .assets
            .vertex_masks
            .get("face")
            .ok_or_else(|| SmirkError::missing("bundle assets", vec!["face".into()]))?;
        let render_triangles = render::face_region_triangles(&faces, face);
        let vgg = match &cfg.vgg16_weights {
            Some(p) => Some(VggPerceptual::load(std::path::Path::new(p), &device)?),
            None => None,
        };
        // Loaded only when the term is on (a network given with emotion_loss = 0 is unused).
        let emotion = match (
            &cfg.emotion_network,
            cfg.train.loss_weights.emotion_loss > 0.0,
        ) {
            (Some(p), true) => Some(EmotionLoss::load(std::path::Path::new(p), &device)?),
            _ => None,
        };
        let mut replicas = Vec::with_capacity(devices.len());
        for (i, d) in devices.iter().enumerate() {
            let dev = if i == 0 {
                device.clone()
            } else {
                d.clone().autodiff()
            };
            replicas.push(Replica {
                flame: Flame::new(&bundle.flame, &bundle.assets, flame_config, &dev)?,
                renderer: DiffRenderer::new(
                    &faces,
                    &render_triangles,
                    bundle.flame.num_vertices,
                    &dev,
                )?,
                vgg: vgg
                    .as_ref()
                    .map(|v| if i == 0 { v.clone() } else { v.fork(&dev) }),
                emotion: emotion
                    .as_ref()
                    .map(|e| if i == 0 { e.clone() } else { e.fork(&dev) }),
                device: dev,
            });
        }
        let region_weights = mask::region_weights(&bundle.assets.triangle_masks, faces.len())?;
        let enc_cfg = EncoderConfig {
            n_shape: a.num_shape,
            n_exp: a.num_expression,
        };
        let gen_cfg = TranslatorConfig {
            in_channels: 6,
            out_channels: 3,
            init_features: a.translator_init_features,
            res_blocks: a.translator_res_blocks,
        };
        let loaded = bundle.networks(&device)?;
        let (mut encoder, mut translator) = match loaded {
            Some(n) => (n.smirk_encoder, n.smirk_generator),
            None => (None, None),
        };
        if encoder.as_ref().is_some_and(|e| e.config() != enc_cfg) {
            encoder = None;
        }
        if translator.as_ref().is_some_and(|t| t.config() != gen_cfg) {
            translator = None;
        }
        // Fresh networks start from the run's seed, so two runs of one config are identical.
        // burn initialises parameters lazily, on first use, from the device's (global) RNG:
        // force it here, right after seeding, so the values never depend on what runs between
        // construction and the first step (nor on the order replicas first touch them).
        device.seed(cfg.train.seed);
        let mut encoder = encoder.unwrap_or_else(|| SmirkEncoder::new(enc_cfg, &device));
        encoder.pose_shape_size = cfg.data.pose_shape_image_size;
        encoder.visit(&mut Materialise);
        let encoder = Some(encoder);
        let translator = if a.enable_fuse_generator && cfg.train.stage == Stage::Core {
            let g = translator.unwrap_or_else(|| Translator::new(gen_cfg, &device));
            g.visit(&mut Materialise);
            Some(g)
        } else {
            None
        };
        let teacher_points = losses::teacher_points(&bundle.assets.mediapipe_indices);
        let w = &cfg.train.loss_weights;
        let lacking: Vec<usize> = (0..4)
            .filter(|&c| w.teacher_columns()[c] > 0.0 && teacher_points[c].is_none())
            .collect();
        if w.teacher > 0.0 && !lacking.is_empty() {
            return Err(SmirkError::missing(
                "the model's MediaPipe landmarks (for train.loss_weights.teacher)",
                lacking
                    .iter()
                    .flat_map(|&c| losses::TEACHER_RATIOS[c])
                    .filter(|&mp| !bundle.assets.mediapipe_indices.contains(&(mp as u32)))
                    .map(|mp| format!("point {mp}"))
                    .collect(),
            ));
        }
        let t = &cfg.train;
        let encoder_optim = AdamConfig::new().init();
        let translator_optim = AdamConfig::new()
            .with_beta_1(t.translator_betas[0] as f32)
            .with_beta_2(t.translator_betas[1] as f32)
            .init();
        Ok(Trainer {
            cfg,
            device,
            replicas,
            flame_eval,
            faces,
            render_triangles,
            region_weights,
            encoder,
            translator,
            encoder_optim,
            translator_optim,
            bank,
            eye_pairs: losses::landmark_pairs(&bundle.assets.mediapipe_indices, &losses::EYE_PAIRS),
            lip_pairs: losses::landmark_pairs(&bundle.assets.mediapipe_indices, &losses::LIP_PAIRS),
            teacher_points,
            iteration: 0,
        })
    }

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

    fn lrs(&self) -> (f64, f64) {
        let t = &self.cfg.train;
        let base_enc = t.lr * t.encoder_lr_scale;
        (
            cosine_lr(base_enc, t.min_lr_fraction, self.iteration, t.iterations),
            cosine_lr(t.lr, t.min_lr_fraction, self.iteration, t.iterations),
        )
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

    /// SMIRK's masked images for a batch (host): the hull hole dilated and cut by the render,
    /// plus mesh-sampled "extra points" moved from `from` to `to` screen vertices.
    #[allow(clippy::too_many_arguments)]
    fn masked_images(
        &self,
        batch: &Batch,
        from: &[f32],
        to: &[f32],
        rendered_masks: &[f32],
        noise: MaskingNoise,
        rng: &mut ChaCha8Rng,
    ) -> Result<Vec<f32>> {
        let (s, n) = (batch.size, batch.len);
        let v3 = from.len() / n;
        let count = mask::num_sample_points(self.cfg.train.mask_ratio as f32, s);
        let mut out = Vec::with_capacity(n * 3 * s * s);
        for i in 0..n {
            let (a, b) = (&from[i * v3..(i + 1) * v3], &to[i * v3..(i + 1) * v3]);
            let img = &batch.images[i * 3 * s * s..(i + 1) * 3 * s * s];
            let weights = mask::sampling_weights(a, &self.faces, &self.region_weights)?;
            let samples = match mask::sample_mesh_points(&weights, count, rng) {
                Ok(x) => x,
                Err(_) => mask::MeshSamples {
                    faces: vec![],
                    bary: vec![],
                },
            };
            let p1 = mask::locate_points(a, &self.faces, &samples, s)?;
            let p2 = mask::locate_points(b, &self.faces, &samples, s)?;
            let extra = mask::transfer_pixels(img, s, &p1, &p2)?;
            let hull = &batch.hull_masks[i * s * s..(i + 1) * s * s];
            let rmask = &rendered_masks[i * s * s..(i + 1) * s * s];
            let hole = mask::face_hole_mask(hull, rmask, s, self.dilation_radius(s))?;
            out.extend(mask::masked_image(img, &hole, &extra, s, noise, rng)?);
        }
        Ok(out)
    }

    /// The hull dilation radius, given for 224 px, scaled to the crop size.
    fn dilation_radius(&self, size: usize) -> usize {
        ((self.cfg.train.mask_dilation_radius * size) as f64 / 224.0).round() as usize
    }

    /// Which encoder branches this stage trains: (expression, pose, shape).
    fn trained_branches(&self) -> [bool; 3] {
        let t = &self.cfg.train;
        let all = t.stage == Stage::Pretrain;
        [
            all || t.optimize_expression,
            all || t.optimize_pose,
            all || t.optimize_shape,
        ]
    }

    /// One shard's gradients of the trained encoder branches, on the main device, weighted.
    fn encoder_grads(
        &self,
        grads: &mut Gradients,
        e: &SmirkEncoder,
        weight: Option<f32>,
    ) -> [Option<GradientsParams>; 3] {
        let [x, p, s] = self.trained_branches();
        [
            x.then(|| shard_grads(grads, &e.expression_encoder, &self.device, weight)),
            p.then(|| shard_grads(grads, &e.pose_encoder, &self.device, weight)),
            s.then(|| shard_grads(grads, &e.shape_encoder, &self.device, weight)),
        ]
    }

    /// An Adam step on the branches this stage trains (all three when pretraining), with the
    /// gradients of every shard summed (each already weighted by its share of the batch).
    fn step_encoder(
        &mut self,
        mut e: SmirkEncoder,
        parts: Vec<[Option<GradientsParams>; 3]>,
        lr: f64,
    ) -> SmirkEncoder {
        let mut by_branch: [Vec<GradientsParams>; 3] = [vec![], vec![], vec![]];
        for p in parts {
            for (k, g) in p.into_iter().enumerate() {
                by_branch[k].extend(g);
            }
        }
        let [x, p, s] = by_branch;
        if !x.is_empty() {
            let gp = merge(&e.expression_encoder, x);
            e.expression_encoder = self.encoder_optim.step(lr, e.expression_encoder, gp);
        }
        if !p.is_empty() {
            let gp = merge(&e.pose_encoder, p);
            e.pose_encoder = self.encoder_optim.step(lr, e.pose_encoder, gp);
        }
        if !s.is_empty() {
            let gp = merge(&e.shape_encoder, s);
            e.shape_encoder = self.encoder_optim.step(lr, e.shape_encoder, gp);
        }
        e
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
        let (n, s) = (batch.len, batch.size);
        let w = self.cfg.train.loss_weights.clone();
        let (lr_enc, lr_gen) = self.lrs();
        let mut losses = Losses::new();
        let mut vis = want_visuals.then(|| Visuals {
            size: s,
            len: n,
            images: batch.images.clone(),
            ..Visuals::default()
        });
        let shards = shard_ranges(n, self.replicas.len());
        let multi = shards.len() > 1;
        let share = |r: &Range<usize>| r.len() as f64 / n as f64;
        let gw = |r: &Range<usize>| multi.then(|| share(r) as f32);
        let add = |losses: &mut Losses, key: &str, v: f64, r: &Range<usize>| {
            *losses.entry(key.to_string()).or_insert(0.0) += v * share(r);
        };
        let k = batch.landmarks_mp.len() / (2 * n);
        let img_len = 3 * s * s;
        let t = self.cfg.train.clone();
        let pretrain = t.stage == Stage::Pretrain;

        // ---------------- reconstruction path ----------------
        let mut encoder = self.encoder.take().expect("encoder present");
        let mut translator = self.translator.take();
        let encs = replicate(&encoder, &self.replicas, shards.len());
        let gens: Option<Vec<Translator>> = translator
            .as_ref()
            .map(|g| replicate(g, &self.replicas, shards.len()));
        struct Rec {
            out: EncoderOutput,
            imgs: Tensor<4>,
            total: Tensor<1>,
            render: Option<DiffRender>,
        }
        let mut recs = Vec::with_capacity(shards.len());
        let (mut screen_host, mut rmask_host) = (Vec::new(), Vec::new());
        for (i, r) in shards.iter().enumerate() {
            let rep = &self.replicas[i];
            let dev = &rep.device;
            let m = r.len();
            let imgs = tensor(
                &batch.images[r.start * img_len..r.end * img_len],
                [m, 3, s, s],
                dev,
            );
            let gt_mp = Tensor::<3>::from_data(
                TensorData::new(
                    batch.landmarks_mp[r.start * k * 2..r.end * k * 2].to_vec(),
                    [m, k, 2],
                ),
                dev,
            );
            let gt_fan = Tensor::<3>::from_data(
                TensorData::new(
                    batch.landmarks_fan[r.start * 136..r.end * 136].to_vec(),
                    [m, 68, 2],
                ),
                dev,
            );
            let out = self.gate(replica_call(i, || encs[i].forward(imgs.clone()))?);
            let f = rep.flame.forward(&Self::flame_params(&out))?;
            let screen = camera::project_tensor(f.vertices.clone(), out.cam.clone());
            let lmk = camera::project_tensor(f.landmarks_mp.clone(), out.cam.clone()).slice([
                0..m,
                0..k,
                0..2,
            ]);
            let gaps = [
                ("eye_closure_loss", w.eye_closure, &self.eye_pairs),
                ("lip_gap_loss", w.lip_gap, &self.lip_pairs),
            ]
            .map(|(name, weight, pairs)| {
                (weight > 0.0)
                    .then(|| losses::gap_loss(lmk.clone(), gt_mp.clone(), pairs))
                    .flatten()
                    .map(|l| (name, weight, l))
            });
            // the shard's rows with blendshape scores
            let rows: Vec<usize> = (0..m)
                .filter(|&j| batch.teacher_valid[r.start + j])
                .collect();
            let teacher = if w.teacher > 0.0 {
                let targets = &batch.teacher[4 * r.start..4 * r.end];
                losses::teacher_loss(
                    lmk.clone(),
                    targets,
                    &rows,
                    &self.teacher_points,
                    w.teacher_columns(),
                )
            } else {
                None
            };
            let rank = (w.teacher_rank > 0.0)
                .then(|| {
                    // jaw opening, left and right eyelid: the scores' order (jawOpen, blinks).
                    // The eyelids before their clamp: a clamped value passes no gradient, so
                    // the pushes down on open eyes would be lost and the rest drift up
                    // (London's mean eyelid 0.09 -> 0.19 in 500 iterations, at a cost in
                    // landmark error); the clamp penalty keeps them near 0 instead. The jaw
                    // after its floor: before it, the closed jaws sank below and tied at 0.
                    let params = Tensor::cat(
                        vec![
                            out.jaw_params.clone().slice([0..m, 0..1]),
                            out.eyelid_raw.clone(),
                        ],
                        1,
                    );
                    let ranks = &batch.teacher_ranks[3 * r.start..3 * r.end];
                    losses::teacher_rank_loss(params, ranks, &rows)
                })
                .flatten()
                .map(|l| ("teacher_rank_loss", w.teacher_rank, l));
            let jaw_score = (w.teacher_jaw_param > 0.0)
                .then(|| {
                    let scores = &batch.teacher_scores[3 * r.start..3 * r.end];
                    let jaw = out.jaw_params.clone().slice([0..m, 0..1]);
                    losses::jaw_score_loss(jaw, scores, &rows, w.teacher_jaw_gain as f32)
                })
                .flatten()
                .map(|l| ("jaw_score_loss", w.teacher_jaw_param, l));
            let lmk_mp = losses::mse(lmk, gt_mp);
            add(&mut losses, "landmark_loss_mp", scalar(&lmk_mp)?, r);
            let mut total = lmk_mp * w.landmark_loss;
            let teacher = teacher.map(|l| ("teacher_loss", w.teacher, l));
            for (name, weight, l) in gaps
                .into_iter()
                .flatten()
                .chain(teacher)
                .chain(rank)
                .chain(jaw_score)
            {
                add(&mut losses, name, scalar(&l)?, r);
                total = total + l * weight;
            }
            let fan = camera::project_tensor(f.landmarks_fan.clone(), out.cam.clone()).slice([
                0..m,
                0..68,
                0..2,
            ]);
            if let Some(l) = losses::fan_contour_loss(fan, gt_fan, &batch.fan_valid[r.clone()]) {
                add(&mut losses, "landmark_loss_fan", scalar(&l)?, r);
                total = total + l * w.landmark_loss;
            }
            if t.optimize_expression || pretrain {
                let e = losses::regularizer(out.expression_params.clone());
                let j = losses::regularizer(out.jaw_params.clone());
                add(&mut losses, "expression_regularization", scalar(&e)?, r);
                add(&mut losses, "jaw_regularization", scalar(&j)?, r);
                total = total + e * w.expression_regularization + j * w.jaw_regularization;
                let c = out.clamp_excess.clone().powi_scalar(2).mean();
                add(&mut losses, "clamp_excess", scalar(&c)?, r);
                total = total + c * CLAMP_EXCESS_WEIGHT;
            }
            if t.optimize_shape || pretrain {
                let sh = losses::regularizer(out.shape_params.clone());
                add(&mut losses, "shape_regularization", scalar(&sh)?, r);
                total = total + sh * w.shape_regularization;
            }
            screen_host.extend(host(screen.clone().detach())?);
            let render = if translator.is_some() {
                let rr = rep.renderer.render(screen.clone(), f.vertices.clone(), s)?;
                rmask_host.extend(host(rr.mask.clone())?);
                Some(rr)
            } else {
                if let Some(v) = vis.as_mut() {
                    let rr = rep
                        .renderer
                        .render(screen.detach(), f.vertices.detach(), s)?;
                    v.renders.extend(host(rr.image)?);
                }
                None
            };
            recs.push(Rec {
                out,
                imgs,
                total,
                render,
            });
        }
        let masked = match translator.is_some() {
            true => {
                let mut rng = self.rng(1);
                Some(self.masked_images(
                    batch,
                    &screen_host,
                    &screen_host,
                    &rmask_host,
                    MaskingNoise::TRAINING,
                    &mut rng,
                )?)
            }
            false => None,
        };
        let mut enc_parts = Vec::with_capacity(shards.len());
        let mut gen_parts = Vec::with_capacity(shards.len());
        let perceptual_key = if self.replicas[0].vgg.is_some() {
            "perceptual_vgg_loss"
        } else {
            "perceptual_msssim_loss"
        };
        for (i, r) in shards.iter().enumerate() {
            let rep = &self.replicas[i];
            let rec_i = &mut recs[i];
            let mut total = rec_i.total.clone();
            if let (Some(gens), Some(masked), Some(rr)) =
                (gens.as_ref(), masked.as_ref(), rec_i.render.as_ref())
            {
                let m = r.len();
                let masked_t = tensor(
                    &masked[r.start * img_len..r.end * img_len],
                    [m, 3, s, s],
                    &rep.device,
                );
                let input = Tensor::cat(vec![rr.image.clone(), masked_t], 1);
                let synth = replica_call(i, || gens[i].forward(input.clone()))?;
                let rec = losses::l1(synth.clone(), rec_i.imgs.clone());
                let perc = match &rep.vgg {
                    Some(vgg) => vgg.loss(synth.clone(), rec_i.imgs.clone()),
                    None => losses::ms_ssim_loss(synth.clone(), rec_i.imgs.clone()),
                };
                add(&mut losses, "reconstruction_loss", scalar(&rec)?, r);
                add(&mut losses, perceptual_key, scalar(&perc)?, r);
                total = total + rec * w.reconstruction_loss + perc * w.perceptual_vgg_loss;
                if let Some(emo) = &rep.emotion {
                    // The official runs the generator a second time with its parameters set
                    // to `requires_grad_(False)` and in `eval()` mode, so this term's gradient
                    // reaches the encoder through the rendered image but never the translator.
                    // The same here: a copy of the translator frozen with `Module::freeze`
                    // (parameters as untracked leaves, BatchNorm on its running statistics,
                    // as `eval()`), run on the same input, in the same graph and the same
                    // backward as the rest of the path; the copy's parameters record no
                    // gradient, so `shard_grads` below collects only the other terms for the
                    // translator. (A second backward would cost a second pass through the
                    // encoder; detaching the input would cut the encoder off as well.)
                    let frozen = gens[i].clone().freeze();
                    let synth_p = replica_call(i, || frozen.forward(input))?;
                    let e = emo.loss(synth_p, rec_i.imgs.clone());
                    add(&mut losses, "emotion_loss", scalar(&e)?, r);
                    total = total + e * w.emotion_loss;
                }
                if let Some(v) = vis.as_mut() {
                    v.renders.extend(host(rr.image.clone().detach())?);
                    v.reconstructions.extend(host(synth.detach())?);
                }
            }
            add(&mut losses, "total_first_path", scalar(&total)?, r);
            let mut grads = total.backward();
            enc_parts.push(self.encoder_grads(&mut grads, &encs[i], gw(r)));
            if let Some(gens) = gens.as_ref() {
                gen_parts.push(shard_grads(&mut grads, &gens[i], &self.device, gw(r)));
            }
        }
        if let (Some(v), Some(m)) = (vis.as_mut(), masked) {
            v.masked = m;
        }
        encoder = self.step_encoder(encoder, enc_parts, lr_enc);
        if let Some(g) = translator.take() {
            let gp = merge(&g, gen_parts);
            translator = Some(self.translator_optim.step(lr_gen, g, gp));
        }

        // ---------------- augmented cycle path ----------------
        if let (Some(g), true) = (translator.take(), w.cycle_loss > 0.0) {
            let d = |t: &Tensor<2>| t.clone().detach();
            let rows = |t: &Tensor<2>| -> Result<Vec<Vec<f32>>> {
                let [_, c] = t.dims();
                Ok(host(t.clone().detach())?
                    .chunks(c)
                    .map(|r| r.to_vec())
                    .collect())
            };
            let all_rows = |f: &dyn Fn(&EncoderOutput) -> &Tensor<2>| -> Result<Vec<Vec<f32>>> {
                let mut v = Vec::with_capacity(n);
                for rec in &recs {
                    v.extend(rows(f(&rec.out))?);
                }
                Ok(v)
            };
            let expr = all_rows(&|o| &o.expression_params)?;
            let base = CycleParams {
                jaw: all_rows(&|o| &o.jaw_params)?
                    .iter()
                    .map(|r| [r[0], r[1], r[2]])
                    .collect(),
                eyelid: all_rows(&|o| &o.eyelid_params)?
                    .iter()
                    .map(|r| [r[0], r[1]])
                    .collect(),
                expression: expr.clone(),
            };
            if self.cfg.templates.is_none() {
                self.bank.offer(&expr);
            }
            let mut rng = self.rng(2);
            let (target, _) =
                cycle::augment(&base, &self.bank, self.cfg.arch.use_eyelids, &mut rng);
            let ne = self.cfg.arch.num_expression;
            let flat = |data: Vec<f32>, r: &Range<usize>, c: usize, dev: &Device| {
                Tensor::<2>::from_data(TensorData::new(data, [r.len(), c]), dev)
            };
            let mut targets = Vec::with_capacity(shards.len());
            let (mut screen2, mut verts2) = (Vec::new(), Vec::new());
            for (i, r) in shards.iter().enumerate() {
                let rep = &self.replicas[i];
                let o = &recs[i].out;
                let t_expr = flat(
                    target.expression[r.clone()]
                        .iter()
                        .flatten()
                        .copied()
                        .collect(),
                    r,
                    ne,
                    &rep.device,
                );
                let t_jaw = flat(
                    target.jaw[r.clone()].iter().flatten().copied().collect(),
                    r,
                    3,
                    &rep.device,
                );
                let t_eye = flat(
                    target.eyelid[r.clone()].iter().flatten().copied().collect(),
                    r,
                    2,
                    &rep.device,
                );
                let f2 = rep.flame.forward(&FlameParams {
                    shape: d(&o.shape_params),
                    expression: t_expr.clone(),
                    pose: d(&o.pose_params),
                    jaw: t_jaw.clone(),
                    eyelid: t_eye.clone(),
                    neck: None,
                    eyes: None,
                })?;
                screen2.extend(host(camera::project_tensor(
                    f2.vertices.clone(),
                    d(&o.cam),
                ))?);
                verts2.extend(host(f2.vertices)?);
                targets.push((t_expr, t_jaw, t_eye));
            }
            let v3 = verts2.len() / n;
            let (mut renders2, mut masks2) = (
                Vec::with_capacity(n * 3 * s * s),
                Vec::with_capacity(n * s * s),
            );
            for i in 0..n {
                let r = render::render(
                    &screen2[i * v3..(i + 1) * v3],
                    &verts2[i * v3..(i + 1) * v3],
                    &self.faces,
                    &self.render_triangles,
                    s,
                )?;
                renders2.extend(r.image);
                masks2.extend(r.mask);
            }
            let noise = MaskingNoise {
                extra_noise_std: 0.05,
                random_mask: self.cfg.train.cycle_random_mask as f32,
            };
            let masked2 =
                self.masked_images(batch, &screen_host, &screen2, &masks2, noise, &mut rng)?;
            let train_translator = self.iteration.is_multiple_of(2);
            let encs = replicate(&encoder, &self.replicas, shards.len());
            let gens = replicate(&g, &self.replicas, shards.len());
            let mut parts = Vec::with_capacity(shards.len());
            let mut outputs = Vec::new();
            for (i, r) in shards.iter().enumerate() {
                let dev = &self.replicas[i].device;
                let m = r.len();
                let span = r.start * img_len..r.end * img_len;
                let input = Tensor::cat(
                    vec![
                        tensor(&renders2[span.clone()], [m, 3, s, s], dev),
                        tensor(&masked2[span], [m, 3, s, s], dev),
                    ],
                    1,
                );
                let synth2 = replica_call(i, || gens[i].forward(input))?;
                let synth_in = if train_translator {
                    synth2.clone()
                } else {
                    synth2.clone().detach()
                };
                // Not gated: the gradient reaches the translator through every (frozen) branch.
                let rec = replica_call(i, || encs[i].forward(synth_in))?;
                let (t_expr, t_jaw, t_eye) = targets[i].clone();
                let mut cyc = losses::mse(rec.expression_params, t_expr)
                    + losses::mse(rec.jaw_params, t_jaw) * 10.0;
                if self.cfg.arch.use_eyelids {
                    cyc = cyc + losses::mse(rec.eyelid_params, t_eye) * 10.0;
                }
                if train_translator {
                    cyc = cyc + losses::mse(rec.shape_params, d(&recs[i].out.shape_params));
                }
                add(&mut losses, "cycle_loss", scalar(&cyc)?, r);
                let mut grads = (cyc * w.cycle_loss).backward();
                parts.push(if train_translator {
                    shard_grads(&mut grads, &gens[i], &self.device, gw(r))
                } else {
                    shard_grads(&mut grads, &encs[i].expression_encoder, &self.device, gw(r))
                });
                if vis.is_some() {
                    outputs.extend(host(synth2.detach())?);
                }
            }
            let g = if train_translator {
                let mut gp = merge(&g, parts);
                let norm =
                    clip_global_norm(&g, &mut gp, self.cfg.train.translator_grad_clip as f32)?;
                losses.insert("translator_grad_norm".into(), norm as f64);
                self.translator_optim.step(lr_gen, g, gp)
            } else {
                let gp = merge(&encoder.expression_encoder, parts);
                encoder.expression_encoder =
                    self.encoder_optim
                        .step(lr_enc, encoder.expression_encoder, gp);
                g
            };
            if let Some(v) = vis.as_mut() {
                v.cycle_renders = renders2;
                v.cycle_masked = masked2;
                v.cycle_outputs = outputs;
            }
            translator = Some(g);
        }
        self.encoder = Some(encoder);
        self.translator = translator;
        self.iteration += 1;
        losses.insert("lr_encoder".into(), lr_enc);
        losses.insert("lr_translator".into(), lr_gen);
        Ok((losses, vis))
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

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::LinearConfig;

    #[test]
    fn a_frozen_translator_copy_passes_the_gradient_to_its_input_only() {
        // The emotion term's translator pass: the input (the render) gets a gradient, the
        // translator's parameters none, while the unfrozen translator still gets one.
        let device = Device::default().autodiff();
        let cfg = TranslatorConfig {
            in_channels: 6,
            out_channels: 3,
            init_features: 4,
            res_blocks: 1,
        };
        let g = Translator::new(cfg, &device);
        // As the trainer does: parameters materialised before any copy is taken.
        g.visit(&mut Materialise);
        let x = Tensor::<4>::random(
            [1, 6, 32, 32],
            burn::tensor::Distribution::Uniform(0.0, 1.0),
            &device,
        )
        .require_grad();
        let frozen = g.clone().freeze();
        let grads = frozen.forward(x.clone()).unwrap().sum().backward();
        assert!(x.grad(&grads).is_some());
        let gp = GradientsParams::from_grads(grads, &g);
        assert!(gp.is_empty(), "{} translator gradients", gp.len());
        let grads = g.forward(x).unwrap().sum().backward();
        assert!(!GradientsParams::from_grads(grads, &g).is_empty());
    }

    #[test]
    fn global_norm_clip_scales_all_gradients_together() {
        let device = Device::default().autodiff();
        let lin = LinearConfig::new(2, 1).init(&device);
        let x = Tensor::<2>::from_data(TensorData::new(vec![3.0f32, 4.0], [1, 2]), &device);
        // d(sum y)/dW = x = (3, 4), d/db = 1: joint norm sqrt(26).
        let grads = lin.forward(x).sum().backward();
        let mut gp = GradientsParams::from_grads(grads, &lin);
        let norm = clip_global_norm(&lin, &mut gp, 0.1).unwrap();
        assert!((norm - 26f32.sqrt()).abs() < 1e-5, "{norm}");
        let after = clip_global_norm(&lin, &mut gp, 1e9).unwrap();
        assert!((after - 0.1).abs() < 1e-5, "{after}");
        // Directions are kept: W's gradient is still proportional to (3, 4).
        let w: Vec<f32> = host(gp.get::<2>(lin.weight.id).unwrap()).unwrap();
        assert!((w[0] / w[1] - 0.75).abs() < 1e-5, "{w:?}");
    }

    #[test]
    fn cosine_schedule_ends_at_one_percent() {
        assert_eq!(cosine_lr(1.0, 0.01, 0, 100), 1.0);
        assert!((cosine_lr(1.0, 0.01, 50, 100) - 0.505).abs() < 1e-12);
        assert!((cosine_lr(1.0, 0.01, 100, 100) - 0.01).abs() < 1e-12);
    }
}

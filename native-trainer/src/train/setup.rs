//! Building a [`Trainer`]: the FLAME layer and renderer on every device, the frozen loss
//! networks, the encoder and translator (from the bundle or fresh from the run's seed), and
//! the optimisers.

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::{AdamConfig, ModuleOptimizer};
use burn::tensor::{Device, Tensor};

use smirk::error::{Result, SmirkError};
use smirk::image::mask;
use smirk::model::bundle::Bundle;
use smirk::model::encoder::{EncoderConfig, SmirkEncoder};
use smirk::model::flame::{Flame, FlameConfig};
use smirk::model::translator::{Translator, TranslatorConfig};
use smirk::render;
use smirk::render::diff::DiffRenderer;

use super::{Replica, Trainer};
use crate::config::{Config, Stage};
use crate::cycle::TemplateBank;
use crate::emotion::EmotionLoss;
use crate::losses;
use crate::vgg::VggPerceptual;

/// Touches every float parameter, which runs burn's deferred initialisation.
pub(super) struct Materialise;

impl ModuleVisitor for Materialise {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let _ = param.val();
    }
}

/// The frozen perceptual and emotion networks the config names. The emotion network is
/// loaded only when its term is on (one given with `emotion_loss = 0` is unused).
fn frozen_networks(
    cfg: &Config,
    device: &Device,
) -> Result<(Option<VggPerceptual>, Option<EmotionLoss>)> {
    let vgg = match &cfg.vgg16_weights {
        Some(p) => Some(VggPerceptual::load(std::path::Path::new(p), device)?),
        None => None,
    };
    let emotion = match (
        &cfg.emotion_network,
        cfg.train.loss_weights.emotion_loss > 0.0,
    ) {
        (Some(p), true) => Some(EmotionLoss::load(std::path::Path::new(p), device)?),
        _ => None,
    };
    Ok((vgg, emotion))
}

/// The encoder and translator: the bundle's where it has them with the config's sizes, else
/// fresh. Fresh networks start from the run's seed, so two runs of one config are identical.
fn networks(
    cfg: &Config,
    bundle: &Bundle,
    device: &Device,
) -> Result<(SmirkEncoder, Option<Translator>)> {
    let a = &cfg.arch;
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
    let (mut encoder, mut translator) = match bundle.networks(device)? {
        Some(n) => (n.smirk_encoder, n.smirk_generator),
        None => (None, None),
    };
    if encoder.as_ref().is_some_and(|e| e.config() != enc_cfg) {
        encoder = None;
    }
    if translator.as_ref().is_some_and(|t| t.config() != gen_cfg) {
        translator = None;
    }
    // burn initialises parameters lazily, on first use, from the device's (global) RNG:
    // force it here, right after seeding, so the values never depend on what runs between
    // construction and the first step (nor on the order replicas first touch them).
    device.seed(cfg.train.seed);
    let mut encoder = encoder.unwrap_or_else(|| SmirkEncoder::new(enc_cfg, device));
    encoder.pose_shape_size = cfg.data.pose_shape_image_size;
    encoder.visit(&mut Materialise);
    let translator = if a.enable_fuse_generator && cfg.train.stage == Stage::Core {
        let g = translator.unwrap_or_else(|| Translator::new(gen_cfg, device));
        g.visit(&mut Materialise);
        Some(g)
    } else {
        None
    };
    Ok((encoder, translator))
}

/// The blendshape teacher's points among the model's landmarks; an error naming the points
/// the model lacks when a ratio the teacher weights needs them.
fn teacher_points(cfg: &Config, bundle: &Bundle) -> Result<[Option<[usize; 4]>; 4]> {
    let indices = &bundle.assets.mediapipe_indices;
    let points = losses::teacher_points(indices);
    let w = &cfg.train.loss_weights;
    let lacking: Vec<usize> = (0..4)
        .filter(|&c| w.teacher_columns()[c] > 0.0 && points[c].is_none())
        .collect();
    if w.teacher > 0.0 && !lacking.is_empty() {
        return Err(SmirkError::missing(
            "the model's MediaPipe landmarks (for train.loss_weights.teacher)",
            lacking
                .iter()
                .flat_map(|&c| losses::TEACHER_RATIOS[c])
                .filter(|&mp| !indices.contains(&(mp as u32)))
                .map(|mp| format!("point {mp}"))
                .collect(),
        ));
    }
    Ok(points)
}

/// Adam for the encoder (default betas) and for the translator (`train.translator_betas`).
fn optimisers(cfg: &Config) -> (ModuleOptimizer, ModuleOptimizer) {
    let t = &cfg.train;
    let encoder_optim = AdamConfig::new().init();
    let translator_optim = AdamConfig::new()
        .with_beta_1(t.translator_betas[0] as f32)
        .with_beta_2(t.translator_betas[1] as f32)
        .init();
    (encoder_optim, translator_optim)
}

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
        let flame_config = FlameConfig {
            n_shape: cfg.arch.num_shape,
            n_exp: cfg.arch.num_expression,
        };
        let flame_eval = Flame::new(&bundle.flame, &bundle.assets, flame_config, &plain)?;
        let faces = bundle.flame.faces.clone();
        let face = bundle
            .assets
            .vertex_masks
            .get("face")
            .ok_or_else(|| SmirkError::missing("bundle assets", vec!["face".into()]))?;
        let render_triangles = render::face_region_triangles(&faces, face);
        let (vgg, emotion) = frozen_networks(&cfg, &device)?;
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
        let (encoder, translator) = networks(&cfg, bundle, &device)?;
        let teacher_points = teacher_points(&cfg, bundle)?;
        let (encoder_optim, translator_optim) = optimisers(&cfg);
        let indices = &bundle.assets.mediapipe_indices;
        Ok(Trainer {
            cfg,
            device,
            replicas,
            flame_eval,
            faces,
            render_triangles,
            region_weights,
            encoder: Some(encoder),
            translator,
            encoder_optim,
            translator_optim,
            bank,
            eye_pairs: losses::landmark_pairs(indices, &losses::EYE_PAIRS),
            lip_pairs: losses::landmark_pairs(indices, &losses::LIP_PAIRS),
            teacher_points,
            iteration: 0,
        })
    }
}

//! The reconstruction path (the official `src/smirk_trainer.py`'s `step1`): encode, FLAME,
//! project and render, the landmark and regularisation losses, the translator's reconstruction
//! of the photo from the render and the masked photo, one backward and one optimiser step.

use burn::module::Module;
use burn::tensor::{Tensor, TensorData};

use smirk::camera;
use smirk::device::to_host as host;
use smirk::error::Result;
use smirk::image::mask::MaskingNoise;
use smirk::model::encoder::{EncoderOutput, SmirkEncoder};
use smirk::model::translator::Translator;
use smirk::render::diff::DiffRender;

use super::masked::MaskInputs;
use super::parallel::{merge, replica_call, replicate, shard_grads};
use super::{Iteration, Trainer, scalar};
use crate::config::Stage;
use crate::losses;

/// Weight of the penalty on eyelid/jaw outputs outside their clamps (no gradient reaches them
/// through the clamp, so without it they can stay saturated for good).
const CLAMP_EXCESS_WEIGHT: f64 = 1.0;

/// What the cycle path takes from the reconstruction path: each shard's encoder output and
/// the batch's screen-space vertices (host, `len x V x 3`).
pub(super) struct FirstPath {
    pub outs: Vec<EncoderOutput>,
    pub screen: Vec<f32>,
}

/// One shard's encoder pass: its output, photos, weighted loss so far, and (with a
/// translator) its differentiable render with the host copies the masking needs.
struct Shard {
    out: EncoderOutput,
    imgs: Tensor<4>,
    total: Tensor<1>,
    render: Option<DiffRender>,
    screen: Vec<f32>,
    render_mask: Vec<f32>,
}

impl Trainer {
    /// The reconstruction path on the whole batch: every shard's forward and losses, the
    /// masked photos (one draw over the batch), the translator's terms, backward, and the
    /// optimiser steps of the encoder's trained branches and the translator.
    pub(super) fn reconstruction_path(&mut self, it: &mut Iteration) -> Result<FirstPath> {
        let encoder = self.encoder.take().expect("encoder present");
        let translator = self.translator.take();
        let count = it.shards.len();
        let encs = replicate(&encoder, &self.replicas, count);
        let gens = translator
            .as_ref()
            .map(|g| replicate(g, &self.replicas, count));
        let mut shards = Vec::with_capacity(count);
        for (i, enc) in encs.iter().enumerate() {
            shards.push(self.encode_shard(it, i, enc, translator.is_some())?);
        }
        let screen: Vec<f32> = shards.iter().flat_map(|s| s.screen.clone()).collect();
        let masked = if translator.is_some() {
            let rmask: Vec<f32> = shards.iter().flat_map(|s| s.render_mask.clone()).collect();
            let mut rng = self.rng(1);
            let inputs = MaskInputs {
                from: &screen,
                to: &screen,
                rendered: &rmask,
                noise: MaskingNoise::TRAINING,
            };
            Some(self.masked_images(it.batch, &inputs, &mut rng)?)
        } else {
            None
        };
        let mut enc_parts = Vec::with_capacity(count);
        let mut gen_parts = Vec::with_capacity(count);
        for (i, shard) in shards.iter().enumerate() {
            let total = match (gens.as_ref(), masked.as_ref()) {
                (Some(gens), Some(masked)) => {
                    self.translator_terms(it, i, &gens[i], masked, shard)?
                }
                _ => shard.total.clone(),
            };
            it.add("total_first_path", scalar(&total)?, i);
            let mut grads = total.backward();
            enc_parts.push(self.encoder_grads(&mut grads, &encs[i], it.grad_weight(i)));
            if let Some(gens) = gens.as_ref() {
                gen_parts.push(shard_grads(
                    &mut grads,
                    &gens[i],
                    &self.device,
                    it.grad_weight(i),
                ));
            }
        }
        if let (Some(v), Some(m)) = (it.vis.as_mut(), masked) {
            v.masked = m;
        }
        self.encoder = Some(self.step_encoder(encoder, enc_parts, it.lr_enc));
        self.translator = translator.map(|g| {
            let gp = merge(&g, gen_parts);
            self.translator_optim.step(it.lr_gen, g, gp)
        });
        Ok(FirstPath {
            outs: shards.into_iter().map(|s| s.out).collect(),
            screen,
        })
    }

    /// Shard `i`'s encoder pass and landmark-side losses, and its render: differentiable
    /// when the translator reads it (`render`), else only a detached one for the pictures.
    fn encode_shard(
        &self,
        it: &mut Iteration,
        i: usize,
        enc: &SmirkEncoder,
        render: bool,
    ) -> Result<Shard> {
        let (rep, r, s) = (&self.replicas[i], it.shards[i].clone(), it.batch.size);
        let (m, k) = (r.len(), it.batch.landmarks_mp.len() / (2 * it.batch.len));
        let dev = &rep.device;
        let imgs = it.images(&it.batch.images, i, dev);
        let gt_mp = Tensor::<3>::from_data(
            TensorData::new(
                it.batch.landmarks_mp[r.start * k * 2..r.end * k * 2].to_vec(),
                [m, k, 2],
            ),
            dev,
        );
        let gt_fan = Tensor::<3>::from_data(
            TensorData::new(
                it.batch.landmarks_fan[r.start * 136..r.end * 136].to_vec(),
                [m, 68, 2],
            ),
            dev,
        );
        let out = self.gate(replica_call(i, || enc.forward(imgs.clone()))?);
        let f = rep.flame.forward(&Self::flame_params(&out))?;
        let screen = camera::project_tensor(f.vertices.clone(), out.cam.clone());
        let lmk = camera::project_tensor(f.landmarks_mp.clone(), out.cam.clone()).slice([
            0..m,
            0..k,
            0..2,
        ]);
        let extra = self.extra_landmark_terms(it, i, &out, &lmk, &gt_mp);
        let lmk_mp = losses::mse(lmk, gt_mp);
        it.add("landmark_loss_mp", scalar(&lmk_mp)?, i);
        let mut total = lmk_mp * self.cfg.train.loss_weights.landmark_loss;
        for (name, weight, l) in extra {
            it.add(name, scalar(&l)?, i);
            total = total + l * weight;
        }
        let fan = camera::project_tensor(f.landmarks_fan.clone(), out.cam.clone()).slice([
            0..m,
            0..68,
            0..2,
        ]);
        if let Some(l) = losses::fan_contour_loss(fan, gt_fan, &it.batch.fan_valid[r.clone()]) {
            it.add("landmark_loss_fan", scalar(&l)?, i);
            total = total + l * self.cfg.train.loss_weights.landmark_loss;
        }
        let total = self.regularisers(it, i, &out, total)?;
        let screen_host = host(screen.clone().detach())?;
        let (render, render_mask) = if render {
            let rr = rep.renderer.render(screen.clone(), f.vertices.clone(), s)?;
            let mask = host(rr.mask.clone())?;
            (Some(rr), mask)
        } else {
            if let Some(v) = it.vis.as_mut() {
                let rr = rep
                    .renderer
                    .render(screen.detach(), f.vertices.detach(), s)?;
                v.renders.extend(host(rr.image)?);
            }
            (None, Vec::new())
        };
        Ok(Shard {
            out,
            imgs,
            total,
            render,
            screen: screen_host,
            render_mask,
        })
    }

    /// The optional landmark terms of shard `i`, in the order they join the total: eye
    /// closure, lip gap, the blendshape teacher, its rank term, the jaw-score term and the
    /// head-pose teacher, each
    /// as (name, weight, unweighted loss); the ones weighted 0 or without rows are left out.
    fn extra_landmark_terms(
        &self,
        it: &Iteration,
        i: usize,
        out: &EncoderOutput,
        lmk: &Tensor<3>,
        gt_mp: &Tensor<3>,
    ) -> Vec<(&'static str, f64, Tensor<1>)> {
        let (w, b, r) = (&self.cfg.train.loss_weights, it.batch, &it.shards[i]);
        let m = r.len();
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
        let rows: Vec<usize> = (0..m).filter(|&j| b.teacher_valid[r.start + j]).collect();
        let teacher = if w.teacher > 0.0 {
            let targets = &b.teacher[4 * r.start..4 * r.end];
            let cols = w.teacher_columns();
            losses::teacher_loss(lmk.clone(), targets, &rows, &self.teacher_points, cols)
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
                let ranks = &b.teacher_ranks[3 * r.start..3 * r.end];
                losses::teacher_rank_loss(params, ranks, &rows)
            })
            .flatten()
            .map(|l| ("teacher_rank_loss", w.teacher_rank, l));
        let jaw_score = (w.teacher_jaw_param > 0.0)
            .then(|| {
                let scores = &b.teacher_scores[3 * r.start..3 * r.end];
                let jaw = out.jaw_params.clone().slice([0..m, 0..1]);
                losses::jaw_score_loss(jaw, scores, &rows, w.teacher_jaw_gain as f32)
            })
            .flatten()
            .map(|l| ("jaw_score_loss", w.teacher_jaw_param, l));
        let teacher = teacher.map(|l| ("teacher_loss", w.teacher, l));
        let pose = (w.pose_teacher > 0.0)
            .then(|| {
                let rows: Vec<usize> = (0..m).filter(|&j| b.pose_valid[r.start + j]).collect();
                let targets = &b.pose_forward[3 * r.start..3 * r.end];
                losses::pose_teacher_loss(out.pose_params.clone(), targets, &rows)
            })
            .flatten()
            .map(|l| ("pose_teacher_loss", w.pose_teacher, l));
        gaps.into_iter()
            .flatten()
            .chain(teacher)
            .chain(rank)
            .chain(jaw_score)
            .chain(pose)
            .collect()
    }

    /// `total` plus the regularisers of the branches this stage trains: expression and jaw
    /// (with the clamp-excess penalty) and shape.
    fn regularisers(
        &self,
        it: &mut Iteration,
        i: usize,
        out: &EncoderOutput,
        mut total: Tensor<1>,
    ) -> Result<Tensor<1>> {
        let (t, w) = (&self.cfg.train, &self.cfg.train.loss_weights);
        let pretrain = t.stage == Stage::Pretrain;
        if t.optimize_expression || pretrain {
            let e = losses::regularizer(out.expression_params.clone());
            let j = losses::regularizer(out.jaw_params.clone());
            it.add("expression_regularization", scalar(&e)?, i);
            it.add("jaw_regularization", scalar(&j)?, i);
            total = total + e * w.expression_regularization + j * w.jaw_regularization;
            let c = out.clamp_excess.clone().powi_scalar(2).mean();
            it.add("clamp_excess", scalar(&c)?, i);
            total = total + c * CLAMP_EXCESS_WEIGHT;
        }
        if t.optimize_shape || pretrain {
            let sh = losses::regularizer(out.shape_params.clone());
            it.add("shape_regularization", scalar(&sh)?, i);
            total = total + sh * w.shape_regularization;
        }
        Ok(total)
    }

    /// Shard `i`'s total with its translator terms, the translator reading the render and
    /// the `masked` photos: L1 and perceptual distance of its output from the photo and, with
    /// an emotion network, the emotion term.
    fn translator_terms(
        &self,
        it: &mut Iteration,
        i: usize,
        generator: &Translator,
        masked: &[f32],
        shard: &Shard,
    ) -> Result<Tensor<1>> {
        let (rep, w) = (&self.replicas[i], &self.cfg.train.loss_weights);
        let mut total = shard.total.clone();
        let Some(rr) = shard.render.as_ref() else {
            return Ok(total);
        };
        let input = Tensor::cat(vec![rr.image.clone(), it.images(masked, i, &rep.device)], 1);
        let synth = replica_call(i, || generator.forward(input.clone()))?;
        let rec = losses::l1(synth.clone(), shard.imgs.clone());
        let perc = match &rep.vgg {
            Some(vgg) => vgg.loss(synth.clone(), shard.imgs.clone()),
            None => losses::ms_ssim_loss(synth.clone(), shard.imgs.clone()),
        };
        let perceptual_key = if self.replicas[0].vgg.is_some() {
            "perceptual_vgg_loss"
        } else {
            "perceptual_msssim_loss"
        };
        it.add("reconstruction_loss", scalar(&rec)?, i);
        it.add(perceptual_key, scalar(&perc)?, i);
        total = total + rec * w.reconstruction_loss + perc * w.perceptual_vgg_loss;
        if let Some(emo) = &rep.emotion {
            // The official runs the generator a second time with its parameters set to
            // `requires_grad_(False)` and in `eval()` mode, so this term's gradient reaches
            // the encoder through the rendered image but never the translator. The same
            // here: a copy of the translator frozen with `Module::freeze` (parameters as
            // untracked leaves, BatchNorm on its running statistics, as `eval()`), run on
            // the same input, in the same graph and the same backward as the rest of the
            // path; the copy's parameters record no gradient, so the translator's
            // gradients hold only the other terms. (A second backward would cost a second
            // pass through the encoder; detaching the input would cut the encoder off as
            // well.)
            let frozen = generator.clone().freeze();
            let synth_p = replica_call(i, || frozen.forward(input))?;
            let e = emo.loss(synth_p, shard.imgs.clone());
            it.add("emotion_loss", scalar(&e)?, i);
            total = total + e * w.emotion_loss;
        }
        if let Some(v) = it.vis.as_mut() {
            v.renders.extend(host(rr.image.clone().detach())?);
            v.reconstructions.extend(host(synth.detach())?);
        }
        Ok(total)
    }
}

#[cfg(test)]
mod tests {
    use burn::optim::GradientsParams;
    use burn::tensor::Device;
    use smirk::model::translator::TranslatorConfig;

    use super::*;
    use crate::train::setup::Materialise;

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
}

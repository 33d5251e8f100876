//! The augmented cycle path (the official `src/smirk_trainer.py`'s `step2`): new expressions
//! from the reconstruction path's detached predictions, rendered and masked on the host,
//! translated and re-encoded; the cycle loss trains the translator on even iterations and the
//! expression encoder on odd ones.

use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor, TensorData};

use smirk::camera;
use smirk::device::to_host as host;
use smirk::error::Result;
use smirk::image::mask::MaskingNoise;
use smirk::model::encoder::{EncoderOutput, SmirkEncoder};
use smirk::model::translator::Translator;
use smirk::params::FlameParams;
use smirk::render;

use super::masked::MaskInputs;
use super::optim::clip_global_norm;
use super::parallel::{merge, replica_call, replicate, shard_grads};
use super::reconstruction::FirstPath;
use super::{Iteration, Trainer, scalar};
use crate::cycle::{self, CycleParams};
use crate::losses;

/// What every shard of the cycle path reads.
struct CycleBatch<'a> {
    first: &'a FirstPath,
    /// Per shard, the target expression, jaw and eyelids, on its device.
    targets: Vec<[Tensor<2>; 3]>,
    /// Host `len x 3 x S x S`: the targets' renders, and the photos masked for them.
    renders: Vec<f32>,
    masked: Vec<f32>,
    /// Even iterations train the translator (through a frozen encoder), odd ones the
    /// expression encoder (on a frozen translator's output).
    train_translator: bool,
}

/// Each shard's target parameters (on its device), and the batch's FLAME vertices for them
/// on the host, `len x V x 3` in screen and model space.
struct Geometry {
    targets: Vec<[Tensor<2>; 3]>,
    screen: Vec<f32>,
    vertices: Vec<f32>,
}

fn detached(t: &Tensor<2>) -> Tensor<2> {
    t.clone().detach()
}

/// A `[len, c]` tensor of rows, detached, as host rows.
fn rows(t: &Tensor<2>) -> Result<Vec<Vec<f32>>> {
    let [_, c] = t.dims();
    Ok(host(detached(t))?.chunks(c).map(|r| r.to_vec()).collect())
}

/// A shard's rows of a table as a `[rows, c]` tensor on `device`.
fn table<const C: usize>(rows: &[[f32; C]], device: &Device) -> Tensor<2> {
    let data: Vec<f32> = rows.iter().flatten().copied().collect();
    Tensor::from_data(TensorData::new(data, [rows.len(), C]), device)
}

impl Trainer {
    /// The cycle path on the whole batch with translator `g`; returns the translator (stepped
    /// on even iterations, unchanged on odd ones).
    pub(super) fn cycle_path(
        &mut self,
        it: &mut Iteration,
        first: &FirstPath,
        g: Translator,
    ) -> Result<Translator> {
        let base = self.augmentation_base(first)?;
        let mut rng = self.rng(2);
        let (target, _) = cycle::augment(&base, &self.bank, self.cfg.arch.use_eyelids, &mut rng);
        let geometry = self.target_geometry(it, first, &target)?;
        let (renders, masks) = self.render_targets(it, &geometry)?;
        let noise = MaskingNoise {
            extra_noise_std: 0.05,
            random_mask: self.cfg.train.cycle_random_mask as f32,
        };
        let inputs = MaskInputs {
            from: &first.screen,
            to: &geometry.screen,
            rendered: &masks,
            noise,
        };
        let masked = self.masked_images(it.batch, &inputs, &mut rng)?;
        let cb = CycleBatch {
            first,
            targets: geometry.targets,
            renders,
            masked,
            train_translator: self.iteration.is_multiple_of(2),
        };
        let encoder = self.encoder.take().expect("encoder present");
        let encs = replicate(&encoder, &self.replicas, it.shards.len());
        let gens = replicate(&g, &self.replicas, it.shards.len());
        let mut parts = Vec::with_capacity(it.shards.len());
        for i in 0..it.shards.len() {
            parts.push(self.cycle_shard(it, i, &encs[i], &gens[i], &cb)?);
        }
        let g = self.cycle_step(it, encoder, g, parts, cb.train_translator)?;
        if let Some(v) = it.vis.as_mut() {
            v.cycle_renders = cb.renders;
            v.cycle_masked = cb.masked;
        }
        Ok(g)
    }

    /// The reconstruction path's expression, jaw and eyelids as host rows, which the
    /// augmentation starts from; a mined template bank is offered the expressions.
    fn augmentation_base(&mut self, first: &FirstPath) -> Result<CycleParams> {
        let all_rows = |f: &dyn Fn(&EncoderOutput) -> &Tensor<2>| -> Result<Vec<Vec<f32>>> {
            let mut v = Vec::new();
            for out in &first.outs {
                v.extend(rows(f(out))?);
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
        Ok(base)
    }

    /// Each shard's target parameters on its device, and the batch's FLAME vertices for them
    /// (with the predicted shape and pose, detached) in screen and model space.
    fn target_geometry(
        &self,
        it: &Iteration,
        first: &FirstPath,
        target: &CycleParams,
    ) -> Result<Geometry> {
        let ne = self.cfg.arch.num_expression;
        let mut g = Geometry {
            targets: Vec::with_capacity(it.shards.len()),
            screen: Vec::new(),
            vertices: Vec::new(),
        };
        for (i, r) in it.shards.iter().enumerate() {
            let rep = &self.replicas[i];
            let o = &first.outs[i];
            let expression: Vec<f32> = target.expression[r.clone()]
                .iter()
                .flatten()
                .copied()
                .collect();
            let t_expr = Tensor::from_data(TensorData::new(expression, [r.len(), ne]), &rep.device);
            let t_jaw = table(&target.jaw[r.clone()], &rep.device);
            let t_eye = table(&target.eyelid[r.clone()], &rep.device);
            let f2 = rep.flame.forward(&FlameParams {
                shape: detached(&o.shape_params),
                expression: t_expr.clone(),
                pose: detached(&o.pose_params),
                jaw: t_jaw.clone(),
                eyelid: t_eye.clone(),
                neck: None,
                eyes: None,
            })?;
            let screen = camera::project_tensor(f2.vertices.clone(), detached(&o.cam));
            g.screen.extend(host(screen)?);
            g.vertices.extend(host(f2.vertices)?);
            g.targets.push([t_expr, t_jaw, t_eye]);
        }
        Ok(g)
    }

    /// The targets' renders on the host: images `len x 3 x S x S` and masks `len x S x S`.
    fn render_targets(&self, it: &Iteration, g: &Geometry) -> Result<(Vec<f32>, Vec<f32>)> {
        let (n, s) = (it.batch.len, it.batch.size);
        let v3 = g.vertices.len() / n;
        let (mut images, mut masks) = (
            Vec::with_capacity(n * 3 * s * s),
            Vec::with_capacity(n * s * s),
        );
        for i in 0..n {
            let r = render::render(
                &g.screen[i * v3..(i + 1) * v3],
                &g.vertices[i * v3..(i + 1) * v3],
                &self.faces,
                &self.render_triangles,
                s,
            )?;
            images.extend(r.image);
            masks.extend(r.mask);
        }
        Ok((images, masks))
    }

    /// Shard `i`'s cycle loss, backward, and the gradients of what this iteration trains:
    /// the translator, or the expression encoder.
    fn cycle_shard(
        &self,
        it: &mut Iteration,
        i: usize,
        enc: &SmirkEncoder,
        generator: &Translator,
        cb: &CycleBatch,
    ) -> Result<GradientsParams> {
        let dev = &self.replicas[i].device;
        let input = Tensor::cat(
            vec![
                it.images(&cb.renders, i, dev),
                it.images(&cb.masked, i, dev),
            ],
            1,
        );
        let synth2 = replica_call(i, || generator.forward(input))?;
        let synth_in = if cb.train_translator {
            synth2.clone()
        } else {
            synth2.clone().detach()
        };
        // Not gated: the gradient reaches the translator through every (frozen) branch.
        let rec = replica_call(i, || enc.forward(synth_in))?;
        let [t_expr, t_jaw, t_eye] = cb.targets[i].clone();
        let mut cyc =
            losses::mse(rec.expression_params, t_expr) + losses::mse(rec.jaw_params, t_jaw) * 10.0;
        if self.cfg.arch.use_eyelids {
            cyc = cyc + losses::mse(rec.eyelid_params, t_eye) * 10.0;
        }
        if cb.train_translator {
            let shape = detached(&cb.first.outs[i].shape_params);
            cyc = cyc + losses::mse(rec.shape_params, shape);
        }
        it.add("cycle_loss", scalar(&cyc)?, i);
        let mut grads = (cyc * self.cfg.train.loss_weights.cycle_loss).backward();
        let weight = it.grad_weight(i);
        let part = if cb.train_translator {
            shard_grads(&mut grads, generator, &self.device, weight)
        } else {
            shard_grads(&mut grads, &enc.expression_encoder, &self.device, weight)
        };
        if let Some(v) = it.vis.as_mut() {
            v.cycle_outputs.extend(host(synth2.detach())?);
        }
        Ok(part)
    }

    /// The cycle path's optimiser step on the summed shard gradients: the translator's,
    /// clipped to `train.translator_grad_clip`, or the expression encoder's. Puts the encoder
    /// back and returns the translator.
    fn cycle_step(
        &mut self,
        it: &mut Iteration,
        mut encoder: SmirkEncoder,
        g: Translator,
        parts: Vec<GradientsParams>,
        train_translator: bool,
    ) -> Result<Translator> {
        let g = if train_translator {
            let mut gp = merge(&g, parts);
            let norm = clip_global_norm(&g, &mut gp, self.cfg.train.translator_grad_clip as f32)?;
            it.losses.insert("translator_grad_norm".into(), norm as f64);
            self.translator_optim.step(it.lr_gen, g, gp)
        } else {
            let gp = merge(&encoder.expression_encoder, parts);
            encoder.expression_encoder =
                self.encoder_optim
                    .step(it.lr_enc, encoder.expression_encoder, gp);
            g
        };
        self.encoder = Some(encoder);
        Ok(g)
    }
}

//! The optimiser side: the learning-rate schedule, the encoder branches' Adam steps, and the
//! translator's gradient clip.

use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Gradients, Tensor};

use smirk::device::to_host as host;
use smirk::error::Result;
use smirk::model::encoder::SmirkEncoder;

use super::Trainer;
use super::parallel::{merge, shard_grads};
use crate::config::Stage;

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

/// Multiplies every gradient of a module's float parameters by `factor`.
pub(super) struct Scale<'a> {
    pub grads: &'a mut GradientsParams,
    pub factor: f32,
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

/// Cosine annealing from `base` to `base · min_fraction` over `total` iterations.
pub fn cosine_lr(base: f64, min_fraction: f64, t: u64, total: u64) -> f64 {
    let min = base * min_fraction;
    let x = (t.min(total) as f64) / (total.max(1) as f64);
    min + (base - min) * 0.5 * (1.0 + (std::f64::consts::PI * x).cos())
}

impl Trainer {
    /// This iteration's learning rates: (encoder, translator).
    pub(super) fn lrs(&self) -> (f64, f64) {
        let t = &self.cfg.train;
        let base_enc = t.lr * t.encoder_lr_scale;
        (
            cosine_lr(base_enc, t.min_lr_fraction, self.iteration, t.iterations),
            cosine_lr(t.lr, t.min_lr_fraction, self.iteration, t.iterations),
        )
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
    pub(super) fn encoder_grads(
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
    pub(super) fn step_encoder(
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
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::LinearConfig;
    use burn::tensor::{Device, TensorData};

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

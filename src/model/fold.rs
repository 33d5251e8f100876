//! BatchNorm folded into the convolution before it, for inference:
//! `w' = w·γ/√(σ²+ε)`, `b' = (b − μ)·γ/√(σ²+ε) + β` per output channel. The encoder and the
//! translator both fold.

use burn::module::Param;
use burn::nn::BatchNorm;
use burn::nn::conv::Conv2d;

/// `conv` followed by `bn` (inference statistics) as one convolution with a bias.
pub fn fold_batchnorm(conv: &Conv2d, bn: &BatchNorm) -> Conv2d {
    let gamma = bn.gamma.val().detach();
    let c = gamma.dims()[0];
    let scale = gamma / (bn.running_var.value().detach() + bn.epsilon).sqrt();
    let weight = conv.weight.val().detach() * scale.clone().reshape([c, 1, 1, 1]);
    let bias = match &conv.bias {
        Some(b) => b.val().detach() - bn.running_mean.value().detach(),
        None => bn.running_mean.value().detach().neg(),
    } * scale
        + bn.beta.val().detach();
    let mut out = conv.clone();
    out.weight = Param::from_tensor(weight);
    out.bias = Some(Param::from_tensor(bias));
    out
}

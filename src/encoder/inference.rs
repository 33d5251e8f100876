//! The encoder in inference form: every BatchNorm folded into the convolution before it
//! (`w' = w·γ/√(σ²+ε)`, `b' = (b − μ)·γ/√(σ²+ε) + β` per output channel), so a block is its
//! convolutions (+ ReLU) alone — no separate normalisation passes. Built once from a loaded
//! [`SmirkEncoder`] ([`SmirkEncoder::for_inference`]); the pipeline runs this form. Training
//! keeps the unfused [`SmirkEncoder`] (BatchNorm's running statistics and batch statistics).

use burn::module::Param;
use burn::nn::conv::Conv2d;
use burn::nn::{BatchNorm, Linear};
use burn::tensor::Tensor;
use burn::tensor::activation::relu;

use burn::module::Module;
use burn::tensor::Device;

use super::mobilenet::{Block, MobileNetV3};
use super::{EncoderConfig, EncoderOutput, SmirkEncoder, check_input, outputs, pose_shape_input};
use crate::error::Result;
use crate::kernels::encoder::CpuEncoder;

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

/// One timm block, folded: its convolutions in order, each with "ReLU after", and the skip.
#[derive(Debug, Clone)]
pub struct FoldedBlock {
    pub(crate) layers: Vec<(Conv2d, bool)>,
    pub(crate) has_skip: bool,
}

impl FoldedBlock {
    fn new(b: &Block) -> Self {
        fn norm(n: &Option<BatchNorm>) -> &BatchNorm {
            n.as_ref().expect("block built with its norms")
        }
        let layers = if let Some(c) = &b.conv {
            vec![(fold_batchnorm(c, &b.bn1), true)]
        } else if let Some(pwl) = &b.conv_pwl {
            let pw = b.conv_pw.as_ref().expect("ir block has conv_pw");
            let dw = b.conv_dw.as_ref().expect("ir block has conv_dw");
            vec![
                (fold_batchnorm(pw, &b.bn1), true),
                (fold_batchnorm(dw, norm(&b.bn2)), true),
                (fold_batchnorm(pwl, norm(&b.bn3)), false),
            ]
        } else {
            let dw = b.conv_dw.as_ref().expect("ds block has conv_dw");
            let pw = b.conv_pw.as_ref().expect("ds block has conv_pw");
            vec![
                (fold_batchnorm(dw, &b.bn1), true),
                (fold_batchnorm(pw, norm(&b.bn2)), false),
            ]
        };
        FoldedBlock {
            layers,
            has_skip: b.has_skip,
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let mut h = x.clone();
        for (conv, act) in &self.layers {
            h = conv.forward(h);
            if *act {
                h = relu(h);
            }
        }
        if self.has_skip { h + x } else { h }
    }
}

/// A MobileNetV3 backbone with its BatchNorms folded.
#[derive(Debug, Clone)]
pub struct FoldedMobileNetV3 {
    pub(crate) stem: Conv2d,
    pub(crate) blocks: Vec<FoldedBlock>,
}

impl FoldedMobileNetV3 {
    pub fn new(net: &MobileNetV3) -> Self {
        FoldedMobileNetV3 {
            stem: fold_batchnorm(&net.conv_stem, &net.bn1),
            blocks: net.blocks.iter().flatten().map(FoldedBlock::new).collect(),
        }
    }

    /// As [`MobileNetV3::pooled_features`]: `[N, 3, H, W]` → `[N, num_features]`.
    pub fn pooled_features(&self, x: Tensor<4>) -> Tensor<2> {
        let mut x = relu(self.stem.forward(x));
        for block in &self.blocks {
            x = block.forward(x);
        }
        let [n, c, _, _] = x.dims();
        x.mean_dim(3).mean_dim(2).reshape([n, c])
    }
}

/// The three backbones folded, the same heads, on burn's modules (any backend).
#[derive(Debug, Clone)]
pub struct FoldedEncoder {
    pub(crate) pose: FoldedMobileNetV3,
    pub(crate) shape: FoldedMobileNetV3,
    pub(crate) expression: FoldedMobileNetV3,
    pub(crate) pose_cam_layer: Linear,
    pub(crate) shape_layer: Linear,
    pub(crate) expression_layer: Linear,
}

#[derive(Debug, Clone)]
enum Form {
    Burn(Box<FoldedEncoder>),
    /// burn's CPU backend: the specialised kernels of [`crate::kernels`].
    Cpu(Box<CpuEncoder>),
}

/// [`SmirkEncoder`] for inference: BatchNorm folded, run by burn's modules or, on burn's CPU
/// backend, by [`crate::kernels`].
#[derive(Debug, Clone)]
pub struct InferenceEncoder {
    form: Form,
    config: EncoderConfig,
    /// As [`SmirkEncoder::pose_shape_size`].
    pose_shape_size: Option<usize>,
}

impl SmirkEncoder {
    /// The inference form of these weights (BatchNorm folded into the convolutions, running
    /// statistics as in eval mode). Same outputs as [`SmirkEncoder::forward`] up to float
    /// rounding. On burn's CPU backend it runs the kernels of [`crate::kernels`]; elsewhere
    /// burn's modules ([`Self::for_inference_burn`]).
    pub fn for_inference(&self) -> Result<InferenceEncoder> {
        let burn = self.for_inference_burn();
        if self.devices().first() != Some(&Device::flex()) {
            return Ok(burn);
        }
        let Form::Burn(folded) = &burn.form else {
            unreachable!("for_inference_burn builds the burn form")
        };
        Ok(InferenceEncoder {
            form: Form::Cpu(Box::new(CpuEncoder::new(folded)?)),
            config: burn.config,
            pose_shape_size: burn.pose_shape_size,
        })
    }

    /// The inference form on burn's modules whatever the device (to compare the kernels with).
    pub fn for_inference_burn(&self) -> InferenceEncoder {
        InferenceEncoder {
            form: Form::Burn(Box::new(FoldedEncoder {
                pose: FoldedMobileNetV3::new(&self.pose_encoder.encoder),
                shape: FoldedMobileNetV3::new(&self.shape_encoder.encoder),
                expression: FoldedMobileNetV3::new(&self.expression_encoder.encoder),
                pose_cam_layer: self.pose_encoder.pose_cam_layers[0].clone(),
                shape_layer: self.shape_encoder.shape_layers[0].clone(),
                expression_layer: self.expression_encoder.expression_layers[0].clone(),
            })),
            config: self.config(),
            pose_shape_size: self.pose_shape_size,
        }
    }
}

impl InferenceEncoder {
    pub fn config(&self) -> EncoderConfig {
        self.config
    }

    /// Which implementation runs: `"cpu kernels"` or `"burn"`.
    pub fn kernels(&self) -> &'static str {
        match self.form {
            Form::Burn(_) => "burn",
            Form::Cpu(_) => "cpu kernels",
        }
    }

    /// As [`SmirkEncoder::forward`].
    pub fn forward(&self, images: Tensor<4>) -> Result<EncoderOutput> {
        check_input(&images)?;
        let small = pose_shape_input(&images, self.pose_shape_size);
        let e = match &self.form {
            Form::Cpu(cpu) => return cpu.forward(images, small, self.config.n_exp),
            Form::Burn(e) => e,
        };
        let small = small.unwrap_or_else(|| images.clone());
        let features_pose = e.pose.pooled_features(small.clone());
        let features_shape = e.shape.pooled_features(small);
        let features_expression = e.expression.pooled_features(images);
        Ok(outputs(
            self.config.n_exp,
            e.pose_cam_layer.forward(features_pose.clone()),
            e.shape_layer.forward(features_shape.clone()),
            e.expression_layer.forward(features_expression.clone()),
            [features_pose, features_shape, features_expression],
        ))
    }
}

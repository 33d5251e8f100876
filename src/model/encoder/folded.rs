//! The encoder's networks with every BatchNorm folded into the convolution before it
//! ([`crate::model::fold`]), so a block is its convolutions (+ ReLU) alone, on burn's modules.
//! [`super::cpu`] builds the CPU kernels' form from these.

use burn::nn::conv::Conv2d;
use burn::nn::{BatchNorm, Linear};
use burn::tensor::Tensor;
use burn::tensor::activation::relu;

use super::mobilenet::{Block, MobileNetV3};
use crate::model::fold::fold_batchnorm;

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

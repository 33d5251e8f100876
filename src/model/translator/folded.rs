//! The U-Net with every BatchNorm folded into the convolution before it
//! ([`crate::model::fold`]), on burn's modules (any backend).

use burn::nn::conv::{Conv2d, ConvTranspose2d};
use burn::nn::pool::MaxPool2d;
use burn::tensor::Tensor;
use burn::tensor::activation::relu;
use burn::tensor::ops::PadMode;

use super::{Block, Translator, UNetBlock};
use crate::model::fold::fold_batchnorm;

/// [`UNetBlock`] with its BatchNorms folded into the convolutions.
#[derive(Debug, Clone)]
pub(super) struct FoldedUNetBlock {
    conv1: Conv2d,
    conv2: Conv2d,
}

impl FoldedUNetBlock {
    fn new(b: &UNetBlock) -> Self {
        FoldedUNetBlock {
            conv1: fold_batchnorm(&b.conv1, &b.norm1),
            conv2: fold_batchnorm(&b.conv2, &b.norm2),
        }
    }
}

impl Block for FoldedUNetBlock {
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        relu(self.conv2.forward(relu(self.conv1.forward(x))))
    }
}

/// [`ResBlock`] with its BatchNorms folded into the convolutions.
#[derive(Debug, Clone)]
pub(super) struct FoldedResBlock {
    conv1: Conv2d,
    conv2: Conv2d,
}

impl Block for FoldedResBlock {
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let h = x.clone().pad((1, 1, 1, 1), PadMode::Reflect);
        let h = relu(self.conv1.forward(h));
        let h = h.pad((1, 1, 1, 1), PadMode::Reflect);
        x + self.conv2.forward(h)
    }
}

/// The U-Net with BatchNorm folded, on burn's modules (any backend).
#[derive(Debug, Clone)]
pub(super) struct FoldedTranslator {
    pub(super) encoders: [FoldedUNetBlock; 4],
    pub(super) bottleneck: FoldedUNetBlock,
    pub(super) resnet_blocks: Vec<FoldedResBlock>,
    pub(super) upconvs: [ConvTranspose2d; 4],
    pub(super) decoders: [FoldedUNetBlock; 4],
    pub(super) conv: Conv2d,
    pub(super) pool: MaxPool2d,
}

impl Translator {
    /// A folded copy of these weights.
    pub(super) fn folded(&self) -> FoldedTranslator {
        let f = FoldedUNetBlock::new;
        FoldedTranslator {
            encoders: [
                &self.encoder1,
                &self.encoder2,
                &self.encoder3,
                &self.encoder4,
            ]
            .map(f),
            bottleneck: f(&self.bottleneck),
            resnet_blocks: self
                .resnet_blocks
                .iter()
                .map(|r| FoldedResBlock {
                    conv1: fold_batchnorm(&r.conv1, &r.norm1),
                    conv2: fold_batchnorm(&r.conv2, &r.norm2),
                })
                .collect(),
            upconvs: [&self.upconv4, &self.upconv3, &self.upconv2, &self.upconv1]
                .map(|u| u.clone()),
            decoders: [
                &self.decoder4,
                &self.decoder3,
                &self.decoder2,
                &self.decoder1,
            ]
            .map(f),
            conv: self.conv.clone(),
            pool: self.pool.clone(),
        }
    }
}

//! SMIRK's neural renderer, the translator (the official `SmirkGenerator`): a U-Net with residual
//! blocks at the bottleneck that turns [rendered face ⊕ masked photo] into a photo. Parameterised
//! by (in, out, F, R), all of which a loader reads off the weights (`TranslatorConfig::infer`).
//! Matches `src/smirk_generator.py` of georgeretsi/smirk. The checkpoint names each block's layers
//! after the block (`encoder1.enc1conv1`); `weights::TRANSLATOR_REMAP` renames them to the shared
//! `UNetBlock` fields.

pub mod cpu;
mod folded;
pub mod inference;

pub use inference::InferenceTranslator;

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig, ConvTranspose2d, ConvTranspose2dConfig};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::tensor::activation::{relu, sigmoid};
use burn::tensor::ops::PadMode;
use burn::tensor::{Device, Tensor};

use crate::error::{Result, SmirkError};

/// (in_channels, out_channels, init_features, res_blocks); released weights: (6, 3, 32, 5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct TranslatorConfig {
    pub in_channels: usize,
    pub out_channels: usize,
    pub init_features: usize,
    pub res_blocks: usize,
}

impl TranslatorConfig {
    /// The released SMIRK translator.
    pub fn released() -> Self {
        TranslatorConfig {
            in_channels: 6,
            out_channels: 3,
            init_features: 32,
            res_blocks: 5,
        }
    }

    /// Read the sizes off checkpoint shapes: `shape_of(key)` gives a key's shape (keys without
    /// the `smirk_generator.` prefix, PyTorch names).
    pub fn infer(shape_of: impl Fn(&str) -> Option<Vec<usize>>) -> Result<Self> {
        let need = |k: &str| {
            shape_of(k)
                .ok_or_else(|| SmirkError::missing("translator weights", vec![k.to_string()]))
        };
        let first = need("encoder1.enc1conv1.weight")?;
        let last = need("conv.weight")?;
        if first.len() != 4 || last.len() != 4 {
            return Err(SmirkError::shape(
                "translator conv weights",
                "4-D",
                format!("{first:?}, {last:?}"),
            ));
        }
        let mut res_blocks = 0;
        while shape_of(&format!("resnet_blocks.{res_blocks}.conv_block.1.weight")).is_some() {
            res_blocks += 1;
        }
        Ok(TranslatorConfig {
            in_channels: first[1],
            out_channels: last[0],
            init_features: first[0],
            res_blocks,
        })
    }

    /// Parameter count (excluding BatchNorm running statistics).
    pub fn num_params(&self) -> usize {
        let f = self.init_features;
        let block = |a: usize, b: usize| 9 * a * b + 2 * b + 9 * b * b + 2 * b;
        let enc = block(self.in_channels, f)
            + block(f, 2 * f)
            + block(2 * f, 4 * f)
            + block(4 * f, 8 * f);
        let bott = block(8 * f, 16 * f);
        let res = self.res_blocks * 2 * (9 * 256 * f * f + 32 * f);
        let mut dec = 0;
        for c in [8 * f, 4 * f, 2 * f, f] {
            dec += 4 * 2 * c * c + c + block(2 * c, c);
        }
        enc + bott + res + dec + f * self.out_channels + self.out_channels
    }
}

fn conv3(c_in: usize, c_out: usize, padding: PaddingConfig2d, device: &Device) -> Conv2d {
    Conv2dConfig::new([c_in, c_out], [3, 3])
        .with_padding(padding)
        .with_bias(false)
        .init(device)
}

fn bn(c: usize, device: &Device) -> BatchNorm {
    BatchNormConfig::new(c).init(device)
}

/// conv3x3 → BN → ReLU → conv3x3 → BN → ReLU (padding 1, no bias).
#[derive(Module, Debug)]
pub struct UNetBlock {
    pub conv1: Conv2d,
    pub norm1: BatchNorm,
    pub conv2: Conv2d,
    pub norm2: BatchNorm,
}

impl UNetBlock {
    fn new(c_in: usize, c_out: usize, device: &Device) -> Self {
        let pad = || PaddingConfig2d::Explicit(1, 1, 1, 1);
        UNetBlock {
            conv1: conv3(c_in, c_out, pad(), device),
            norm1: bn(c_out, device),
            conv2: conv3(c_out, c_out, pad(), device),
            norm2: bn(c_out, device),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let x = relu(self.norm1.forward(self.conv1.forward(x)));
        relu(self.norm2.forward(self.conv2.forward(x)))
    }
}

/// A block of the U-Net, as trained or folded for inference.
pub(crate) trait Block {
    fn forward(&self, x: Tensor<4>) -> Tensor<4>;
}

impl Block for UNetBlock {
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        UNetBlock::forward(self, x)
    }
}

/// `x + [reflect-pad → conv3x3 → BN → ReLU → reflect-pad → conv3x3 → BN](x)`.
#[derive(Module, Debug)]
pub struct ResBlock {
    pub conv1: Conv2d,
    pub norm1: BatchNorm,
    pub conv2: Conv2d,
    pub norm2: BatchNorm,
}

impl ResBlock {
    fn new(c: usize, device: &Device) -> Self {
        ResBlock {
            conv1: conv3(c, c, PaddingConfig2d::Valid, device),
            norm1: bn(c, device),
            conv2: conv3(c, c, PaddingConfig2d::Valid, device),
            norm2: bn(c, device),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let h = x.clone().pad((1, 1, 1, 1), PadMode::Reflect);
        let h = relu(self.norm1.forward(self.conv1.forward(h)));
        let h = h.pad((1, 1, 1, 1), PadMode::Reflect);
        x + self.norm2.forward(self.conv2.forward(h))
    }
}

impl Block for ResBlock {
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        ResBlock::forward(self, x)
    }
}

/// The U-Net's wiring over either kind of block.
pub(crate) struct UNet<'a, U, R> {
    encoders: [&'a U; 4],
    bottleneck: &'a U,
    resnet_blocks: &'a [R],
    upconvs: [&'a ConvTranspose2d; 4],
    decoders: [&'a U; 4],
    conv: &'a Conv2d,
    pool: &'a MaxPool2d,
}

impl<U: Block, R: Block> UNet<'_, U, R> {
    pub(crate) fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [enc1, enc2, enc3, enc4] = self.encoders;
        let e1 = enc1.forward(x);
        let e2 = enc2.forward(self.pool.forward(e1.clone()));
        let e3 = enc3.forward(self.pool.forward(e2.clone()));
        let e4 = enc4.forward(self.pool.forward(e3.clone()));
        let mut b = self.bottleneck.forward(self.pool.forward(e4.clone()));
        for r in self.resnet_blocks {
            b = r.forward(b);
        }
        let level = |up: &ConvTranspose2d, dec: &U, x: Tensor<4>, skip: Tensor<4>| {
            dec.forward(Tensor::cat(vec![up.forward(x), skip], 1))
        };
        let [up4, up3, up2, up1] = self.upconvs;
        let [dec4, dec3, dec2, dec1] = self.decoders;
        let d4 = level(up4, dec4, b, e4);
        let d3 = level(up3, dec3, d4, e3);
        let d2 = level(up2, dec2, d3, e2);
        let d1 = level(up1, dec1, d2, e1);
        sigmoid(self.conv.forward(d1))
    }
}

/// `[N, in, H, W]` with H, W positive multiples of 16, or an error.
pub(crate) fn check_input(x: &Tensor<4>, c: TranslatorConfig) -> Result<()> {
    let d = x.dims();
    if d[1] != c.in_channels
        || !d[2].is_multiple_of(16)
        || !d[3].is_multiple_of(16)
        || d[2] == 0
        || d[3] == 0
    {
        return Err(SmirkError::shape(
            "translator input",
            format!(
                "[N, {}, H, W] with H, W positive multiples of 16",
                c.in_channels
            ),
            format!("{d:?}"),
        ));
    }
    Ok(())
}

/// The U-Net. Levels 1..4 halve the resolution; input sides must be multiples of 16.
#[derive(Module, Debug)]
pub struct Translator {
    pub encoder1: UNetBlock,
    pub encoder2: UNetBlock,
    pub encoder3: UNetBlock,
    pub encoder4: UNetBlock,
    pub bottleneck: UNetBlock,
    pub resnet_blocks: Vec<ResBlock>,
    pub upconv4: ConvTranspose2d,
    pub decoder4: UNetBlock,
    pub upconv3: ConvTranspose2d,
    pub decoder3: UNetBlock,
    pub upconv2: ConvTranspose2d,
    pub decoder2: UNetBlock,
    pub upconv1: ConvTranspose2d,
    pub decoder1: UNetBlock,
    pub conv: Conv2d,
    pub pool: MaxPool2d,
}

fn up(c: usize, device: &Device) -> ConvTranspose2d {
    ConvTranspose2dConfig::new([c, c / 2], [2, 2])
        .with_stride([2, 2])
        .init(device)
}

impl Translator {
    pub fn new(config: TranslatorConfig, device: &Device) -> Self {
        let f = config.init_features;
        Translator {
            encoder1: UNetBlock::new(config.in_channels, f, device),
            encoder2: UNetBlock::new(f, 2 * f, device),
            encoder3: UNetBlock::new(2 * f, 4 * f, device),
            encoder4: UNetBlock::new(4 * f, 8 * f, device),
            bottleneck: UNetBlock::new(8 * f, 16 * f, device),
            resnet_blocks: (0..config.res_blocks)
                .map(|_| ResBlock::new(16 * f, device))
                .collect(),
            upconv4: up(16 * f, device),
            decoder4: UNetBlock::new(16 * f, 8 * f, device),
            upconv3: up(8 * f, device),
            decoder3: UNetBlock::new(8 * f, 4 * f, device),
            upconv2: up(4 * f, device),
            decoder2: UNetBlock::new(4 * f, 2 * f, device),
            upconv1: up(2 * f, device),
            decoder1: UNetBlock::new(2 * f, f, device),
            conv: Conv2dConfig::new([f, config.out_channels], [1, 1]).init(device),
            pool: MaxPool2dConfig::new([2, 2]).with_strides([2, 2]).init(),
        }
    }

    /// Sizes read back from the layers.
    pub fn config(&self) -> TranslatorConfig {
        let w = self.encoder1.conv1.weight.dims();
        TranslatorConfig {
            in_channels: w[1],
            out_channels: self.conv.weight.dims()[0],
            init_features: w[0],
            res_blocks: self.resnet_blocks.len(),
        }
    }

    /// # Shapes
    /// `[N, in, H, W]` (H, W multiples of 16) → `[N, out, H, W]` in (0, 1).
    ///
    /// For inference, [`Translator::for_inference`] gives the same outputs faster
    /// (BatchNorm folded into the convolutions).
    pub fn forward(&self, x: Tensor<4>) -> Result<Tensor<4>> {
        check_input(&x, self.config())?;
        Ok(UNet {
            encoders: [
                &self.encoder1,
                &self.encoder2,
                &self.encoder3,
                &self.encoder4,
            ],
            bottleneck: &self.bottleneck,
            resnet_blocks: &self.resnet_blocks,
            upconvs: [&self.upconv4, &self.upconv3, &self.upconv2, &self.upconv1],
            decoders: [
                &self.decoder4,
                &self.decoder3,
                &self.decoder2,
                &self.decoder1,
            ],
            conv: &self.conv,
            pool: &self.pool,
        }
        .forward(x))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn released_size_has_the_published_parameter_count() {
        // The released size (6, 3, 32, 5) has 31.4M parameters.
        let n = TranslatorConfig::released().num_params();
        assert!((31_300_000..31_500_000).contains(&n), "{n}");
    }

    #[test]
    fn num_params_counts_the_module() {
        let device = Device::default();
        let cfg = TranslatorConfig {
            in_channels: 6,
            out_channels: 3,
            init_features: 4,
            res_blocks: 2,
        };
        let g = Translator::new(cfg, &device);
        // burn counts BatchNorm running statistics too: 2 per channel per norm.
        let norms: usize = 2 * (4 + 8 + 16 + 32 + 64 + 64 * 2 * 2 / 2 + 32 + 16 + 8 + 4) * 2;
        assert_eq!(g.num_params(), cfg.num_params() + norms);
        assert_eq!(g.config(), cfg);
    }
}

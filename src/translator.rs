//! SMIRK's neural renderer ("SmirkGenerator", SPEC §2): a U-Net with residual blocks at the
//! bottleneck that turns [rendered face ⊕ masked photo] into a photo. Parameterised by
//! (in, out, F, R), all of which a loader reads off the weights (`TranslatorConfig::infer`).
//! Matches `src/smirk_generator.py` of georgeretsi/smirk. The checkpoint names each block's
//! layers after the block (`encoder1.enc1conv1`); `weights::GENERATOR_REMAP` renames them to
//! the shared `UNetBlock` fields.

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig, ConvTranspose2d, ConvTranspose2dConfig};
use burn::nn::pool::{MaxPool2d, MaxPool2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::tensor::activation::{relu, sigmoid};
use burn::tensor::ops::PadMode;
use burn::tensor::{Device, Tensor};

use crate::encoder::inference::fold_batchnorm;
use crate::error::{Result, SmirkError};
use crate::kernels::translator::CpuGenerator;

/// (in_channels, out_channels, init_features, res_blocks); released weights: (6, 3, 32, 5).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct TranslatorConfig {
    pub in_channels: usize,
    pub out_channels: usize,
    pub init_features: usize,
    pub res_blocks: usize,
}

impl TranslatorConfig {
    /// The released SMIRK generator.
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
trait Stage {
    fn run(&self, x: Tensor<4>) -> Tensor<4>;
}

impl Stage for UNetBlock {
    fn run(&self, x: Tensor<4>) -> Tensor<4> {
        self.forward(x)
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

impl Stage for ResBlock {
    fn run(&self, x: Tensor<4>) -> Tensor<4> {
        self.forward(x)
    }
}

/// [`UNetBlock`] with its BatchNorms folded into the convolutions.
#[derive(Debug, Clone)]
struct FoldedUNetBlock {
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

impl Stage for FoldedUNetBlock {
    fn run(&self, x: Tensor<4>) -> Tensor<4> {
        relu(self.conv2.forward(relu(self.conv1.forward(x))))
    }
}

/// [`ResBlock`] with its BatchNorms folded into the convolutions.
#[derive(Debug, Clone)]
struct FoldedResBlock {
    conv1: Conv2d,
    conv2: Conv2d,
}

impl Stage for FoldedResBlock {
    fn run(&self, x: Tensor<4>) -> Tensor<4> {
        let h = x.clone().pad((1, 1, 1, 1), PadMode::Reflect);
        let h = relu(self.conv1.forward(h));
        let h = h.pad((1, 1, 1, 1), PadMode::Reflect);
        x + self.conv2.forward(h)
    }
}

/// The U-Net's wiring over either kind of block.
struct UNet<'a, U, R> {
    encoders: [&'a U; 4],
    bottleneck: &'a U,
    resnet_blocks: &'a [R],
    upconvs: [&'a ConvTranspose2d; 4],
    decoders: [&'a U; 4],
    conv: &'a Conv2d,
    pool: &'a MaxPool2d,
}

impl<U: Stage, R: Stage> UNet<'_, U, R> {
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let [enc1, enc2, enc3, enc4] = self.encoders;
        let e1 = enc1.run(x);
        let e2 = enc2.run(self.pool.forward(e1.clone()));
        let e3 = enc3.run(self.pool.forward(e2.clone()));
        let e4 = enc4.run(self.pool.forward(e3.clone()));
        let mut b = self.bottleneck.run(self.pool.forward(e4.clone()));
        for r in self.resnet_blocks {
            b = r.run(b);
        }
        let level = |up: &ConvTranspose2d, dec: &U, x: Tensor<4>, skip: Tensor<4>| {
            dec.run(Tensor::cat(vec![up.forward(x), skip], 1))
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
fn check_input(x: &Tensor<4>, c: TranslatorConfig) -> Result<()> {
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
pub struct SmirkGenerator {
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

impl SmirkGenerator {
    pub fn new(config: TranslatorConfig, device: &Device) -> Self {
        let f = config.init_features;
        SmirkGenerator {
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
    /// For inference, [`SmirkGenerator::for_inference`] gives the same outputs faster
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

    /// The inference form of these weights: every BatchNorm folded into the convolution before
    /// it (running statistics, as in eval mode). Same outputs as [`Self::forward`] up to float
    /// rounding; the trainer keeps this unfused form. On burn's CPU backend it runs the kernels
    /// of [`crate::kernels`]; elsewhere burn's modules ([`Self::for_inference_burn`]).
    pub fn for_inference(&self) -> Result<InferenceGenerator> {
        self.clone().into_inference()
    }

    /// [`Self::for_inference`] taking the generator, whose layers are freed as they are
    /// converted (loading then holds about one copy of the weights, not two).
    pub fn into_inference(self) -> Result<InferenceGenerator> {
        if self.devices().first() != Some(&Device::flex()) {
            return Ok(self.for_inference_burn());
        }
        let config = self.config();
        Ok(InferenceGenerator {
            form: Form::Cpu(Box::new(CpuGenerator::new(self)?)),
            config,
        })
    }

    /// The inference form on burn's modules whatever the device (to compare the kernels with).
    pub fn for_inference_burn(&self) -> InferenceGenerator {
        InferenceGenerator {
            form: Form::Burn(Box::new(self.folded())),
            config: self.config(),
        }
    }

    fn folded(&self) -> FoldedGenerator {
        let f = FoldedUNetBlock::new;
        FoldedGenerator {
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

/// The U-Net with BatchNorm folded, on burn's modules (any backend).
#[derive(Debug, Clone)]
struct FoldedGenerator {
    encoders: [FoldedUNetBlock; 4],
    bottleneck: FoldedUNetBlock,
    resnet_blocks: Vec<FoldedResBlock>,
    upconvs: [ConvTranspose2d; 4],
    decoders: [FoldedUNetBlock; 4],
    conv: Conv2d,
    pool: MaxPool2d,
}

#[derive(Debug, Clone)]
enum Form {
    Burn(Box<FoldedGenerator>),
    /// burn's CPU backend: the specialised kernels of [`crate::kernels`].
    Cpu(Box<CpuGenerator>),
}

/// [`SmirkGenerator`] for inference ([`SmirkGenerator::for_inference`]): BatchNorm folded, run
/// by burn's modules or, on burn's CPU backend, by [`crate::kernels`].
#[derive(Debug, Clone)]
pub struct InferenceGenerator {
    form: Form,
    config: TranslatorConfig,
}

impl InferenceGenerator {
    pub fn config(&self) -> TranslatorConfig {
        self.config
    }

    /// Which implementation runs: `"cpu kernels"` or `"burn"`.
    pub fn kernels(&self) -> &'static str {
        match self.form {
            Form::Burn(_) => "burn",
            Form::Cpu(_) => "cpu kernels",
        }
    }

    /// [`Self::forward`] on the CPU kernels, calling `lap` with each layer's name as it ends
    /// (`smirk bench --layers`); an error on burn's modules, which run asynchronously.
    pub fn forward_laps(
        &self,
        x: Tensor<4>,
        lap: &mut crate::kernels::translator::Lap,
    ) -> Result<Tensor<4>> {
        check_input(&x, self.config)?;
        match &self.form {
            Form::Cpu(cpu) => cpu.forward_laps(x, lap),
            Form::Burn(_) => Err(SmirkError::Invalid(
                "per-layer times need the translator on the CPU kernels (not burn's modules: \
                 --burn-kernels, --unfused or --device wgpu)"
                    .into(),
            )),
        }
    }

    /// As [`SmirkGenerator::forward`].
    pub fn forward(&self, x: Tensor<4>) -> Result<Tensor<4>> {
        check_input(&x, self.config)?;
        let g = match &self.form {
            Form::Cpu(cpu) => return cpu.forward(x),
            Form::Burn(g) => g,
        };
        let [e1, e2, e3, e4] = &g.encoders;
        let [u4, u3, u2, u1] = &g.upconvs;
        let [d4, d3, d2, d1] = &g.decoders;
        Ok(UNet {
            encoders: [e1, e2, e3, e4],
            bottleneck: &g.bottleneck,
            resnet_blocks: &g.resnet_blocks,
            upconvs: [u4, u3, u2, u1],
            decoders: [d4, d3, d2, d1],
            conv: &g.conv,
            pool: &g.pool,
        }
        .forward(x))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn released_size_has_the_published_parameter_count() {
        // SPEC §2: 31.4M parameters at (6, 3, 32, 5).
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
        let g = SmirkGenerator::new(cfg, &device);
        // burn counts BatchNorm running statistics too: 2 per channel per norm.
        let norms: usize = 2 * (4 + 8 + 16 + 32 + 64 + 64 * 2 * 2 / 2 + 32 + 16 + 8 + 4) * 2;
        assert_eq!(g.num_params(), cfg.num_params() + norms);
        assert_eq!(g.config(), cfg);
    }
}

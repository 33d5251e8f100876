//! The translator (U-Net) on [`crate::kernels`]: every 3x3 convolution by Winograd F(2x2, 3x3)
//! (natively with AVX-512 those with few channels directly, [`crate::kernels::direct`])
//! with its ReLU fused (zero padding in the U-Net blocks, reflection in the residual blocks),
//! max-pooling, the 2x2 transposed convolutions, channel concatenation and the final 1x1 +
//! sigmoid, one image at a time. Built from the trained modules one convolution at a time
//! (BatchNorm folded, transformed, the folded copy dropped) so that loading never holds the
//! network's weights more than about twice.

use burn::nn::conv::{Conv2d, ConvTranspose2d};
use burn::tensor::{Tensor, TensorData};

use crate::device::to_host as host;
use crate::error::{Result, SmirkError};
use crate::kernels::{Act, Conv1x1, ConvTranspose2x2, Fmap, Pad, Winograd3x3, max_pool2};
use crate::model::fold::fold_batchnorm;
use crate::model::translator::{ResBlock, Translator, UNetBlock};

fn bias_of(bias: &Option<burn::module::Param<Tensor<1>>>, n: usize) -> Result<Vec<f32>> {
    match bias {
        Some(b) => host(b.val()),
        None => Ok(vec![0.0; n]),
    }
}

/// Layers with `cin · cout` up to this run direct (where the CPU has AVX-512 or AVX2), the
/// others by Winograd. Measured per layer at 224 px on a 2-core Xeon (ms, Winograd → direct):
/// 6x8 1.33 → 0.67, 8x8 1.41 → 0.76, 16x16 0.90 → 0.60, 16x32 0.39 → 0.30, 6x32 4.11 → 1.76;
/// from 32x32 Winograd's fewer products win (32x32 at 224 px 8.9 vs 9.5, 64x64 5.7 vs 8.5).
/// The AVX2 kernel on a Zen 3 core: 6x8 1.15 → 0.63, 8x8 1.29 → 0.79, 16x8 2.10 → 1.55, 6x32
/// 3.40 → 2.41, 16x16 at 112 px 0.81 → 0.70, 32x16 at 112 1.38 → 1.37; 32x32 at 56 px 0.64
/// vs 0.74, so the same bound.
#[cfg(target_arch = "x86_64")]
const DIRECT_MAX_CHANNELS: usize = 512;

/// A 3x3 convolution on the kernel that suits its size.
#[derive(Debug, Clone)]
enum Conv3x3 {
    Winograd(Winograd3x3),
    #[cfg(target_arch = "x86_64")]
    Direct(crate::kernels::direct::Direct3x3),
}

impl Conv3x3 {
    fn forward(&self, x: &Fmap) -> Fmap {
        match self {
            Conv3x3::Winograd(c) => c.forward(x),
            #[cfg(target_arch = "x86_64")]
            Conv3x3::Direct(c) => c.forward(x),
        }
    }
}

fn conv3x3(conv: &Conv2d, act: Act, pad: Pad) -> Result<Conv3x3> {
    let [cout, cin, kh, kw] = conv.weight.dims();
    if (kh, kw, conv.groups, conv.stride, conv.dilation) != (3, 3, 1, [1, 1], [1, 1]) {
        return Err(SmirkError::Invalid(format!(
            "translator kernels: unsupported convolution {:?}",
            conv.weight.dims()
        )));
    }
    let w = host(conv.weight.val())?;
    let b = bias_of(&conv.bias, cout)?;
    #[cfg(target_arch = "x86_64")]
    if crate::kernels::direct::Direct3x3::available() && cin * cout <= DIRECT_MAX_CHANNELS {
        return Ok(Conv3x3::Direct(crate::kernels::direct::Direct3x3::new(
            &w, b, cin, act, pad,
        )));
    }
    Ok(Conv3x3::Winograd(Winograd3x3::new(&w, b, cin, act, pad)))
}

#[derive(Debug, Clone)]
struct Block {
    conv1: Conv3x3,
    conv2: Conv3x3,
}

impl Block {
    fn unet(b: &UNetBlock) -> Result<Self> {
        Ok(Block {
            conv1: conv3x3(&fold_batchnorm(&b.conv1, &b.norm1), Act::Relu, Pad::Zero)?,
            conv2: conv3x3(&fold_batchnorm(&b.conv2, &b.norm2), Act::Relu, Pad::Zero)?,
        })
    }

    fn res(b: &ResBlock) -> Result<Self> {
        Ok(Block {
            conv1: conv3x3(&fold_batchnorm(&b.conv1, &b.norm1), Act::Relu, Pad::Reflect)?,
            conv2: conv3x3(&fold_batchnorm(&b.conv2, &b.norm2), Act::None, Pad::Reflect)?,
        })
    }

    fn forward(&self, x: &Fmap) -> Fmap {
        self.conv2.forward(&self.conv1.forward(x))
    }

    /// [`Self::forward`], calling `lap` with each convolution's name as it ends.
    fn forward_laps(&self, x: &Fmap, lap: &mut Lap, [n1, n2]: [&'static str; 2]) -> Fmap {
        let y = self.conv1.forward(x);
        lap(n1);
        let y = self.conv2.forward(&y);
        lap(n2);
        y
    }
}

/// Called with a layer's name as the layer ends (per-layer timing, `smirk bench --layers`).
pub type Lap<'a> = dyn FnMut(&'static str) + Send + 'a;

/// The names [`CpuTranslator::forward_laps`] reports, in order (PyTorch's module names; the
/// residual blocks together, each upconv with its concatenation).
const ENCODER_NAMES: [[&str; 2]; 4] = [
    ["encoder1.conv1", "encoder1.conv2"],
    ["encoder2.conv1", "encoder2.conv2"],
    ["encoder3.conv1", "encoder3.conv2"],
    ["encoder4.conv1", "encoder4.conv2"],
];
const POOL_NAMES: [&str; 4] = ["pool1", "pool2", "pool3", "pool4"];
const UP_NAMES: [&str; 4] = ["upconv4", "upconv3", "upconv2", "upconv1"];
const DECODER_NAMES: [[&str; 2]; 4] = [
    ["decoder4.conv1", "decoder4.conv2"],
    ["decoder3.conv1", "decoder3.conv2"],
    ["decoder2.conv1", "decoder2.conv2"],
    ["decoder1.conv1", "decoder1.conv2"],
];

fn up(u: &ConvTranspose2d) -> Result<ConvTranspose2x2> {
    let [cin, cout, kh, kw] = u.weight.dims();
    if (kh, kw, u.stride, u.groups, u.padding) != (2, 2, [2, 2], 1, [0, 0]) {
        return Err(SmirkError::Invalid(format!(
            "translator kernels: unsupported transposed convolution {:?}",
            u.weight.dims()
        )));
    }
    Ok(ConvTranspose2x2::new(
        &host(u.weight.val())?,
        bias_of(&u.bias, cout)?,
        cin,
    ))
}

/// The U-Net on the CPU kernels.
#[derive(Debug, Clone)]
pub struct CpuTranslator {
    encoders: [Block; 4],
    bottleneck: Block,
    resnet_blocks: Vec<Block>,
    upconvs: [ConvTranspose2x2; 4],
    decoders: [Block; 4],
    conv: Conv1x1,
}

impl CpuTranslator {
    /// Takes the translator: each layer is dropped once converted, so the burn weights and
    /// the kernels' (Winograd-transformed, 16/9 the size) coexist one layer at a time.
    pub fn new(g: Translator) -> Result<Self> {
        /// `f` of `layer`, then `layer` freed.
        fn take<T, R>(layer: T, f: impl FnOnce(&T) -> Result<R>) -> Result<R> {
            f(&layer)
        }
        let Translator {
            encoder1,
            encoder2,
            encoder3,
            encoder4,
            bottleneck,
            resnet_blocks,
            upconv4,
            decoder4,
            upconv3,
            decoder3,
            upconv2,
            decoder2,
            upconv1,
            decoder1,
            conv,
            pool: _,
        } = g;
        let [cout, _, _, _] = conv.weight.dims();
        Ok(CpuTranslator {
            encoders: [
                take(encoder1, Block::unet)?,
                take(encoder2, Block::unet)?,
                take(encoder3, Block::unet)?,
                take(encoder4, Block::unet)?,
            ],
            bottleneck: take(bottleneck, Block::unet)?,
            resnet_blocks: resnet_blocks
                .into_iter()
                .map(|r| take(r, Block::res))
                .collect::<Result<_>>()?,
            upconvs: [
                take(upconv4, up)?,
                take(upconv3, up)?,
                take(upconv2, up)?,
                take(upconv1, up)?,
            ],
            decoders: [
                take(decoder4, Block::unet)?,
                take(decoder3, Block::unet)?,
                take(decoder2, Block::unet)?,
                take(decoder1, Block::unet)?,
            ],
            conv: take(conv, |c| {
                Ok(Conv1x1::new(
                    host(c.weight.val())?,
                    bias_of(&c.bias, cout)?,
                    Act::Sigmoid,
                ))
            })?,
        })
    }

    fn forward_one(&self, x: &Fmap, lap: &mut Lap) -> Fmap {
        let mut skips: Vec<Fmap> = Vec::with_capacity(4);
        for (k, enc) in self.encoders.iter().enumerate() {
            let pooled;
            let input = match skips.last() {
                None => x,
                Some(prev) => {
                    pooled = max_pool2(prev);
                    lap(POOL_NAMES[k - 1]);
                    &pooled
                }
            };
            skips.push(enc.forward_laps(input, lap, ENCODER_NAMES[k]));
        }
        let pooled = max_pool2(skips.last().expect("four encoder levels"));
        lap(POOL_NAMES[3]);
        let mut b =
            self.bottleneck
                .forward_laps(&pooled, lap, ["bottleneck.conv1", "bottleneck.conv2"]);
        drop(pooled);
        for r in &self.resnet_blocks {
            let mut y = r.forward(&b);
            y.data.iter_mut().zip(&b.data).for_each(|(a, s)| *a += s);
            b = y;
        }
        lap("resnet_blocks");
        for (k, (up, dec)) in self.upconvs.iter().zip(&self.decoders).enumerate() {
            let skip = skips.pop().expect("one skip per level");
            let cat = up.forward_concat(&b, &skip);
            drop(skip);
            lap(UP_NAMES[k]);
            b = dec.forward_laps(&cat, lap, DECODER_NAMES[k]);
        }
        let y = self.conv.forward(&b, None);
        lap("conv");
        y
    }

    /// `[N, in, H, W]` (checked by the caller) → `[N, out, H, W]` on the input's device.
    pub fn forward(&self, x: Tensor<4>) -> Result<Tensor<4>> {
        self.forward_laps(x, &mut |_| {})
    }

    /// [`Self::forward`], calling `lap` as each layer ends with its name (in order: encoder
    /// convolutions and pools, bottleneck, the residual blocks together, each upconv with its
    /// concatenation and its decoder's convolutions, the final 1x1).
    pub fn forward_laps(&self, x: Tensor<4>, lap: &mut Lap) -> Result<Tensor<4>> {
        let [n, c, h, w] = x.dims();
        let device = x.device();
        let data = host(x)?;
        let mut out = Vec::new();
        let mut cout = 0;
        for i in 0..n {
            let img = Fmap::copied(c, h, w, &data[i * c * h * w..(i + 1) * c * h * w]);
            let y = crate::kernels::on_pool(|| self.forward_one(&img, lap));
            cout = y.c;
            out.extend_from_slice(&y.data);
        }
        Ok(Tensor::from_data(
            TensorData::new(out, [n, cout, h, w]),
            &device,
        ))
    }
}

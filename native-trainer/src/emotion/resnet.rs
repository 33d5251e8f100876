//! The ResNet-50 trunk of EMOCA's emotion network, in torchvision's layout and names, with
//! EMOCA's variant of the bottleneck (the stride on the 3×3 convolution).

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::tensor::activation::relu;
use burn::tensor::module::{avg_pool2d, max_pool2d};
use burn::tensor::ops::{AvgPoolOptions, MaxPoolOptions};
use burn::tensor::{Device, Tensor};

/// Bottlenecks per stage (ResNet-50).
pub const BLOCKS: [usize; 4] = [3, 4, 6, 3];
/// Channel expansion of a bottleneck.
pub(super) const EXPANSION: usize = 4;
/// The official network's stem width.
pub const EMOCA_WIDTH: usize = 64;

fn conv(c_in: usize, c_out: usize, k: usize, stride: usize, device: &Device) -> Conv2d {
    let p = k / 2;
    Conv2dConfig::new([c_in, c_out], [k, k])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(p, p, p, p))
        .with_bias(false)
        .init(device)
}

fn bn(c: usize, device: &Device) -> BatchNorm {
    // PyTorch's default epsilon (1e-5).
    BatchNormConfig::new(c).with_epsilon(1e-5).init(device)
}

/// `downsample = Sequential(conv1x1(stride), BatchNorm)`; `conv` is torchvision's
/// `downsample.0`, `bn` its `downsample.1`.
#[derive(Module, Debug)]
pub struct Downsample {
    pub conv: Conv2d,
    pub bn: BatchNorm,
}

/// torchvision's `Bottleneck` as EMOCA builds it (stride on the 3×3 convolution).
#[derive(Module, Debug)]
pub struct Bottleneck {
    pub conv1: Conv2d,
    pub bn1: BatchNorm,
    pub conv2: Conv2d,
    pub bn2: BatchNorm,
    pub conv3: Conv2d,
    pub bn3: BatchNorm,
    pub downsample: Option<Downsample>,
}

impl Bottleneck {
    fn new(c_in: usize, planes: usize, stride: usize, device: &Device) -> Self {
        let out = planes * EXPANSION;
        Bottleneck {
            conv1: conv(c_in, planes, 1, 1, device),
            bn1: bn(planes, device),
            conv2: conv(planes, planes, 3, stride, device),
            bn2: bn(planes, device),
            conv3: conv(planes, out, 1, 1, device),
            bn3: bn(out, device),
            downsample: (stride != 1 || c_in != out).then(|| Downsample {
                conv: conv(c_in, out, 1, stride, device),
                bn: bn(out, device),
            }),
        }
    }

    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let y = relu(self.bn1.forward(self.conv1.forward(x.clone())));
        let y = relu(self.bn2.forward(self.conv2.forward(y)));
        let y = self.bn3.forward(self.conv3.forward(y));
        let skip = match &self.downsample {
            Some(d) => d.bn.forward(d.conv.forward(x)),
            None => x,
        };
        relu(y + skip)
    }
}

/// The ResNet-50 trunk (torchvision names: `conv1`, `bn1`, `layer1`..`layer4`).
#[derive(Module, Debug)]
pub struct ResNet50 {
    pub conv1: Conv2d,
    pub bn1: BatchNorm,
    pub layer1: Vec<Bottleneck>,
    pub layer2: Vec<Bottleneck>,
    pub layer3: Vec<Bottleneck>,
    pub layer4: Vec<Bottleneck>,
}

impl ResNet50 {
    /// Randomly initialised with stem width `width` (64 for the real network).
    pub fn new(width: usize, device: &Device) -> Self {
        let mut c_in = width;
        let mut stage = |s: usize| {
            let planes = width << s;
            let stride = if s == 0 { 1 } else { 2 };
            let blocks: Vec<Bottleneck> = (0..BLOCKS[s])
                .map(|b| {
                    let blk =
                        Bottleneck::new(c_in, planes, if b == 0 { stride } else { 1 }, device);
                    c_in = planes * EXPANSION;
                    blk
                })
                .collect();
            blocks
        };
        let (layer1, layer2, layer3, layer4) = (stage(0), stage(1), stage(2), stage(3));
        ResNet50 {
            conv1: conv(3, width, 7, 2, device),
            bn1: bn(width, device),
            layer1,
            layer2,
            layer3,
            layer4,
        }
    }

    /// `avgpool(layer4(...))` flattened: `[N, 32·width]` (2048 for EMOCA's).
    pub fn features(&self, x: Tensor<4>) -> Tensor<2> {
        let x = relu(self.bn1.forward(self.conv1.forward(x)));
        let mut x = max_pool2d(
            x,
            MaxPoolOptions::new([3, 3])
                .with_stride([2, 2])
                .with_padding([1, 1]),
        );
        for layer in [&self.layer1, &self.layer2, &self.layer3, &self.layer4] {
            for b in layer {
                x = b.forward(x);
            }
        }
        // `AvgPool2d(7, stride=1)`: at 224 the 7×7 map pools to 1×1. Smaller maps (tiny test
        // inputs that are not resized) pool over all of it.
        let [_, _, h, w] = x.dims();
        let k = [h.min(7), w.min(7)];
        avg_pool2d(x, AvgPoolOptions::new(k).with_stride([1, 1])).flatten::<2>(1, 3)
    }
}

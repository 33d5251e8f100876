//! timm's MobileNetV3 "minimal" backbones (`tf_mobilenetv3_{small,large}_minimal_100`) as
//! feature extractors (`features_only=True`): stem plus block stages, no head. "Minimal" means
//! ReLU everywhere, no squeeze-excitation, 3x3 depthwise kernels; the `tf_` variants use
//! TensorFlow 'SAME' padding (extra row/column at the bottom/right) and BatchNorm eps 1e-3.
//! Field names are timm's state-dict keys, so a checkpoint loads without a remapping table.

use burn::module::Module;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{BatchNorm, BatchNormConfig, PaddingConfig2d};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};

/// BatchNorm epsilon of the TensorFlow-ported timm models.
const BN_EPS: f64 = 1e-3;

/// The two backbone sizes SMIRK uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Variant {
    /// `tf_mobilenetv3_small_minimal_100`: 576 pooled features (pose/camera branch).
    Small,
    /// `tf_mobilenetv3_large_minimal_100`: 960 pooled features (shape and expression branches).
    Large,
}

/// One block of the architecture definition (timm's `ds_`, `ir_`, `cn_` strings).
#[derive(Debug, Clone, Copy)]
enum BlockDef {
    /// Depthwise-separable: dw3x3 → BN+ReLU → pw1x1 → BN (skip when stride 1 and in == out).
    Ds { stride: usize, out: usize },
    /// Inverted residual: pw1x1 expand → BN+ReLU → dw3x3 → BN+ReLU → pw1x1 → BN (+ skip).
    Ir { stride: usize, exp: f64, out: usize },
    /// Conv-BN-ReLU 1x1 (the last stage).
    Cn { out: usize },
}

impl Variant {
    /// The stages of timm's `_gen_mobilenet_v3` arch_def for the minimal variants.
    fn stages(self) -> Vec<Vec<BlockDef>> {
        use BlockDef::*;
        let ir = |stride, exp, out| Ir { stride, exp, out };
        match self {
            Variant::Small => vec![
                vec![Ds { stride: 2, out: 16 }],
                vec![ir(2, 4.5, 24), ir(1, 3.67, 24)],
                vec![ir(2, 4.0, 40), ir(1, 6.0, 40), ir(1, 6.0, 40)],
                vec![ir(1, 3.0, 48), ir(1, 3.0, 48)],
                vec![ir(2, 6.0, 96), ir(1, 6.0, 96), ir(1, 6.0, 96)],
                vec![Cn { out: 576 }],
            ],
            Variant::Large => vec![
                vec![Ds { stride: 1, out: 16 }],
                vec![ir(2, 4.0, 24), ir(1, 3.0, 24)],
                vec![ir(2, 3.0, 40), ir(1, 3.0, 40), ir(1, 3.0, 40)],
                vec![
                    ir(2, 6.0, 80),
                    ir(1, 2.5, 80),
                    ir(1, 2.3, 80),
                    ir(1, 2.3, 80),
                ],
                vec![ir(1, 6.0, 112), ir(1, 6.0, 112)],
                vec![ir(2, 6.0, 160), ir(1, 6.0, 160), ir(1, 6.0, 160)],
                vec![Cn { out: 960 }],
            ],
        }
    }

    /// Channels of the last stage, i.e. of the pooled feature vector.
    pub fn num_features(self) -> usize {
        match self {
            Variant::Small => 576,
            Variant::Large => 960,
        }
    }
}

/// timm's `make_divisible(v, 8)`: round to the nearest multiple of 8, never below 90% of `v`.
fn make_divisible(v: f64) -> usize {
    let d = 8.0;
    let mut n = ((v + d / 2.0) / d).floor() * d;
    if n < 0.9 * v {
        n += d;
    }
    n.max(d) as usize
}

fn conv(
    c_in: usize,
    c_out: usize,
    k: usize,
    stride: usize,
    groups: usize,
    device: &Device,
) -> Conv2d {
    Conv2dConfig::new([c_in, c_out], [k, k])
        .with_stride([stride, stride])
        .with_groups(groups)
        .with_padding(PaddingConfig2d::Same)
        .with_bias(false)
        .init(device)
}

fn bn(c: usize, device: &Device) -> BatchNorm {
    BatchNormConfig::new(c).with_epsilon(BN_EPS).init(device)
}

/// One timm block. The optional convolutions say which kind it is; names are timm's keys
/// (`ds`: conv_dw, bn1, conv_pw, bn2; `ir`: conv_pw, bn1, conv_dw, bn2, conv_pwl, bn3;
/// `cn`: conv, bn1).
#[derive(Module, Debug)]
pub struct Block {
    pub conv: Option<Conv2d>,
    pub conv_pw: Option<Conv2d>,
    pub conv_dw: Option<Conv2d>,
    pub conv_pwl: Option<Conv2d>,
    pub bn1: BatchNorm,
    pub bn2: Option<BatchNorm>,
    pub bn3: Option<BatchNorm>,
    /// Residual connection (stride 1 and equal channels).
    pub has_skip: bool,
}

impl Block {
    fn new(def: BlockDef, c_in: usize, device: &Device) -> (Self, usize) {
        let empty = Block {
            conv: None,
            conv_pw: None,
            conv_dw: None,
            conv_pwl: None,
            bn1: bn(1, device),
            bn2: None,
            bn3: None,
            has_skip: false,
        };
        match def {
            BlockDef::Ds { stride, out } => (
                Block {
                    conv_dw: Some(conv(c_in, c_in, 3, stride, c_in, device)),
                    bn1: bn(c_in, device),
                    conv_pw: Some(conv(c_in, out, 1, 1, 1, device)),
                    bn2: Some(bn(out, device)),
                    has_skip: stride == 1 && c_in == out,
                    ..empty
                },
                out,
            ),
            BlockDef::Ir { stride, exp, out } => {
                let mid = make_divisible(c_in as f64 * exp);
                (
                    Block {
                        conv_pw: Some(conv(c_in, mid, 1, 1, 1, device)),
                        bn1: bn(mid, device),
                        conv_dw: Some(conv(mid, mid, 3, stride, mid, device)),
                        bn2: Some(bn(mid, device)),
                        conv_pwl: Some(conv(mid, out, 1, 1, 1, device)),
                        bn3: Some(bn(out, device)),
                        has_skip: stride == 1 && c_in == out,
                        ..empty
                    },
                    out,
                )
            }
            BlockDef::Cn { out } => (
                Block {
                    conv: Some(conv(c_in, out, 1, 1, 1, device)),
                    bn1: bn(out, device),
                    ..empty
                },
                out,
            ),
        }
    }

    /// # Shapes
    /// `[N, C_in, H, W]` → `[N, C_out, H/stride, W/stride]`
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let bn_opt =
            |b: &Option<BatchNorm>, x| b.as_ref().expect("block built with its norms").forward(x);
        let y = if let Some(c) = &self.conv {
            relu(self.bn1.forward(c.forward(x.clone())))
        } else if let Some(pwl) = &self.conv_pwl {
            let pw = self.conv_pw.as_ref().expect("ir block has conv_pw");
            let dw = self.conv_dw.as_ref().expect("ir block has conv_dw");
            let h = relu(self.bn1.forward(pw.forward(x.clone())));
            let h = relu(bn_opt(&self.bn2, dw.forward(h)));
            bn_opt(&self.bn3, pwl.forward(h))
        } else {
            let dw = self.conv_dw.as_ref().expect("ds block has conv_dw");
            let pw = self.conv_pw.as_ref().expect("ds block has conv_pw");
            let h = relu(self.bn1.forward(dw.forward(x.clone())));
            bn_opt(&self.bn2, pw.forward(h))
        };
        if self.has_skip { y + x } else { y }
    }
}

/// The backbone: `conv_stem` (3x3 stride 2, 16 channels) → `bn1` + ReLU → `blocks`.
#[derive(Module, Debug)]
pub struct MobileNetV3 {
    pub conv_stem: Conv2d,
    pub bn1: BatchNorm,
    pub blocks: Vec<Vec<Block>>,
}

impl MobileNetV3 {
    pub fn new(variant: Variant, device: &Device) -> Self {
        let mut c = 16;
        let blocks = variant
            .stages()
            .into_iter()
            .map(|stage| {
                stage
                    .into_iter()
                    .map(|def| {
                        let (b, out) = Block::new(def, c, device);
                        c = out;
                        b
                    })
                    .collect()
            })
            .collect();
        MobileNetV3 {
            conv_stem: conv(3, 16, 3, 2, 1, device),
            bn1: bn(16, device),
            blocks,
        }
    }

    /// Global-average-pooled features of the last stage.
    ///
    /// # Shapes
    /// `[N, 3, H, W]` → `[N, num_features]`
    pub fn pooled_features(&self, x: Tensor<4>) -> Tensor<2> {
        let mut x = relu(self.bn1.forward(self.conv_stem.forward(x)));
        for stage in &self.blocks {
            for block in stage {
                x = block.forward(x);
            }
        }
        let [n, c, _, _] = x.dims();
        x.mean_dim(3).mean_dim(2).reshape([n, c])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn make_divisible_matches_timm() {
        // Values timm gives for the expansion ratios of these architectures.
        assert_eq!(make_divisible(24.0 * 3.67), 88);
        assert_eq!(make_divisible(80.0 * 2.3), 184);
        assert_eq!(make_divisible(80.0 * 2.5), 200);
        assert_eq!(make_divisible(16.0 * 4.5), 72);
    }

    #[test]
    fn output_sizes_follow_same_padding() {
        let device = Device::default();
        let net = MobileNetV3::new(Variant::Small, &device);
        let x = Tensor::<4>::zeros([1, 3, 64, 64], &device);
        assert_eq!(net.pooled_features(x).dims(), [1, 576]);
    }
}

//! The encoder on [`crate::kernels`]: each folded MobileNetV3 block as its depthwise and
//! pointwise kernels (skip fused into the last one) on channels-last maps ([`super::hwc`]),
//! global pooling and the three heads, one image at a time. Built from the burn-module form
//! ([`FoldedEncoder`]), so the weights and the block structure come from one place.

use burn::nn::Linear;
use burn::nn::conv::Conv2d;
use burn::tensor::{Tensor, TensorData};

use super::hwc::{DepthwiseHwc, Hwc, PointwiseHwc, StemConv};
use super::{Act, Dense, Fmap};
use crate::device::to_host as host;
use crate::encoder::inference::{FoldedEncoder, FoldedMobileNetV3};
use crate::encoder::{EncoderOutput, outputs};
use crate::error::{Result, SmirkError};

#[derive(Debug, Clone)]
enum Layer {
    Pointwise(PointwiseHwc),
    Depthwise(DepthwiseHwc),
}

#[derive(Debug, Clone)]
struct CpuBlock {
    layers: Vec<Layer>,
    has_skip: bool,
}

/// One backbone: stem, blocks, pooled features.
#[derive(Debug, Clone)]
struct CpuMobileNet {
    stem: StemConv,
    blocks: Vec<CpuBlock>,
}

fn conv_parts(conv: &Conv2d) -> Result<(Vec<f32>, Vec<f32>)> {
    let bias = conv
        .bias
        .as_ref()
        .ok_or_else(|| SmirkError::Invalid("folded convolution without a bias".into()))?;
    Ok((host(conv.weight.val())?, host(bias.val())?))
}

fn act(relu: bool) -> Act {
    if relu { Act::Relu } else { Act::None }
}

fn layer(conv: &Conv2d, relu: bool) -> Result<Layer> {
    let [cout, cin_g, kh, kw] = conv.weight.dims();
    let (w, b) = conv_parts(conv)?;
    match (kh, kw, conv.groups, conv.dilation) {
        (1, 1, 1, _) if conv.stride == [1, 1] => {
            Ok(Layer::Pointwise(PointwiseHwc::new(&w, b, act(relu))))
        }
        (3, 3, g, [1, 1]) if g == cout && cin_g == 1 && conv.stride[0] == conv.stride[1] => Ok(
            Layer::Depthwise(DepthwiseHwc::new(&w, b, conv.stride[0], act(relu))),
        ),
        _ => Err(SmirkError::Invalid(format!(
            "encoder kernels: unsupported convolution {:?} groups {} stride {:?}",
            conv.weight.dims(),
            conv.groups,
            conv.stride
        ))),
    }
}

impl CpuMobileNet {
    fn new(net: &FoldedMobileNetV3) -> Result<Self> {
        let [_, cin, k, _] = net.stem.weight.dims();
        let (w, b) = conv_parts(&net.stem)?;
        let blocks = net
            .blocks
            .iter()
            .map(|b| {
                let layers: Vec<Layer> = b
                    .layers
                    .iter()
                    .map(|(c, r)| layer(c, *r))
                    .collect::<Result<_>>()?;
                // timm's skips close on the pointwise projection, where the kernel fuses them.
                if b.has_skip && !matches!(layers.last(), Some(Layer::Pointwise(_))) {
                    return Err(SmirkError::Invalid(
                        "encoder kernels: a residual block must end in a 1x1 convolution".into(),
                    ));
                }
                Ok(CpuBlock {
                    layers,
                    has_skip: b.has_skip,
                })
            })
            .collect::<Result<_>>()?;
        Ok(CpuMobileNet {
            stem: StemConv::new(w, b, cin, k, net.stem.stride[0], Act::Relu),
            blocks,
        })
    }

    fn pooled_features(&self, x: &Fmap) -> Vec<f32> {
        let mut x = self.stem.forward(x);
        for block in &self.blocks {
            let input = x;
            #[cfg(target_arch = "x86_64")]
            {
                let fused = match &block.layers[..] {
                    [
                        Layer::Pointwise(e),
                        Layer::Depthwise(d),
                        Layer::Pointwise(p),
                    ] => super::hwc::fused_block(Some(e), d, p, &input, block.has_skip),
                    [Layer::Depthwise(d), Layer::Pointwise(p)] => {
                        super::hwc::fused_block(None, d, p, &input, block.has_skip)
                    }
                    _ => None,
                };
                if let Some(out) = fused {
                    x = out;
                    continue;
                }
            }
            let mut h: Option<Hwc> = None;
            let last = block.layers.len() - 1;
            for (i, l) in block.layers.iter().enumerate() {
                let src = h.as_ref().unwrap_or(&input);
                let skip = (block.has_skip && i == last).then_some(&input);
                h = Some(match l {
                    Layer::Pointwise(c) => c.forward(src, skip),
                    Layer::Depthwise(d) => d.forward(src),
                });
            }
            x = h.unwrap_or(input);
        }
        x.mean_pool()
    }
}

fn dense(l: &Linear) -> Result<Dense> {
    let b = match &l.bias {
        Some(b) => host(b.val())?,
        None => vec![0.0; l.weight.dims()[1]],
    };
    Ok(Dense::new(host(l.weight.val())?, b))
}

/// The encoder's three branches on the CPU kernels.
#[derive(Debug, Clone)]
pub struct CpuEncoder {
    pose: CpuMobileNet,
    shape: CpuMobileNet,
    expression: CpuMobileNet,
    pose_cam: Dense,
    shape_head: Dense,
    expression_head: Dense,
}

impl CpuEncoder {
    pub fn new(e: &FoldedEncoder) -> Result<Self> {
        Ok(CpuEncoder {
            pose: CpuMobileNet::new(&e.pose)?,
            shape: CpuMobileNet::new(&e.shape)?,
            expression: CpuMobileNet::new(&e.expression)?,
            pose_cam: dense(&e.pose_cam_layer)?,
            shape_head: dense(&e.shape_layer)?,
            expression_head: dense(&e.expression_layer)?,
        })
    }

    /// `[N, 3, H, W]` (checked by the caller) → the encoder's outputs, on the images' device;
    /// `pose_shape`: what the pose and shape branches see instead of `images`, if not them
    /// (`[N, 3, h, w]`, [`crate::encoder::SmirkEncoder::pose_shape_size`]).
    pub fn forward(
        &self,
        images: Tensor<4>,
        pose_shape: Option<Tensor<4>>,
        n_exp: usize,
    ) -> Result<EncoderOutput> {
        let [n, c, h, w] = images.dims();
        let device = images.device();
        let data = host(images)?;
        let fmap = |data: &[f32], [c, h, w]: [usize; 3], i: usize| Fmap {
            c,
            h,
            w,
            data: data[i * c * h * w..(i + 1) * c * h * w].to_vec(),
        };
        let small = match pose_shape {
            Some(t) => {
                let [_, c, h, w] = t.dims();
                Some((host(t)?, [c, h, w]))
            }
            None => None,
        };
        let mut cols: [Vec<f32>; 6] = Default::default();
        for i in 0..n {
            let x = fmap(&data, [c, h, w], i);
            let xs = small.as_ref().map(|(d, dims)| fmap(d, *dims, i));
            let xs = xs.as_ref().unwrap_or(&x);
            // The three branches side by side with the `threads` feature.
            let (fp, (fs, fe)) = super::join(
                || self.pose.pooled_features(xs),
                || {
                    super::join(
                        || self.shape.pooled_features(xs),
                        || self.expression.pooled_features(&x),
                    )
                },
            );
            cols[0].extend(self.pose_cam.forward(&fp));
            cols[1].extend(self.shape_head.forward(&fs));
            cols[2].extend(self.expression_head.forward(&fe));
            cols[3].extend(fp);
            cols[4].extend(fs);
            cols[5].extend(fe);
        }
        let [pc, sh, ex, fp, fs, fe] = cols.map(|v| {
            let d = v.len() / n.max(1);
            Tensor::<2>::from_data(TensorData::new(v, [n, d]), &device)
        });
        Ok(outputs(n_exp, pc, sh, ex, [fp, fs, fe]))
    }
}

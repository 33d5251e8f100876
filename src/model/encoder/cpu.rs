//! The encoder on [`crate::kernels`]: each folded MobileNetV3 block as its depthwise and
//! pointwise kernels (skip fused into the last one) on channels-last maps ([`crate::kernels::hwc`]),
//! global pooling and the three heads, one image at a time. Built from the burn-module form
//! ([`FoldedEncoder`]), so the weights and the block structure come from one place.

use burn::nn::Linear;
use burn::nn::conv::Conv2d;
use burn::tensor::{Tensor, TensorData};

use crate::device::to_host as host;
use crate::error::{Result, SmirkError};
use crate::kernels::hwc::{DepthwiseHwc, Hwc, PointwiseHwc, StemConv};
use crate::kernels::{Act, Dense, Fmap};
use crate::model::encoder::folded::{FoldedEncoder, FoldedMobileNetV3};
use crate::model::encoder::{EncoderOutput, outputs};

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
    /// Multiply-adds per input pixel: the stem's, then each block's (a proxy for their time,
    /// by which [`CpuEncoder::forward`] shares the pose branch between two threads).
    costs: Vec<f64>,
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

/// `conv`'s multiply-adds per input pixel, and its output's pixels per input pixel, for an
/// input at `px` pixels per network-input pixel.
fn conv_cost(conv: &Conv2d, px: f64) -> (f64, f64) {
    let [cout, cin_g, kh, kw] = conv.weight.dims();
    let out = px / (conv.stride[0] * conv.stride[1]) as f64;
    ((cout * cin_g * kh * kw) as f64 * out, out)
}

impl CpuMobileNet {
    fn new(net: &FoldedMobileNetV3) -> Result<Self> {
        let [_, cin, k, _] = net.stem.weight.dims();
        let (w, b) = conv_parts(&net.stem)?;
        let (stem_cost, mut px) = conv_cost(&net.stem, 1.0);
        let mut costs = vec![stem_cost];
        for b in &net.blocks {
            let mut cost = 0.0;
            for (c, _) in &b.layers {
                let (m, p) = conv_cost(c, px);
                cost += m;
                px = p;
            }
            costs.push(cost);
        }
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
            costs,
        })
    }

    fn pooled_features(&self, x: &Fmap) -> Vec<f32> {
        self.blocks(self.stem.forward(x), 0..self.blocks.len())
            .mean_pool()
    }

    /// Multiply-adds of the whole branch for an input of `px` pixels.
    fn cost(&self, px: usize) -> f64 {
        self.costs.iter().sum::<f64>() * px as f64
    }

    /// The number of blocks, from the first, whose cost with the stem's reaches `target`
    /// multiply-adds for an input of `px` pixels.
    fn blocks_costing(&self, target: f64, px: usize) -> usize {
        let mut sum = 0.0;
        for (i, c) in self.costs.iter().enumerate() {
            sum += c * px as f64;
            if sum >= target {
                return i;
            }
        }
        self.blocks.len()
    }

    /// The blocks in `range` on `x` (the stem's output for a range from 0).
    fn blocks(&self, mut x: Hwc, range: std::ops::Range<usize>) -> Hwc {
        for block in &self.blocks[range] {
            let input = x;
            #[cfg(target_arch = "x86_64")]
            {
                let fused = match &block.layers[..] {
                    [
                        Layer::Pointwise(e),
                        Layer::Depthwise(d),
                        Layer::Pointwise(p),
                    ] => crate::kernels::hwc::fused_block(Some(e), d, p, &input, block.has_skip),
                    [Layer::Depthwise(d), Layer::Pointwise(p)] => {
                        crate::kernels::hwc::fused_block(None, d, p, &input, block.has_skip)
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
        x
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
    /// (`[N, 3, h, w]`, [`crate::model::encoder::SmirkEncoder::pose_shape_size`]).
    pub fn forward(
        &self,
        images: Tensor<4>,
        pose_shape: Option<Tensor<4>>,
        n_exp: usize,
    ) -> Result<EncoderOutput> {
        let [n, c, h, w] = images.dims();
        let device = images.device();
        let data = host(images)?;
        let fmap = |data: &[f32], [c, h, w]: [usize; 3], i: usize| {
            Fmap::copied(c, h, w, &data[i * c * h * w..(i + 1) * c * h * w])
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
            let (fp, fs, fe) = self.branches(xs, &x);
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

    /// The pooled features of the pose, shape (both on `xs`) and expression (on `x`) branches.
    /// With the `threads` feature on two threads: one runs the pose branch's first blocks and
    /// then the expression branch, the other the shape branch and then the pose branch's
    /// remaining blocks, cut where the two threads' multiply-adds balance. The cut map is sent
    /// over a channel long before the shape branch ends (a fifth of a branch against a whole
    /// one); run in order (no `threads`, or one worker) the sender's side runs first.
    fn branches(&self, xs: &Fmap, x: &Fmap) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let px_s = xs.h * xs.w;
        let (pose, shape, expr) = (
            self.pose.cost(px_s),
            self.shape.cost(px_s),
            self.expression.cost(x.h * x.w),
        );
        // head + expression = shape + (pose - head).
        let cut = self.pose.blocks_costing((pose + shape - expr) / 2.0, px_s);
        let (tx, rx) = std::sync::mpsc::sync_channel::<Hwc>(1);
        let (fe, (fs, fp)) = crate::kernels::join(
            move || {
                let head = self.pose.blocks(self.pose.stem.forward(xs), 0..cut);
                // The receiver lives until it has received.
                let _ = tx.send(head);
                self.expression.pooled_features(x)
            },
            move || {
                let fs = self.shape.pooled_features(xs);
                let head = rx.recv().expect("the pose branch's first blocks");
                let fp = self
                    .pose
                    .blocks(head, cut..self.pose.blocks.len())
                    .mean_pool();
                (fs, fp)
            },
        );
        (fp, fs, fe)
    }
}

//! SMIRK's encoder: three independent MobileNetV3 branches, each pooled and fed to
//! one Linear layer — pose+camera, FLAME shape, and expression+eyelids+jaw. Matches
//! `SmirkEncoder` of the official code (georgeretsi/smirk, `src/smirk_encoder.py`); field names
//! are its state-dict keys.

pub mod cpu;
pub mod folded;
pub mod inference;
pub mod mobilenet;

use burn::module::{Module, Param};
use burn::nn::{Linear, LinearConfig};
use burn::tensor::activation::relu;
use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
use burn::tensor::{Device, Tensor, TensorData};

use crate::error::{Result, SmirkError};
pub use inference::InferenceEncoder;
use mobilenet::{MobileNetV3, Variant};

/// Encoder sizes (the released model: 300 shape, 50 expression coefficients).
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct EncoderConfig {
    pub n_shape: usize,
    pub n_exp: usize,
}

impl Default for EncoderConfig {
    fn default() -> Self {
        EncoderConfig {
            n_shape: 300,
            n_exp: 50,
        }
    }
}

/// A branch: backbone → global average pool → `layers.0` (a one-element `nn.Sequential`).
#[derive(Module, Debug)]
pub struct PoseEncoder {
    pub encoder: MobileNetV3,
    pub pose_cam_layers: Vec<Linear>,
}

#[derive(Module, Debug)]
pub struct ShapeEncoder {
    pub encoder: MobileNetV3,
    pub shape_layers: Vec<Linear>,
}

#[derive(Module, Debug)]
pub struct ExpressionEncoder {
    pub encoder: MobileNetV3,
    pub expression_layers: Vec<Linear>,
}

/// The three branches.
#[derive(Module, Debug)]
pub struct SmirkEncoder {
    pub pose_encoder: PoseEncoder,
    pub shape_encoder: ShapeEncoder,
    pub expression_encoder: ExpressionEncoder,
    /// The side the pose and shape branches see: when set (and not the input's), the input
    /// resized to it, bilinearly, while the expression branch sees the input itself (a bundle's
    /// `pose_shape_image_size`: the open default's expression encoder reads a larger crop than
    /// its pose and shape encoders were trained on). `None`: all three see the input (SMIRK).
    pub pose_shape_size: Option<usize>,
}

/// What the pose and shape branches see when it is not `images` itself: `images` resized to
/// `size` (see [`SmirkEncoder::pose_shape_size`]).
pub(crate) fn pose_shape_input(images: &Tensor<4>, size: Option<usize>) -> Option<Tensor<4>> {
    let [_, _, h, w] = images.dims();
    let s = size.filter(|&s| (h, w) != (s, s))?;
    Some(interpolate(
        images.clone(),
        InterpolateOptions::new(InterpolateMode::Bilinear)
            .with_align_corners(false)
            .with_output_size([s, s]),
    ))
}

/// What the encoder predicts for a batch of N crops (all `[N, k]`).
#[derive(Debug, Clone)]
pub struct EncoderOutput {
    /// Global rotation, axis-angle.
    pub pose_params: Tensor<2>,
    /// Orthographic camera (s, tx, ty).
    pub cam: Tensor<2>,
    pub shape_params: Tensor<2>,
    pub expression_params: Tensor<2>,
    /// Clamped to [0, 1].
    pub eyelid_params: Tensor<2>,
    /// [relu(open), clamp(±0.2), clamp(±0.2)].
    pub jaw_params: Tensor<2>,
    /// How far the expression head's eyelid and jaw outputs lie outside their clamps, `[N, 5]`
    /// (0 inside): the clamps pass no gradient there, so the trainer penalises this to bring
    /// them back.
    pub clamp_excess: Tensor<2>,
    /// The expression head's eyelid outputs before their clamp to [0, 1], `[N, 2]`: for losses
    /// that must reach a clamped value (the trainer's rank term).
    pub eyelid_raw: Tensor<2>,
    /// Pooled backbone features (debugging and the fixtures): 576, 960, 960.
    pub features_pose: Tensor<2>,
    pub features_shape: Tensor<2>,
    pub features_expression: Tensor<2>,
}

/// A head's Linear for fresh training: weight and bias scaled (the official `init_weights`),
/// then some biases set — with their weights zeroed too when `pin` (the camera scale, 7).
fn head(
    c_in: usize,
    c_out: usize,
    scale: f32,
    biases: &[(usize, f32)],
    pin: bool,
    device: &Device,
) -> Vec<Linear> {
    let mut l = LinearConfig::new(c_in, c_out).init(device);
    let mut keep_w = vec![1.0f32; c_out];
    let mut keep_b = vec![1.0f32; c_out];
    let mut add = vec![0.0f32; c_out];
    for &(k, v) in biases {
        keep_b[k] = 0.0;
        add[k] = v;
        if pin {
            keep_w[k] = 0.0;
        }
    }
    let row = |v: Vec<f32>| Tensor::<1>::from_data(TensorData::new(v, [c_out]), device);
    let w = l.weight.val() * scale * row(keep_w).reshape([1, c_out]);
    // detached: on an autodiff device the product is not a leaf, and parameters must be
    l.weight = Param::from_tensor(w.detach());
    if let Some(b) = l.bias.take() {
        let b = b.val() * scale * row(keep_b) + row(add);
        l.bias = Some(Param::from_tensor(b.detach()));
    }
    vec![l]
}

impl SmirkEncoder {
    /// Fresh random weights, the heads initialised as the official `init_weights` (camera scale
    /// 7, pose ~0, shape 0) and the expression head near 0 with eyelids and jaw opening inside
    /// their clamps: otherwise those outputs saturate and stop learning.
    pub fn new(config: EncoderConfig, device: &Device) -> Self {
        let (small, large) = (Variant::Small.num_features(), Variant::Large.num_features());
        let n_exp = config.n_exp;
        SmirkEncoder {
            pose_encoder: PoseEncoder {
                encoder: MobileNetV3::new(Variant::Small, device),
                // official init: pose/camera outputs ~0 except the camera scale, 7
                pose_cam_layers: head(small, 6, 1e-3, &[(3, 7.0)], true, device),
            },
            shape_encoder: ShapeEncoder {
                encoder: MobileNetV3::new(Variant::Large, device),
                // official init: shape starts at exactly 0 (the mean face)
                shape_layers: head(large, config.n_shape, 0.0, &[], false, device),
            },
            expression_encoder: ExpressionEncoder {
                encoder: MobileNetV3::new(Variant::Large, device),
                // The official scales these by 0.1 on an ImageNet-pretrained backbone; from a
                // random one that still saturates the clamped jaw sides (±0.2) and eyelids,
                // where the gradient is zero for good. So: ~0 outputs, and the eyelids and
                // jaw opening start inside their ranges.
                expression_layers: head(
                    large,
                    n_exp + 5,
                    1e-3,
                    &[(n_exp, 0.1), (n_exp + 1, 0.1), (n_exp + 2, 0.05)],
                    false,
                    device,
                ),
            },
            pose_shape_size: None,
        }
    }

    /// Sizes read back from the heads.
    pub fn config(&self) -> EncoderConfig {
        let out = |l: &[Linear]| l[0].weight.dims()[1];
        EncoderConfig {
            n_shape: out(&self.shape_encoder.shape_layers),
            n_exp: out(&self.expression_encoder.expression_layers) - 5,
        }
    }

    /// # Shapes
    /// `images`: `[N, 3, H, W]` RGB in [0, 1] (224x224 for the released weights; no mean/std).
    ///
    /// For inference, [`SmirkEncoder::for_inference`] gives the same outputs faster
    /// (BatchNorm folded into the convolutions).
    pub fn forward(&self, images: Tensor<4>) -> Result<EncoderOutput> {
        check_input(&images)?;
        let small =
            pose_shape_input(&images, self.pose_shape_size).unwrap_or_else(|| images.clone());
        let features_pose = self.pose_encoder.encoder.pooled_features(small.clone());
        let features_shape = self.shape_encoder.encoder.pooled_features(small);
        let features_expression = self.expression_encoder.encoder.pooled_features(images);
        Ok(outputs(
            self.config().n_exp,
            self.pose_encoder.pose_cam_layers[0].forward(features_pose.clone()),
            self.shape_encoder.shape_layers[0].forward(features_shape.clone()),
            self.expression_encoder.expression_layers[0].forward(features_expression.clone()),
            [features_pose, features_shape, features_expression],
        ))
    }
}

/// `[N, 3, H>=32, W>=32]`, or an error.
fn check_input(images: &Tensor<4>) -> Result<()> {
    let dims = images.dims();
    if dims[1] != 3 || dims[2] < 32 || dims[3] < 32 {
        return Err(SmirkError::shape(
            "encoder input",
            "[N, 3, H>=32, W>=32]",
            format!("{dims:?}"),
        ));
    }
    Ok(())
}

/// The heads' outputs split into parameters (jaw and eyelids clamped); `features`: pose,
/// shape, expression.
pub(crate) fn outputs(
    n_exp: usize,
    pose_cam: Tensor<2>,
    shape_params: Tensor<2>,
    e: Tensor<2>,
    features: [Tensor<2>; 3],
) -> EncoderOutput {
    let n = e.dims()[0];
    let [features_pose, features_shape, features_expression] = features;
    let jaw_open = relu(e.clone().slice([0..n, n_exp + 2..n_exp + 3]));
    let jaw_side = e
        .clone()
        .slice([0..n, n_exp + 3..n_exp + 5])
        .clamp(-0.2, 0.2);
    let raw = e.clone().slice([0..n, n_exp..n_exp + 5]);
    let (lo, hi) = (
        [0.0f32, 0.0, 0.0, -0.2, -0.2],
        [1.0f32, 1.0, f32::INFINITY, 0.2, 0.2],
    );
    let bound = |v: [f32; 5]| {
        Tensor::<1>::from_data(TensorData::new(v.to_vec(), [5]), &e.device()).reshape([1, 5])
    };
    let clamp_excess = relu(raw.clone() - bound(hi)) + relu(bound(lo) - raw);
    EncoderOutput {
        clamp_excess,
        eyelid_raw: e.clone().slice([0..n, n_exp..n_exp + 2]),
        pose_params: pose_cam.clone().slice([0..n, 0..3]),
        cam: pose_cam.slice([0..n, 3..6]),
        shape_params,
        expression_params: e.clone().slice([0..n, 0..n_exp]),
        eyelid_params: e.slice([0..n, n_exp..n_exp + 2]).clamp(0.0, 1.0),
        jaw_params: Tensor::cat(vec![jaw_open, jaw_side], 1),
        features_pose,
        features_shape,
        features_expression,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heads_are_clamped_and_the_excess_and_raw_eyelids_kept() {
        let d = Device::default();
        // 2 expression coefficients, then eyelids L/R, jaw opening, jaw sides
        let e = Tensor::<2>::from_data(
            TensorData::new(
                vec![
                    0.1f32, 0.2, -0.3, 1.4, -0.5, 0.3, -0.1, //
                    0.0, 0.0, 0.5, 0.25, 0.7, 0.1, 0.15,
                ],
                [2, 7],
            ),
            &d,
        );
        let z = |n| Tensor::<2>::zeros([2, n], &d);
        let o = outputs(2, z(6), z(3), e, [z(1), z(1), z(1)]);
        let v = |t: Tensor<2>| {
            t.into_data()
                .convert::<f32>()
                .try_into_vec::<f32>()
                .unwrap()
        };
        assert_eq!(v(o.eyelid_params), [0.0, 1.0, 0.5, 0.25]);
        assert_eq!(v(o.eyelid_raw), [-0.3, 1.4, 0.5, 0.25]);
        assert_eq!(v(o.jaw_params), [0.0, 0.2, -0.1, 0.7, 0.1, 0.15]);
        let x = v(o.clamp_excess);
        let want = [0.3, 0.4, 0.5, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        assert!(
            x.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-6),
            "{x:?}"
        );
        assert_eq!(v(o.expression_params), [0.1, 0.2, 0.0, 0.0]);
    }
}

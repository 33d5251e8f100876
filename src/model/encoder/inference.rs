//! The encoder in inference form: BatchNorm folded ([`super::folded`]), run by burn's modules
//! or, on burn's CPU backend, by the CPU kernels ([`super::cpu`]). Built once from a loaded
//! [`SmirkEncoder`] ([`SmirkEncoder::for_inference`]); the pipeline runs this form. Training
//! keeps the unfused [`SmirkEncoder`] (BatchNorm's running statistics and batch statistics).

use burn::module::Module;
use burn::tensor::{Device, Tensor};

use super::cpu::CpuEncoder;
use super::folded::{FoldedEncoder, FoldedMobileNetV3};
use super::{EncoderConfig, EncoderOutput, SmirkEncoder, check_input, outputs, pose_shape_input};
use crate::error::Result;

#[derive(Debug, Clone)]
enum Form {
    Burn(Box<FoldedEncoder>),
    /// burn's CPU backend: the specialised kernels of [`crate::kernels`].
    Cpu(Box<CpuEncoder>),
}

/// [`SmirkEncoder`] for inference: BatchNorm folded, run by burn's modules or, on burn's CPU
/// backend, by [`crate::kernels`].
#[derive(Debug, Clone)]
pub struct InferenceEncoder {
    form: Form,
    config: EncoderConfig,
    /// As [`SmirkEncoder::pose_shape_size`].
    pose_shape_size: Option<usize>,
}

impl SmirkEncoder {
    /// The inference form of these weights (BatchNorm folded into the convolutions, running
    /// statistics as in eval mode). Same outputs as [`SmirkEncoder::forward`] up to float
    /// rounding. On burn's CPU backend it runs the kernels of [`crate::kernels`]; elsewhere
    /// burn's modules ([`Self::for_inference_burn`]).
    pub fn for_inference(&self) -> Result<InferenceEncoder> {
        let burn = self.for_inference_burn();
        if self.devices().first() != Some(&Device::flex()) {
            return Ok(burn);
        }
        let Form::Burn(folded) = &burn.form else {
            unreachable!("for_inference_burn builds the burn form")
        };
        Ok(InferenceEncoder {
            form: Form::Cpu(Box::new(CpuEncoder::new(folded)?)),
            config: burn.config,
            pose_shape_size: burn.pose_shape_size,
        })
    }

    /// The inference form on burn's modules whatever the device (to compare the kernels with).
    pub fn for_inference_burn(&self) -> InferenceEncoder {
        InferenceEncoder {
            form: Form::Burn(Box::new(FoldedEncoder {
                pose: FoldedMobileNetV3::new(&self.pose_encoder.encoder),
                shape: FoldedMobileNetV3::new(&self.shape_encoder.encoder),
                expression: FoldedMobileNetV3::new(&self.expression_encoder.encoder),
                pose_cam_layer: self.pose_encoder.pose_cam_layers[0].clone(),
                shape_layer: self.shape_encoder.shape_layers[0].clone(),
                expression_layer: self.expression_encoder.expression_layers[0].clone(),
            })),
            config: self.config(),
            pose_shape_size: self.pose_shape_size,
        }
    }
}

impl InferenceEncoder {
    pub fn config(&self) -> EncoderConfig {
        self.config
    }

    /// Which implementation runs: `"cpu kernels"` or `"burn"`.
    pub fn kernels(&self) -> &'static str {
        match self.form {
            Form::Burn(_) => "burn",
            Form::Cpu(_) => "cpu kernels",
        }
    }

    /// As [`SmirkEncoder::forward`].
    ///
    /// # Shapes
    /// `images`: `[N, 3, H, W]` RGB in [0, 1].
    pub fn forward(&self, images: Tensor<4>) -> Result<EncoderOutput> {
        check_input(&images)?;
        let small = pose_shape_input(&images, self.pose_shape_size);
        let e = match &self.form {
            Form::Cpu(cpu) => return cpu.forward(images, small, self.config.n_exp),
            Form::Burn(e) => e,
        };
        let small = small.unwrap_or_else(|| images.clone());
        let features_pose = e.pose.pooled_features(small.clone());
        let features_shape = e.shape.pooled_features(small);
        let features_expression = e.expression.pooled_features(images);
        Ok(outputs(
            self.config.n_exp,
            e.pose_cam_layer.forward(features_pose.clone()),
            e.shape_layer.forward(features_shape.clone()),
            e.expression_layer.forward(features_expression.clone()),
            [features_pose, features_shape, features_expression],
        ))
    }
}

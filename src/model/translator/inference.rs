//! The translator in inference form: BatchNorm folded (`super::folded`), run by burn's
//! modules or, on burn's CPU backend, by the CPU kernels ([`super::cpu`]). The trainer keeps
//! the unfused [`Translator`].

use burn::module::Module;
use burn::tensor::{Device, Tensor};

use super::cpu::{CpuTranslator, Lap};
use super::folded::FoldedTranslator;
use super::{Translator, TranslatorConfig, UNet, check_input};
use crate::error::{Result, SmirkError};

impl Translator {
    /// The inference form of these weights: every BatchNorm folded into the convolution before
    /// it (running statistics, as in eval mode). Same outputs as [`Self::forward`] up to float
    /// rounding; the trainer keeps this unfused form. On burn's CPU backend it runs the kernels
    /// of [`crate::kernels`]; elsewhere burn's modules ([`Self::for_inference_burn`]).
    pub fn for_inference(&self) -> Result<InferenceTranslator> {
        self.clone().into_inference()
    }

    /// [`Self::for_inference`] taking the translator, whose layers are freed as they are
    /// converted (loading then holds about one copy of the weights, not two).
    pub fn into_inference(self) -> Result<InferenceTranslator> {
        if self.devices().first() != Some(&Device::flex()) {
            return Ok(self.for_inference_burn());
        }
        let config = self.config();
        Ok(InferenceTranslator {
            form: Form::Cpu(Box::new(CpuTranslator::new(self)?)),
            config,
        })
    }

    /// The inference form on burn's modules whatever the device (to compare the kernels with).
    pub fn for_inference_burn(&self) -> InferenceTranslator {
        InferenceTranslator {
            form: Form::Burn(Box::new(self.folded())),
            config: self.config(),
        }
    }
}

#[derive(Debug, Clone)]
enum Form {
    Burn(Box<FoldedTranslator>),
    /// burn's CPU backend: the specialised kernels of [`crate::kernels`].
    Cpu(Box<CpuTranslator>),
}

/// [`Translator`] for inference ([`Translator::for_inference`]): BatchNorm folded, run
/// by burn's modules or, on burn's CPU backend, by [`crate::kernels`].
#[derive(Debug, Clone)]
pub struct InferenceTranslator {
    form: Form,
    config: TranslatorConfig,
}

impl InferenceTranslator {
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
    pub fn forward_laps(&self, x: Tensor<4>, lap: &mut Lap) -> Result<Tensor<4>> {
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

    /// As [`Translator::forward`].
    ///
    /// # Shapes
    /// `[N, in, H, W]` (H, W multiples of 16) → `[N, out, H, W]` in (0, 1).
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

//! The VGG16 perceptual loss of the official trainer (`src/losses/VGGPerceptualLoss.py` of
//! georgeretsi/smirk), on torchvision's ImageNet VGG16 weights that the user supplies
//! (`vgg16-397923af.pth`, or the same tensors as .safetensors).
//!
//! What the official loss does, and so this one:
//! - both images go through `x · 0.5 + 0.5`, then ImageNet normalisation
//!   (mean 0.485/0.456/0.406, std 0.229/0.224/0.225), then a bilinear resize to 224×224
//!   (half-pixel, `align_corners=False`; skipped when the crop already is 224);
//! - four blocks of `vgg16.features`: `[:4]` (conv1_1..relu1_2), `[4:9]` (pool, conv2_x),
//!   `[9:16]` (pool, conv3_x), `[16:23]` (pool, conv4_1..relu4_3);
//! - the loss is the sum over the four blocks of the mean absolute difference of the feature
//!   maps, each block weighted 1.
//!
//! The network is frozen: its parameters never require gradients, while the gradient reaches
//! the generated image through it. Only the ten convolutions the four blocks use are loaded
//! (`features.{0,2,5,7,10,12,14,17,19,21}.{weight,bias}`); the rest of the file (conv5,
//! the classifier) is ignored, and any of the ten that is missing is named in the error.

use std::path::Path;

use burn::module::Module;
use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::store::{ModuleSnapshot, PytorchStore, SafetensorsStore};
use burn::tensor::activation::relu;
use burn::tensor::module::{interpolate, max_pool2d};
use burn::tensor::ops::{InterpolateMode, InterpolateOptions, MaxPoolOptions};
use burn::tensor::{Device, Tensor, TensorData};

use smirk::error::{Result, SmirkError};

/// torchvision's `features` indices of the convolutions in blocks 1–4, and their widths.
pub const CONVS: [(usize, usize, usize); 10] = [
    (0, 3, 64),
    (2, 64, 64),
    (5, 64, 128),
    (7, 128, 128),
    (10, 128, 256),
    (12, 256, 256),
    (14, 256, 256),
    (17, 256, 512),
    (19, 512, 512),
    (21, 512, 512),
];

/// The convolutions of `vgg16.features[:23]`, named after their torchvision index (`f5` is
/// `features.5`).
#[derive(Module, Debug)]
pub struct Vgg16Features {
    pub f0: Conv2d,
    pub f2: Conv2d,
    pub f5: Conv2d,
    pub f7: Conv2d,
    pub f10: Conv2d,
    pub f12: Conv2d,
    pub f14: Conv2d,
    pub f17: Conv2d,
    pub f19: Conv2d,
    pub f21: Conv2d,
}

/// The frozen VGG16 perceptual loss.
#[derive(Debug, Clone)]
pub struct VggPerceptual {
    pub net: Vgg16Features,
    /// Side the images are resized to before the network (224 as the official; `None` keeps
    /// the input size, for tests on tiny images).
    pub resize: Option<usize>,
}

const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
const STD: [f32; 3] = [0.229, 0.224, 0.225];

fn conv(c_in: usize, c_out: usize, device: &Device) -> Conv2d {
    Conv2dConfig::new([c_in, c_out], [3, 3])
        .with_padding(PaddingConfig2d::Explicit(1, 1, 1, 1))
        .init(device)
}

impl Vgg16Features {
    /// Randomly initialised (for tests; real use loads torchvision's weights).
    pub fn new(device: &Device) -> Self {
        let c = |i: usize| {
            let (_, a, b) = CONVS[i];
            conv(a, b, device)
        };
        Vgg16Features {
            f0: c(0),
            f2: c(1),
            f5: c(2),
            f7: c(3),
            f10: c(4),
            f12: c(5),
            f14: c(6),
            f17: c(7),
            f19: c(8),
            f21: c(9),
        }
    }

    /// The outputs of the four blocks.
    pub fn blocks(&self, x: Tensor<4>) -> [Tensor<4>; 4] {
        let pool = |x| max_pool2d(x, MaxPoolOptions::new([2, 2]).with_stride([2, 2]));
        let b1 = relu(self.f2.forward(relu(self.f0.forward(x))));
        let x = pool(b1.clone());
        let b2 = relu(self.f7.forward(relu(self.f5.forward(x))));
        let x = pool(b2.clone());
        let b3 = relu(
            self.f14
                .forward(relu(self.f12.forward(relu(self.f10.forward(x))))),
        );
        let x = pool(b3.clone());
        let b4 = relu(
            self.f21
                .forward(relu(self.f19.forward(relu(self.f17.forward(x))))),
        );
        [b1, b2, b3, b4]
    }
}

/// torchvision key (`features.5.weight`) ↔ module path (`f5.weight`).
const TORCH_TO_MODULE: (&str, &str) = (r"^features\.(\d+)\.", "f$1.");
const MODULE_TO_TORCH: (&str, &str) = (r"^f(\d+)\.", "features.$1.");

impl VggPerceptual {
    /// Load torchvision's VGG16 weights (`.pth`/`.pt` torch zip, or `.safetensors` with the
    /// same key names) onto `device`, frozen, resizing to 224 as the official loss does.
    pub fn load(path: &Path, device: &Device) -> Result<Self> {
        let what = format!("VGG16 weights {}", path.display());
        if !path.is_file() {
            return Err(SmirkError::format(what, "no such file"));
        }
        let mut net = Vgg16Features::new(device);
        let (from, to) = TORCH_TO_MODULE;
        let is_safetensors = path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("safetensors"));
        let result = if is_safetensors {
            let mut store = SafetensorsStore::from_file(path)
                .with_key_remapping(from, to)
                .map_indices_contiguous(false)
                .allow_partial(true);
            net.load_from(&mut store).map_err(|e| e.to_string())
        } else {
            let mut store = PytorchStore::from_file(path)
                .with_key_remapping(from, to)
                .map_indices_contiguous(false)
                .allow_partial(true);
            net.load_from(&mut store).map_err(|e| e.to_string())
        }
        .map_err(|e| SmirkError::format(what.clone(), e))?;
        if !result.missing.is_empty() {
            let mut keys: Vec<String> = result
                .missing
                .iter()
                .map(|(p, _)| p.replacen('f', "features.", 1))
                .collect();
            keys.sort();
            return Err(SmirkError::missing(what, keys));
        }
        if !result.errors.is_empty() {
            let msgs: Vec<String> = result.errors.iter().map(|e| format!("{e:?}")).collect();
            return Err(SmirkError::format(what, msgs.join("; ")));
        }
        Ok(VggPerceptual {
            net: net.no_grad(),
            resize: Some(224),
        })
    }

    /// Random, frozen weights (tests).
    pub fn random(device: &Device, resize: Option<usize>) -> Self {
        VggPerceptual {
            net: Vgg16Features::new(device).no_grad(),
            resize,
        }
    }

    /// Write the weights with torchvision's key names as .safetensors (tests, conversions).
    pub fn save_safetensors(&self, path: &Path) -> Result<()> {
        let (from, to) = MODULE_TO_TORCH;
        let mut store = SafetensorsStore::from_file(path)
            .with_key_remapping(from, to)
            .overwrite(true);
        self.net
            .save_into(&mut store)
            .map_err(|e| SmirkError::format(path.display().to_string(), e.to_string()))
    }

    /// The same frozen network on another device (data-parallel replicas).
    pub fn fork(&self, device: &Device) -> Self {
        VggPerceptual {
            net: self.net.clone().fork(device),
            resize: self.resize,
        }
    }

    fn prepare(&self, x: Tensor<4>) -> Tensor<4> {
        let device = x.device();
        let col = |v: [f32; 3]| {
            Tensor::<4>::from_data(TensorData::new(v.to_vec(), [1, 3, 1, 1]), &device)
        };
        // The official `x * 0.5 + 0.5` (written for [-1, 1] images, applied to SMIRK's [0, 1]).
        let x = ((x * 0.5 + 0.5) - col(MEAN)) / col(STD);
        let [_, _, h, w] = x.dims();
        match self.resize {
            Some(s) if (h, w) != (s, s) => interpolate(
                x,
                InterpolateOptions::new(InterpolateMode::Bilinear)
                    .with_align_corners(false)
                    .with_output_size([s, s]),
            ),
            _ => x,
        }
    }

    /// Σ over the four blocks of mean |φ(x) − φ(y)| (images `[N, 3, H, W]` in [0, 1]).
    pub fn loss(&self, x: Tensor<4>, y: Tensor<4>) -> Tensor<1> {
        let n = x.dims()[0];
        let both = self.prepare(Tensor::cat(vec![x, y.detach()], 0));
        let mut total = None::<Tensor<1>>;
        for f in self.net.blocks(both) {
            let [_, c, h, w] = f.dims();
            let a = f.clone().slice([0..n, 0..c, 0..h, 0..w]);
            let b = f.slice([n..2 * n, 0..c, 0..h, 0..w]);
            let l = (a - b).abs().mean();
            total = Some(match total {
                Some(t) => t + l,
                None => l,
            });
        }
        total.expect("four blocks")
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    fn tmp(name: &str) -> std::path::PathBuf {
        smirk_test_support::file(&format!("vgg-{name}"))
    }

    fn host(t: Tensor<1>) -> Vec<f32> {
        t.into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .unwrap()
    }

    fn image(seed: u64, size: usize, device: &Device) -> Tensor<4> {
        device.seed(seed);
        Tensor::<4>::random([1, 3, size, size], Distribution::Uniform(0.0, 1.0), device)
    }

    #[test]
    fn weights_round_trip_with_torchvision_key_names() {
        let d = Device::default();
        let vgg = VggPerceptual::random(&d, Some(224));
        let p = tmp("vgg16.safetensors");
        vgg.save_safetensors(&p).unwrap();
        // The file uses torchvision's names.
        let bytes = std::fs::read(&p).unwrap();
        let names = safetensors::SafeTensors::deserialize(&bytes)
            .unwrap()
            .names()
            .into_iter()
            .map(|s| s.to_string())
            .collect::<Vec<_>>();
        for (i, _, _) in CONVS {
            assert!(names.contains(&format!("features.{i}.weight")), "{names:?}");
            assert!(names.contains(&format!("features.{i}.bias")), "{names:?}");
        }
        let back = VggPerceptual::load(&p, &d).unwrap();
        assert_eq!(back.resize, Some(224));
        let w = |v: &VggPerceptual| host(v.net.f21.weight.val().flatten::<1>(0, 3));
        assert_eq!(w(&vgg), w(&back));
        let (x, y) = (image(1, 32, &d), image(2, 32, &d));
        assert_eq!(host(vgg.loss(x.clone(), y.clone())), host(back.loss(x, y)));
    }

    #[test]
    fn missing_keys_are_named_and_bad_files_are_errors() {
        let d = Device::default();
        let vgg = VggPerceptual::random(&d, None);
        // Only conv1_1 and conv1_2 in the file.
        let p = tmp("partial.safetensors");
        let (from, to) = MODULE_TO_TORCH;
        let mut store = SafetensorsStore::from_file(&p)
            .with_key_remapping(from, to)
            .with_regex(r"^f[02]\.")
            .overwrite(true);
        vgg.net.save_into(&mut store).unwrap();
        let e = VggPerceptual::load(&p, &d).unwrap_err().to_string();
        assert!(
            e.contains("features.21.weight") && e.contains("features.5.bias"),
            "{e}"
        );
        assert!(!e.contains("features.0.weight"), "{e}");
        // Truncated safetensors and a torch file that is not one.
        let full = tmp("full.safetensors");
        vgg.save_safetensors(&full).unwrap();
        let bytes = std::fs::read(&full).unwrap();
        let cut = tmp("cut.safetensors");
        std::fs::write(&cut, &bytes[..bytes.len() / 3]).unwrap();
        let e = VggPerceptual::load(&cut, &d).unwrap_err().to_string();
        assert!(e.contains("cut.safetensors"), "{e}");
        let bad = tmp("vgg16-397923af.pth");
        std::fs::write(&bad, b"PK\x03\x04 not really a torch zip").unwrap();
        let e = VggPerceptual::load(&bad, &d).unwrap_err().to_string();
        assert!(e.contains("vgg16-397923af.pth"), "{e}");
        let e = VggPerceptual::load(&tmp("absent.pth"), &d)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("absent.pth") && e.contains("no such file"),
            "{e}"
        );
    }

    #[test]
    fn zero_for_identical_images_and_gradient_matches_finite_differences() {
        let d = Device::default().autodiff();
        let vgg = VggPerceptual::random(&d, None);
        let (x, y) = (image(3, 16, &d), image(4, 16, &d));
        assert_eq!(host(vgg.loss(x.clone(), x.clone()))[0], 0.0);
        // The network is frozen: no parameter asks for a gradient.
        assert!(!vgg.net.f0.weight.val().is_require_grad());
        let xg = x.clone().require_grad();
        let grads = vgg.loss(xg.clone(), y.clone()).backward();
        let g = xg.grad(&grads).expect("the image gets a gradient");
        // Along the gradient itself, scaled to a largest step of 1 (so the directional
        // derivative is |g|² / max|g| and does not cancel out).
        let gmax = host(g.clone().abs().max())[0];
        let v = Tensor::<4>::from_inner(g.clone() / gmax);
        let analytic = host((g.clone() * g / gmax).sum())[0] as f64;
        let eps = 1e-3;
        let at = |t: f64| host(vgg.loss(x.clone() + v.clone() * t, y.clone()))[0] as f64;
        let numeric = (at(eps) - at(-eps)) / (2.0 * eps);
        assert!(analytic.abs() > 1e-4, "{analytic}");
        // Crops of another size are resized (bilinear) on the way in, and the gradient passes.
        let up = VggPerceptual {
            net: vgg.net.clone(),
            resize: Some(24),
        };
        let grads = up.loss(xg.clone(), y.clone()).backward();
        let g_up = host(xg.grad(&grads).expect("through the resize").abs().sum())[0];
        assert!(g_up > 0.0 && g_up.is_finite(), "{g_up}");
        assert!(
            (analytic - numeric).abs() <= 0.02 * numeric.abs(),
            "analytic {analytic} numeric {numeric}"
        );
    }
}

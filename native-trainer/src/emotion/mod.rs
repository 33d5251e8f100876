//! The optional emotion loss of the official trainer (`src/losses/ExpressionLoss.py` of
//! georgeretsi/smirk, "borrowed from EMOCA"), on the frozen emotion-recognition ResNet-50 the
//! user supplies: EMOCA's `ResNet50/checkpoints/deca-epoch=01-val_loss_total/dataloader_idx_0=1.27607644.ckpt`,
//! a PyTorch-Lightning checkpoint (a torch zip whose top-level dict holds `state_dict`).
//!
//! What the official loss does, and so this one:
//! - the network is `backbone` of that checkpoint: a ResNet-50 in torchvision's layout
//!   (`conv1`, `bn1`, `layer1..4` of 3/4/6/3 bottlenecks, `downsample.0/1`) in EMOCA's variant:
//!   the stride of a stage's first bottleneck sits on its 3×3 convolution, the stem's max-pool
//!   is 3×3/2 with padding 1; BatchNorm in eval mode (running statistics);
//! - the feature is the output of `AvgPool2d(7, stride=1)` on `layer4`, flattened (the network
//!   is built with `include_top=False`: `backbone.fc` and the classifier `linear` of the file
//!   are dropped);
//! - the images go in as they are (no normalisation, as the official passes the translator's
//!   output and the input image directly); crops of another size than 224 are first resized
//!   to 224 (bilinear, half-pixel), where `AvgPool2d(7)` is the global average the official
//!   computes (this trainer also trains at smaller crops; the official only at 224);
//! - the loss is the squared feature difference averaged over the features of a sample, then
//!   over the batch (`metric='l2'`).
//!
//! The network is frozen (no parameter asks for a gradient, BatchNorm never in training mode);
//! the gradient reaches the generated image through it. Loading is strict: any of the backbone's
//! tensors missing from the file is named in the error (the official's `strict=False` would
//! silently keep random weights). The stem's width is read from `backbone.conv1.weight`, so
//! narrower networks of the same layout load too (the tests use them); EMOCA's is 64.

mod resnet;
mod torch_zip;

use std::path::Path;

use burn::module::Module;
use burn::store::{ModuleSnapshot, ModuleStore, PytorchStore};
use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};
use burn::tensor::{Device, Tensor};

use smirk::error::{Result, SmirkError};

pub use resnet::{BLOCKS, Bottleneck, Downsample, EMOCA_WIDTH, ResNet50};

use resnet::EXPANSION;

/// The key of the checkpoint's tensors inside a PyTorch-Lightning `.ckpt`.
pub const TOP_LEVEL_KEY: &str = "state_dict";

/// The official `ExpressionLoss` module: its `backbone`.
#[derive(Module, Debug)]
pub struct EmotionNet {
    pub backbone: ResNet50,
}

/// The frozen emotion loss.
#[derive(Debug, Clone)]
pub struct EmotionLoss {
    pub net: EmotionNet,
    /// Side the images are resized to before the network (224; `None` keeps the input size,
    /// for tests on tiny images).
    pub resize: Option<usize>,
}

/// Checkpoint key pieces ↔ module path pieces (`downsample.0.` is `downsample.conv.`).
const TORCH_TO_MODULE: [(&str, &str); 2] = [
    (r"\.downsample\.0\.", ".downsample.conv."),
    (r"\.downsample\.1\.", ".downsample.bn."),
];

/// The checkpoint's name of a module path (`…downsample.bn.gamma` → `…downsample.1.weight`).
pub fn torch_key(module_path: &str) -> String {
    let k = module_path
        .replace(".downsample.conv.", ".downsample.0.")
        .replace(".downsample.bn.", ".downsample.1.");
    if let Some(s) = k.strip_suffix(".gamma") {
        format!("{s}.weight")
    } else if let Some(s) = k.strip_suffix(".beta") {
        format!("{s}.bias")
    } else {
        k
    }
}

impl EmotionLoss {
    /// Load the `backbone.*` tensors of EMOCA's emotion checkpoint (a PyTorch-Lightning
    /// `.ckpt`: `state_dict` inside a torch zip) onto `device`, frozen, resizing to 224.
    pub fn load(path: &Path, device: &Device) -> Result<Self> {
        let what = format!("emotion network {}", path.display());
        if !path.is_file() {
            return Err(SmirkError::format(what, "no such file"));
        }
        let mut store = PytorchStore::from_file(path)
            .with_top_level_key(TOP_LEVEL_KEY)
            .map_indices_contiguous(false)
            .allow_partial(true);
        for (from, to) in TORCH_TO_MODULE {
            store = store.with_key_remapping(from, to);
        }
        let stem = "backbone.conv1.weight";
        let width = match store.get_tensor(stem) {
            Ok(Some(t)) => t.shape[0],
            Ok(None) => return Err(SmirkError::missing(what, vec![stem.into()])),
            Err(e) => return Err(SmirkError::format(what, e.to_string())),
        };
        if width == 0 {
            return Err(SmirkError::format(what, format!("{stem} has no channels")));
        }
        let mut net = EmotionNet {
            backbone: ResNet50::new(width, device),
        };
        let result = net
            .load_from(&mut store)
            .map_err(|e| SmirkError::format(what.clone(), e.to_string()))?;
        if !result.missing.is_empty() {
            let mut keys: Vec<String> = result.missing.iter().map(|(p, _)| torch_key(p)).collect();
            keys.sort();
            return Err(SmirkError::missing(what, keys));
        }
        if !result.errors.is_empty() {
            let msgs: Vec<String> = result.errors.iter().map(|e| format!("{e:?}")).collect();
            return Err(SmirkError::format(what, msgs.join("; ")));
        }
        Ok(EmotionLoss {
            net: net.freeze(),
            resize: Some(224),
        })
    }

    /// Random, frozen weights of stem width `width` (tests).
    pub fn random(width: usize, device: &Device, resize: Option<usize>) -> Self {
        EmotionLoss {
            net: EmotionNet {
                backbone: ResNet50::new(width, device),
            }
            .freeze(),
            resize,
        }
    }

    /// The same frozen network on another device (data-parallel replicas).
    pub fn fork(&self, device: &Device) -> Self {
        EmotionLoss {
            net: self.net.clone().fork(device).freeze(),
            resize: self.resize,
        }
    }

    /// The feature vectors `[N, F]` of images `[N, 3, H, W]`.
    pub fn features(&self, x: Tensor<4>) -> Tensor<2> {
        let [_, _, h, w] = x.dims();
        let x = match self.resize {
            Some(s) if (h, w) != (s, s) => interpolate(
                x,
                InterpolateOptions::new(InterpolateMode::Bilinear)
                    .with_align_corners(false)
                    .with_output_size([s, s]),
            ),
            _ => x,
        };
        self.net.backbone.features(x)
    }

    /// mean over the batch of mean over the features of (φ(x) − φ(y))² (images in [0, 1]).
    pub fn loss(&self, x: Tensor<4>, y: Tensor<4>) -> Tensor<1> {
        let n = x.dims()[0];
        let f = self.features(Tensor::cat(vec![x, y.detach()], 0));
        let [_, c] = f.dims();
        let a = f.clone().slice([0..n, 0..c]);
        let b = f.slice([n..2 * n, 0..c]);
        // Every sample has the same number of features, so the mean of per-sample means is
        // the mean over all elements.
        (a - b).powi_scalar(2).mean()
    }

    /// Write the weights as the official checkpoint lays them out: a torch zip
    /// (`torch.save` format) whose top-level dict has `state_dict` with `backbone.*` keys
    /// in torchvision's names, plus a classifier `backbone.fc`, EMOCA's `linear` head and
    /// the BatchNorms' `num_batches_tracked` (all ignored on loading), and a Lightning-like
    /// `epoch`. For tests and conversions; `skip` leaves out keys (to test the errors).
    pub fn save_checkpoint(&self, path: &Path, skip: &[&str]) -> Result<()> {
        let mut tensors: Vec<torch_zip::Entry> = Vec::new();
        for t in self.net.collect(None, None, true) {
            let key = torch_key(&t.name);
            if skip.contains(&key.as_str()) {
                continue;
            }
            let data = burn::store::bridge::to_data(&t)
                .map_err(|e| SmirkError::format(key.clone(), e.to_string()))?
                .convert::<f32>();
            let shape = t.shape.to_vec();
            let values = data
                .try_to_vec::<f32>()
                .map_err(|e| SmirkError::format(key.clone(), format!("{e:?}")))?;
            if key.ends_with(".running_var") {
                let bnt = key.replace(".running_var", ".num_batches_tracked");
                tensors.push(torch_zip::Entry::long(bnt, vec![], vec![1000]));
            }
            tensors.push(torch_zip::Entry::float(key, shape, values));
        }
        let feat = self.net.backbone.conv1.weight.dims()[0] * 8 * EXPANSION;
        for (k, shape) in [
            ("backbone.fc.weight", vec![100, feat]),
            ("backbone.fc.bias", vec![100]),
            ("linear.weight", vec![7, feat]),
            ("linear.bias", vec![7]),
        ] {
            let n = shape.iter().product();
            tensors.push(torch_zip::Entry::float(k.into(), shape, vec![0.01; n]));
        }
        std::fs::write(path, torch_zip::checkpoint(TOP_LEVEL_KEY, &tensors))
            .map_err(|e| SmirkError::format(path.display().to_string(), e.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::BatchNorm;
    use burn::tensor::Distribution;

    fn tmp(name: &str) -> std::path::PathBuf {
        smirk_test_support::file(&format!("emotion-{name}"))
    }

    fn host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .unwrap()
    }

    fn image(seed: u64, size: usize, device: &Device) -> Tensor<4> {
        device.seed(seed);
        Tensor::<4>::random([2, 3, size, size], Distribution::Uniform(0.0, 1.0), device)
    }

    /// Random weights with non-trivial BatchNorm statistics (so eval mode is exercised).
    fn network(device: &Device) -> EmotionLoss {
        device.seed(7);
        let mut e = EmotionLoss::random(4, device, None);
        let perturb = |b: &mut BatchNorm| {
            let [c] = b.running_mean.value().dims();
            let m = Tensor::<1>::random([c], Distribution::Uniform(-0.2, 0.2), device);
            let v = Tensor::<1>::random([c], Distribution::Uniform(0.5, 2.0), device);
            b.running_mean = burn::module::RunningState::new(m);
            b.running_var = burn::module::RunningState::new(v);
        };
        perturb(&mut e.net.backbone.bn1);
        for b in e.net.backbone.layer4.iter_mut() {
            perturb(&mut b.bn3);
        }
        e
    }

    #[test]
    fn checkpoint_round_trip_in_the_official_layout() {
        let d = Device::default();
        let e = network(&d);
        let p = tmp("emotion.ckpt");
        e.save_checkpoint(&p, &[]).unwrap();
        let back = EmotionLoss::load(&p, &d).unwrap();
        assert_eq!(back.resize, Some(224));
        assert_eq!(back.net.backbone.conv1.weight.dims()[0], 4);
        let x = image(1, 32, &d);
        let f = host(e.features(x.clone()));
        assert_eq!(f.len(), 2 * 4 * 32);
        let back = EmotionLoss {
            resize: None,
            ..back
        };
        assert_eq!(f, host(back.features(x.clone())));
        let y = image(2, 32, &d);
        assert_eq!(host(e.loss(x.clone(), y.clone())), host(back.loss(x, y)));
        // The names are the official ones.
        assert_eq!(
            torch_key("backbone.layer2.0.downsample.bn.gamma"),
            "backbone.layer2.0.downsample.1.weight"
        );
    }

    #[test]
    fn missing_keys_are_named_and_bad_files_are_errors() {
        let d = Device::default();
        let e = network(&d);
        let p = tmp("partial.ckpt");
        e.save_checkpoint(
            &p,
            &[
                "backbone.layer3.5.bn2.running_var",
                "backbone.layer1.0.downsample.0.weight",
            ],
        )
        .unwrap();
        let err = EmotionLoss::load(&p, &d).unwrap_err().to_string();
        assert!(
            err.contains("backbone.layer3.5.bn2.running_var")
                && err.contains("backbone.layer1.0.downsample.0.weight"),
            "{err}"
        );
        assert!(!err.contains("backbone.conv1.weight"), "{err}");
        let full = tmp("full.ckpt");
        e.save_checkpoint(&full, &[]).unwrap();
        let bytes = std::fs::read(&full).unwrap();
        let cut = tmp("cut.ckpt");
        std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
        let err = EmotionLoss::load(&cut, &d).unwrap_err().to_string();
        assert!(err.contains("cut.ckpt"), "{err}");
        let err = EmotionLoss::load(&tmp("absent.ckpt"), &d)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("absent.ckpt") && err.contains("no such file"),
            "{err}"
        );
    }

    #[test]
    fn zero_for_identical_images_and_gradient_matches_finite_differences() {
        let d = Device::default().autodiff();
        let e = network(&d);
        let (x, y) = (image(3, 32, &d), image(4, 32, &d));
        assert_eq!(host(e.loss(x.clone(), x.clone()))[0], 0.0);
        assert!(!e.net.backbone.conv1.weight.val().is_require_grad());
        let xg = x.clone().require_grad();
        let grads = e.loss(xg.clone(), y.clone()).backward();
        let g = xg.grad(&grads).expect("the image gets a gradient");
        let gmax = host(g.clone().abs().max())[0];
        let v = Tensor::<4>::from_inner(g.clone() / gmax);
        let analytic = host((g.clone() * g / gmax).sum())[0] as f64;
        // A small step: ReLU and max-pool kinks make ±1e-2 unreliable (in 4 of 20 random
        // networks it was off by 5–10%); at 3e-4 40 random networks and images agreed to 0.2%.
        let eps = 3e-4;
        let at = |t: f64| host(e.loss(x.clone() + v.clone() * t, y.clone()))[0] as f64;
        let numeric = (at(eps) - at(-eps)) / (2.0 * eps);
        assert!(analytic.abs() > 1e-8, "{analytic}");
        // BatchNorm stays in eval mode on the autodiff device: a sample's features do not
        // depend on the rest of the batch.
        let one = host(e.features(x.clone().slice([0..1, 0..3, 0..32, 0..32])));
        let both = host(e.features(x.clone()));
        assert_eq!(one[..], both[..one.len()]);
        assert!(
            (analytic - numeric).abs() <= 0.05 * numeric.abs(),
            "analytic {analytic} numeric {numeric}"
        );
    }
}

//! `smirk bench` (the CLI's, not part of the library): time one component — encoder,
//! translator, FLAME, renderer or the whole reconstruct/edit pipeline — on a device, and print
//! one JSON line with the statistics. One iteration is what an application pays per call:
//! host input → device → forward → host output (so on wgpu it includes the upload and the
//! readback that waits for the GPU). The first call is reported on its own (`first_ms`: shader
//! compilation, autotuning, first allocations); `--warmup` calls are then made and left out of
//! the statistics.

mod components;

use std::path::PathBuf;
use std::time::Instant;

use burn::tensor::{Device, Tensor, TensorData};
use clap::Args;
use serde_json::{Value, json};

use smirk::camera::{self, CROP_SIZE};
use smirk::device::parse_device;
use smirk::device::to_host as host;
use smirk::error::{Result, SmirkError};
use smirk::io::image::{self as image_io, Pixels};
use smirk::model::bundle::Bundle;
use smirk::model::encoder::{EncoderConfig, SmirkEncoder};
use smirk::model::flame::FlameConfig;
use smirk::model::translator::{InferenceTranslator, Translator, TranslatorConfig};
use smirk::params::FaceParams;
use smirk::pipeline::{FaceHint, MaskOptions, Smirk};
use smirk::render;

use crate::{DeviceArg, networks, read_landmarks};

/// The `batchnorm` field of the JSON line.
fn batchnorm(unfused: bool) -> &'static str {
    if unfused { "separate" } else { "folded" }
}

/// What to time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Component {
    Encoder,
    Translator,
    Flame,
    Render,
    /// Test-time landmark fitting: [`FIT_STEPS`] steps from sample parameters to the
    /// landmarks of others (the host landmark model; no device work).
    Fit,
    Pipeline,
}

/// Steps of the `fit` benchmark (the demo's default).
pub const FIT_STEPS: usize = 5;

impl Component {
    fn name(self) -> &'static str {
        match self {
            Component::Encoder => "encoder",
            Component::Translator => "translator",
            Component::Flame => "flame",
            Component::Render => "render",
            Component::Fit => "fit",
            Component::Pipeline => "pipeline",
        }
    }
}

/// Where the weights of the timed network come from.
pub enum Weights {
    /// A `.pt` checkpoint or a bundle.
    File(std::path::PathBuf),
    /// Freshly initialised (burn's default init): the numbers of `--random`.
    Random(Vec<usize>),
}

/// Iteration counts.
#[derive(Debug, Clone, Copy)]
pub struct Plan {
    pub iters: usize,
    pub warmup: usize,
}

/// Milliseconds of every call, and per-stage milliseconds when the component has stages.
#[derive(Debug, Default)]
pub struct Samples {
    pub first_ms: f64,
    pub first_stages: Vec<(&'static str, f64)>,
    pub times: Vec<f64>,
    pub stages: Vec<(&'static str, Vec<f64>)>,
}

/// Median, minimum and mean of a non-empty list.
pub fn stats(v: &[f64]) -> (f64, f64, f64) {
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let n = s.len();
    let median = if n % 2 == 1 {
        s[n / 2]
    } else {
        0.5 * (s[n / 2 - 1] + s[n / 2])
    };
    (median, s[0], s.iter().sum::<f64>() / n as f64)
}

/// Call `f` once (the first call), `warmup` more times, then `iters` timed times; progress on
/// stderr at most about once a second. `f` returns the stage times of its call, if any.
pub fn measure(
    label: &str,
    plan: Plan,
    mut f: impl FnMut() -> Result<Vec<(&'static str, f64)>>,
) -> Result<Samples> {
    let mut out = Samples::default();
    let t = Instant::now();
    out.first_stages = f()?;
    out.first_ms = ms(t);
    eprintln!("{label}: first call {:.1} ms", out.first_ms);
    for _ in 0..plan.warmup {
        f()?;
    }
    let mut last_print = Instant::now();
    for i in 0..plan.iters {
        let t = Instant::now();
        let stages = f()?;
        out.times.push(ms(t));
        for (name, v) in stages {
            match out.stages.iter_mut().find(|(n, _)| *n == name) {
                Some((_, list)) => list.push(v),
                None => out.stages.push((name, vec![v])),
            }
        }
        if last_print.elapsed().as_secs_f64() >= 1.0 || i + 1 == plan.iters {
            let (median, min, _) = stats(&out.times);
            eprintln!(
                "{label}: {}/{} median {median:.1} ms, min {min:.1} ms",
                i + 1,
                plan.iters
            );
            last_print = Instant::now();
        }
    }
    Ok(out)
}

fn ms(t: Instant) -> f64 {
    t.elapsed().as_secs_f64() * 1e3
}

/// Deterministic pseudo-random values in [0, 1) (a 64-bit LCG), for inputs.
pub fn uniform(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 40) as f32 / (1u64 << 24) as f32
        })
        .collect()
}

/// Everything `smirk bench` was asked.
pub struct Request {
    pub component: Component,
    pub device_name: String,
    pub device: Device,
    pub weights: Option<Weights>,
    pub bundle: Option<std::path::PathBuf>,
    pub image: Option<std::path::PathBuf>,
    pub landmarks: Option<Vec<[f32; 2]>>,
    pub edit: Option<String>,
    /// Encoder / translator as trained (separate BatchNorm passes) rather than folded.
    pub unfused: bool,
    /// Folded networks on burn's modules even on the CPU (the kernels they were replaced by
    /// in `src/kernels` otherwise).
    pub burn_kernels: bool,
    /// Translator: per-layer times as stages (CPU kernels only).
    pub layers: bool,
    pub plan: Plan,
}

/// Run the benchmark and return its JSON line.
pub fn run(
    req: Request,
    load_networks: impl Fn(&std::path::Path, &Device) -> Result<smirk::model::weights::Networks>,
) -> Result<Value> {
    let label = req.component.name();
    if req.layers && !matches!(req.component, Component::Translator) {
        return Err(SmirkError::Invalid(format!(
            "--layers times the translator's layers; --component {label} has none to time"
        )));
    }
    let mut extra = serde_json::Map::new();
    let (device_name, plan) = (req.device_name.clone(), req.plan);
    let samples = match req.component {
        Component::Encoder => components::encoder(req, &load_networks, &mut extra)?,
        Component::Translator => components::translator(req, &load_networks, &mut extra)?,
        Component::Flame | Component::Render | Component::Fit => components::flame_or_render(req)?,
        Component::Pipeline => components::pipeline(req, &mut extra)?,
    };
    Ok(report(&device_name, label, plan, &samples, extra))
}

fn need_weights(label: &str) -> SmirkError {
    SmirkError::Invalid(format!(
        "the {label} needs weights: --checkpoint FILE (.pt or bundle) or --random ..."
    ))
}

fn read_bundle(path: Option<&std::path::Path>, label: &str) -> Result<Bundle> {
    let path = path.ok_or_else(|| {
        SmirkError::Invalid(format!(
            "the {label} benchmark needs --bundle FILE (make one with `smirk convert`)"
        ))
    })?;
    Bundle::from_vec(smirk::io::fs::read(path)?)
        .map_err(|e| SmirkError::format(path.display().to_string(), e.to_string()))
}

/// A plausible face: small shape and expression, a little pose and jaw, the fixtures' camera.
fn sample_params(c: FlameConfig) -> FaceParams {
    let centred = |n, seed| -> Vec<f32> { uniform(n, seed).iter().map(|v| v - 0.5).collect() };
    FaceParams {
        shape: centred(c.n_shape, 3),
        expression: centred(c.n_exp, 4),
        pose: vec![0.1, 0.2, 0.0],
        jaw: vec![0.1, 0.0, 0.0],
        eyelid: vec![0.2, 0.3],
        cam: vec![7.0, 0.0, 0.0],
    }
}

/// The JSON line: the statistics, the setting, `peak_rss_mb` (loading included) and `extra`.
pub fn report(
    device_name: &str,
    component: &str,
    plan: Plan,
    s: &Samples,
    extra: serde_json::Map<String, Value>,
) -> Value {
    let (median, min, mean) = stats(&s.times);
    let round = |v: f64| (v * 1000.0).round() / 1000.0;
    let mut m = serde_json::Map::new();
    m.insert("component".into(), json!(component));
    m.insert("median_ms".into(), json!(round(median)));
    m.insert("min_ms".into(), json!(round(min)));
    m.insert("mean_ms".into(), json!(round(mean)));
    m.insert("batch".into(), json!(1));
    m.insert("resolution".into(), json!(CROP_SIZE));
    let (backend, threads) = match device_name {
        "cpu" => (
            "cpu (burn flex)".to_string(),
            json!(smirk::device::threads()),
        ),
        other => (other.to_string(), Value::Null),
    };
    m.insert("backend".into(), json!(backend));
    m.insert("threads".into(), threads);
    m.insert("iters".into(), json!(plan.iters));
    m.insert("warmup".into(), json!(plan.warmup));
    m.insert("first_ms".into(), json!(round(s.first_ms)));
    if !s.stages.is_empty() {
        let stages: serde_json::Map<String, Value> = s
            .stages
            .iter()
            .map(|(n, v)| (n.to_string(), json!(round(stats(v).0))))
            .collect();
        m.insert("stages_median_ms".into(), Value::Object(stages));
        let first: serde_json::Map<String, Value> = s
            .first_stages
            .iter()
            .map(|(n, v)| (n.to_string(), json!(round(*v))))
            .collect();
        m.insert("stages_first_ms".into(), Value::Object(first));
    }
    m.insert("peak_rss_mb".into(), json!(peak_rss_mb().map(round)));
    m.extend(extra);
    Value::Object(m)
}

/// The process's peak resident size so far (Linux `VmHWM`), in MiB; `None` elsewhere.
pub fn peak_rss_mb() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kib: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kib / 1024.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_of_odd_and_even_lists() {
        assert_eq!(stats(&[3.0, 1.0, 2.0]), (2.0, 1.0, 2.0));
        assert_eq!(stats(&[4.0, 1.0, 2.0, 3.0]), (2.5, 1.0, 2.5));
    }

    #[test]
    fn uniform_is_deterministic_and_in_range() {
        let a = uniform(1000, 7);
        assert_eq!(a, uniform(1000, 7));
        assert!(a.iter().all(|v| (0.0..1.0).contains(v)));
        assert_ne!(a, uniform(1000, 8));
    }
}

#[derive(Args)]
pub struct BenchArgs {
    #[arg(long, value_enum)]
    component: Component,
    /// Network weights for encoder / translator: a `.pt` checkpoint or a bundle.
    #[arg(long, conflicts_with = "random")]
    checkpoint: Option<PathBuf>,
    /// Freshly initialised weights instead: translator `in,out,F,R` (released: 6,3,32,5);
    /// encoder `n_shape,n_exp` (or no value: 300,50).
    #[arg(long, value_parser = parse_sizes, num_args = 0..=1, default_missing_value = "")]
    random: Option<Sizes>,
    /// Bundle for flame, render and pipeline.
    #[arg(long)]
    bundle: Option<PathBuf>,
    /// Photo for the pipeline (default: a grey 256x256 picture with a face box).
    #[arg(long)]
    image: Option<PathBuf>,
    /// MediaPipe's 478 landmarks for the pipeline's photo (.npy; no self-crop then).
    #[arg(long)]
    landmarks: Option<PathBuf>,
    /// Pipeline: time `edit` with these edits (e.g. `jaw=0.3`) instead of `reconstruct`.
    #[arg(long)]
    edit: Option<String>,
    /// Timed iterations.
    #[arg(long, default_value_t = 20)]
    iters: usize,
    /// Untimed calls after the first one.
    #[arg(long, default_value_t = 1)]
    warmup: usize,
    /// Encoder / translator: time the network as trained (separate BatchNorm passes) instead
    /// of its inference form (BatchNorm folded into the convolutions, what the pipeline runs).
    #[arg(long)]
    unfused: bool,
    /// Encoder / translator on the CPU: run the folded network on burn's modules instead of
    /// smirk's CPU kernels (src/kernels), to compare the two.
    #[arg(long)]
    burn_kernels: bool,
    /// Translator on the CPU kernels: each layer's median too (`stages_median_ms`, PyTorch's
    /// module names), to see which layers a machine or a build is slow on.
    #[arg(long)]
    layers: bool,
    #[command(flatten)]
    device: DeviceArg,
}

/// Comma-separated sizes (`--random`).
#[derive(Clone)]
struct Sizes(Vec<usize>);

/// `6,3,32,5` (or empty) as numbers.
fn parse_sizes(s: &str) -> std::result::Result<Sizes, String> {
    if s.trim().is_empty() {
        return Ok(Sizes(vec![]));
    }
    s.split(',')
        .map(|x| {
            x.trim()
                .parse::<usize>()
                .map_err(|_| format!("{x:?} is not a non-negative integer"))
        })
        .collect::<std::result::Result<_, _>>()
        .map(Sizes)
}

/// `smirk bench`: one component timed, its JSON line printed.
pub fn command(a: BenchArgs) -> Result<()> {
    if a.iters == 0 {
        return Err(SmirkError::Invalid("--iters must be at least 1".into()));
    }
    let device = parse_device(&a.device.device)?;
    let weights = match (a.checkpoint, a.random) {
        (Some(p), _) => Some(Weights::File(p)),
        (None, Some(v)) => Some(Weights::Random(v.0)),
        (None, None) => None,
    };
    let landmarks = a.landmarks.map(|p| read_landmarks(&p)).transpose()?;
    let line = run(
        Request {
            component: a.component,
            device_name: a.device.device,
            device,
            weights,
            bundle: a.bundle,
            image: a.image,
            landmarks,
            edit: a.edit,
            unfused: a.unfused,
            burn_kernels: a.burn_kernels,
            layers: a.layers,
            plan: Plan {
                iters: a.iters,
                warmup: a.warmup,
            },
        },
        networks,
    )?;
    println!("{line}");
    Ok(())
}

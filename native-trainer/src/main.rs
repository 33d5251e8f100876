//! `smirk-trainer`: train SMIRK's encoder and translator (both paths of the official
//! `src/smirk_trainer.py`), benchmark iterations, and export the weights as a bundle the
//! library loads.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use burn::tensor::Device;
use clap::{Parser, Subcommand};
use smirk::device::parse_device;
use smirk::error::{Result, SmirkError};
use smirk::io::fs;
use smirk::model::bundle::{Provenance, Storage};
use smirk_trainer::config::Config;
use smirk_trainer::run::Run;

/// Cache-line-aligned large allocations: the CPU kernels' vector loads and stores stay
/// within one line (see `smirk::kernels::alloc`).
#[global_allocator]
static ALLOC: smirk::kernels::alloc::CacheAligned = smirk::kernels::alloc::CacheAligned;

#[derive(Parser)]
#[command(
    name = "smirk-trainer",
    version,
    about = "Train SMIRK (both paths) on folders of photos with landmarks"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(clap::Args)]
struct Common {
    /// The run's TOML config (see native-trainer/configs/).
    #[arg(long)]
    config: PathBuf,
    /// Overrides, `section.key=value` (TOML values), applied after the file.
    #[arg(long = "set")]
    overrides: Vec<String>,
    #[arg(long, default_value = "cpu")]
    device: String,
    /// Data-parallel training over several devices of this machine, comma-separated
    /// (`wgpu:0,wgpu:1`, or `cpu,cpu`): each batch is split across them, gradients are
    /// averaged on the first, one optimiser step. Overrides --device.
    #[arg(long, value_delimiter = ',')]
    devices: Vec<String>,
}

/// `cpu`, `wgpu` (the default adapter) or `wgpu:N` (the N-th discrete GPU).
fn parse_one(name: &str) -> Result<Device> {
    match name.split_once(':') {
        #[cfg(feature = "wgpu")]
        Some(("wgpu", i)) => {
            let i: usize = i
                .parse()
                .map_err(|_| SmirkError::Invalid(format!("device {name:?}: bad index")))?;
            Ok(Device::wgpu(burn::tensor::DeviceKind::DiscreteGpu(i)))
        }
        Some(_) => Err(SmirkError::Invalid(format!(
            "unknown device {name:?}: use cpu, wgpu or wgpu:N (with the wgpu feature)"
        ))),
        None => parse_device(name),
    }
}

fn devices(c: &Common) -> Result<Vec<Device>> {
    if c.devices.is_empty() {
        Ok(vec![parse_one(&c.device)?])
    } else {
        c.devices.iter().map(|d| parse_one(d.trim())).collect()
    }
}

#[derive(Subcommand)]
enum Command {
    /// Train (or resume) a run; Ctrl-C saves a checkpoint.
    Train {
        #[command(flatten)]
        common: Common,
        /// A checkpoint directory, or a run's output directory (its latest checkpoint).
        #[arg(long)]
        resume: Option<PathBuf>,
    },
    /// Time iterations of the reconstruction path alone and with the cycle path.
    Bench {
        #[command(flatten)]
        common: Common,
        #[arg(long, default_value_t = 5)]
        iterations: u64,
    },
    /// Write a checkpoint's networks with the run's face model as a bundle.
    Export {
        #[command(flatten)]
        common: Common,
        #[arg(long)]
        checkpoint: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[arg(long)]
        f16: bool,
        #[arg(long, default_value = "smirk-trainer run")]
        weights_name: String,
        #[arg(
            long,
            default_value = "trained by smirk-trainer; see the training data's licences"
        )]
        weights_licence: String,
        /// How the weights were made (recipe, stages), for the manifest's `notes`; the name
        /// stays short, as a page shows it.
        #[arg(long, default_value = "")]
        notes: String,
    },
}

fn config(c: &Common) -> Result<Config> {
    let text = String::from_utf8(fs::read(&c.config)?)
        .map_err(|e| SmirkError::format(c.config.display().to_string(), e.to_string()))?;
    let cfg = Config::from_toml(&text)
        .and_then(|cfg| cfg.with_overrides(&c.overrides))
        .map_err(SmirkError::Invalid)?;
    Ok(cfg)
}

fn run(cmd: Command) -> Result<()> {
    match cmd {
        Command::Train { common, resume } => train(&common, resume.as_deref()),
        Command::Bench { common, iterations } => bench(&common, iterations),
        Command::Export {
            common,
            checkpoint,
            out,
            f16,
            weights_name,
            weights_licence,
            notes,
        } => {
            let weights = Provenance {
                name: weights_name,
                licence: weights_licence,
                source: String::new(), // the recipe and run, filled in by `export`
            };
            export(&common, &checkpoint, &out, f16, weights, notes)
        }
    }
}

/// `train`: open the run (resumed from `resume` when given) and train it, Ctrl-C saving a
/// checkpoint.
fn train(common: &Common, resume: Option<&Path>) -> Result<()> {
    let devs = devices(common)?;
    let cfg = config(common)?;
    let mut run = Run::open_multi(cfg, resume, &devs)?;
    eprintln!(
        "training {:?} from iteration {} to {} on {} device(s): perceptual loss = {}; emotion loss = {}; logs in {}",
        run.cfg.train.stage,
        run.trainer.iteration,
        run.cfg.train.iterations,
        run.trainer.num_devices(),
        run.trainer.perceptual_description(),
        run.trainer.emotion_description(),
        run.out.display()
    );
    let stop = Arc::new(AtomicBool::new(false));
    let flag = stop.clone();
    ctrlc::set_handler(move || flag.store(true, Ordering::SeqCst))
        .map_err(|e| SmirkError::Invalid(format!("cannot install the Ctrl-C handler: {e}")))?;
    run.train(stop)
}

/// `bench`: iterations per second of the reconstruction path alone and with the cycle path,
/// after one warm-up iteration, as one JSON line.
fn bench(common: &Common, iterations: u64) -> Result<()> {
    let devs = devices(common)?;
    let mut cfg = config(common)?;
    let n = cfg.train.batch_size;
    let mut out = serde_json::Map::new();
    for (name, cycle) in [
        ("reconstruction", 0.0),
        (
            "reconstruction+cycle",
            cfg.train.loss_weights.cycle_loss.max(1.0),
        ),
    ] {
        cfg.train.loss_weights.cycle_loss = cycle;
        cfg.train.visualize_every = 0;
        let mut run = Run::open_multi(cfg.clone(), None, &devs)?;
        let batches: Vec<_> = (0..iterations + 1)
            .map(|i| run.loader.batch(i, n))
            .collect::<Result<_>>()?;
        run.trainer.step(&batches[0], false)?; // warm-up
        let t = Instant::now();
        for b in &batches[1..] {
            run.trainer.step(b, false)?;
        }
        let per = t.elapsed().as_secs_f64() / iterations as f64;
        out.insert(
            name.into(),
            serde_json::json!({ "it_per_s": 1.0 / per, "ms_per_it": per * 1e3 }),
        );
    }
    out.insert("batch".into(), n.into());
    out.insert("resolution".into(), cfg.data.image_size.into());
    let names = if common.devices.is_empty() {
        common.device.clone()
    } else {
        common.devices.join(",")
    };
    out.insert("device".into(), names.into());
    println!("{}", serde_json::Value::Object(out));
    Ok(())
}

/// `export`: the networks of `checkpoint` with the run's face model, as a bundle at `out`.
fn export(
    common: &Common,
    checkpoint: &Path,
    out: &Path,
    f16: bool,
    weights: Provenance,
    notes: String,
) -> Result<()> {
    let device = parse_device(&common.device)?;
    let cfg = config(common)?;
    let run = Run::open(cfg, Some(checkpoint), &device)?;
    let storage = if f16 { Storage::F16 } else { Storage::F32 };
    let weights = Provenance {
        source: source_of(&common.config, &run.out, run.trainer.iteration),
        ..weights
    };
    let mut b = run.export(storage, weights)?;
    if !notes.is_empty() {
        b.manifest.notes = notes;
    }
    fs::write(out, &b.to_bytes()?)?;
    eprintln!(
        "wrote {} (iteration {})",
        out.display(),
        run.trainer.iteration
    );
    Ok(())
}

/// A manifest's `weights.source`: the recipe and the run by name, never a local path (a
/// bundle travels; the builder's folders mean nothing elsewhere).
fn source_of(config: &Path, run_dir: &Path, iteration: u64) -> String {
    let name = |p: &Path| {
        p.file_name()
            .map_or_else(|| "?".into(), |n| n.to_string_lossy().into_owned())
    };
    format!(
        "smirk-trainer: config {}, run {}, iteration {iteration}",
        name(config),
        name(run_dir)
    )
}

fn main() -> ExitCode {
    match run(Cli::parse().command) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_manifest_names_the_recipe_and_run_not_a_path() {
        let s = source_of(
            Path::new("/home/someone/smirk-rs/open-model/configs/core.toml"),
            Path::new("/home/someone/.cache/smirk-rs/open-model/runs/open-core"),
            800,
        );
        assert_eq!(
            s,
            "smirk-trainer: config core.toml, run open-core, iteration 800"
        );
    }
}

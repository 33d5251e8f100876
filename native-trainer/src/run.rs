//! A whole run around [`Trainer::step`]: data, logging (progress bar, JSONL), PNG grids,
//! validation, checkpoints that resume to the same trajectory, Ctrl-C, and export to the
//! library's bundle.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use burn::tensor::Device;
use indicatif::{ProgressBar, ProgressStyle};

use smirk::error::{Result, SmirkError};
use smirk::io::fs;
use smirk::io::image::RgbImage;
use smirk::model::bundle::{Bundle, Provenance, Storage};
use smirk::model::flame::FlameConfig;

use crate::config::{Config, DataSource};
use crate::cycle::TemplateBank;
use crate::data::{Dataset, Loader, LoaderConfig};
pub use crate::train::load_checkpoint;
use crate::train::{Losses, Trainer, Visuals};

/// A timed run (`train.seconds`) measures its rate after this many iterations (the first ones
/// compile and tune kernels on a GPU) ...
const TIMED_WARM_UP: u64 = 5;
/// ... over this many.
const TIMED_MEASURED: u64 = 10;

/// A line beside the progress bar, or on stderr when the bar is hidden (no terminal, as in a
/// log file), where `println` would drop it.
fn say(pb: &ProgressBar, line: impl AsRef<str>) {
    if pb.is_hidden() {
        eprintln!("{}", line.as_ref());
    } else {
        pb.println(line);
    }
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> SmirkError + '_ {
    move |source| SmirkError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// A fresh run must not append to another run's log or mix its checkpoints with its own.
fn refuse_used_output_dir(out: &Path) -> Result<()> {
    let log = out.join("losses.jsonl");
    let used = std::fs::metadata(&log)
        .map(|m| m.len() > 0)
        .unwrap_or(false)
        || out.join("checkpoints").join("latest").is_file();
    if used {
        return Err(SmirkError::Invalid(format!(
            "output_dir {} already holds a run (losses.jsonl or checkpoints/latest): resume it \
             with --resume {0}, or pick another output_dir, or delete that one",
            out.display()
        )));
    }
    Ok(())
}

/// Resuming at `iteration`: drop the log's lines from that iteration on (an older checkpoint
/// than the log's end, e.g. after a crash), so the log reads as one uninterrupted run.
fn trim_log(log: &Path, iteration: u64) -> Result<()> {
    let Ok(text) = std::fs::read_to_string(log) else {
        return Ok(());
    };
    let keep = |line: &&str| {
        let v: serde_json::Value = match serde_json::from_str(line) {
            Ok(v) => v,
            Err(_) => return false, // a line cut short by the crash
        };
        let it = v["iteration"].as_u64().unwrap_or(0);
        // validation at N is logged after step N - 1, with the checkpoint at N
        if v.get("validation").is_some() {
            it <= iteration
        } else {
            it < iteration
        }
    };
    let kept: Vec<&str> = text.lines().filter(keep).collect();
    if kept.len() != text.lines().count() {
        let mut t = kept.join("\n");
        if !t.is_empty() {
            t.push('\n');
        }
        std::fs::write(log, t).map_err(io_err(log))?;
    }
    Ok(())
}

/// The run's JSONL log (`losses.jsonl`), appended to, one value a line.
struct Log {
    file: std::fs::File,
    path: PathBuf,
}

impl Log {
    fn open(path: PathBuf) -> Result<Self> {
        let file = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(io_err(&path))?;
        Ok(Log { file, path })
    }

    fn write(&mut self, value: &serde_json::Value) -> Result<()> {
        writeln!(self.file, "{value}").map_err(io_err(&self.path))
    }
}

/// The progress bar's message: the main losses of an iteration.
fn progress_message(losses: &Losses) -> String {
    let show = |k: &str| {
        losses
            .get(k)
            .map(|v| format!("{k} {v:.4} "))
            .unwrap_or_default()
    };
    format!(
        "{}{}{}{}",
        show("landmark_loss_mp"),
        show("reconstruction_loss"),
        show("cycle_loss"),
        show("total_first_path")
    )
}

/// For each MediaPipe landmark of the loss, the one it becomes when the face is mirrored:
/// their positions on the face model's template (the landmark embedding), paired by the
/// template's plane of symmetry (`smirk::model::flame::mirror::Symmetry`).
fn landmark_partners(bundle: &Bundle) -> Result<Vec<usize>> {
    let (e, f, t) = (
        &bundle.assets.mediapipe,
        &bundle.flame.faces,
        &bundle.flame.v_template,
    );
    let mut points = Vec::with_capacity(e.faces.len() * 3);
    for (&tri, b) in e.faces.iter().zip(&e.bary) {
        let corners = f.get(tri as usize).ok_or_else(|| {
            SmirkError::Invalid(format!(
                "landmark embedding: triangle {tri} is not in the mesh"
            ))
        })?;
        for k in 0..3 {
            points.push((0..3).map(|c| b[c] * t[corners[c] as usize * 3 + k]).sum());
        }
    }
    Ok(smirk::model::flame::mirror::Symmetry::of(&points).map)
}

fn datasets(sources: &[DataSource]) -> Result<Vec<Dataset>> {
    sources.iter().map(Dataset::open).collect()
}

/// Everything a run needs, opened and checked.
pub struct Run {
    pub cfg: Config,
    pub bundle: Bundle,
    pub trainer: Trainer,
    pub loader: Loader,
    pub validation: Vec<Dataset>,
    pub out: PathBuf,
    /// Whether the networks came from a checkpoint (`resume`).
    resumed: bool,
    /// Whether `out` has been checked and set up for this run's logs (by the first
    /// [`Run::train_until`]; opening a run, to export or time it, writes nothing there).
    started: bool,
}

impl Run {
    /// Open the model, data and networks (from `resume`, a checkpoint directory, when given).
    pub fn open(cfg: Config, resume: Option<&Path>, device: &Device) -> Result<Self> {
        Self::open_multi(cfg, resume, std::slice::from_ref(device))
    }

    /// As [`Run::open`], data-parallel over `devices` (the first is the main one).
    pub fn open_multi(mut cfg: Config, resume: Option<&Path>, devices: &[Device]) -> Result<Self> {
        let bundle = Bundle::from_bytes(&fs::read(Path::new(&cfg.model))?)?;
        // Fine-tuning a bundle whose pose and shape encoders see a resized crop keeps feeding
        // them that size unless the config says otherwise (a larger crop costs them accuracy).
        if cfg.data.pose_shape_image_size.is_none()
            && let Some(p) = bundle.manifest.pose_shape_image_size
            && p < cfg.data.image_size
        {
            eprintln!(
                "data.pose_shape_image_size = {p}, from the starting bundle's manifest (set it to \
                 data.image_size to feed pose and shape the whole crop)"
            );
            cfg.data.pose_shape_image_size = Some(p);
        }
        let bank = match &cfg.templates {
            Some(dir) => TemplateBank::from_famos_dir(Path::new(dir), cfg.arch.num_expression)
                .map_err(SmirkError::Invalid)?,
            None => TemplateBank::mined(256),
        };
        let d = &cfg.data;
        let mut lc = LoaderConfig::new(bundle.assets.mediapipe_indices.clone());
        lc.size = d.image_size;
        lc.scale_min = d.train_scale_min;
        lc.scale_max = d.train_scale_max;
        lc.test_scale = d.test_scale;
        lc.seed = cfg.train.seed;
        lc.expression_balance = d.expression_balance;
        lc.flip = d.flip;
        (lc.profile, lc.profile_yaw, lc.profile_pitch) =
            (d.profile, d.profile_yaw, d.profile_pitch);
        if d.profile > 0.0 {
            if bundle.flame.num_vertices != smirk::image::profile::MESH_POINTS {
                return Err(SmirkError::Invalid(format!(
                    "data.profile needs a face model on MediaPipe's mesh (the open model's {} points); this one has {} vertices",
                    smirk::image::profile::MESH_POINTS,
                    bundle.flame.num_vertices
                )));
            }
            lc.profile_faces = bundle.flame.faces.clone();
        }
        if d.flip > 0.0 {
            lc.flip_partners = landmark_partners(&bundle)?;
            let p = &lc.flip_partners;
            let both = (0..p.len()).filter(|&k| p[p[k]] == k).count();
            eprintln!(
                "data.flip = {}: {both} of {} landmarks pair both ways by the face model's symmetry",
                d.flip,
                p.len()
            );
        }
        if !d.augment {
            lc.augment = crate::augment::AugmentConfig::none();
        }
        if d.train.is_empty() {
            return Err(SmirkError::Invalid(
                "config: data.train lists no datasets".into(),
            ));
        }
        let loader = Loader::new(datasets(&d.train)?, lc)?;
        if cfg.train.loss_weights.teacher > 0.0 {
            let t = loader.teacher().ok_or_else(|| {
                SmirkError::Invalid(
                    "train.loss_weights.teacher > 0 but no training item has both blendshape \
                     scores and landmarks (do the blendshapes tables' names match the images'?)"
                        .into(),
                )
            })?;
            eprintln!(
                "blendshape teacher: targets from {} training items' scores",
                t.len()
            );
        }
        let validation = datasets(&d.validation)?;
        let mut trainer = Trainer::new_multi(cfg.clone(), &bundle, bank, devices)?;
        if let Some(dir) = resume {
            load_checkpoint(&mut trainer, dir)?;
        }
        let out = PathBuf::from(&cfg.output_dir);
        Ok(Run {
            cfg,
            bundle,
            trainer,
            loader,
            validation,
            out,
            resumed: resume.is_some(),
            started: false,
        })
    }

    /// Before the first iteration: a fresh run refuses an `output_dir` holding another run's
    /// log or checkpoints; a resumed one drops the log's lines from its iteration on. Then the
    /// directories and `config.toml`.
    fn start(&mut self) -> Result<()> {
        if self.started {
            return Ok(());
        }
        let out = &self.out;
        if self.resumed {
            trim_log(&out.join("losses.jsonl"), self.trainer.iteration)?;
        } else {
            refuse_used_output_dir(out)?;
        }
        std::fs::create_dir_all(out.join("checkpoints")).map_err(io_err(out))?;
        std::fs::create_dir_all(out.join("grids")).map_err(io_err(out))?;
        fs::write(&out.join("config.toml"), self.cfg.to_toml().as_bytes())?;
        self.started = true;
        Ok(())
    }

    /// Train until `train.iterations` (or Ctrl-C, which saves a checkpoint first).
    pub fn train(&mut self, stop: Arc<AtomicBool>) -> Result<()> {
        self.train_until(stop, self.cfg.train.iterations)
    }

    /// Train up to iteration `until` of the schedule (≤ `train.iterations`), then checkpoint.
    pub fn train_until(&mut self, stop: Arc<AtomicBool>, until: u64) -> Result<()> {
        self.start()?;
        let t = self.cfg.train.clone();
        let until = until.min(t.iterations);
        let mut log = Log::open(self.out.join("losses.jsonl"))?;
        let pb = ProgressBar::new(t.iterations);
        pb.set_style(
            ProgressStyle::with_template("{bar:30} {pos}/{len} {per_sec} eta {eta} {msg}")
                .expect("valid template"),
        );
        pb.set_position(self.trainer.iteration);
        let started = Instant::now();
        let first = self.trainer.iteration;
        let mut until = until;
        let mut warm: Option<Instant> = None;
        while self.trainer.iteration < until {
            if stop.load(Ordering::SeqCst) {
                say(&pb, "interrupted: saving a checkpoint");
                self.save_checkpoint()?;
                return Ok(());
            }
            if let Some(budget) = t.seconds {
                let done = self.trainer.iteration - first;
                if started.elapsed().as_secs_f64() >= budget {
                    say(
                        &pb,
                        format!("train.seconds ({budget} s) spent: saving a checkpoint"),
                    );
                    break;
                }
                if done == TIMED_WARM_UP {
                    warm = Some(Instant::now());
                } else if let Some(w) = warm.filter(|_| done == TIMED_WARM_UP + TIMED_MEASURED) {
                    until = self.fit_schedule(budget, (started, w), TIMED_MEASURED, until, &pb);
                    pb.set_length(self.cfg.train.iterations);
                }
            }
            let it = self.trainer.iteration;
            let batch = self.loader.batch(it, t.batch_size)?;
            let want_vis = t.visualize_every > 0 && it.is_multiple_of(t.visualize_every);
            let (losses, vis) = self.trainer.step(&batch, want_vis)?;
            let mut line = serde_json::Map::new();
            line.insert("iteration".into(), it.into());
            for (k, v) in &losses {
                line.insert(k.clone(), (*v).into());
            }
            log.write(&serde_json::Value::Object(line))?;
            if t.log_losses_every > 0 && it.is_multiple_of(t.log_losses_every) {
                pb.set_message(progress_message(&losses));
            }
            if let Some(v) = vis {
                let p = self.out.join("grids").join(format!("iter_{it:06}.png"));
                fs::write(&p, &grid(&v)?.to_png()?)?;
            }
            for w in self.loader.drain_warnings() {
                say(&pb, format!("warning: {w}"));
            }
            self.validate_and_save_when_due(&mut log, &pb)?;
            pb.inc(1);
        }
        let secs = started.elapsed().as_secs_f64();
        let rate = format!(
            "{:.2} it/s",
            (self.trainer.iteration - first) as f64 / secs.max(1e-9)
        );
        if pb.is_hidden() {
            eprintln!(
                "{} iterations in {secs:.0} s, {rate}",
                self.trainer.iteration - first
            );
        }
        pb.finish_with_message(rate);
        self.save_checkpoint()?;
        Ok(())
    }

    /// A timed run's schedule: the iterations the rest of `budget` holds at the rate measured
    /// over `measured` iterations since `warm`, 5% kept back for checkpoints and validation.
    /// Sets `train.iterations` (never above the configured most) and returns the new end.
    fn fit_schedule(
        &mut self,
        budget: f64,
        (started, warm): (Instant, Instant),
        measured: u64,
        until: u64,
        pb: &ProgressBar,
    ) -> u64 {
        let per_it = warm.elapsed().as_secs_f64() / measured as f64;
        let left = (0.95 * budget - started.elapsed().as_secs_f64()).max(0.0);
        let now = self.trainer.iteration;
        let total = (now + (left / per_it.max(1e-9)) as u64)
            .min(self.cfg.train.iterations)
            .max(now + 1);
        say(
            pb,
            format!(
                "train.seconds: {per_it:.3} s an iteration, the schedule set to {total} iterations"
            ),
        );
        self.cfg.train.iterations = total;
        self.trainer.cfg.train.iterations = total;
        until.min(total)
    }

    /// After an iteration: validation (logged) and a checkpoint, each when its
    /// `train.*_every` says it is due.
    fn validate_and_save_when_due(&self, log: &mut Log, pb: &ProgressBar) -> Result<()> {
        let t = &self.cfg.train;
        let done = self.trainer.iteration;
        if t.validate_every > 0
            && done.is_multiple_of(t.validate_every)
            && !self.validation.is_empty()
        {
            let v = self.validate()?;
            log.write(&serde_json::json!({ "iteration": done, "validation": v }))?;
            say(pb, format!("iteration {done}: validation {v}"));
        }
        if t.save_every > 0 && done.is_multiple_of(t.save_every) {
            self.save_checkpoint()?;
        }
        Ok(())
    }

    /// Mean validation losses over the held-out datasets.
    pub fn validate(&self) -> Result<serde_json::Value> {
        let mut sums = std::collections::BTreeMap::<String, (f64, usize)>::new();
        for b in self
            .loader
            .validation_batches(&self.validation, self.cfg.train.batch_size)
        {
            let b = b?;
            for (k, v) in self.trainer.validate(&b)? {
                let e = sums.entry(k).or_insert((0.0, 0));
                e.0 += v * b.len as f64;
                e.1 += b.len;
            }
        }
        Ok(sums
            .into_iter()
            .map(|(k, (s, n))| (k, serde_json::json!(s / n.max(1) as f64)))
            .collect())
    }

    /// `checkpoints/iter_NNNNNN/` with the trainer's checkpoint (see [`Trainer::save_checkpoint`]),
    /// and `checkpoints/latest` naming it.
    pub fn save_checkpoint(&self) -> Result<PathBuf> {
        let dir = self
            .out
            .join("checkpoints")
            .join(format!("iter_{:06}", self.trainer.iteration));
        std::fs::create_dir_all(&dir).map_err(io_err(&dir))?;
        self.trainer.save_checkpoint(&dir)?;
        fs::write(
            &self.out.join("checkpoints").join("latest"),
            dir.file_name().unwrap().to_string_lossy().as_bytes(),
        )?;
        Ok(dir)
    }

    /// The trained networks with the run's face model, as one bundle.
    pub fn export(&self, storage: Storage, weights: Provenance) -> Result<Bundle> {
        let net = self.trainer.networks();
        let m = &self.bundle.manifest;
        let a = &self.cfg.arch;
        let mut b = Bundle::new(
            self.bundle.flame.clone(),
            self.bundle.assets.clone(),
            Some(&net),
            storage,
            (m.model.clone(), m.assets.clone(), Some(weights)),
            FlameConfig {
                n_shape: a.num_shape,
                n_exp: a.num_expression,
            },
        )?;
        // The library runs the networks at the size they were trained at.
        b.manifest.image_size = self.cfg.data.image_size;
        b.manifest.pose_shape_image_size = self.cfg.data.pose_shape_image_size;
        Ok(b)
    }
}

/// The official visualisation as one PNG: per sample a row of input, render, masked input,
/// reconstruction, and the cycle path's render, masked input and output.
pub fn grid(v: &Visuals) -> Result<RgbImage> {
    let s = v.size;
    let cols: Vec<&Vec<f32>> = [
        &v.images,
        &v.renders,
        &v.masked,
        &v.reconstructions,
        &v.cycle_renders,
        &v.cycle_masked,
        &v.cycle_outputs,
    ]
    .into_iter()
    .filter(|c| !c.is_empty())
    .collect();
    let rows = v.len.min(8);
    let (w, h) = (cols.len() * s, rows * s);
    let mut data = vec![0f32; w * h * 3];
    let n = s * s;
    for r in 0..rows {
        for (c, col) in cols.iter().enumerate() {
            let img = &col[r * 3 * n..(r + 1) * 3 * n];
            for y in 0..s {
                for x in 0..s {
                    let o = ((r * s + y) * w + c * s + x) * 3;
                    for ch in 0..3 {
                        data[o + ch] = img[ch * n + y * s + x];
                    }
                }
            }
        }
    }
    Ok(RgbImage {
        width: w,
        height: h,
        data,
    })
}

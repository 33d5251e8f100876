//! A trainer's checkpoint, one folder: the networks and optimiser state as burnpack files
//! (which keep parameter ids, so Adam's moments reattach) and `state.json` with the iteration
//! and the template bank.

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::optim::{AdamConfig, ModuleOptimizer};
use burn::store::{BurnpackStore, ModuleSnapshot};

use smirk::error::{Result, SmirkError};
use smirk::io::fs;

use super::Trainer;

const ENCODER: &str = "encoder.bpk";
const TRANSLATOR: &str = "translator.bpk";
const ENCODER_OPTIM: &str = "encoder_optim.bpk";
const TRANSLATOR_OPTIM: &str = "translator_optim.bpk";
const STATE: &str = "state.json";

impl Trainer {
    /// Writes the checkpoint's files into `dir` (which exists).
    pub fn save_checkpoint(&self, dir: &Path) -> Result<()> {
        let pack = |name: &str| BurnpackStore::from_file(dir.join(name)).overwrite(true);
        let err = |e: String| SmirkError::format("checkpoint", e);
        if let Some(e) = &self.encoder {
            e.save_into(&mut pack(ENCODER))
                .map_err(|e| err(e.to_string()))?;
        }
        if let Some(g) = &self.translator {
            g.save_into(&mut pack(TRANSLATOR))
                .map_err(|e| err(e.to_string()))?;
        }
        self.encoder_optim
            .save(dir.join(ENCODER_OPTIM))
            .map_err(|e| err(format!("{e:?}")))?;
        self.translator_optim
            .save(dir.join(TRANSLATOR_OPTIM))
            .map_err(|e| err(format!("{e:?}")))?;
        let state =
            serde_json::json!({ "iteration": self.iteration, "templates": self.bank.vectors });
        fs::write(&dir.join(STATE), state.to_string().as_bytes())
    }
}

/// Restore networks, optimiser state, template bank and iteration from a checkpoint directory
/// (or a run's output directory, whose `checkpoints/latest` names the newest).
pub fn load_checkpoint(trainer: &mut Trainer, dir: &Path) -> Result<()> {
    let dir = resolve(dir)?;
    let err = |e: String| SmirkError::format(format!("checkpoint {}", dir.display()), e);
    let state: serde_json::Value =
        serde_json::from_slice(&fs::read(&dir.join(STATE))?).map_err(|e| err(e.to_string()))?;
    if let Some(e) = trainer.encoder.as_mut() {
        load_module(&dir, e, ENCODER)?;
    }
    if let Some(g) = trainer.translator.as_mut() {
        load_module(&dir, g, TRANSLATOR)?;
    }
    let opt = |name: &str, o: &mut ModuleOptimizer| -> Result<()> {
        let old = std::mem::replace(o, AdamConfig::new().init());
        *o = old
            .load(dir.join(name))
            .map_err(|e| err(format!("{name}: {e:?}")))?;
        Ok(())
    };
    opt(ENCODER_OPTIM, &mut trainer.encoder_optim)?;
    opt(TRANSLATOR_OPTIM, &mut trainer.translator_optim)?;
    trainer.iteration = state["iteration"]
        .as_u64()
        .ok_or_else(|| err("state.json has no iteration".into()))?;
    if let Some(v) = state["templates"].as_array() {
        trainer.bank.vectors = v
            .iter()
            .filter_map(|r| {
                r.as_array().map(|r| {
                    r.iter()
                        .filter_map(|x| x.as_f64())
                        .map(|x| x as f32)
                        .collect()
                })
            })
            .collect();
    }
    Ok(())
}

/// The checkpoint folder `dir` names: itself, or the one its `checkpoints/latest` names.
fn resolve(dir: &Path) -> Result<PathBuf> {
    let latest = dir.join("checkpoints").join("latest");
    Ok(if latest.is_file() {
        dir.join("checkpoints")
            .join(String::from_utf8_lossy(&fs::read(&latest)?).trim())
    } else {
        dir.to_path_buf()
    })
}

/// Loads `module`'s parameters from the checkpoint's file `name`, which must exist.
fn load_module<M: Module>(dir: &Path, module: &mut M, name: &str) -> Result<()> {
    let what = format!("checkpoint {}", dir.display());
    let p = dir.join(name);
    if !p.is_file() {
        return Err(SmirkError::missing(what, vec![name.to_string()]));
    }
    module
        .load_from(&mut BurnpackStore::from_file(p))
        .map(|_| ())
        .map_err(|e| SmirkError::format(what, e.to_string()))
}

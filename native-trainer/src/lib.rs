//! smirk-trainer: SMIRK's training (both paths of the official `src/smirk_trainer.py`) on the
//! smirk core's own modules — data, the differentiable render, and export to the library's
//! bundle.

pub mod augment;
pub mod config;
pub mod cycle;
pub mod data;
pub mod emotion;
pub mod losses;
pub mod run;
pub mod train;
pub mod vgg;

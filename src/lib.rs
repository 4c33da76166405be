//! pwm: a distributed training framework for the Policy World Model (PWM, NeurIPS 2025) on
//! libtorch.
//!
//! Layering (each arrow points down): `cli` → `schedule` → `engine` → `optim`, `checkpoint`,
//! `dist`, `observe`, `io`; schedules also use the models and data. `config` is plain data.

// Tensor names carry shape suffixes (`x_BLD`), the torchtitan convention.
#![allow(non_snake_case)]

pub mod bench;
pub mod checkpoint;
pub mod cli;
pub mod config;
pub mod data;
pub mod demo;
pub mod dist;
pub mod engine;
pub mod eval;
pub mod forecast;
pub mod io;
pub mod loss;
pub mod metrics;
pub mod model;
pub mod observe;
pub mod optim;
pub mod planner;
pub mod schedule;
pub mod sequence;
pub mod text;
pub mod tokenize;
pub mod tokenizer;
pub mod vocab;
pub mod world;

#[cfg(test)]
mod test_support;

/// The code version (`git describe`) recorded in checkpoints.
pub fn code_version() -> &'static str {
    env!("PWM_GIT_REV")
}

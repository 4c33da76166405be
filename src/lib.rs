//! pwm: a distributed training framework for the Policy World Model (PWM, NeurIPS 2025) on
//! libtorch.
//!
//! The modules form layers, each using only its own and lower ones: docs/ARCHITECTURE.md lists
//! them, and tests/layering.rs holds the code to that order.

// Tensor names carry shape suffixes (`x_BLD`), the torchtitan convention.
#![allow(non_snake_case)]

pub mod bench;
pub mod checkpoint;
pub mod cli;
pub mod config;
pub mod data;
pub mod dist;
pub mod engine;
pub mod eval;
pub mod file_names;
pub mod forecast;
pub mod image_tokenizer;
pub mod io;
pub mod loss;
pub mod metrics;
pub mod model;
pub mod observe;
pub mod optim;
pub mod planner;
pub mod runtime;
pub mod schedule;
pub mod sequence;
pub mod study;
pub mod text_tokenizer;
pub mod tokenize;
pub mod vocab;
pub mod world;

#[cfg(test)]
mod test_support;

/// The code version (`git describe`) recorded in checkpoints.
pub fn code_version() -> &'static str {
    env!("PWM_GIT_REV")
}

//! Data: the synthetic driving world's readers, real dataset readers, pre-tokenised shards, and
//! the resumable, rank-sliced, prefetching loaders that feed the step loop.

pub mod clips;
pub mod ego;
pub mod frame;
pub mod hf_saved;
pub mod image_captions;
pub mod language_shards;
pub mod loader;
pub mod mix;
pub mod navsim;
pub mod nuscenes;
pub mod opendv;
pub mod planning_truth;
pub mod pwm_navsim;
pub mod pwm_nuscenes;
pub mod sampler;
pub mod shards;
pub mod window;
pub mod text_corpus;

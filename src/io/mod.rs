//! File-level building blocks shared by checkpoints, data shards and exporters: safetensors
//! reading/writing between tch tensors and files, durable writes (fsync, atomic rename) and
//! file checksums.

pub mod durable;
pub mod safetensors;
pub mod sigbus;

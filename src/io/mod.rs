//! File-level building blocks shared by checkpoints, data shards and exporters: safetensors
//! reading/writing between tch tensors and files, Python pickles of plain data and numpy arrays
//! (the NAVSIM logs), durable writes (fsync, atomic rename) and file checksums.

pub mod durable;
pub mod pickle;
pub mod safetensors;
pub mod sigbus;

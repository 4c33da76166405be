//! Communication between data-parallel ranks.
//!
//! [`Communicator`] is the one interface the engine and the checkpointer use. The single-process
//! implementation here is the debug mode; the MPI (CPU tensors, bootstrap) and NCCL (CUDA
//! tensors) back-ends implement the same trait. The communicator is a leaf: it knows tensors and
//! ranks, nothing of models or checkpoints.

mod env;

pub use env::{from_environment, launcher_world_size, mpi_status};

use anyhow::Result;
use tch::Tensor;

/// Collective operations over the data-parallel group.
pub trait Communicator {
    fn rank(&self) -> usize;
    fn world_size(&self) -> usize;
    /// Rank within the node (selects the GPU).
    fn local_rank(&self) -> usize;
    fn barrier(&self) -> Result<()>;
    /// In-place sum over ranks.
    fn all_reduce_sum(&self, t: &mut Tensor) -> Result<()>;
    /// In-place broadcast from `root`.
    fn broadcast(&self, t: &mut Tensor, root: usize) -> Result<()>;
    /// Sum of `x` over ranks (host scalars: losses, token counts, flags).
    fn all_reduce_f64(&self, x: &[f64]) -> Result<Vec<f64>>;
    /// Every rank's bytes, in rank order (small host payloads: per-rank checkpoint records).
    fn all_gather_bytes(&self, bytes: &[u8]) -> Result<Vec<Vec<u8>>>;
    /// Short name for logs (`single`, `mpi`, `nccl`).
    fn backend(&self) -> &'static str;
}

/// One process, no launcher: every collective is the identity.
#[derive(Debug, Default)]
pub struct SingleProcess;

impl Communicator for SingleProcess {
    fn rank(&self) -> usize {
        0
    }
    fn world_size(&self) -> usize {
        1
    }
    fn local_rank(&self) -> usize {
        0
    }
    fn barrier(&self) -> Result<()> {
        Ok(())
    }
    fn all_reduce_sum(&self, _t: &mut Tensor) -> Result<()> {
        Ok(())
    }
    fn broadcast(&self, _t: &mut Tensor, _root: usize) -> Result<()> {
        Ok(())
    }
    fn all_reduce_f64(&self, x: &[f64]) -> Result<Vec<f64>> {
        Ok(x.to_vec())
    }
    fn all_gather_bytes(&self, bytes: &[u8]) -> Result<Vec<Vec<u8>>> {
        Ok(vec![bytes.to_vec()])
    }
    fn backend(&self) -> &'static str {
        "single"
    }
}

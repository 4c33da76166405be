//! Communication between data-parallel ranks.
//!
//! [`Communicator`] is the one interface the engine and the checkpointer use. Implementations:
//! - [`SingleProcess`]: one process, no launcher (the debug mode); every collective is the identity.
//! - `MpiComm` (cargo feature `mpi`): launched by `mpirun`/`srun`; collectives on CPU tensors
//!   through MPI (CUDA tensors are staged through host memory).
//! - [`NcclComm`]: CUDA tensors through NCCL (loaded at run time); the NCCL id is made on rank 0
//!   and sent over MPI, or over TCP for a launch by `PWM_*` variables.
//!
//! [`from_environment_on`] picks one from the launcher and `[dist]`. A [`watchdog`] turns a collective
//! that never completes (a dead or hung rank) into a clear error and a non-zero exit on every rank.
//! The communicator is a leaf: it knows tensors and ranks, nothing of models or checkpoints.
//!
//! Tensor arguments: any shape; collectives see them as flat arrays of `numel` elements.
//! Reduce-scatter and all-gather split a flat array into `world_size` equal chunks, chunk `r`
//! belonging to rank `r` (see [`buckets`] for the padding rule of ZeRO-1 flat buffers).

pub mod bench;
pub mod buckets;
mod cuda_rt;
mod env;
#[cfg(feature = "mpi")]
mod mpi_comm;
mod nccl_comm;
mod nccl_lib;
pub mod overlap;
pub mod selftest;
mod single;
mod tcp;
mod tensor_io;
pub mod watchdog;

pub use bench::{bench_comm, default_bench_sizes};
pub use buckets::{all_gather_flat, all_reduce_buckets, bucket_bytes, reduce_scatter_flat, shard_range, shard_size};
pub use env::{from_environment, from_environment_on, launcher_local_rank, launcher_rank, launcher_world_size, mpi_status, nccl_status};
#[cfg(feature = "mpi")]
pub use mpi_comm::MpiComm;
pub use nccl_comm::NcclComm;
pub use selftest::{check_collectives, nccl_self_test};
pub use single::SingleProcess;
pub use tcp::TcpBootstrap;

use anyhow::Result;
use tch::Tensor;

/// Collective operations over the data-parallel group. Every rank must call the same
/// collectives in the same order with the same element counts and kinds; a rank that does not
/// leaves the others waiting until the [`watchdog`] ends the job.
pub trait Communicator {
    fn rank(&self) -> usize;
    fn world_size(&self) -> usize;
    /// Rank within the node (selects the GPU).
    fn local_rank(&self) -> usize;
    fn barrier(&self) -> Result<()>;
    /// In-place sum over ranks.
    fn all_reduce_sum(&self, t: &mut Tensor) -> Result<()>;
    /// In-place sum over ranks that may run alongside later compute (NCCL: on a communication
    /// stream of its own): `t` holds the sum, and may be written again, only after the next
    /// [`Communicator::wait_deferred`]. `t`'s memory must stay alive until then. Default: the
    /// blocking [`Communicator::all_reduce_sum`].
    fn all_reduce_sum_deferred(&self, t: &mut Tensor) -> Result<()> {
        self.all_reduce_sum(t)
    }
    /// Orders every later kernel after the deferred reductions queued so far (without
    /// blocking the host where the back-end can).
    fn wait_deferred(&self) -> Result<()> {
        Ok(())
    }
    /// `output` (n elements) = sum over ranks of chunk `rank` of `input` (`world_size · n`
    /// elements). `input` and `output` must not overlap and must have the same kind.
    fn reduce_scatter_sum(&self, input: &Tensor, output: &mut Tensor) -> Result<()>;
    /// Chunk `r` of `output` (`world_size · n` elements) = rank `r`'s `input` (n elements).
    /// `input` and `output` must not overlap and must have the same kind.
    fn all_gather(&self, input: &Tensor, output: &mut Tensor) -> Result<()>;
    /// In-place broadcast from `root`.
    fn broadcast(&self, t: &mut Tensor, root: usize) -> Result<()>;
    /// Sum of `x` over ranks (host scalars: losses, token counts, flags).
    fn all_reduce_f64(&self, x: &[f64]) -> Result<Vec<f64>>;
    /// Every rank's bytes, in rank order (small host payloads: per-rank checkpoint records).
    /// Sizes may differ between ranks.
    fn all_gather_bytes(&self, bytes: &[u8]) -> Result<Vec<Vec<u8>>>;
    /// Short name for logs (`single`, `mpi`, `nccl`).
    fn backend(&self) -> &'static str;
    /// Ends the whole job now with exit code `code` (every rank, where the back-end can reach
    /// them: `MPI_Abort`). For a rank that hit an error the others cannot know about; without
    /// it they would wait in their next collective until the watchdog's timeout.
    fn abort(&self, code: i32) -> ! {
        std::process::exit(code)
    }
}

/// Ends the job after an error on this rank that the other ranks cannot know about: prints it
/// with the rank, then [`Communicator::abort`]s. Returning the error instead would leave the
/// other ranks waiting for this one in their next collective (and this one in `MPI_Finalize`)
/// until the watchdog's timeout, whose exit would also swallow the message.
pub fn fail_job(comm: &dyn Communicator, err: &anyhow::Error) -> ! {
    eprintln!("rank {}: error: {err:#}", comm.rank());
    comm.abort(1)
}

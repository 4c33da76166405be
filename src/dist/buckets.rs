//! Collectives over the engine's flat buffers: bucketed gradient all-reduce and the ZeRO-1
//! reduce-scatter / all-gather.
//!
//! Buckets: the flat gradient is reduced in consecutive slices of `bucket_bytes` rather than
//! in one call. This bounds the scratch memory a back-end needs (MPI's receive buffer, the f32
//! copy of a bf16 bucket, host staging of CUDA tensors under MPI) to one bucket, keeps each
//! MPI count far below its C-int limit, and puts the watchdog's `bucket i of n` label on a
//! hang. [`super::overlap`] reduces the same buckets during backward.
//!
//! ZeRO-1 padding rule: a flat buffer of `N` elements over `W` ranks is padded to `W·S`
//! elements with `S = ceil(N / W)`; rank `r` owns shard `[r·S, (r+1)·S)`. The padding
//! `[N, W·S)` belongs to the last shards; callers keep it zero in gradients and parameters, so
//! the optimizer steps on it are no-ops (AdamW of a zero gradient on a zero weight stays zero).

use super::{watchdog, Communicator};
use crate::config::DistConfig;
use anyhow::{ensure, Context, Result};
use std::ops::Range;
use tch::Tensor;

/// `dist.bucket_mb` in bytes (must be positive).
pub fn bucket_bytes(cfg: &DistConfig) -> Result<usize> {
    ensure!(cfg.bucket_mb.is_finite() && cfg.bucket_mb > 0.0, "dist.bucket_mb = {}: must be a positive number of MiB", cfg.bucket_mb);
    Ok(((cfg.bucket_mb * 1024.0 * 1024.0) as usize).max(1))
}

/// `flat` seen as one dimension, sharing its memory.
pub(super) fn flat_view(op: &str, flat: &Tensor) -> Result<Tensor> {
    ensure!(flat.is_contiguous(), "{op}: the flat buffer must be contiguous");
    flat.f_view([-1]).with_context(|| format!("{op}: cannot view the flat buffer as 1-D"))
}

/// The buckets of a flat buffer of `len` elements of `elt_size` bytes: consecutive slices of
/// `bucket_bytes` (the last one shorter). Every rank derives the same list from the same inputs.
pub fn bucket_ranges(len: usize, elt_size: usize, bucket_bytes: usize) -> Vec<Range<usize>> {
    let per = (bucket_bytes / elt_size.max(1)).max(1);
    (0..len).step_by(per).map(|start| start..(start + per).min(len)).collect()
}

/// Sums bucket `index` (`range`) of the 1-D `flat1` over ranks in place; `count` buckets in all
/// (for the watchdog's label and the error message). `deferred`: through
/// [`Communicator::all_reduce_sum_deferred`] (the caller then waits with `wait_deferred`).
pub fn reduce_bucket(comm: &dyn Communicator, flat1: &Tensor, index: usize, range: &Range<usize>, count: usize, deferred: bool) -> Result<()> {
    // A narrow slice of a contiguous 1-D tensor is itself contiguous: the back-end reduces
    // straight into the flat buffer's memory.
    let mut bucket = flat1.f_narrow(0, range.start as i64, range.len() as i64)?;
    let _ctx = watchdog::context(format!("bucket {} of {count}", index + 1));
    let reduced = if deferred { comm.all_reduce_sum_deferred(&mut bucket) } else { comm.all_reduce_sum(&mut bucket) };
    reduced.with_context(|| format!("gradient bucket {} of {count}", index + 1))
}

/// Sums `flat` over ranks in place, `bucket_bytes` at a time (the caller divides by the world
/// size for a mean). Every rank must pass the same element count, kind and bucket size.
pub fn all_reduce_buckets(comm: &dyn Communicator, flat: &mut Tensor, bucket_bytes: usize) -> Result<()> {
    if comm.world_size() == 1 {
        return Ok(());
    }
    let flat1 = flat_view("all_reduce", flat)?;
    let buckets = bucket_ranges(flat1.numel(), flat1.kind().elt_size_in_bytes(), bucket_bytes);
    for (i, range) in buckets.iter().enumerate() {
        reduce_bucket(comm, &flat1, i, range, buckets.len(), false)?;
    }
    Ok(())
}

/// Elements per shard: `S = ceil(numel / world)`.
pub fn shard_size(numel: usize, world: usize) -> usize {
    numel.div_ceil(world.max(1))
}

/// Rank `rank`'s shard `[r·S, (r+1)·S)` of a padded flat buffer of `numel` (unpadded) elements.
pub fn shard_range(numel: usize, world: usize, rank: usize) -> Range<usize> {
    let s = shard_size(numel, world);
    rank * s..(rank + 1) * s
}

/// ZeRO-1 gradient reduction: `shard` (S elements) ← the sum over ranks of this rank's shard of
/// `flat_padded` (W·S elements, see the padding rule above).
pub fn reduce_scatter_flat(comm: &dyn Communicator, flat_padded: &Tensor, shard: &mut Tensor) -> Result<()> {
    let op = "reduce_scatter";
    let flat1 = flat_view(op, flat_padded)?;
    ensure!(
        flat1.numel() == shard.numel() * comm.world_size(),
        "{op}: flat buffer of {} elements is not world size {} × shard of {} (pad it to a multiple of the world size)",
        flat1.numel(),
        comm.world_size(),
        shard.numel()
    );
    comm.reduce_scatter_sum(&flat1, shard)
}

/// ZeRO-1 parameter gather, in place: each rank's shard of `flat_padded` (its
/// [`shard_range`], already updated by its optimizer) is sent to every rank, filling the rest.
pub fn all_gather_flat(comm: &dyn Communicator, flat_padded: &mut Tensor) -> Result<()> {
    let op = "all_gather";
    let world = comm.world_size();
    let mut flat1 = flat_view(op, flat_padded)?;
    let n = flat1.numel();
    ensure!(n % world == 0, "{op}: flat buffer of {n} elements is not a multiple of the world size {world} (pad it)");
    if world == 1 {
        return Ok(());
    }
    let s = n / world;
    // The shard is copied out first: back-ends do not take overlapping input and output (MPI
    // forbids aliasing); the copy is 1/W of the buffer.
    let mine = flat1.f_narrow(0, (comm.rank() * s) as i64, s as i64)?.f_detach_copy()?;
    comm.all_gather(&mine, &mut flat1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dist::SingleProcess;
    use tch::{Device, Kind};

    #[test]
    fn padding_rule() {
        assert_eq!(shard_size(10, 4), 3);
        assert_eq!(shard_range(10, 4, 3), 9..12);
        assert_eq!(shard_range(8, 4, 1), 2..4);
        assert_eq!(shard_size(5, 1), 5);
    }

    #[test]
    fn single_process_helpers_are_identities() -> Result<()> {
        let c = SingleProcess;
        let mut flat = Tensor::arange(10, (Kind::Float, Device::Cpu));
        all_reduce_buckets(&c, &mut flat, 8)?;
        all_gather_flat(&c, &mut flat)?;
        let mut shard = Tensor::zeros([10], (Kind::Float, Device::Cpu));
        reduce_scatter_flat(&c, &flat, &mut shard)?;
        assert!(shard.equal(&Tensor::arange(10, (Kind::Float, Device::Cpu))));
        let bad = Tensor::zeros([9], (Kind::Float, Device::Cpu));
        assert!(reduce_scatter_flat(&c, &bad, &mut shard).is_err());
        assert!(bucket_bytes(&DistConfig { bucket_mb: 0.0, ..Default::default() }).is_err());
        assert_eq!(bucket_bytes(&DistConfig { bucket_mb: 1.0, ..Default::default() })?, 1 << 20);
        assert_eq!(bucket_ranges(10, 4, 16), vec![0..4, 4..8, 8..10]);
        assert_eq!(bucket_ranges(3, 2, 1), vec![0..1, 1..2, 2..3]);
        Ok(())
    }
}

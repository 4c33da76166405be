//! The MPI back-end (cargo feature `mpi`): collectives on CPU tensors through Open MPI.
//!
//! Started by `mpirun`/`srun`: rank and world size come from `MPI_COMM_WORLD`, the local rank
//! from splitting it by node (`MPI_Comm_split_type(MPI_COMM_TYPE_SHARED)`, ordered by world
//! rank: the same numbering as Open MPI's `OMPI_COMM_WORLD_LOCAL_RANK`, but launcher-agnostic).
//!
//! Buffers: a contiguous CPU tensor of a kind MPI has (f32, f64, i64) is handed to MPI as it is
//! (zero-copy, see `tensor_io::host_slice` for why that is safe); any other tensor is staged
//! (CUDA → host, bf16/f16 → f32 for sums). Moves without arithmetic (broadcast, all-gather)
//! carry bf16/f16 as their raw 16 bits, so they stay exact and zero-copy. The in-place
//! all-reduce receives into a scratch buffer and copies back, because rsmpi does not expose
//! `MPI_IN_PLACE` (its value is implementation-defined: `(void*)1` in Open MPI, `-1` in MPICH).
//! MPI counts are C ints: all-reduce and broadcast go in chunks of 2^30 elements; the chunked
//! collectives refuse shards beyond `i32::MAX` elements with a clear error.

use super::tensor_io::{check_chunked, host_kind, host_slice, host_slice_mut, Staged};
use super::{watchdog, Communicator};
use anyhow::{bail, ensure, Context, Result};
use mpi::collective::SystemOperation;
use mpi::datatype::PartitionMut;
use mpi::environment::Universe;
use mpi::topology::SimpleCommunicator;
use mpi::traits::{Communicator as _, CommunicatorCollectives as _, Root as _};
use mpi::Threading;
use tch::{Device, Kind, Tensor};

/// Elements per MPI call for all-reduce and broadcast (below `i32::MAX`).
const CHUNK: usize = 1 << 30;

/// Runs `$body` with `$T` the Rust element type of host kind `$kind`.
macro_rules! with_host_type {
    ($kind:expr, $T:ident => $body:expr) => {
        match $kind {
            Kind::Float => {
                type $T = f32;
                $body
            }
            Kind::Double => {
                type $T = f64;
                $body
            }
            Kind::Int64 => {
                type $T = i64;
                $body
            }
            Kind::Int16 => {
                type $T = i16;
                $body
            }
            k => bail!("internal error: no MPI type for {k:?}"),
        }
    };
}

/// A communicator over `MPI_COMM_WORLD`. Dropping it finalises MPI (under the watchdog).
pub struct MpiComm {
    world: SimpleCommunicator,
    rank: usize,
    size: usize,
    local_rank: usize,
    local_size: usize,
    universe: Option<Universe>,
}

/// `t` as seen by a move without arithmetic: bf16/f16 reinterpreted as i16 (a view of the same
/// memory), other kinds as they are.
fn raw_view(op: &str, t: &Tensor) -> Result<Tensor> {
    match t.kind() {
        Kind::BFloat16 | Kind::Half => t.f_view_dtype(Kind::Int16).with_context(|| format!("{op}: cannot view {:?} as 16-bit words", t.kind())),
        k => host_kind(op, k).map(|_| t.shallow_clone()),
    }
}

fn count(op: &str, n: usize) -> Result<i32> {
    i32::try_from(n).ok().with_context(|| format!("{op}: {n} elements per rank exceed MPI's limit of {} per call", i32::MAX))
}

impl MpiComm {
    /// Initialises MPI and the process-wide watchdog (`timeout_s` from `DistConfig::timeout_s`).
    pub fn init(timeout_s: f64) -> Result<MpiComm> {
        // Serialized: any thread may call, never two at once (the trait object is not Sync).
        let (universe, _) = mpi::initialize_with_threading(Threading::Serialized).context("MPI was already initialised in this process")?;
        let world = universe.world();
        let (rank, size) = (world.rank() as usize, world.size() as usize);
        watchdog::install(rank, timeout_s)?;
        let (local_rank, local_size) = {
            let _g = watchdog::begin("split_shared");
            let node = world.split_shared(rank as i32);
            (node.rank() as usize, node.size() as usize)
        };
        Ok(MpiComm { world, rank, size, local_rank, local_size, universe: Some(universe) })
    }

    /// Ranks on this node.
    pub fn local_size(&self) -> usize {
        self.local_size
    }

    /// Chunked in-place all-reduce of a staged host buffer (result in `recv`).
    fn all_reduce_host(&self, send: &Tensor, recv: &mut Tensor) -> Result<()> {
        let op = "all_reduce";
        with_host_type!(send.kind(), T => {
            let (s, r) = (host_slice::<T>(op, send)?, host_slice_mut::<T>(op, recv)?);
            for a in (0..s.len()).step_by(CHUNK) {
                let b = (a + CHUNK).min(s.len());
                self.world.all_reduce_into(&s[a..b], &mut r[a..b], SystemOperation::sum());
            }
        });
        Ok(())
    }
}

impl Drop for MpiComm {
    fn drop(&mut self) {
        // MPI_Finalize synchronises with the other ranks; a dead one would hang it forever.
        let _g = watchdog::begin("finalize");
        drop(self.universe.take());
    }
}

impl Communicator for MpiComm {
    fn rank(&self) -> usize {
        self.rank
    }
    fn world_size(&self) -> usize {
        self.size
    }
    fn local_rank(&self) -> usize {
        self.local_rank
    }

    fn barrier(&self) -> Result<()> {
        let _g = watchdog::begin("barrier");
        self.world.barrier();
        Ok(())
    }

    fn all_reduce_sum(&self, t: &mut Tensor) -> Result<()> {
        let op = "all_reduce";
        if t.numel() == 0 {
            return Ok(());
        }
        let staged = Staged::new(op, t, Device::Cpu, host_kind(op, t.kind())?)?;
        let mut recv = staged.buf.f_empty_like().with_context(|| format!("{op}: no memory for the receive buffer"))?;
        {
            let _g = watchdog::begin(op);
            self.all_reduce_host(&staged.buf, &mut recv)?;
        }
        staged.finish_from(op, t, &recv)
    }

    fn reduce_scatter_sum(&self, input: &Tensor, output: &mut Tensor) -> Result<()> {
        let op = "reduce_scatter";
        check_chunked(op, input, output, self.size)?;
        let n = count(op, output.numel())?;
        if n == 0 {
            return Ok(());
        }
        let hk = host_kind(op, input.kind())?;
        let send = Staged::new(op, input, Device::Cpu, hk)?;
        let mut recv = Staged::new(op, output, Device::Cpu, hk)?;
        {
            let _g = watchdog::begin(op);
            with_host_type!(hk, T => {
                let s = host_slice::<T>(op, &send.buf)?;
                let r = host_slice_mut::<T>(op, &mut recv.buf)?;
                self.world.reduce_scatter_block_into(s, r, SystemOperation::sum());
            });
        }
        recv.finish(op, output)
    }

    fn all_gather(&self, input: &Tensor, output: &mut Tensor) -> Result<()> {
        let op = "all_gather";
        check_chunked(op, output, input, self.size)?;
        count(op, input.numel())?;
        if input.numel() == 0 {
            return Ok(());
        }
        let (input, mut output_raw) = (raw_view(op, input)?, raw_view(op, output)?);
        let send = Staged::new(op, &input, Device::Cpu, input.kind())?;
        let mut recv = Staged::new(op, &output_raw, Device::Cpu, output_raw.kind())?;
        {
            let _g = watchdog::begin(op);
            with_host_type!(input.kind(), T => {
                let s = host_slice::<T>(op, &send.buf)?;
                let r = host_slice_mut::<T>(op, &mut recv.buf)?;
                self.world.all_gather_into(s, r);
            });
        }
        recv.finish(op, &mut output_raw)
    }

    fn broadcast(&self, t: &mut Tensor, root: usize) -> Result<()> {
        let op = "broadcast";
        ensure!(root < self.size, "{op}: root {root} is not a rank (world size {})", self.size);
        if t.numel() == 0 {
            return Ok(());
        }
        let mut raw = raw_view(op, t)?;
        let mut buf = Staged::new(op, &raw, Device::Cpu, raw.kind())?;
        {
            let _g = watchdog::begin(op);
            let root = self.world.process_at_rank(root as i32);
            with_host_type!(raw.kind(), T => {
                let b = host_slice_mut::<T>(op, &mut buf.buf)?;
                for chunk in b.chunks_mut(CHUNK) {
                    root.broadcast_into(chunk);
                }
            });
        }
        buf.finish(op, &mut raw)
    }

    fn all_reduce_f64(&self, x: &[f64]) -> Result<Vec<f64>> {
        count("all_reduce_f64", x.len())?;
        if x.is_empty() {
            return Ok(Vec::new()); // see all_gather_bytes on empty slices
        }
        let mut out = vec![0.0; x.len()];
        let _g = watchdog::begin("all_reduce_f64");
        self.world.all_reduce_into(x, &mut out[..], SystemOperation::sum());
        Ok(out)
    }

    fn all_gather_bytes(&self, bytes: &[u8]) -> Result<Vec<Vec<u8>>> {
        let op = "all_gather_bytes";
        let mine = count(op, bytes.len())?;
        let mut counts = vec![0i32; self.size];
        {
            let _g = watchdog::begin(op);
            self.world.all_gather_into(&mine, &mut counts[..]);
        }
        let mut displs = Vec::with_capacity(self.size);
        let mut total = 0usize;
        for &c in &counts {
            displs.push(count(op, total)?);
            total += c as usize;
        }
        count(op, total)?;
        // Never hand MPI an empty Rust slice: its address is the dangling 0x1, which Open MPI
        // reads as MPI_IN_PLACE. Real (one byte longer) buffers with a count of 0 are safe.
        let mut buf = vec![0u8; total + 1];
        let mut send = bytes.to_vec();
        send.push(0);
        {
            let _g = watchdog::begin(op);
            let mut part = PartitionMut::new(&mut buf[..], &counts[..], &displs[..]);
            self.world.all_gather_varcount_into(&send[..bytes.len()], &mut part);
        }
        Ok(counts.iter().zip(&displs).map(|(&c, &d)| buf[d as usize..(d + c) as usize].to_vec()).collect())
    }

    fn backend(&self) -> &'static str {
        "mpi"
    }

    fn abort(&self, code: i32) -> ! {
        self.world.abort(code)
    }
}

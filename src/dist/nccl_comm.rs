//! The NCCL back-end: collectives on CUDA tensors.
//!
//! Stream: every NCCL call gets the null stream, i.e. the legacy default stream of the
//! communicator's GPU. tch exposes no stream API, so every libtorch kernel of this process runs
//! on that stream too; CUDA orders work within a stream, so a collective starts only after the
//! kernels that produced its input and finishes before any later kernel reads its output, with
//! no host synchronisation. The same fact makes freeing staging buffers right after the call
//! safe: libtorch's caching allocator hands freed memory only to later work on that stream.
//! [`crate::dist::nccl_self_test`] checks this ordering on a GPU.
//!
//! The one exception is the deferred all-reduce of gradient buckets during backward
//! (`all_reduce_sum_deferred`): on the default stream a bucket's reduction would wait behind the
//! backward kernels queued before it and delay the ones queued after it, so it runs on a
//! communication stream of its own, ordered by events: the stream waits for the compute queued
//! before the call, and `wait_deferred` makes the compute queued after it wait for the
//! reductions. The buffers are views of the flat gradient, which lives for the whole run, so the
//! caching allocator's per-stream reuse cannot hand their memory out while NCCL reads it.
//!
//! Tensors not on the communicator's GPU (CPU tensors) go to the host communicator when there is
//! one (MPI under `mpirun`); otherwise they are staged through the GPU, and so are host payloads
//! (`all_reduce_f64`, `all_gather_bytes`), which is what a launch without MPI (`PWM_*`) relies on.
//!
//! Timeouts: an NCCL call returns once its kernel is queued, so each one records a CUDA event
//! after itself and hands it to the watchdog, which polls it; a collective that never completes
//! (a dead or hung rank) ends the process with the watchdog's message.

use super::cuda_rt::{cuda, CudaRt, Event, Stream};
use super::nccl_lib::{nccl, nccl_dtype, NcclLib, RawComm, UniqueId};
use super::tcp::TcpBootstrap;
use super::tensor_io::{check_chunked, Staged};
use super::watchdog::{self, Probe};
use super::Communicator;
use anyhow::{bail, ensure, Context, Result};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Duration;
use tch::{Device, Kind, Tensor};

/// The legacy default stream (see the module doc).
const DEFAULT_STREAM: Stream = std::ptr::null_mut();

/// A communicator of NCCL ranks, one GPU each.
pub struct NcclComm {
    lib: &'static NcclLib,
    cuda: &'static CudaRt,
    comm: RawComm,
    rank: usize,
    world: usize,
    local_rank: usize,
    /// CUDA index of this rank's GPU.
    gpu: usize,
    /// Watchdog owner id of this communicator's asynchronous entries.
    owner: u64,
    /// MPI for CPU tensors and host payloads, when launched by mpirun.
    host: Option<Box<dyn Communicator>>,
    /// The communication stream of the deferred all-reduces (non-blocking: not implicitly
    /// ordered with the default stream; see the module doc).
    side: Stream,
    /// A deferred reduction was queued since the last `wait_deferred`.
    deferred: AtomicBool,
}

/// A CUDA event the watchdog polls from its own thread.
struct EventProbe {
    cuda: &'static CudaRt,
    event: Event,
    gpu: usize,
}

// SAFETY: a CUDA event handle may be queried and destroyed from any thread.
unsafe impl Send for EventProbe {}

impl EventProbe {
    fn poll(&mut self) -> Probe {
        // The watchdog thread must query with this GPU current: otherwise the runtime would make
        // GPU 0 current there and create a context on it from every rank of the node.
        let state = self.cuda.set_device(self.gpu).and_then(|_| self.cuda.event_done(self.event));
        match state {
            Ok(true) => Probe::Done,
            Ok(false) => Probe::Pending,
            Err(e) => Probe::Failed(format!("{e:#}")),
        }
    }
}

impl Drop for EventProbe {
    fn drop(&mut self) {
        self.cuda.destroy_event(self.event);
    }
}

impl NcclComm {
    /// Joins communicator `id` as `rank` of `world` on GPU `gpu`; blocks until all ranks joined.
    /// Starts the process-wide watchdog with `timeout_s`.
    pub(crate) fn join(rank: usize, world: usize, local_rank: usize, gpu: usize, id: UniqueId, host: Option<Box<dyn Communicator>>, timeout_s: f64) -> Result<NcclComm> {
        let lib = nccl()?;
        let cuda = cuda()?;
        watchdog::install(rank, timeout_s)?;
        let n = cuda.device_count().context("NCCL needs a CUDA GPU")?;
        ensure!(gpu < n, "rank {rank} (local rank {local_rank}) needs GPU {gpu}, but only {n} are visible");
        // NCCL binds a communicator to the current device; libtorch's kernels for `cuda:gpu`
        // use that device's default stream, which NCCL then shares.
        cuda.set_device(gpu)?;
        let comm = {
            let _g = watchdog::begin("nccl_init");
            lib.init_rank(world, id, rank)?
        };
        let side = cuda.create_non_blocking_stream()?;
        static OWNERS: AtomicU64 = AtomicU64::new(1);
        let owner = OWNERS.fetch_add(1, Ordering::Relaxed);
        Ok(NcclComm { lib, cuda, comm, rank, world, local_rank, gpu, owner, host, side, deferred: AtomicBool::new(false) })
    }

    /// A communicator of one rank on GPU `gpu` (self-tests, benchmarks).
    pub fn single(gpu: usize, timeout_s: f64) -> Result<NcclComm> {
        let id = nccl()?.unique_id()?;
        Self::join(0, 1, 0, gpu, id, None, timeout_s)
    }

    /// NCCL over the ranks of `host` (MPI): rank 0 makes the unique id and `host` carries it;
    /// `host` then serves CPU tensors and host payloads. This rank's GPU is `gpu`.
    pub fn over(host: Box<dyn Communicator>, gpu: usize, timeout_s: f64) -> Result<NcclComm> {
        let id = if host.rank() == 0 { nccl()?.unique_id()?.to_bytes() } else { Vec::new() };
        let all = host.all_gather_bytes(&id).context("sending the NCCL unique id from rank 0")?;
        let id = UniqueId::from_bytes(&all[0]).context("the NCCL unique id from rank 0")?;
        let (rank, world, local) = (host.rank(), host.world_size(), host.local_rank());
        Self::join(rank, world, local, gpu, id, Some(host), timeout_s)
    }

    /// NCCL over a `PWM_*` launch: the unique id travels over TCP from rank 0.
    pub fn over_tcp(boot: &TcpBootstrap, gpu: usize, timeout_s: f64) -> Result<NcclComm> {
        let id = if boot.rank == 0 { Some(nccl()?.unique_id()?.to_bytes()) } else { None };
        let bytes = boot.share(id.as_deref(), Duration::from_secs_f64(timeout_s))?;
        let id = UniqueId::from_bytes(&bytes)?;
        Self::join(boot.rank, boot.world, boot.local_rank, gpu, id, None, timeout_s)
    }

    /// The device of this rank's GPU.
    pub fn device(&self) -> Device {
        Device::Cuda(self.gpu)
    }

    /// Loaded NCCL's version and origin, for `pwm env` and logs.
    pub fn library(&self) -> String {
        format!("NCCL {} ({})", self.lib.version().unwrap_or_else(|_| "?".into()), self.lib.origin)
    }

    /// A CPU tensor that the host communicator should handle instead of NCCL.
    fn host_for(&self, tensors: &[&Tensor]) -> Option<&dyn Communicator> {
        self.host.as_deref().filter(|_| tensors.iter().all(|t| t.device() == Device::Cpu))
    }

    /// `t` staged on this GPU in its own kind (NCCL has every kind we use, bf16 included).
    fn stage(&self, op: &str, t: &Tensor) -> Result<Staged> {
        ensure!(nccl_dtype(t.kind()).is_some(), "{op}: tensors of kind {:?} are not supported by NCCL", t.kind());
        if let Device::Cuda(i) = t.device() {
            ensure!(i == self.gpu, "{op}: the tensor is on cuda:{i}, this rank's NCCL communicator on cuda:{}", self.gpu);
        }
        Staged::new(op, t, self.device(), t.kind())
    }

    /// Queues one NCCL call on `stream` and hands its completion to the watchdog.
    fn launch(&self, op: &str, stream: Stream, call: impl FnOnce(RawComm, Stream) -> Result<()>) -> Result<()> {
        if let Some(e) = self.lib.async_error(self.comm)? {
            bail!("{op}: NCCL reported an earlier failure: {e}");
        }
        self.cuda.set_device(self.gpu)?;
        call(self.comm, stream).with_context(|| format!("{op} on rank {} of {}", self.rank, self.world))?;
        let event = self.cuda.record_event(stream)?;
        let mut probe = EventProbe { cuda: self.cuda, event, gpu: self.gpu };
        match watchdog::global() {
            Some(w) => w.track(op, self.owner, Box::new(move || probe.poll())),
            None => drop(probe),
        }
        Ok(())
    }

    /// Out-of-place all-gather of contiguous tensors on this GPU, on an explicit stream (the
    /// self-test's negative control runs it on a stream that is not ordered with libtorch's).
    pub(crate) fn all_gather_on(&self, input: &Tensor, output: &mut Tensor, stream: Stream) -> Result<()> {
        check_chunked("all_gather", output, input, self.world)?;
        let dtype = nccl_dtype(input.kind()).context("all_gather: kind not supported by NCCL")?;
        let (s, r, n) = (input.data_ptr() as *const _, output.data_ptr(), input.numel());
        // SAFETY: both are contiguous tensors on this GPU (checked by the callers), alive until
        // the caller synchronises `stream` (or, on the default stream, see the module doc).
        self.launch("all_gather", stream, |c, st| unsafe { self.lib.all_gather(s, r, n, dtype, c, st) })
    }

    /// All-gather on the communication stream with the deferred reductions' ordering (the
    /// self-test's proof of that ordering: out of place, so a read too early would show).
    pub(crate) fn all_gather_deferred(&self, input: &Tensor, output: &mut Tensor) -> Result<()> {
        self.cuda.set_device(self.gpu)?;
        self.cuda.order_after(self.side, DEFAULT_STREAM)?;
        self.all_gather_on(input, output, self.side)?;
        self.deferred.store(true, Ordering::Release);
        Ok(())
    }
}

impl Drop for NcclComm {
    fn drop(&mut self) {
        let _g = watchdog::begin("nccl_destroy");
        // Wait for queued collectives before the communicator goes; failures here can only be
        // reported, not handled.
        let synced = self.cuda.set_device(self.gpu).and_then(|_| self.cuda.synchronize(DEFAULT_STREAM)).and_then(|_| self.cuda.synchronize(self.side));
        if let Err(e) = synced {
            eprintln!("rank {}: {e:#}", self.rank);
        }
        self.cuda.destroy_stream(self.side);
        if let Some(w) = watchdog::global() {
            w.forget(self.owner);
        }
        if let Err(e) = self.lib.destroy(self.comm) {
            eprintln!("rank {}: {e:#}", self.rank);
        }
    }
}

impl Communicator for NcclComm {
    fn rank(&self) -> usize {
        self.rank
    }
    fn world_size(&self) -> usize {
        self.world
    }
    fn local_rank(&self) -> usize {
        self.local_rank
    }

    fn barrier(&self) -> Result<()> {
        if let Some(h) = &self.host {
            return h.barrier();
        }
        // One all-reduce of one element, then a host read: returns when every rank got there.
        let mut t = Tensor::f_zeros([1], (Kind::Float, self.device()))?;
        self.all_reduce_sum(&mut t)?;
        let _ = t.f_to_device(Device::Cpu)?;
        Ok(())
    }

    fn all_reduce_sum(&self, t: &mut Tensor) -> Result<()> {
        let op = "all_reduce";
        if let Some(h) = self.host_for(&[t]) {
            return h.all_reduce_sum(t);
        }
        if t.numel() == 0 {
            return Ok(());
        }
        let s = self.stage(op, t)?;
        let (p, n, dtype) = (s.buf.data_ptr(), s.buf.numel(), nccl_dtype(t.kind()).unwrap_or_default());
        // SAFETY: `s.buf` is contiguous on this GPU; stream order keeps it valid (module doc).
        self.launch(op, DEFAULT_STREAM, |c, st| unsafe { self.lib.all_reduce(p, p, n, dtype, c, st) })?;
        s.finish(op, t)
    }

    fn all_reduce_sum_deferred(&self, t: &mut Tensor) -> Result<()> {
        let op = "all_reduce";
        // Only a buffer NCCL can use in place goes to the side stream: a staged copy would be
        // freed (and its result copied back) on the default stream while NCCL still works on it.
        let in_place = t.device() == self.device() && t.is_contiguous() && nccl_dtype(t.kind()).is_some();
        if !in_place || t.numel() == 0 {
            return self.all_reduce_sum(t);
        }
        let (p, n, dtype) = (t.data_ptr(), t.numel(), nccl_dtype(t.kind()).unwrap_or_default());
        self.cuda.set_device(self.gpu)?;
        self.cuda.order_after(self.side, DEFAULT_STREAM)?;
        // SAFETY: `t` is contiguous on this GPU; the side stream starts after the kernels that
        // wrote it, and the caller keeps its memory alive until `wait_deferred` (trait doc).
        self.launch(op, self.side, |c, st| unsafe { self.lib.all_reduce(p, p, n, dtype, c, st) })?;
        self.deferred.store(true, Ordering::Release);
        Ok(())
    }

    fn wait_deferred(&self) -> Result<()> {
        if self.deferred.swap(false, Ordering::AcqRel) {
            self.cuda.set_device(self.gpu)?;
            self.cuda.order_after(DEFAULT_STREAM, self.side)?;
        }
        Ok(())
    }

    fn reduce_scatter_sum(&self, input: &Tensor, output: &mut Tensor) -> Result<()> {
        let op = "reduce_scatter";
        check_chunked(op, input, output, self.world)?;
        if let Some(h) = self.host_for(&[input, output]) {
            return h.reduce_scatter_sum(input, output);
        }
        if output.numel() == 0 {
            return Ok(());
        }
        let (send, recv) = (self.stage(op, input)?, self.stage(op, output)?);
        let (s, r, n, dtype) = (send.buf.data_ptr() as *const _, recv.buf.data_ptr(), recv.buf.numel(), nccl_dtype(input.kind()).unwrap_or_default());
        // SAFETY: as in `all_reduce_sum`; `send` holds world · n elements (checked).
        self.launch(op, DEFAULT_STREAM, |c, st| unsafe { self.lib.reduce_scatter(s, r, n, dtype, c, st) })?;
        recv.finish(op, output)
    }

    fn all_gather(&self, input: &Tensor, output: &mut Tensor) -> Result<()> {
        let op = "all_gather";
        check_chunked(op, output, input, self.world)?;
        if let Some(h) = self.host_for(&[input, output]) {
            return h.all_gather(input, output);
        }
        if input.numel() == 0 {
            return Ok(());
        }
        let (send, mut recv) = (self.stage(op, input)?, self.stage(op, output)?);
        self.all_gather_on(&send.buf, &mut recv.buf, DEFAULT_STREAM)?;
        recv.finish(op, output)
    }

    fn broadcast(&self, t: &mut Tensor, root: usize) -> Result<()> {
        let op = "broadcast";
        ensure!(root < self.world, "{op}: root {root} is not a rank (world size {})", self.world);
        if let Some(h) = self.host_for(&[t]) {
            return h.broadcast(t, root);
        }
        if t.numel() == 0 {
            return Ok(());
        }
        let s = self.stage(op, t)?;
        let (p, n, dtype) = (s.buf.data_ptr(), s.buf.numel(), nccl_dtype(t.kind()).unwrap_or_default());
        // SAFETY: as in `all_reduce_sum`.
        self.launch(op, DEFAULT_STREAM, |c, st| unsafe { self.lib.broadcast(p, p, n, dtype, root, c, st) })?;
        s.finish(op, t)
    }

    fn all_reduce_f64(&self, x: &[f64]) -> Result<Vec<f64>> {
        if let Some(h) = &self.host {
            return h.all_reduce_f64(x);
        }
        let mut t = Tensor::f_from_slice(x)?.f_to_device(self.device())?;
        self.all_reduce_sum(&mut t)?;
        Ok(Vec::<f64>::try_from(&t.f_to_device(Device::Cpu)?)?)
    }

    fn all_gather_bytes(&self, bytes: &[u8]) -> Result<Vec<Vec<u8>>> {
        if let Some(h) = &self.host {
            return h.all_gather_bytes(bytes);
        }
        // Lengths first, then every payload padded to the longest.
        let dev = self.device();
        let len = Tensor::f_from_slice(&[bytes.len() as i64])?.f_to_device(dev)?;
        let mut lens = Tensor::f_zeros([self.world as i64], (Kind::Int64, dev))?;
        self.all_gather(&len, &mut lens)?;
        let lens = Vec::<i64>::try_from(&lens.f_to_device(Device::Cpu)?)?;
        let max = lens.iter().copied().max().unwrap_or(0) as usize;
        if max == 0 {
            return Ok(vec![Vec::new(); self.world]);
        }
        let mut padded = bytes.to_vec();
        padded.resize(max, 0);
        let mine = Tensor::f_from_slice(&padded)?.f_to_device(dev)?;
        let mut all = Tensor::f_zeros([(self.world * max) as i64], (Kind::Uint8, dev))?;
        self.all_gather(&mine, &mut all)?;
        let all = Vec::<u8>::try_from(&all.f_to_device(Device::Cpu)?)?;
        Ok(all.chunks(max).zip(&lens).map(|(c, &l)| c[..l as usize].to_vec()).collect())
    }

    fn backend(&self) -> &'static str {
        "nccl"
    }

    fn abort(&self, code: i32) -> ! {
        // Unblocks this rank's queued NCCL kernels so the process can exit, then ends the job.
        self.lib.abort(self.comm);
        match &self.host {
            Some(h) => h.abort(code),
            None => std::process::exit(code),
        }
    }
}

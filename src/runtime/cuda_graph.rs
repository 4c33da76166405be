//! CUDA graphs through the C++ shim `csrc/cuda_graph.cpp` (tch 0.24 exposes none).
//!
//! A decode step at batch 1 is a few hundred small kernels; launched one by one through tch it
//! costs milliseconds of host dispatch while the GPU work (reading the weights once) takes well
//! under one. [`CudaGraph::capture`] records one call of a closure that only issues device work
//! on tensors that stay alive (static inputs it reads, static outputs it writes), and
//! [`CudaGraph::replay`] relaunches all of it at once.
//!
//! What the closure must not do while captured: move data between host and device, read a value
//! on the host, or allocate tensors that outlive it except through the graph's own pool (tensors
//! created inside are fine; keep handles to the ones read after replay).
//!
//! Builds without the shim (no CUDA libtorch or headers at build time) report
//! [`CudaGraph::available`] false, and callers run the same step eagerly.

use anyhow::{bail, Result};

#[cfg(pwm_cuda_graphs)]
mod shim {
    use std::ffi::{c_char, c_int, c_void};
    pub type Step = unsafe extern "C" fn(ctx: *mut c_void) -> c_int;
    extern "C" {
        pub fn pwm_cuda_graph_capture(device: c_int, step: Step, ctx: *mut c_void, warmup: c_int, err: *mut c_char, err_len: usize) -> *mut c_void;
        pub fn pwm_cuda_graph_replay(graph: *mut c_void, err: *mut c_char, err_len: usize) -> c_int;
        pub fn pwm_cuda_graph_free(graph: *mut c_void);
        pub fn pwm_stream_marker_record(device: c_int, err: *mut c_char, err_len: usize) -> *mut c_void;
        pub fn pwm_stream_marker_wait(marker: *mut c_void, err: *mut c_char, err_len: usize) -> c_int;
        pub fn pwm_stream_marker_free(marker: *mut c_void);
        pub fn pwm_stream_marker_block_current(marker: *mut c_void, err: *mut c_char, err_len: usize) -> c_int;
        pub fn pwm_side_stream_enter(device: c_int, err: *mut c_char, err_len: usize) -> *mut c_void;
        pub fn pwm_side_stream_leave(previous: *mut c_void, err: *mut c_char, err_len: usize) -> c_int;
    }
}

/// A captured CUDA graph of one step.
#[derive(Debug)]
pub struct CudaGraph {
    #[cfg(pwm_cuda_graphs)]
    raw: std::ptr::NonNull<std::ffi::c_void>,
}

/// Runs a shim entry point that returns 0 or a status with a message in its `err` buffer.
#[cfg(pwm_cuda_graphs)]
fn status(what: &str, call: impl FnOnce(*mut std::ffi::c_char, usize) -> std::ffi::c_int) -> Result<()> {
    let mut err = vec![0u8; 512];
    if call(err.as_mut_ptr() as *mut _, err.len()) != 0 {
        bail!("{what} failed: {}", super::shim_message(&err));
    }
    Ok(())
}

/// Runs a shim entry point that returns a handle, or null with a message in its `err` buffer.
#[cfg(pwm_cuda_graphs)]
fn handle(what: &str, call: impl FnOnce(*mut std::ffi::c_char, usize) -> *mut std::ffi::c_void) -> Result<std::ptr::NonNull<std::ffi::c_void>> {
    let mut err = vec![0u8; 512];
    match std::ptr::NonNull::new(call(err.as_mut_ptr() as *mut _, err.len())) {
        Some(raw) => Ok(raw),
        None => bail!("{what} failed: {}", super::shim_message(&err)),
    }
}

/// What the trampoline hands the shim: the closure and where its error goes.
#[cfg(pwm_cuda_graphs)]
struct StepCtx<'a> {
    step: &'a mut dyn FnMut() -> Result<()>,
    error: Option<anyhow::Error>,
}

#[cfg(pwm_cuda_graphs)]
unsafe extern "C" fn trampoline(ctx: *mut std::ffi::c_void) -> std::ffi::c_int {
    // SAFETY: `ctx` is the `StepCtx` that `capture` passed for the duration of the call.
    let ctx = unsafe { &mut *(ctx as *mut StepCtx) };
    // A panic must not unwind into C++.
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| (ctx.step)())) {
        Ok(Ok(())) => 0,
        Ok(Err(e)) => {
            ctx.error = Some(e);
            1
        }
        Err(_) => {
            ctx.error = Some(anyhow::anyhow!("the captured step panicked"));
            1
        }
    }
}

impl CudaGraph {
    /// True when this build has the shim.
    pub fn available() -> bool {
        cfg!(pwm_cuda_graphs)
    }

    /// Runs `step` `warmup` times eagerly on a side stream of CUDA device `device`, then captures
    /// one more call. The warm-up calls really execute: the step must be safe to repeat.
    #[cfg(pwm_cuda_graphs)]
    pub fn capture(device: usize, warmup: usize, step: &mut dyn FnMut() -> Result<()>) -> Result<Self> {
        let mut ctx = StepCtx { step, error: None };
        let mut err = vec![0u8; 1024];
        // SAFETY: the shim calls `trampoline` with our `ctx` only during this call, catches every
        // C++ exception, and writes at most `err.len()` bytes (NUL-terminated) into `err`.
        let raw = unsafe {
            shim::pwm_cuda_graph_capture(device as i32, trampoline, &mut ctx as *mut StepCtx as *mut _, warmup as i32, err.as_mut_ptr() as *mut _, err.len())
        };
        match std::ptr::NonNull::new(raw) {
            Some(raw) => Ok(Self { raw }),
            None => {
                let why = super::shim_message(&err);
                match ctx.error {
                    Some(e) => Err(e.context(format!("CUDA graph capture: {why}"))),
                    None => bail!("CUDA graph capture failed: {why}"),
                }
            }
        }
    }

    #[cfg(not(pwm_cuda_graphs))]
    pub fn capture(_device: usize, _warmup: usize, _step: &mut dyn FnMut() -> Result<()>) -> Result<Self> {
        bail!("this pwm build has no CUDA graph support (csrc/cuda_graph.cpp was not compiled)")
    }

    /// Launches the captured work on the current stream.
    #[cfg(pwm_cuda_graphs)]
    pub fn replay(&self) -> Result<()> {
        // SAFETY: `raw` is a live graph from `capture`; the shim catches C++ exceptions.
        status("CUDA graph replay", |err, len| unsafe { shim::pwm_cuda_graph_replay(self.raw.as_ptr(), err, len) })
    }

    #[cfg(not(pwm_cuda_graphs))]
    pub fn replay(&self) -> Result<()> {
        bail!("this pwm build has no CUDA graph support")
    }
}

#[cfg(pwm_cuda_graphs)]
impl Drop for CudaGraph {
    fn drop(&mut self) {
        // SAFETY: `raw` came from `capture` and is freed once.
        unsafe { shim::pwm_cuda_graph_free(self.raw.as_ptr()) }
    }
}

/// A point in the current CUDA stream's queue (a CUDA event): [`StreamMarker::wait`] blocks the
/// host until the work queued before it has finished, and not the work queued after it, where a
/// plain device synchronisation (reading a value with `int64_value`) waits for everything.
#[derive(Debug)]
pub struct StreamMarker {
    #[cfg(pwm_cuda_graphs)]
    raw: std::ptr::NonNull<std::ffi::c_void>,
}

impl StreamMarker {
    /// Records a marker on the current stream of CUDA device `device`.
    #[cfg(pwm_cuda_graphs)]
    pub fn record(device: usize) -> Result<Self> {
        // SAFETY: the shim catches every C++ exception and writes at most `len` bytes.
        let raw = handle("recording a CUDA stream marker", |err, len| unsafe { shim::pwm_stream_marker_record(device as i32, err, len) })?;
        Ok(Self { raw })
    }

    #[cfg(not(pwm_cuda_graphs))]
    pub fn record(_device: usize) -> Result<Self> {
        bail!("this pwm build has no CUDA stream markers (csrc/cuda_graph.cpp was not compiled)")
    }

    /// Blocks until the work queued before the marker has finished.
    #[cfg(pwm_cuda_graphs)]
    pub fn wait(&self) -> Result<()> {
        // SAFETY: `raw` is a live event from `record`; the shim catches C++ exceptions.
        status("waiting for a CUDA stream marker", |err, len| unsafe { shim::pwm_stream_marker_wait(self.raw.as_ptr(), err, len) })
    }

    #[cfg(not(pwm_cuda_graphs))]
    pub fn wait(&self) -> Result<()> {
        bail!("this pwm build has no CUDA stream markers")
    }

    /// Makes the current stream wait, on the device, for the work queued before the marker (the
    /// host does not block).
    #[cfg(pwm_cuda_graphs)]
    pub fn block_current(&self) -> Result<()> {
        // SAFETY: `raw` is a live event from `record`; the shim catches C++ exceptions.
        status("waiting for a CUDA stream marker on the device", |err, len| unsafe { shim::pwm_stream_marker_block_current(self.raw.as_ptr(), err, len) })
    }

    #[cfg(not(pwm_cuda_graphs))]
    pub fn block_current(&self) -> Result<()> {
        bail!("this pwm build has no CUDA stream markers")
    }
}

// SAFETY: a CUDA event may be recorded, waited for and destroyed from any thread.
#[cfg(pwm_cuda_graphs)]
unsafe impl Send for StreamMarker {}

/// While alive, libtorch's current stream on one CUDA device is a side stream (the same one at
/// every [`SideStream::enter`]), which first waited for the work queued so far on the stream it
/// replaces. Kernels issued meanwhile run beside the ones issued on the main stream afterwards;
/// a [`StreamMarker`] recorded before the guard drops says when they are done. Dropping it makes
/// the previous stream current again, without waiting.
#[derive(Debug)]
pub struct SideStream {
    #[cfg(pwm_cuda_graphs)]
    previous: std::ptr::NonNull<std::ffi::c_void>,
}

impl SideStream {
    #[cfg(pwm_cuda_graphs)]
    pub fn enter(device: usize) -> Result<Self> {
        // SAFETY: the shim catches every C++ exception and writes at most `len` bytes.
        let previous = handle("switching to a side CUDA stream", |err, len| unsafe { shim::pwm_side_stream_enter(device as i32, err, len) })?;
        Ok(Self { previous })
    }

    #[cfg(not(pwm_cuda_graphs))]
    pub fn enter(_device: usize) -> Result<Self> {
        bail!("this pwm build has no CUDA stream shim (csrc/cuda_graph.cpp was not compiled)")
    }
}

#[cfg(pwm_cuda_graphs)]
impl Drop for SideStream {
    fn drop(&mut self) {
        let mut err = vec![0u8; 512];
        // SAFETY: `previous` came from `enter` and is handed back (and freed) once.
        let rc = unsafe { shim::pwm_side_stream_leave(self.previous.as_ptr(), err.as_mut_ptr() as *mut _, err.len()) };
        if rc != 0 {
            tracing::error!("restoring the CUDA stream after a side stream failed: {}", super::shim_message(&err));
        }
    }
}

#[cfg(pwm_cuda_graphs)]
impl Drop for StreamMarker {
    fn drop(&mut self) {
        // SAFETY: `raw` came from `record` and is freed once.
        unsafe { shim::pwm_stream_marker_free(self.raw.as_ptr()) }
    }
}

//! The few CUDA runtime calls NCCL needs around it, loaded at run time.
//!
//! libtorch_cuda already depends on `libcudart.so.13`, so opening that soname returns the copy the
//! process has loaded (the one libtorch uses): the device selection and events below act on the
//! same runtime state as libtorch's kernels. Loading at run time keeps the binary free of a link
//! to the CUDA toolkit, so the same binary runs on machines without one.

use anyhow::{anyhow, bail, Result};
use libloading::Library;
use std::ffi::{c_char, c_int, c_uint, c_void, CStr};
use std::sync::OnceLock;

/// `cudaStream_t`; null is the legacy default stream, the one libtorch's kernels run on.
pub(crate) type Stream = *mut c_void;
/// `cudaEvent_t`.
pub(crate) type Event = *mut c_void;

const CUDA_SUCCESS: c_int = 0;
const CUDA_ERROR_NOT_READY: c_int = 600;
const EVENT_DISABLE_TIMING: c_uint = 0x02;
const STREAM_NON_BLOCKING: c_uint = 0x01;

/// Sonames tried in order (torch 2.11 wheels use CUDA 13).
const CANDIDATES: &[&str] = &["libcudart.so.13", "libcudart.so.12", "libcudart.so"];

/// Function table of the CUDA runtime. The library is never unloaded (it lives in a static).
pub(crate) struct CudaRt {
    _lib: Library,
    set_device: unsafe extern "C" fn(c_int) -> c_int,
    get_device_count: unsafe extern "C" fn(*mut c_int) -> c_int,
    event_create: unsafe extern "C" fn(*mut Event, c_uint) -> c_int,
    event_record: unsafe extern "C" fn(Event, Stream) -> c_int,
    event_query: unsafe extern "C" fn(Event) -> c_int,
    event_destroy: unsafe extern "C" fn(Event) -> c_int,
    stream_create: unsafe extern "C" fn(*mut Stream, c_uint) -> c_int,
    stream_destroy: unsafe extern "C" fn(Stream) -> c_int,
    stream_synchronize: unsafe extern "C" fn(Stream) -> c_int,
    stream_wait_event: unsafe extern "C" fn(Stream, Event, c_uint) -> c_int,
    error_string: unsafe extern "C" fn(c_int) -> *const c_char,
}

// SAFETY: the table holds plain function pointers into a library that stays loaded; the CUDA
// runtime API is thread-safe.
unsafe impl Send for CudaRt {}
unsafe impl Sync for CudaRt {}

/// The process's CUDA runtime, loaded on first use.
pub(crate) fn cuda() -> Result<&'static CudaRt> {
    static RT: OnceLock<std::result::Result<CudaRt, String>> = OnceLock::new();
    RT.get_or_init(|| CudaRt::load().map_err(|e| format!("{e:#}"))).as_ref().map_err(|e| anyhow!("{e}"))
}

impl CudaRt {
    fn load() -> Result<CudaRt> {
        let mut tried = Vec::new();
        for name in CANDIDATES {
            // SAFETY: loading the CUDA runtime runs only its (well-behaved) initialisers.
            match unsafe { Library::new(name) } {
                Ok(lib) => return Self::bind(lib).map_err(|e| anyhow!("{name}: {e:#}")),
                Err(e) => tried.push(format!("{name}: {e}")),
            }
        }
        bail!("the CUDA runtime library was not found ({}); NCCL needs a CUDA build of libtorch on a machine with a GPU", tried.join("; "))
    }

    fn bind(lib: Library) -> Result<CudaRt> {
        // SAFETY: each symbol is declared with its C signature from the CUDA runtime API.
        unsafe {
            Ok(CudaRt {
                set_device: *lib.get(b"cudaSetDevice\0")?,
                get_device_count: *lib.get(b"cudaGetDeviceCount\0")?,
                event_create: *lib.get(b"cudaEventCreateWithFlags\0")?,
                event_record: *lib.get(b"cudaEventRecord\0")?,
                event_query: *lib.get(b"cudaEventQuery\0")?,
                event_destroy: *lib.get(b"cudaEventDestroy\0")?,
                stream_create: *lib.get(b"cudaStreamCreateWithFlags\0")?,
                stream_destroy: *lib.get(b"cudaStreamDestroy\0")?,
                stream_synchronize: *lib.get(b"cudaStreamSynchronize\0")?,
                stream_wait_event: *lib.get(b"cudaStreamWaitEvent\0")?,
                error_string: *lib.get(b"cudaGetErrorString\0")?,
                _lib: lib,
            })
        }
    }

    fn check(&self, what: &str, code: c_int) -> Result<()> {
        if code == CUDA_SUCCESS {
            return Ok(());
        }
        // SAFETY: cudaGetErrorString returns a static NUL-terminated string for any code.
        let msg = unsafe { CStr::from_ptr((self.error_string)(code)) }.to_string_lossy();
        bail!("{what} failed: CUDA error {code} ({msg})")
    }

    /// Makes `device` current on this thread (NCCL binds a communicator to the current device).
    pub fn set_device(&self, device: usize) -> Result<()> {
        self.check(&format!("cudaSetDevice({device})"), unsafe { (self.set_device)(device as c_int) })
    }

    pub fn device_count(&self) -> Result<usize> {
        let mut n: c_int = 0;
        self.check("cudaGetDeviceCount", unsafe { (self.get_device_count)(&mut n) })?;
        Ok(n as usize)
    }

    /// Records an event on `stream` of the current device (timing off: cheapest kind).
    pub fn record_event(&self, stream: Stream) -> Result<Event> {
        let mut ev: Event = std::ptr::null_mut();
        self.check("cudaEventCreateWithFlags", unsafe { (self.event_create)(&mut ev, EVENT_DISABLE_TIMING) })?;
        if let Err(e) = self.check("cudaEventRecord", unsafe { (self.event_record)(ev, stream) }) {
            unsafe { (self.event_destroy)(ev) };
            return Err(e);
        }
        Ok(ev)
    }

    /// `Ok(true)` once the work before the event has finished.
    pub fn event_done(&self, ev: Event) -> Result<bool> {
        match unsafe { (self.event_query)(ev) } {
            CUDA_ERROR_NOT_READY => Ok(false),
            code => self.check("cudaEventQuery", code).map(|_| true),
        }
    }

    pub fn destroy_event(&self, ev: Event) {
        // Nothing useful can be done with a failure to free an event.
        unsafe { (self.event_destroy)(ev) };
    }

    /// Makes work queued on `waiter` after this call wait until everything queued on `source`
    /// so far has finished, without blocking the host (an event recorded on `source`, waited on
    /// by `waiter`; the event can go at once, CUDA keeps what the wait needs).
    pub fn order_after(&self, waiter: Stream, source: Stream) -> Result<()> {
        let ev = self.record_event(source)?;
        let waited = self.check("cudaStreamWaitEvent", unsafe { (self.stream_wait_event)(waiter, ev, 0) });
        self.destroy_event(ev);
        waited
    }

    /// A stream that does not synchronise with the legacy default stream (the communication
    /// stream; the self-test's control).
    pub fn create_non_blocking_stream(&self) -> Result<Stream> {
        let mut s: Stream = std::ptr::null_mut();
        self.check("cudaStreamCreateWithFlags", unsafe { (self.stream_create)(&mut s, STREAM_NON_BLOCKING) })?;
        Ok(s)
    }

    pub fn destroy_stream(&self, s: Stream) {
        unsafe { (self.stream_destroy)(s) };
    }

    pub fn synchronize(&self, s: Stream) -> Result<()> {
        self.check("cudaStreamSynchronize", unsafe { (self.stream_synchronize)(s) })
    }
}

//! NCCL, declared here and loaded at run time.
//!
//! Why our own ten declarations and `libloading` rather than cudarc's binding: pip and Debian
//! ship NCCL only as `libnccl.so.2`, which cudarc 0.19's loader does not try (it tries
//! `libnccl.so`, `.so.13`, `.so.12`, …) and it panics when none is found; working around that
//! needs a `libnccl.so` symlink made by a setup script on every machine, and a panic instead of
//! an error where the symlink is missing. Opening `libnccl.so.2` ourselves needs nothing on the
//! machine, returns an error naming every place we looked, and, because libtorch_cuda lists
//! `libnccl.so.2` among its dependencies, usually returns the very copy libtorch already
//! loaded (one NCCL per process, the version torch was built with). The C API used here has
//! been stable since NCCL 2.0 (2.13 for `ncclGetLastError`, which is optional).
//!
//! Search order: `$PWM_NCCL_LIBRARY` (a path; nothing else is tried when it is set), then
//! `libnccl.so.2` and `libnccl.so` through the dynamic loader, then `nvidia/nccl/lib/libnccl.so.2`
//! beside every libtorch directory we know of (the build's, and those on `LD_LIBRARY_PATH`).

use anyhow::{anyhow, bail, Result};
use libloading::Library;
use std::ffi::{c_char, c_int, c_void, CStr};
use std::path::PathBuf;
use std::sync::OnceLock;
use tch::Kind;

/// `ncclComm_t`.
pub(crate) type RawComm = *mut c_void;
type Stream = super::cuda_rt::Stream;

/// `ncclUniqueId`: 128 opaque bytes, passed by value to `ncclCommInitRank`.
#[repr(C)]
#[derive(Clone, Copy)]
pub(crate) struct UniqueId {
    pub internal: [c_char; 128],
}

impl UniqueId {
    pub fn to_bytes(self) -> Vec<u8> {
        self.internal.iter().map(|&c| c as u8).collect()
    }

    pub fn from_bytes(b: &[u8]) -> Result<UniqueId> {
        if b.len() != 128 {
            bail!("an NCCL unique id has 128 bytes, got {}", b.len());
        }
        let mut id = UniqueId { internal: [0; 128] };
        for (d, s) in id.internal.iter_mut().zip(b) {
            *d = *s as c_char;
        }
        Ok(id)
    }
}

const NCCL_SUCCESS: c_int = 0;
/// `ncclInProgress`: a non-blocking operation is still running (not an error).
pub(crate) const NCCL_IN_PROGRESS: c_int = 7;
/// `ncclSum`.
pub(crate) const NCCL_SUM: c_int = 0;

/// `ncclDataType_t` for a tensor kind.
pub(crate) fn nccl_dtype(k: Kind) -> Option<c_int> {
    Some(match k {
        Kind::Int8 => 0,
        Kind::Uint8 => 1,
        Kind::Int => 2,
        Kind::Int64 => 4,
        Kind::Half => 6,
        Kind::Float => 7,
        Kind::Double => 8,
        Kind::BFloat16 => 9,
        _ => return None,
    })
}

type SendBuf = *const c_void;
type RecvBuf = *mut c_void;

/// Function table of the NCCL library. The library is never unloaded (it lives in a static:
/// NCCL's proxy threads run code from it until the process ends).
pub(crate) struct NcclLib {
    _lib: Library,
    /// Where it was found.
    pub origin: String,
    get_version: unsafe extern "C" fn(*mut c_int) -> c_int,
    get_unique_id: unsafe extern "C" fn(*mut UniqueId) -> c_int,
    comm_init_rank: unsafe extern "C" fn(*mut RawComm, c_int, UniqueId, c_int) -> c_int,
    comm_destroy: unsafe extern "C" fn(RawComm) -> c_int,
    comm_abort: unsafe extern "C" fn(RawComm) -> c_int,
    comm_get_async_error: unsafe extern "C" fn(RawComm, *mut c_int) -> c_int,
    get_error_string: unsafe extern "C" fn(c_int) -> *const c_char,
    get_last_error: Option<unsafe extern "C" fn(RawComm) -> *const c_char>,
    all_reduce: unsafe extern "C" fn(SendBuf, RecvBuf, usize, c_int, c_int, RawComm, Stream) -> c_int,
    reduce_scatter: unsafe extern "C" fn(SendBuf, RecvBuf, usize, c_int, c_int, RawComm, Stream) -> c_int,
    all_gather: unsafe extern "C" fn(SendBuf, RecvBuf, usize, c_int, RawComm, Stream) -> c_int,
    broadcast: unsafe extern "C" fn(SendBuf, RecvBuf, usize, c_int, c_int, RawComm, Stream) -> c_int,
}

// SAFETY: plain function pointers into a library that stays loaded; NCCL's API may be called
// from any thread (concurrent use of one communicator is the caller's business).
unsafe impl Send for NcclLib {}
unsafe impl Sync for NcclLib {}

/// The process's NCCL, loaded on first use (an error, never a panic, when it is missing).
pub(crate) fn nccl() -> Result<&'static NcclLib> {
    static LIB: OnceLock<std::result::Result<NcclLib, String>> = OnceLock::new();
    LIB.get_or_init(|| NcclLib::open(&default_candidates()).map_err(|e| format!("{e:#}"))).as_ref().map_err(|e| anyhow!("{e}"))
}

/// The places [`nccl`] looks, in order.
pub(crate) fn default_candidates() -> Vec<String> {
    if let Ok(p) = std::env::var("PWM_NCCL_LIBRARY") {
        return vec![p];
    }
    let mut c = vec!["libnccl.so.2".to_string(), "libnccl.so".to_string()];
    let mut torch_dirs: Vec<PathBuf> = option_env!("PWM_LIBTORCH_LIB").map(PathBuf::from).into_iter().collect();
    if let Ok(ld) = std::env::var("LD_LIBRARY_PATH") {
        torch_dirs.extend(std::env::split_paths(&ld).filter(|d| d.join("libtorch_cuda.so").exists()));
    }
    for d in torch_dirs {
        // torch/lib → site-packages/nvidia/nccl/lib (the nvidia-nccl wheel torch depends on).
        let p = d.join("../../nvidia/nccl/lib/libnccl.so.2");
        c.push(p.to_string_lossy().into_owned());
    }
    c
}

impl NcclLib {
    /// Opens the first of `candidates` that loads and has the NCCL API.
    pub fn open(candidates: &[String]) -> Result<NcclLib> {
        let mut tried = Vec::new();
        for name in candidates {
            // SAFETY: loading NCCL runs only its initialisers.
            match unsafe { Library::new(name) } {
                Ok(lib) => match Self::bind(lib, name) {
                    Ok(l) => return Ok(l),
                    Err(e) => tried.push(format!("{name}: {e:#}")),
                },
                Err(e) => tried.push(format!("{name}: {e}")),
            }
        }
        bail!(
            "NCCL library not found (tried {}). Install NCCL 2 (pip: nvidia-nccl-cu13, which torch's CUDA wheel brings; Debian: libnccl2), put its folder on LD_LIBRARY_PATH, or set PWM_NCCL_LIBRARY=/path/to/libnccl.so.2",
            tried.join("; ")
        )
    }

    fn bind(lib: Library, origin: &str) -> Result<NcclLib> {
        // SAFETY: each symbol is declared with its C signature from nccl.h (enums are C ints).
        unsafe {
            Ok(NcclLib {
                get_version: *lib.get(b"ncclGetVersion\0")?,
                get_unique_id: *lib.get(b"ncclGetUniqueId\0")?,
                comm_init_rank: *lib.get(b"ncclCommInitRank\0")?,
                comm_destroy: *lib.get(b"ncclCommDestroy\0")?,
                comm_abort: *lib.get(b"ncclCommAbort\0")?,
                comm_get_async_error: *lib.get(b"ncclCommGetAsyncError\0")?,
                get_error_string: *lib.get(b"ncclGetErrorString\0")?,
                get_last_error: lib.get(b"ncclGetLastError\0").ok().map(|s| *s),
                all_reduce: *lib.get(b"ncclAllReduce\0")?,
                reduce_scatter: *lib.get(b"ncclReduceScatter\0")?,
                all_gather: *lib.get(b"ncclAllGather\0")?,
                broadcast: *lib.get(b"ncclBroadcast\0")?,
                origin: origin.to_string(),
                _lib: lib,
            })
        }
    }

    /// Turns an `ncclResult_t` into a `Result`, with NCCL's own words (and its last error
    /// message for `comm` when there is one).
    pub fn check(&self, what: &str, code: c_int, comm: Option<RawComm>) -> Result<()> {
        if code == NCCL_SUCCESS {
            return Ok(());
        }
        bail!("{what} failed: {}", self.describe(code, comm))
    }

    pub fn describe(&self, code: c_int, comm: Option<RawComm>) -> String {
        // SAFETY: ncclGetErrorString returns a static string for any code.
        let s = unsafe { CStr::from_ptr((self.get_error_string)(code)) }.to_string_lossy().into_owned();
        let last = match (self.get_last_error, comm) {
            // SAFETY: `c` is a live communicator; the message is a NUL-terminated string.
            (Some(f), Some(c)) => unsafe { CStr::from_ptr(f(c)) }.to_string_lossy().into_owned(),
            _ => String::new(),
        };
        if last.is_empty() {
            format!("NCCL error {code} ({s})")
        } else {
            format!("NCCL error {code} ({s}): {last}")
        }
    }

    /// `major.minor.patch` of the loaded library.
    pub fn version(&self) -> Result<String> {
        let mut v: c_int = 0;
        self.check("ncclGetVersion", unsafe { (self.get_version)(&mut v) }, None)?;
        // NCCL ≥ 2.9 encodes major·10000 + minor·100 + patch (older: ·1000, ·100).
        let (major, minor, patch) = if v >= 10000 { (v / 10000, (v % 10000) / 100, v % 100) } else { (v / 1000, (v % 1000) / 100, v % 100) };
        Ok(format!("{major}.{minor}.{patch}"))
    }

    pub fn unique_id(&self) -> Result<UniqueId> {
        let mut id = UniqueId { internal: [0; 128] };
        self.check("ncclGetUniqueId", unsafe { (self.get_unique_id)(&mut id) }, None)?;
        Ok(id)
    }

    /// Joins the communicator `id` as `rank` of `world` on the current CUDA device; blocks until
    /// every rank joined.
    pub fn init_rank(&self, world: usize, id: UniqueId, rank: usize) -> Result<RawComm> {
        let mut comm: RawComm = std::ptr::null_mut();
        let code = unsafe { (self.comm_init_rank)(&mut comm, world as c_int, id, rank as c_int) };
        self.check(&format!("ncclCommInitRank(world {world}, rank {rank})"), code, None)?;
        Ok(comm)
    }

    pub fn destroy(&self, comm: RawComm) -> Result<()> {
        self.check("ncclCommDestroy", unsafe { (self.comm_destroy)(comm) }, None)
    }

    pub fn abort(&self, comm: RawComm) {
        unsafe { (self.comm_abort)(comm) };
    }

    /// The communicator's asynchronous error (`None`: none, or still in progress).
    pub fn async_error(&self, comm: RawComm) -> Result<Option<String>> {
        let mut e: c_int = NCCL_SUCCESS;
        self.check("ncclCommGetAsyncError", unsafe { (self.comm_get_async_error)(comm, &mut e) }, Some(comm))?;
        Ok((e != NCCL_SUCCESS && e != NCCL_IN_PROGRESS).then(|| self.describe(e, Some(comm))))
    }

    /// # Safety
    /// `send`/`recv` are device buffers of `count` elements of `dtype` on the communicator's
    /// device that stay alive until the work queued on `stream` has run.
    pub unsafe fn all_reduce(&self, send: SendBuf, recv: RecvBuf, count: usize, dtype: c_int, comm: RawComm, stream: Stream) -> Result<()> {
        self.check("ncclAllReduce", (self.all_reduce)(send, recv, count, dtype, NCCL_SUM, comm, stream), Some(comm))
    }

    /// # Safety
    /// As [`Self::all_reduce`]; `send` holds `world · recv_count` elements.
    pub unsafe fn reduce_scatter(&self, send: SendBuf, recv: RecvBuf, recv_count: usize, dtype: c_int, comm: RawComm, stream: Stream) -> Result<()> {
        self.check("ncclReduceScatter", (self.reduce_scatter)(send, recv, recv_count, dtype, NCCL_SUM, comm, stream), Some(comm))
    }

    /// # Safety
    /// As [`Self::all_reduce`]; `recv` holds `world · send_count` elements.
    pub unsafe fn all_gather(&self, send: SendBuf, recv: RecvBuf, send_count: usize, dtype: c_int, comm: RawComm, stream: Stream) -> Result<()> {
        self.check("ncclAllGather", (self.all_gather)(send, recv, send_count, dtype, comm, stream), Some(comm))
    }

    /// # Safety
    /// As [`Self::all_reduce`].
    #[allow(clippy::too_many_arguments)] // mirrors ncclBroadcast's C signature
    pub unsafe fn broadcast(&self, send: SendBuf, recv: RecvBuf, count: usize, dtype: c_int, root: usize, comm: RawComm, stream: Stream) -> Result<()> {
        self.check("ncclBroadcast", (self.broadcast)(send, recv, count, dtype, root as c_int, comm, stream), Some(comm))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn missing_library_is_a_clear_error_not_a_panic() {
        let e = NcclLib::open(&["/nonexistent/libnccl.so.2".into(), "libnccl-does-not-exist.so.2".into()]).err().expect("loaded a library that does not exist");
        let msg = format!("{e:#}");
        assert!(msg.contains("NCCL library not found") && msg.contains("/nonexistent/libnccl.so.2") && msg.contains("PWM_NCCL_LIBRARY"), "{msg}");
    }

    #[test]
    fn a_library_without_nccl_symbols_is_rejected() {
        let e = NcclLib::open(&["libm.so.6".into()]).err().expect("libm accepted as NCCL");
        assert!(format!("{e:#}").contains("libm.so.6"), "{e:#}");
    }

    /// With libtorch_cuda linked, its dependency `libnccl.so.2` is in the process: the default
    /// search must find it (no GPU needed to load it and read its version and a unique id).
    #[test]
    fn finds_the_nccl_libtorch_brought() {
        match nccl() {
            Ok(lib) => {
                let v = lib.version().unwrap();
                assert!(v.starts_with("2."), "unexpected NCCL version {v}");
                eprintln!("NCCL {v} from {}", lib.origin);
            }
            Err(e) if env!("PWM_LINKED_CUDA") != "1" => eprintln!("skipped: libtorch without CUDA, no NCCL to find ({e:#})"),
            Err(e) => panic!("libtorch_cuda is linked but NCCL was not found: {e:#}"),
        }
    }

    #[test]
    fn unique_id_round_trips_through_bytes() {
        let mut b = vec![0u8; 128];
        b[0] = 200;
        b[127] = 7;
        let id = UniqueId::from_bytes(&b).unwrap();
        assert_eq!(id.to_bytes(), b);
        assert!(UniqueId::from_bytes(&b[..5]).is_err());
    }
}

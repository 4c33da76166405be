//! A message instead of a bare SIGBUS when a memory-mapped file shrinks under the process.
//!
//! pwm never rewrites a file in place (it writes a temporary name and renames), so a mapping
//! pwm made keeps its pages. Another program that truncates a mapped shard or checkpoint file
//! does take the pages away, and the next read of them raises SIGBUS, which kills the process
//! with no word. The handler here names the file whose mapping faulted (from the fault
//! address) on stderr and exits with status 135 (128 + SIGBUS).
//!
//! Hand-written on `sigaction`: signal-hook's flag API cannot handle a fault signal (the faulting
//! read would repeat forever after the handler returns). The handler only reads atomics and
//! leaked, immutable strings and calls `write` and `_exit`, which are async-signal-safe.

use std::sync::atomic::{AtomicPtr, AtomicUsize, Ordering};
use std::sync::Once;

/// Mappings that can be named; more stay unnamed (the message is then generic).
const SLOTS: usize = 1024;

struct Slot {
    start: AtomicUsize,
    len: AtomicUsize,
    name: AtomicPtr<u8>,
    name_len: AtomicUsize,
}

#[allow(clippy::declare_interior_mutable_const)]
const EMPTY: Slot = Slot { start: AtomicUsize::new(0), len: AtomicUsize::new(0), name: AtomicPtr::new(std::ptr::null_mut()), name_len: AtomicUsize::new(0) };
static MAPPINGS: [Slot; SLOTS] = [EMPTY; SLOTS];
static INSTALL: Once = Once::new();

/// Registers a mapping of `len` bytes at `start` made of `path`; returns its slot (for
/// [`unregister`]), or `None` when every slot is taken.
pub fn register(start: *const u8, len: usize, path: &std::path::Path) -> Option<usize> {
    INSTALL.call_once(install_handler);
    let start = start as usize;
    if start == 0 || len == 0 {
        return None;
    }
    // The name is leaked: the handler may read it at any moment, even after the slot is reused.
    let name: &'static mut [u8] = Box::leak(path.display().to_string().into_bytes().into_boxed_slice());
    for (i, slot) in MAPPINGS.iter().enumerate() {
        if slot.start.compare_exchange(0, usize::MAX, Ordering::AcqRel, Ordering::Relaxed).is_ok() {
            slot.len.store(len, Ordering::Release);
            slot.name_len.store(name.len(), Ordering::Release);
            slot.name.store(name.as_mut_ptr(), Ordering::Release);
            slot.start.store(start, Ordering::Release);
            return Some(i);
        }
    }
    None
}

/// Forgets the mapping of `slot` (the file was unmapped).
pub fn unregister(slot: usize) {
    MAPPINGS[slot].start.store(0, Ordering::Release);
}

fn install_handler() {
    // SAFETY: a zeroed sigaction with SA_SIGINFO and our handler is a valid argument; the
    // handler is async-signal-safe (see the module docs).
    unsafe {
        let mut action: libc::sigaction = std::mem::zeroed();
        action.sa_sigaction = on_sigbus as extern "C" fn(libc::c_int, *mut libc::siginfo_t, *mut libc::c_void) as usize;
        action.sa_flags = libc::SA_SIGINFO;
        libc::sigemptyset(&mut action.sa_mask);
        libc::sigaction(libc::SIGBUS, &action, std::ptr::null_mut());
    }
}

fn write_stderr(bytes: &[u8]) {
    // SAFETY: write(2) on fd 2 with a valid buffer.
    unsafe {
        libc::write(2, bytes.as_ptr().cast(), bytes.len());
    }
}

extern "C" fn on_sigbus(_sig: libc::c_int, info: *mut libc::siginfo_t, _ctx: *mut libc::c_void) {
    // SAFETY: the kernel passes a valid siginfo for SA_SIGINFO handlers.
    let addr = unsafe { (*info).si_addr() } as usize;
    write_stderr(b"error: SIGBUS: ");
    let hit = MAPPINGS.iter().find(|s| {
        let start = s.start.load(Ordering::Acquire);
        start != 0 && start != usize::MAX && addr >= start && addr < start + s.len.load(Ordering::Acquire)
    });
    match hit {
        Some(slot) => {
            // SAFETY: name / name_len describe a leaked, never-freed byte slice.
            let name = unsafe { std::slice::from_raw_parts(slot.name.load(Ordering::Acquire), slot.name_len.load(Ordering::Acquire)) };
            write_stderr(b"the memory-mapped file ");
            write_stderr(name);
        }
        None => write_stderr(b"a memory-mapped file"),
    }
    write_stderr(b" was truncated or rewritten in place by another program while pwm read it (pwm itself only replaces files by renaming); the run cannot continue\n");
    // SAFETY: _exit is async-signal-safe and ends the process without unwinding.
    unsafe { libc::_exit(128 + libc::SIGBUS) }
}

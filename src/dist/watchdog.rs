//! The collective watchdog: turns a collective that never completes into a clear error.
//!
//! A rank that dies or hangs leaves every other rank blocked inside a collective. Neither MPI
//! nor an enqueued NCCL kernel can be cancelled from the outside, so waiting with a deadline
//! is not possible in the calling thread. Instead every collective registers itself (name,
//! context label, start time) with one watchdog thread per process; when one is older than
//! `timeout`, the watchdog prints one line on stderr, e.g.
//!
//! `rank 0: collective all_reduce (bucket 3 of 8) did not complete within 30 s; a rank died or hung`
//!
//! and ends the process with `_exit(WATCHDOG_EXIT_CODE)`. `_exit`, not `std::process::exit`,
//! because the main thread is stuck inside the MPI/NCCL library, possibly holding its locks:
//! `exit` runs atexit handlers (Open MPI installs some) that could block on those locks. The
//! launcher (`mpirun`, `srun`) then sees a failed rank and tears the job down.
//!
//! Blocking collectives (MPI) register with [`Watchdog::begin`] and are done when the guard drops.
//! Asynchronous ones (NCCL: the call returns once the kernel is queued) register with
//! [`Watchdog::track`] and a probe (a CUDA event query) the watchdog polls until it says done.

use anyhow::{ensure, Result};
use std::cell::RefCell;
use std::collections::BTreeMap;
use std::sync::{Arc, Condvar, Mutex, OnceLock};
use std::time::{Duration, Instant};

/// Exit code of a process the watchdog ends (the one `timeout(1)` uses).
pub const WATCHDOG_EXIT_CODE: i32 = 124;

/// What a probe of an asynchronous collective found.
#[derive(Debug, Clone, PartialEq)]
pub enum Probe {
    Done,
    Pending,
    /// The collective failed (message for the user); treated like a timeout, at once.
    Failed(String),
}

/// A completion test for an asynchronous collective, polled from the watchdog thread.
pub type ProbeFn = Box<dyn FnMut() -> Probe + Send>;

/// Called once with the message when a collective is overdue or failed. The process-wide
/// watchdog prints it and exits; tests record it.
pub type OnTimeout = Box<dyn Fn(&str) + Send + Sync>;

struct Entry {
    what: String,
    start: Instant,
    owner: u64,
    probe: Option<ProbeFn>,
}

#[derive(Default)]
struct State {
    next_id: u64,
    entries: BTreeMap<u64, Entry>,
    stop: bool,
    fired: bool,
}

struct Shared {
    rank: usize,
    timeout: Duration,
    state: Mutex<State>,
    wake: Condvar,
    on_timeout: OnTimeout,
}

/// One watchdog thread and its table of collectives in flight.
pub struct Watchdog {
    shared: Arc<Shared>,
    thread: Option<std::thread::JoinHandle<()>>,
}

/// Marks a blocking collective as in flight until dropped.
#[must_use = "the collective counts as in flight only while the guard lives"]
pub struct Guard<'a> {
    dog: &'a Watchdog,
    id: u64,
}

impl Drop for Guard<'_> {
    fn drop(&mut self) {
        self.dog.lock().entries.remove(&self.id);
    }
}

thread_local! {
    /// Context labels (`bucket 3 of 8`) of this thread, innermost last.
    static CONTEXT: RefCell<Vec<String>> = const { RefCell::new(Vec::new()) };
}

/// Pushes a context label that collectives started on this thread carry until the guard drops.
pub fn context(label: impl Into<String>) -> ContextGuard {
    CONTEXT.with(|c| c.borrow_mut().push(label.into()));
    ContextGuard(())
}

/// Pops the label pushed by [`context`].
pub struct ContextGuard(());

impl Drop for ContextGuard {
    fn drop(&mut self) {
        CONTEXT.with(|c| c.borrow_mut().pop());
    }
}

fn describe(op: &str) -> String {
    CONTEXT.with(|c| {
        let c = c.borrow();
        if c.is_empty() {
            op.to_string()
        } else {
            format!("{op} ({})", c.join(", "))
        }
    })
}

/// Seconds as people write them: `30`, `2.5`.
fn secs(d: Duration) -> String {
    let s = d.as_secs_f64();
    if s.fract() == 0.0 {
        format!("{s:.0}")
    } else {
        format!("{s}")
    }
}

impl Watchdog {
    /// Starts a watchdog thread for `rank` that calls `on_timeout` when a collective is older
    /// than `timeout` or a probe reports a failure.
    pub fn start(rank: usize, timeout: Duration, on_timeout: OnTimeout) -> Result<Watchdog> {
        ensure!(!timeout.is_zero(), "watchdog timeout must be positive");
        let shared = Arc::new(Shared { rank, timeout, state: Mutex::new(State::default()), wake: Condvar::new(), on_timeout });
        let s = shared.clone();
        let thread = std::thread::Builder::new().name("pwm-dist-watchdog".into()).spawn(move || watch(&s))?;
        Ok(Watchdog { shared, thread: Some(thread) })
    }

    /// The timeout this watchdog enforces.
    pub fn timeout(&self) -> Duration {
        self.shared.timeout
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        // A poisoned lock only means a panic elsewhere; the table itself stays consistent.
        self.shared.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn insert(&self, op: &str, owner: u64, probe: Option<ProbeFn>) -> u64 {
        let mut st = self.lock();
        st.next_id += 1;
        let id = st.next_id;
        st.entries.insert(id, Entry { what: describe(op), start: Instant::now(), owner, probe });
        id
    }

    /// Registers a blocking collective `op` (with this thread's context labels).
    pub fn begin(&self, op: &str) -> Guard<'_> {
        Guard { dog: self, id: self.insert(op, 0, None) }
    }

    /// Registers an asynchronous collective of `owner` whose completion `probe` tells.
    pub fn track(&self, op: &str, owner: u64, probe: ProbeFn) {
        self.insert(op, owner, Some(probe));
        self.shared.wake.notify_one();
    }

    /// Drops every asynchronous entry of `owner` (a communicator being destroyed after it
    /// synchronised: its probes must not outlive the handles they query).
    pub fn forget(&self, owner: u64) {
        self.lock().entries.retain(|_, e| e.owner != owner || e.probe.is_none());
    }

    /// Collectives in flight (for tests and diagnostics).
    pub fn in_flight(&self) -> usize {
        self.lock().entries.len()
    }
}

impl Drop for Watchdog {
    fn drop(&mut self) {
        self.lock().stop = true;
        self.shared.wake.notify_all();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// The watchdog thread: wakes a few times per timeout (at least once a second, so finished
/// asynchronous entries are reaped), polls probes, and fires on the first overdue entry.
fn watch(s: &Shared) {
    let period = (s.timeout / 8).clamp(Duration::from_millis(20), Duration::from_secs(1));
    let mut st = s.state.lock().unwrap_or_else(|e| e.into_inner());
    loop {
        if st.stop {
            return;
        }
        let now = Instant::now();
        let mut verdict: Option<String> = None;
        st.entries.retain(|_, e| {
            let probe = e.probe.as_mut().map(|p| p()).unwrap_or(Probe::Pending);
            match probe {
                Probe::Done => false,
                Probe::Failed(why) => {
                    verdict.get_or_insert_with(|| format!("rank {}: collective {} failed: {why}", s.rank, e.what));
                    true
                }
                Probe::Pending => {
                    if now.duration_since(e.start) > s.timeout {
                        verdict.get_or_insert_with(|| {
                            format!("rank {}: collective {} did not complete within {} s; a rank died or hung", s.rank, e.what, secs(s.timeout))
                        });
                    }
                    true
                }
            }
        });
        if let Some(msg) = verdict {
            if !st.fired {
                st.fired = true;
                drop(st);
                (s.on_timeout)(&msg);
                st = s.state.lock().unwrap_or_else(|e| e.into_inner());
            }
        }
        st = s.wake.wait_timeout(st, period).unwrap_or_else(|e| e.into_inner()).0;
    }
}

extern "C" {
    /// POSIX `_exit(2)` from the C library every Rust binary on Linux links (declared here
    /// rather than through the `libc` crate for this one function).
    fn _exit(status: std::ffi::c_int) -> !;
}

static GLOBAL: OnceLock<Watchdog> = OnceLock::new();

/// Starts the process-wide watchdog (prints and `_exit`s on timeout), or returns the running
/// one. `timeout_s` comes from `DistConfig::timeout_s`; the first installation's rank and
/// timeout stay for the life of the process.
pub fn install(rank: usize, timeout_s: f64) -> Result<&'static Watchdog> {
    ensure!(timeout_s.is_finite() && timeout_s > 0.0, "dist.timeout_s = {timeout_s}: must be a positive number of seconds");
    if let Some(w) = GLOBAL.get() {
        return Ok(w);
    }
    let dog = Watchdog::start(
        rank,
        Duration::from_secs_f64(timeout_s),
        Box::new(|msg| {
            eprintln!("{msg}");
            // SAFETY: `_exit` ends the process at once; it has no preconditions.
            unsafe { _exit(WATCHDOG_EXIT_CODE) }
        }),
    )?;
    // A concurrent install may have won the race; its watchdog is equivalent, ours stops.
    Ok(GLOBAL.get_or_init(|| dog))
}

/// The process-wide watchdog, if a communicator installed one.
pub fn global() -> Option<&'static Watchdog> {
    GLOBAL.get()
}

/// Registers a blocking collective with the process-wide watchdog, if there is one.
pub fn begin(op: &str) -> Option<Guard<'static>> {
    global().map(|w| w.begin(op))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::mpsc;

    fn recording(timeout_ms: u64) -> (Watchdog, mpsc::Receiver<String>) {
        let (tx, rx) = mpsc::channel();
        let tx = Mutex::new(tx);
        let dog = Watchdog::start(3, Duration::from_millis(timeout_ms), Box::new(move |m| {
            let _ = tx.lock().unwrap().send(m.to_string());
        }))
        .unwrap();
        (dog, rx)
    }

    #[test]
    fn overdue_blocking_collective_fires_with_context() {
        let (dog, rx) = recording(200);
        let _ctx = context("bucket 3 of 8");
        let _g = dog.begin("all_reduce");
        let msg = rx.recv_timeout(Duration::from_secs(5)).expect("watchdog did not fire");
        assert_eq!(msg, "rank 3: collective all_reduce (bucket 3 of 8) did not complete within 0.2 s; a rank died or hung");
    }

    #[test]
    fn finished_collectives_do_not_fire() {
        let (dog, rx) = recording(150);
        for _ in 0..5 {
            let _g = dog.begin("barrier");
            std::thread::sleep(Duration::from_millis(20));
        }
        assert_eq!(dog.in_flight(), 0);
        assert!(rx.recv_timeout(Duration::from_millis(400)).is_err());
    }

    #[test]
    fn async_probes_are_reaped_or_reported() {
        let (dog, rx) = recording(5_000);
        let polls = Arc::new(Mutex::new(0));
        let p = polls.clone();
        dog.track("all_gather", 7, Box::new(move || {
            let mut n = p.lock().unwrap();
            *n += 1;
            if *n >= 2 { Probe::Done } else { Probe::Pending }
        }));
        let t0 = Instant::now();
        while dog.in_flight() > 0 && t0.elapsed() < Duration::from_secs(5) {
            std::thread::sleep(Duration::from_millis(20));
        }
        assert_eq!(dog.in_flight(), 0, "a finished async collective was not reaped");
        dog.track("broadcast", 7, Box::new(|| Probe::Failed("NCCL error 6 (remote error)".into())));
        let msg = rx.recv_timeout(Duration::from_secs(5)).expect("failure not reported");
        assert_eq!(msg, "rank 3: collective broadcast failed: NCCL error 6 (remote error)");
        dog.forget(7);
        assert_eq!(dog.in_flight(), 0);
    }
}

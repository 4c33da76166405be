//! libtorch's Kineto profiler around pwm's own work, through the C++ shim `csrc/profiler.cpp`
//! (tch 0.24 exposes no profiler).
//!
//! [`Profiler::start`] collects CPU operator events (and CUDA kernels, copies and memsets on a
//! GPU); [`Profiler::stop`] returns them aggregated by name as a [`Profile`] and can save the
//! Chrome trace (`chrome://tracing`, Perfetto, TensorBoard's profiler plugin). Device kernels are
//! also grouped into coarse [`kernel_category`]s (GEMM, attention, norms, copies and casts, …),
//! which is what says where a training step's GPU time goes.
//!
//! Kineto is process-global: one profiler at a time. CPU operator times are inclusive (an
//! `aten::linear` event contains its `aten::addmm`); device kernel times do not nest.

use anyhow::{bail, Result};
use serde_json::{json, Value};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};

/// Set while a [`Profiler`] runs: Kineto is process-global, and libtorch does not refuse a
/// second start.
static RUNNING: AtomicBool = AtomicBool::new(false);

#[cfg(pwm_profiler)]
mod shim {
    use std::ffi::{c_char, c_int, c_void};
    pub type OnEvent = unsafe extern "C" fn(ctx: *mut c_void, name: *const c_char, on_device: c_int, duration_ns: u64);
    extern "C" {
        pub fn pwm_profiler_start(with_cuda: c_int, err: *mut c_char, err_len: usize) -> c_int;
        pub fn pwm_profiler_stop(trace_path: *const c_char, on_event: OnEvent, ctx: *mut c_void, err: *mut c_char, err_len: usize) -> c_int;
    }
}

/// Calls and total time of the events of one name.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EventTotal {
    pub name: String,
    /// A device kernel, copy or memset (false: a CPU operator).
    pub on_device: bool,
    pub calls: u64,
    pub total_ns: u64,
}

/// What one profiled stretch of work did, aggregated by event name.
#[derive(Debug, Clone, Default)]
pub struct Profile {
    /// Sorted by total time, longest first.
    pub events: Vec<EventTotal>,
}

impl Profile {
    /// Builds a profile from raw `(name, on_device, duration_ns)` events.
    pub fn from_events<'a>(events: impl IntoIterator<Item = (&'a str, bool, u64)>) -> Self {
        let mut by_name: HashMap<(String, bool), (u64, u64)> = HashMap::new();
        for (name, on_device, ns) in events {
            let e = by_name.entry((name.to_string(), on_device)).or_default();
            e.0 += 1;
            e.1 += ns;
        }
        let mut events: Vec<EventTotal> =
            by_name.into_iter().map(|((name, on_device), (calls, total_ns))| EventTotal { name, on_device, calls, total_ns }).collect();
        events.sort_by(|a, b| b.total_ns.cmp(&a.total_ns).then_with(|| a.name.cmp(&b.name)));
        Self { events }
    }

    /// Total time of the device events (kernels do not nest, so this is the GPU's busy time,
    /// up to overlap between streams).
    pub fn device_ns(&self) -> u64 {
        self.events.iter().filter(|e| e.on_device).map(|e| e.total_ns).sum()
    }

    /// Device time per [`kernel_category`].
    pub fn device_categories(&self) -> BTreeMap<&'static str, u64> {
        let mut out = BTreeMap::new();
        for e in self.events.iter().filter(|e| e.on_device) {
            *out.entry(kernel_category(&e.name)).or_insert(0) += e.total_ns;
        }
        out
    }

    /// The longest `n` events that ran on the device (`on_device`) or the host.
    pub fn top(&self, n: usize, on_device: bool) -> impl Iterator<Item = &EventTotal> {
        self.events.iter().filter(move |e| e.on_device == on_device).take(n)
    }

    /// The summary as JSON, times in milliseconds per step for `steps` profiled steps: device
    /// time, its categories and top kernels (when any ran on a device), and the top CPU
    /// operators (inclusive times).
    pub fn summary(&self, steps: usize, top: usize) -> Value {
        let per_step = |ns: u64| round4(ns as f64 / 1e6 / steps.max(1) as f64);
        let device = self.device_ns();
        let rows = |on_device: bool| -> Vec<Value> {
            self.top(top, on_device)
                .map(|e| {
                    let mut row = json!({ "name": e.name, "calls_per_step": e.calls as f64 / steps.max(1) as f64, "ms_per_step": per_step(e.total_ns) });
                    if on_device && device > 0 {
                        row["share"] = json!(round4(e.total_ns as f64 / device as f64));
                    }
                    row
                })
                .collect()
        };
        let categories: BTreeMap<&str, f64> = self.device_categories().into_iter().map(|(k, ns)| (k, per_step(ns))).collect();
        json!({
            "profiled_steps": steps,
            "device_ms_per_step": per_step(device),
            "device_categories_ms_per_step": categories,
            "top_kernels": rows(true),
            "top_cpu_ops_inclusive": rows(false),
        })
    }
}

/// Four decimals, for readable JSON (milliseconds and shares alike).
fn round4(x: f64) -> f64 {
    (x * 1e4).round() / 1e4
}

/// A coarse class of a device kernel from its (mangled or demangled) name: "communication"
/// (NCCL), "attention",
/// "convolution", "gemm", "norm", "softmax / loss", "copy / cast", "element-wise", "other".
/// The order of the checks matters: cuDNN's attention and convolution kernels also carry GEMM
/// tile names, and dtype casts run as element-wise `copy_kernel`s.
pub fn kernel_category(name: &str) -> &'static str {
    let n = name.to_ascii_lowercase();
    let has = |words: &[&str]| words.iter().any(|w| n.contains(w));
    if has(&["nccl"]) {
        "communication"
    } else if has(&["flash", "fmha", "sdpa", "attention", "attn"]) {
        "attention"
    } else if has(&["conv", "fprop", "dgrad", "wgrad", "winograd"]) {
        "convolution"
    } else if has(&["gemm", "nvjet", "cutlass", "xmma", "cublas", "matmul"]) {
        "gemm"
    } else if has(&["layer_norm", "layernorm", "group_norm", "groupnorm", "batch_norm", "rms_norm"]) {
        "norm"
    } else if has(&["softmax", "nll_loss", "cross_entropy", "logsumexp"]) {
        "softmax / loss"
    } else if has(&["copy", "memcpy", "memset", "cast", "fill", "cat_", "catarray", "index", "scatter", "gather"]) {
        "copy / cast"
    } else if has(&["elementwise", "vectorized", "unrolled", "pointwise", "reduce", "foreach"]) {
        "element-wise"
    } else {
        "other"
    }
}

/// A running profiler; [`Profiler::stop`] ends it (dropping it stops it and discards the events).
pub struct Profiler {
    running: bool,
}

impl Profiler {
    /// Whether this build has the shim.
    pub fn available() -> bool {
        cfg!(pwm_profiler)
    }

    /// Starts collecting CPU operators, and CUDA activity when `cuda` is set.
    pub fn start(cuda: bool) -> Result<Self> {
        #[cfg(pwm_profiler)]
        {
            if RUNNING.swap(true, Ordering::SeqCst) {
                bail!("a profiler is already running (libtorch's profiler is one per process)");
            }
            let mut err = [0u8; 1024];
            // SAFETY: `err` outlives the call and its length is passed with it.
            let rc = unsafe { shim::pwm_profiler_start(cuda as i32, err.as_mut_ptr().cast(), err.len()) };
            if rc != 0 {
                RUNNING.store(false, Ordering::SeqCst);
                bail!("cannot start libtorch's profiler: {}", message(&err));
            }
            Ok(Self { running: true })
        }
        #[cfg(not(pwm_profiler))]
        {
            let _ = cuda;
            bail!("this build has no profiler: csrc/profiler.cpp was not compiled (see the build warnings)")
        }
    }

    /// Stops collecting, saves the Chrome trace to `trace` (if given) and returns the events.
    pub fn stop(mut self, trace: Option<&Path>) -> Result<Profile> {
        self.running = false;
        let profile = stop_raw(trace);
        RUNNING.store(false, Ordering::SeqCst);
        profile
    }
}

impl Drop for Profiler {
    fn drop(&mut self) {
        if self.running {
            let _ = stop_raw(None);
            RUNNING.store(false, Ordering::SeqCst);
        }
    }
}

/// `logging.profile_steps = [first, last]` of a training run: profiles steps first..=last
/// (1-based; a run resumed inside the window profiles the rest of it), then writes this rank's
/// Chrome trace to `<tb dir>/<host>_rank<r>.<unix ns>.pt.trace.json` (the layout TensorBoard's
/// PyTorch profiler plugin reads) and, on every rank, a summary next to it in the run directory.
pub struct ProfileWindow {
    steps: Option<(u64, u64)>,
    run_dir: std::path::PathBuf,
    rank: usize,
    device: tch::Device,
    running: Option<(u64, Profiler)>,
}

impl ProfileWindow {
    /// A window over `steps` (`[]` = off; the config validation checks the shape).
    pub fn new(steps: &[u64], run_dir: &Path, rank: usize, device: tch::Device) -> Result<Self> {
        let steps = match steps {
            [] => None,
            [first, last] if *first >= 1 && first <= last => Some((*first, *last)),
            other => bail!("logging.profile_steps: expected [first, last] with 1 <= first <= last, got {other:?}"),
        };
        if steps.is_some() && !Profiler::available() {
            bail!("logging.profile_steps: this build has no profiler (csrc/profiler.cpp did not compile; see the build warnings)");
        }
        Ok(Self { steps, run_dir: run_dir.to_path_buf(), rank, device, running: None })
    }

    /// Before step `step` (1-based) runs: starts the profiler when the step is in the window.
    /// A profiler that cannot start (e.g. CUPTI missing) is a warning: the run goes on unprofiled.
    pub fn before_step(&mut self, step: u64) {
        if let (Some((first, last)), None) = (self.steps, &self.running) {
            if (first..=last).contains(&step) {
                match Profiler::start(self.device.is_cuda()) {
                    Ok(p) => self.running = Some((step, p)),
                    Err(e) => {
                        tracing::warn!("logging.profile_steps: steps {first}..={last} run unprofiled: {e:#}");
                        self.steps = None;
                    }
                }
            }
        }
    }

    /// After step `step` (1-based) ran: at the window's last step, stops the profiler and writes
    /// the trace and the summary; returns the trace's path then. Failures are warnings.
    pub fn after_step(&mut self, step: u64) -> Option<std::path::PathBuf> {
        let (_, last) = self.steps?;
        if step < last {
            return None;
        }
        let (first, profiler) = self.running.take()?;
        match self.finish(first, step, profiler) {
            Ok(trace) => Some(trace),
            Err(e) => {
                tracing::warn!("logging.profile_steps: the profile of steps {first}..={step} was not written: {e:#}");
                None
            }
        }
    }

    fn finish(&self, first: u64, step: u64, profiler: Profiler) -> Result<std::path::PathBuf> {
        if let tch::Device::Cuda(i) = self.device {
            // Kernels still queued would be missing from the trace.
            tch::Cuda::synchronize(i as i64);
        }
        let tb = self.run_dir.join(crate::file_names::TENSORBOARD_DIR);
        std::fs::create_dir_all(&tb).map_err(|e| anyhow::anyhow!("creating {}: {e}", tb.display()))?;
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname").map(|h| h.trim().to_string()).unwrap_or_else(|_| "host".into());
        let stamp = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
        let trace = tb.join(format!("{host}_rank{}.{stamp}.pt.trace.json", self.rank));
        let profile = profiler.stop(Some(&trace))?;
        let steps = (step - first + 1) as usize;
        let mut summary = profile.summary(steps, 25);
        summary["steps"] = json!([first, step]);
        summary["rank"] = json!(self.rank);
        summary["trace"] = json!(trace.display().to_string());
        let name = if self.rank == 0 { format!("profile-steps-{first}-{step}.json") } else { format!("profile-steps-{first}-{step}.rank{}.json", self.rank) };
        let path = self.run_dir.join(name);
        let text = serde_json::to_string_pretty(&summary)?;
        crate::io::durable::write_atomic(&path, text.as_bytes())?;
        tracing::info!(trace = %trace.display(), summary = %path.display(), device_ms_per_step = summary["device_ms_per_step"].as_f64(), "profiled steps {first}..={step}");
        Ok(trace)
    }
}

#[cfg(pwm_profiler)]
fn message(buf: &[u8]) -> String {
    let end = buf.iter().position(|&b| b == 0).unwrap_or(buf.len());
    String::from_utf8_lossy(&buf[..end]).into_owned()
}

/// Raw events as the shim reports them.
#[cfg(pwm_profiler)]
type RawEvents = Vec<(String, bool, u64)>;

#[cfg(pwm_profiler)]
unsafe extern "C" fn collect(ctx: *mut std::ffi::c_void, name: *const std::ffi::c_char, on_device: std::ffi::c_int, duration_ns: u64) {
    // A panic must not unwind into C++; a failed push only loses one event.
    let _ = std::panic::catch_unwind(|| {
        // SAFETY: `ctx` is the `RawEvents` that `stop_raw` passed, and `name` is a
        // NUL-terminated string that lives for the duration of this call.
        let (events, name) = unsafe { (&mut *(ctx as *mut RawEvents), std::ffi::CStr::from_ptr(name)) };
        events.push((name.to_string_lossy().into_owned(), on_device != 0, duration_ns));
    });
}

#[cfg(pwm_profiler)]
fn stop_raw(trace: Option<&Path>) -> Result<Profile> {
    use std::ffi::CString;
    use std::os::unix::ffi::OsStrExt;
    let path = match trace {
        Some(p) => Some(CString::new(p.as_os_str().as_bytes()).map_err(|_| anyhow::anyhow!("trace path {} contains a NUL byte", p.display()))?),
        None => None,
    };
    let mut events: RawEvents = Vec::new();
    let mut err = [0u8; 1024];
    // SAFETY: every pointer outlives the call; `collect` only touches `events`.
    let rc = unsafe {
        shim::pwm_profiler_stop(
            path.as_ref().map_or(std::ptr::null(), |p| p.as_ptr()),
            collect,
            (&mut events as *mut RawEvents).cast(),
            err.as_mut_ptr().cast(),
            err.len(),
        )
    };
    if rc != 0 {
        bail!("stopping libtorch's profiler failed: {}", message(&err));
    }
    if let Some(p) = trace {
        if !p.exists() {
            bail!("the profiler did not write its trace to {}", p.display());
        }
    }
    Ok(Profile::from_events(events.iter().map(|(n, d, ns)| (n.as_str(), *d, *ns))))
}

#[cfg(not(pwm_profiler))]
fn stop_raw(_trace: Option<&Path>) -> Result<Profile> {
    bail!("this build has no profiler")
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind, Tensor};

    #[test]
    fn kernel_names_fall_into_categories() {
        let cases = [
            ("nvjet_sm90_tst_128x256_64x4_2x1_v_bz_coopA_TNT", "gemm"),
            ("sm90_xmma_gemm_bf16bf16_bf16f32_f32_tn_n_tilesize128x256x64", "gemm"),
            ("cudnn_generated_fort_native_sdpa_sm90_flash_bprop_wgmma_f16", "attention"),
            ("sm90_xmma_fprop_implicit_gemm_bf16bf16_bf16f32_f32_nhwckrsc_nhwc", "convolution"),
            ("void at::native::(anonymous namespace)::vectorized_layer_norm_kernel<c10::BFloat16, float>", "norm"),
            ("void at::native::vectorized_elementwise_kernel<4, at::native::copy_kernel_cuda(at::TensorIteratorBase&)>", "copy / cast"),
            ("void at::native::vectorized_elementwise_kernel<4, at::native::GeluCUDAKernelImpl>", "element-wise"),
            ("void at::native::(anonymous namespace)::cunn_SoftMaxForward<4, float>", "softmax / loss"),
            ("Memcpy DtoD (Device -> Device)", "copy / cast"),
            ("ncclDevKernel_AllReduce_Sum_bf16_RING_LL", "communication"),
            ("void at::native::unrolled_elementwise_kernel<at::native::direct_copy_kernel_cuda>", "copy / cast"),
            ("some_custom_kernel", "other"),
        ];
        for (name, want) in cases {
            assert_eq!(kernel_category(name), want, "{name}");
        }
    }

    #[test]
    fn profiles_aggregate_by_name_and_sort_by_time() {
        let p = Profile::from_events([("k1", true, 5), ("op", false, 100), ("k2", true, 7), ("k1", true, 4), ("memset", true, 1)]);
        let names: Vec<_> = p.events.iter().map(|e| (e.name.as_str(), e.calls, e.total_ns)).collect();
        assert_eq!(names, [("op", 1, 100), ("k1", 2, 9), ("k2", 1, 7), ("memset", 1, 1)]);
        assert_eq!(p.device_ns(), 17);
        assert_eq!(p.device_categories().get("copy / cast"), Some(&1));
        let s = p.summary(2, 1);
        assert_eq!(s["device_ms_per_step"], json!(round4(17e-6 / 2.0)));
        assert_eq!(s["top_kernels"][0]["name"], "k1");
        assert_eq!(s["top_kernels"].as_array().unwrap().len(), 1);
        assert_eq!(s["top_cpu_ops_inclusive"][0]["calls_per_step"], json!(0.5));
    }

    #[test]
    fn the_cpu_profile_sees_the_operators_and_writes_a_chrome_trace() {
        if !Profiler::available() {
            assert!(Profiler::start(false).is_err());
            return;
        }
        let dir = tempfile::tempdir().unwrap();
        let trace = dir.path().join("trace.json");
        let a = Tensor::randn([64, 64], (Kind::Float, Device::Cpu));
        let p = Profiler::start(false).unwrap();
        assert!(Profiler::start(false).is_err(), "one profiler at a time");
        for _ in 0..3 {
            let _ = a.matmul(&a).relu();
        }
        let profile = p.stop(Some(&trace)).unwrap();
        let mm = profile.events.iter().find(|e| e.name == "aten::mm").expect("aten::mm was profiled");
        assert_eq!(mm.calls, 3);
        assert!(profile.events.iter().any(|e| e.name == "aten::relu"));
        assert!(profile.events.iter().all(|e| !e.on_device), "nothing ran on a device");
        let chrome: Value = serde_json::from_str(&std::fs::read_to_string(&trace).unwrap()).unwrap();
        let names: Vec<&str> = chrome["traceEvents"].as_array().unwrap().iter().filter_map(|e| e["name"].as_str()).collect();
        assert!(names.contains(&"aten::mm"), "the trace holds the operators");
        // Stopped: a new profiler can start, and work outside it is not recorded.
        let _ = a.matmul(&a);
        let again = Profiler::start(false).unwrap().stop(None).unwrap();
        assert!(again.events.iter().all(|e| e.name != "aten::mm"));
    }
}

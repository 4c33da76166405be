//! Link-time glue between pwm and the libtorch of the project's venv.
//!
//! torch-sys tells us where libtorch lives (`DEP_TCH_LIBTORCH_LIB`). We
//! 1. set an rpath to it so `cargo run`/`cargo test` need no LD_LIBRARY_PATH, and
//! 2. link `libtorch_cuda.so` with `--no-as-needed` when libtorch has it: cargo's
//!    default `--as-needed` would drop it (nothing references its symbols
//!    directly), leaving a binary that silently has no CUDA. The result still runs
//!    on machines without a GPU; `tch::Cuda::is_available()` is then false.
//! 3. compile `csrc/cuda_stats.cpp` (peak-memory statistics of libtorch's CUDA caching
//!    allocator for `pwm bench`, which tch does not expose) against the libtorch headers, and
//!    set `cfg(pwm_cuda_stats)` when that worked. It needs only c10's core headers, so it builds
//!    with any libtorch; without it, `pwm bench` falls back to `cudaMemGetInfo`.
//! 4. compile `csrc/cuda_graph.cpp` (CUDA graph capture and replay of decode steps, which tch
//!    does not expose) when libtorch is a CUDA build and the CUDA runtime headers are found
//!    (the torch wheel ships them under `nvidia/cu*/include`), link `libc10_cuda`, and set
//!    `cfg(pwm_cuda_graphs)`; without it, decoding runs the same steps eagerly.
//! 5. compile `csrc/profiler.cpp` (libtorch's Kineto profiler for `pwm bench --profile`, which
//!    tch does not expose) against the libtorch headers, CPU or CUDA build alike, and set
//!    `cfg(pwm_profiler)`; without it, `--profile` is an error that says so.
//! 6. compile `csrc/grad_hooks.cpp` (post-accumulate-grad hooks, which tch does not expose, so
//!    the trainer can reduce gradient buckets during backward) against the libtorch headers and
//!    set `cfg(pwm_grad_hooks)`; without it, `dist.overlap_grad_reduce` reduces after backward.
//! 7. compile the fused CUDA kernels `csrc/fused_qk.cu`, `csrc/fused_add.cu`, `csrc/fused_adamw.cu`,
//!    `csrc/bounded_attention.cu`, `csrc/decode_attention.cu`, `csrc/greedy_head.cu`, `csrc/row_gemv.cu`, `csrc/row_mma.cu`,
//!    `csrc/column_sum.cu`, `csrc/cross_entropy.cu` with nvcc
//!    (the venv's `nvidia-cuda-nvcc` package, or `$CUDA_HOME/bin/nvcc`) for sm_80 and sm_90a
//!    (+ PTX), and their wrappers `csrc/fused_ops.cpp` and `csrc/cross_entropy_ops.cpp` (autograd) and `csrc/decode_ops.cpp` (inference), when libtorch is a CUDA build; link the CUDA runtime libtorch itself
//!    loads and set `cfg(pwm_fused_kernels)`. Without nvcc, or with `PWM_NO_FUSED_KERNELS` set,
//!    a warning, and the model runs the unfused composition of the same ops.
//! 8. compile `csrc/prefix_attention.cpp` (attention for the PWM mask as two causal flash calls
//!    merged by logsumexp, an autograd function tch cannot define; docs/ATTENTION.md) against the
//!    libtorch headers, CPU or CUDA build alike, and set `cfg(pwm_prefix_attention)`; without
//!    it, `model.attention = "prefix"` runs the masked SDPA.
//! 9. compile `csrc/linear_grad.cpp` (a linear layer whose backward adds the weight gradient into
//!    the weight's `.grad` in its own GEMM, an autograd function tch cannot define) against the
//!    libtorch headers, CPU or CUDA build alike, and set `cfg(pwm_linear_grad)`; without it,
//!    autograd adds each weight gradient into the flat buffer in a pass of its own.
use std::path::{Path, PathBuf};

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    println!("cargo:rerun-if-changed=csrc/shim_error.h");
    println!("cargo:rerun-if-changed=.git/HEAD");
    println!("cargo:rerun-if-changed=.git/refs/heads");
    // The code version recorded in every checkpoint manifest.
    let rev = std::process::Command::new("git")
        .args(["describe", "--always", "--dirty", "--abbrev=12"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_else(|| "unknown".into());
    println!("cargo:rustc-env=PWM_GIT_REV={rev}");
    println!("cargo:rerun-if-env-changed=PWM_NO_CUDA_LINK");
    println!("cargo:rerun-if-changed=csrc/cuda_stats.cpp");
    println!("cargo:rerun-if-env-changed=LIBTORCH_CXX11_ABI");
    println!("cargo:rustc-check-cfg=cfg(pwm_cuda_stats)");
    println!("cargo:rerun-if-changed=csrc/cuda_graph.cpp");
    println!("cargo:rerun-if-env-changed=CUDA_HOME");
    println!("cargo:rustc-check-cfg=cfg(pwm_cuda_graphs)");
    println!("cargo:rerun-if-changed=csrc/profiler.cpp");
    println!("cargo:rustc-check-cfg=cfg(pwm_profiler)");
    println!("cargo:rerun-if-changed=csrc/grad_hooks.cpp");
    println!("cargo:rustc-check-cfg=cfg(pwm_grad_hooks)");
    println!("cargo:rerun-if-changed=csrc/prefix_attention.cpp");
    println!("cargo:rustc-check-cfg=cfg(pwm_prefix_attention)");
    println!("cargo:rerun-if-changed=csrc/linear_grad.cpp");
    println!("cargo:rerun-if-changed=csrc/deferred_zero.h");
    println!("cargo:rustc-check-cfg=cfg(pwm_linear_grad)");
    println!("cargo:rerun-if-changed=csrc/gelu_gemm.cpp");
    println!("cargo:rustc-check-cfg=cfg(pwm_gelu_gemm)");
    for f in ["csrc/fused_qk.cu", "csrc/fused_qk.h", "csrc/fused_qk_vec.cuh", "csrc/fused_add.cu", "csrc/fused_add.h", "csrc/fused_adamw.cu", "csrc/fused_adamw.h", "csrc/fused_convert.cuh", "csrc/bounded_attention.cu", "csrc/bounded_attention.h", "csrc/bounded_forward.cuh", "csrc/bounded_backward.cuh", "csrc/wgmma.cuh", "csrc/pdl.cuh", "csrc/decode_attention.cu", "csrc/decode_attention.h", "csrc/greedy_head.cu", "csrc/greedy_head.h", "csrc/row_dot.cuh", "csrc/row_gemv.cu", "csrc/row_gemv.h", "csrc/row_mma.cu", "csrc/mma_tiles.cuh", "csrc/column_sum.cu", "csrc/column_sum.h", "csrc/multiprocessors.cuh", "csrc/fused_ops.cpp", "csrc/decode_ops.cpp", "csrc/fused_shim.h", "csrc/cross_entropy.cu", "csrc/cross_entropy.h", "csrc/cross_entropy_ops.cpp"] {
        println!("cargo:rerun-if-changed={f}");
    }
    println!("cargo:rerun-if-env-changed=PWM_NO_FUSED_KERNELS");
    println!("cargo:rustc-check-cfg=cfg(pwm_fused_kernels)");
    let Ok(lib_dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") else {
        println!("cargo:warning=torch-sys did not report a libtorch directory; no rpath set");
        return;
    };
    let lib_dir = PathBuf::from(lib_dir);
    compile_cuda_stats(&lib_dir);
    compile_profiler(&lib_dir);
    compile_grad_hooks(&lib_dir);
    compile_prefix_attention(&lib_dir);
    compile_linear_grad(&lib_dir);
    println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib_dir.display());
    println!("cargo:rustc-env=PWM_LIBTORCH_LIB={}", lib_dir.display());
    let has_cuda = lib_dir.join("libtorch_cuda.so").exists();
    if has_cuda && std::env::var_os("PWM_NO_CUDA_LINK").is_none() {
        compile_cuda_graph(&lib_dir);
        compile_fused_kernels(&lib_dir);
        compile_gelu_gemm(&lib_dir);
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed");
        println!("cargo:rustc-link-arg=-ltorch_cuda");
        println!("cargo:rustc-link-arg=-Wl,--as-needed");
        println!("cargo:rustc-env=PWM_LINKED_CUDA=1");
    } else {
        println!("cargo:rustc-env=PWM_LINKED_CUDA=0");
    }
}

/// Compiles `csrc/<name>.cpp` into `libpwm_<name>.a` against the libtorch headers (plus `extra`
/// include folders), once `needs` (a header below libtorch's include folder) is found. On
/// success it sets `cfg(<cfg>)`; a missing header or a failed compile is a warning ending in
/// `fallback` (what pwm does without the shim), never a build error.
fn compile_shim(lib_dir: &Path, name: &str, needs: &str, extra: &[PathBuf], cfg: &str, fallback: &str) -> bool {
    compile_shim_sources(lib_dir, name, &[], needs, extra, cfg, fallback)
}

/// [`compile_shim`] of `csrc/<name>.cpp` and the files `csrc/<more>.cpp` into one archive.
fn compile_shim_sources(lib_dir: &Path, name: &str, more: &[&str], needs: &str, extra: &[PathBuf], cfg: &str, fallback: &str) -> bool {
    let include = lib_dir.join("../include");
    if !include.join(needs).exists() {
        println!("cargo:warning={needs} not found under {}; {fallback}", include.display());
        return false;
    }
    let abi = std::env::var("LIBTORCH_CXX11_ABI").unwrap_or_else(|_| "1".into());
    let mut build = cc::Build::new();
    build.cpp(true).std("c++17").file(format!("csrc/{name}.cpp")).include(&include).include(include.join("torch/csrc/api/include"));
    for file in more {
        build.file(format!("csrc/{file}.cpp"));
    }
    for dir in extra {
        build.include(dir);
    }
    let built = build
        .define("_GLIBCXX_USE_CXX11_ABI", abi.as_str())
        .flag_if_supported("-Wno-unused-parameter")
        .warnings(false)
        .try_compile(&format!("pwm_{name}"));
    match built {
        Ok(()) => {
            println!("cargo:rustc-cfg={cfg}");
            true
        }
        Err(e) => {
            println!("cargo:warning=csrc/{name}.cpp did not compile ({e}); {fallback}");
            false
        }
    }
}

/// The allocator-statistics shim; without it the benchmarks report device memory through
/// `cudaMemGetInfo`. It needs only c10's core headers, so it builds with any libtorch.
fn compile_cuda_stats(lib_dir: &Path) {
    let fallback = "pwm bench reports CUDA memory through cudaMemGetInfo";
    compile_shim(lib_dir, "cuda_stats", "c10/core/CachingDeviceAllocator.h", &[], "pwm_cuda_stats", fallback);
}

/// The profiler shim (CPU or CUDA libtorch alike); without it `pwm bench --profile` says it is
/// not available.
fn compile_profiler(lib_dir: &Path) {
    let fallback = "pwm bench --profile is not available";
    compile_shim(lib_dir, "profiler", "torch/csrc/autograd/profiler_kineto.h", &[], "pwm_profiler", fallback);
}

/// The gradient-hook shim (CPU or CUDA libtorch alike); without it gradient buckets are reduced
/// after backward.
fn compile_grad_hooks(lib_dir: &Path) {
    let fallback = "dist.overlap_grad_reduce reduces gradients after backward";
    compile_shim(lib_dir, "grad_hooks", "torch/csrc/autograd/function_hook.h", &[], "pwm_grad_hooks", fallback);
}

/// The prefix-attention shim (CPU or CUDA libtorch alike: it calls only ATen ops); without it
/// the model runs the masked SDPA whatever `model.attention` says.
fn compile_prefix_attention(lib_dir: &Path) {
    let fallback = "model.attention = \"prefix\" runs the masked SDPA";
    compile_shim(lib_dir, "prefix_attention", "torch/csrc/autograd/custom_function.h", &[], "pwm_prefix_attention", fallback);
}

/// The weight-gradient accumulation shim (CPU or CUDA libtorch alike: only ATen ops).
fn compile_linear_grad(lib_dir: &Path) {
    let fallback = "autograd adds each weight gradient into the flat buffer in a pass of its own";
    compile_shim(lib_dir, "linear_grad", "torch/csrc/autograd/custom_function.h", &[], "pwm_linear_grad", fallback);
}

/// The CUDA runtime headers next to libtorch: the torch wheel's `nvidia/cu*/include` (CUDA 13
/// wheels) or `nvidia/cuda_runtime/include` (CUDA 12 wheels), else `$CUDA_HOME` or /usr/local/cuda.
fn cuda_include(lib_dir: &Path) -> Option<PathBuf> {
    let site = lib_dir.join("../..");
    let mut candidates: Vec<PathBuf> = std::fs::read_dir(site.join("nvidia"))
        .map(|d| d.flatten().map(|e| e.path().join("include")).collect())
        .unwrap_or_default();
    candidates.push(site.join("nvidia/cuda_runtime/include"));
    if let Some(home) = std::env::var_os("CUDA_HOME") {
        candidates.push(PathBuf::from(home).join("include"));
    }
    candidates.push(PathBuf::from("/usr/local/cuda/include"));
    candidates.into_iter().find(|p| p.join("cuda_runtime_api.h").exists())
}

/// The CUDA-graph shim; without it decoding runs the same steps eagerly.
fn compile_cuda_graph(lib_dir: &Path) {
    let fallback = "decoding runs without CUDA graphs";
    let Some(cuda) = cuda_include(lib_dir) else {
        println!("cargo:warning=CUDA runtime headers (cuda_runtime_api.h) not found; {fallback}");
        return;
    };
    if compile_shim(lib_dir, "cuda_graph", "ATen/cuda/CUDAGraph.h", &[cuda], "pwm_cuda_graphs", fallback) {
        println!("cargo:rustc-link-lib=dylib=c10_cuda");
    }
}

/// ptxas's C7520 ("wgmma.mma_async instructions are serialized") as a build warning: the kernel
/// still computes the right thing, but every product waits for the one before, which undoes
/// the asynchronous wgmma (docs/ATTENTION.md: one round's forward lost 3 % to it unnoticed).
/// benches/gpu/prepare.sh refuses to stage such a binary.
fn warn_on_serialized_wgmma(stderr: &[u8]) {
    for line in String::from_utf8_lossy(stderr).lines().filter(|l| l.contains("C7520")) {
        println!("cargo:warning=wgmma serialized by ptxas: {}", line.trim());
    }
}

/// nvcc: the venv's `nvidia/cu*/bin/nvcc` (pip package `nvidia-cuda-nvcc`), else `$CUDA_HOME`'s,
/// else /usr/local/cuda's.
fn find_nvcc(lib_dir: &Path) -> Option<PathBuf> {
    let site = lib_dir.join("../..");
    let mut candidates: Vec<PathBuf> = std::fs::read_dir(site.join("nvidia"))
        .map(|d| d.flatten().map(|e| e.path().join("bin/nvcc")).collect())
        .unwrap_or_default();
    candidates.sort();
    if let Some(home) = std::env::var_os("CUDA_HOME") {
        candidates.push(PathBuf::from(home).join("bin/nvcc"));
    }
    candidates.push(PathBuf::from("/usr/local/cuda/bin/nvcc"));
    candidates.into_iter().find(|p| p.is_file())
}

/// The folder holding the shared CUDA runtime next to the headers `cuda_include` found, and the
/// file name with its major version (`libcudart.so.13`): the one libtorch_cuda loads, so the
/// process keeps a single CUDA runtime.
fn cudart(cuda_include: &Path) -> Option<(PathBuf, String)> {
    versioned_library(cuda_include, "libcudart.so.")
}

/// The folder next to `cuda_include` (`lib` or `lib64`) holding `<prefix><major version>`, and
/// that file's name (the highest version where several are).
fn versioned_library(cuda_include: &Path, prefix: &str) -> Option<(PathBuf, String)> {
    for sub in ["lib", "lib64"] {
        let dir = cuda_include.parent()?.join(sub);
        let Ok(entries) = std::fs::read_dir(&dir) else { continue };
        let mut names: Vec<String> = entries
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.strip_prefix(prefix).is_some_and(|v| !v.is_empty() && v.chars().all(|c| c.is_ascii_digit())))
            .collect();
        names.sort();
        if let Some(name) = names.pop() {
            return Some((dir, name));
        }
    }
    None
}

/// The GEMMs with the MLP's GELU in cuBLASLt's epilogues (csrc/gelu_gemm.cpp; CUDA libtorch
/// only). Without them training runs GELU and its backward as kernels of their own.
fn compile_gelu_gemm(lib_dir: &Path) {
    let fallback = "training runs the MLP's GELU as kernels of its own";
    let Some(cuda) = cuda_include(lib_dir).filter(|c| c.join("cublasLt.h").exists()) else {
        println!("cargo:warning=cuBLASLt's header (cublasLt.h) not found next to the CUDA runtime headers; {fallback}");
        return;
    };
    let Some((dir, name)) = versioned_library(&cuda, "libcublasLt.so.") else {
        println!("cargo:warning=the shared cuBLASLt library (libcublasLt.so.N) was not found next to {}; {fallback}", cuda.display());
        return;
    };
    if compile_shim(lib_dir, "gelu_gemm", "ATen/cuda/CUDAContext.h", &[cuda], "pwm_gelu_gemm", fallback) {
        println!("cargo:rustc-link-lib=dylib=c10_cuda");
        println!("cargo:rustc-link-search=native={}", dir.display());
        println!("cargo:rustc-link-lib=dylib:+verbatim={name}");
    }
}

/// The fused kernels (CUDA libtorch only). nvcc runs directly rather than through `cc`'s CUDA
/// mode, which links the static CUDA runtime by default: a second runtime next to the one
/// libtorch loads. Failures are warnings; the model then runs the unfused composition.
fn compile_fused_kernels(lib_dir: &Path) {
    let fallback = "the model runs the unfused ops (qk-LayerNorm, rotary, residual adds)";
    if std::env::var_os("PWM_NO_FUSED_KERNELS").is_some() {
        println!("cargo:warning=PWM_NO_FUSED_KERNELS is set; {fallback}");
        return;
    }
    let Some(nvcc) = find_nvcc(lib_dir) else {
        println!("cargo:warning=nvcc not found (pip package nvidia-cuda-nvcc, or $CUDA_HOME/bin/nvcc); {fallback}");
        return;
    };
    let Some(cuda) = cuda_include(lib_dir) else {
        println!("cargo:warning=CUDA runtime headers (cuda_runtime_api.h) not found; {fallback}");
        return;
    };
    let Some((cudart_dir, cudart_name)) = cudart(&cuda) else {
        println!("cargo:warning=the shared CUDA runtime (libcudart.so.N) was not found next to {}; {fallback}", cuda.display());
        return;
    };
    let out_dir = PathBuf::from(std::env::var("OUT_DIR").expect("cargo sets OUT_DIR"));
    let archive = out_dir.join("libpwm_fused_qk.a");
    let mut cmd = std::process::Command::new(&nvcc);
    cmd.args(["--lib", "-O3", "-std=c++17", "--expt-relaxed-constexpr", "-Xcompiler", "-fPIC"])
        // sm_90a: the H100 and H200's own target, with wgmma (csrc/wgmma.cuh); its code runs on
        // compute capability 9.0 only, which the launchers check before they pick a wgmma kernel.
        .args(["-gencode", "arch=compute_80,code=sm_80", "-gencode", "arch=compute_90a,code=sm_90a"])
        .args(["-gencode", "arch=compute_90,code=compute_90"])
        .arg(format!("-D_GLIBCXX_USE_CXX11_ABI={}", std::env::var("LIBTORCH_CXX11_ABI").unwrap_or_else(|_| "1".into())))
        .arg("-I")
        .arg(&cuda)
        .arg("-o")
        .arg(&archive)
        .args(["csrc/fused_qk.cu", "csrc/fused_add.cu", "csrc/fused_adamw.cu", "csrc/bounded_attention.cu", "csrc/decode_attention.cu", "csrc/greedy_head.cu", "csrc/row_gemv.cu", "csrc/row_mma.cu", "csrc/column_sum.cu", "csrc/cross_entropy.cu"]);
    // nvcc's host compiler is `g++` from PATH unless the build names another.
    if let Some(cxx) = std::env::var_os("CXX") {
        cmd.arg("-ccbin").arg(cxx);
    }
    match cmd.output() {
        Ok(o) if o.status.success() => warn_on_serialized_wgmma(&o.stderr),
        Ok(o) => {
            let msg = String::from_utf8_lossy(&o.stderr);
            let first = msg.lines().find(|l| !l.trim().is_empty()).unwrap_or("no message");
            println!("cargo:warning=nvcc failed on csrc/fused_*.cu ({first}); {fallback}");
            return;
        }
        Err(e) => {
            println!("cargo:warning=cannot run {} ({e}); {fallback}", nvcc.display());
            return;
        }
    }
    if !compile_shim_sources(lib_dir, "fused_ops", &["decode_ops", "cross_entropy_ops"], "torch/csrc/autograd/custom_function.h", &[cuda], "pwm_fused_kernels", fallback) {
        return;
    }
    // After the shim's archive, so the linker resolves the shim's calls into the kernels.
    println!("cargo:rustc-link-search=native={}", out_dir.display());
    println!("cargo:rustc-link-lib=static=pwm_fused_qk");
    println!("cargo:rustc-link-lib=dylib=c10_cuda");
    println!("cargo:rustc-link-search=native={}", cudart_dir.display());
    println!("cargo:rustc-link-lib=dylib:+verbatim={cudart_name}");
    println!("cargo:rustc-link-arg=-Wl,-rpath,{}", cudart_dir.display());
}

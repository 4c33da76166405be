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
use std::path::{Path, PathBuf};

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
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
    let Ok(lib_dir) = std::env::var("DEP_TCH_LIBTORCH_LIB") else {
        println!("cargo:warning=torch-sys did not report a libtorch directory; no rpath set");
        return;
    };
    let lib_dir = PathBuf::from(lib_dir);
    compile_cuda_stats(&lib_dir);
    println!("cargo:rustc-link-arg=-Wl,-rpath,{}", lib_dir.display());
    println!("cargo:rustc-env=PWM_LIBTORCH_LIB={}", lib_dir.display());
    let has_cuda = lib_dir.join("libtorch_cuda.so").exists();
    if has_cuda && std::env::var_os("PWM_NO_CUDA_LINK").is_none() {
        compile_cuda_graph(&lib_dir);
        println!("cargo:rustc-link-arg=-Wl,--no-as-needed");
        println!("cargo:rustc-link-arg=-ltorch_cuda");
        println!("cargo:rustc-link-arg=-Wl,--as-needed");
        println!("cargo:rustc-env=PWM_LINKED_CUDA=1");
    } else {
        println!("cargo:rustc-env=PWM_LINKED_CUDA=0");
    }
}

/// Builds the allocator-statistics shim; a failure is a warning, not an error (the benchmarks
/// then report device memory through `cudaMemGetInfo`).
fn compile_cuda_stats(lib_dir: &Path) {
    let include = lib_dir.join("../include");
    if !include.join("c10/core/CachingDeviceAllocator.h").exists() {
        println!("cargo:warning=libtorch headers not found under {}; pwm bench reports CUDA memory through cudaMemGetInfo", include.display());
        return;
    }
    let abi = std::env::var("LIBTORCH_CXX11_ABI").unwrap_or_else(|_| "1".into());
    let built = cc::Build::new()
        .cpp(true)
        .std("c++17")
        .file("csrc/cuda_stats.cpp")
        .include(&include)
        .define("_GLIBCXX_USE_CXX11_ABI", abi.as_str())
        .flag_if_supported("-Wno-unused-parameter")
        .warnings(false)
        .try_compile("pwm_cuda_stats");
    match built {
        Ok(()) => println!("cargo:rustc-cfg=pwm_cuda_stats"),
        Err(e) => println!("cargo:warning=csrc/cuda_stats.cpp did not compile ({e}); pwm bench reports CUDA memory through cudaMemGetInfo"),
    }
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

/// Builds the CUDA-graph shim; a failure is a warning (decoding then runs eagerly).
fn compile_cuda_graph(lib_dir: &Path) {
    let include = lib_dir.join("../include");
    if !include.join("ATen/cuda/CUDAGraph.h").exists() {
        println!("cargo:warning=ATen/cuda/CUDAGraph.h not found under {}; decoding runs without CUDA graphs", include.display());
        return;
    }
    let Some(cuda) = cuda_include(lib_dir) else {
        println!("cargo:warning=CUDA runtime headers (cuda_runtime_api.h) not found; decoding runs without CUDA graphs");
        return;
    };
    let abi = std::env::var("LIBTORCH_CXX11_ABI").unwrap_or_else(|_| "1".into());
    let built = cc::Build::new()
        .cpp(true)
        .std("c++17")
        .file("csrc/cuda_graph.cpp")
        .include(&include)
        .include(include.join("torch/csrc/api/include"))
        .include(&cuda)
        .define("_GLIBCXX_USE_CXX11_ABI", abi.as_str())
        .warnings(false)
        .try_compile("pwm_cuda_graph");
    match built {
        Ok(()) => {
            println!("cargo:rustc-link-lib=dylib=c10_cuda");
            println!("cargo:rustc-cfg=pwm_cuda_graphs");
        }
        Err(e) => println!("cargo:warning=csrc/cuda_graph.cpp did not compile ({e}); decoding runs without CUDA graphs"),
    }
}

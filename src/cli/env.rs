//! `pwm env`: what this binary runs on — libtorch version, CUDA, devices, MPI, threads.

use anyhow::Result;

fn libtorch_version() -> String {
    let lib = env!("PWM_LIBTORCH_LIB");
    // The torch wheel records its version next to the library directory.
    let version_py = std::path::Path::new(lib).join("../version.py");
    std::fs::read_to_string(&version_py)
        .ok()
        .and_then(|s| s.lines().find_map(|l| l.strip_prefix("__version__ = ").map(|v| v.trim_matches(['\'', '"']).to_string())))
        .unwrap_or_else(|| format!("2.11.0 (bound by tch {}, libtorch at {lib})", "0.24.0"))
}

/// Facts about the build and the machine, one per line.
pub fn report() -> Vec<(String, String)> {
    let cuda = tch::Cuda::is_available();
    let mut rows = vec![
        ("pwm".to_string(), crate::code_version().to_string()),
        ("libtorch".into(), libtorch_version()),
        ("libtorch dir (build)".into(), env!("PWM_LIBTORCH_LIB").into()),
        ("libtorch_cuda linked".into(), (env!("PWM_LINKED_CUDA") == "1").to_string()),
        ("cuda available".into(), cuda.to_string()),
        ("cuda devices".into(), if cuda { tch::Cuda::device_count().to_string() } else { "0".into() }),
        ("cudnn available".into(), tch::Cuda::cudnn_is_available().to_string()),
        ("cuda graphs (decode)".into(), crate::runtime::cuda_graph::CudaGraph::available().to_string()),
        ("fused CUDA kernels".into(), crate::runtime::fused_ops::compiled().to_string()),
        ("profiler (kineto)".into(), crate::observe::profiler::Profiler::available().to_string()),
        ("mpi".into(), crate::dist::mpi_status()),
        ("nccl".into(), crate::dist::nccl_status()),
        ("threads (intra-op)".into(), tch::get_num_threads().to_string()),
        ("cpu cores".into(), std::thread::available_parallelism().map(|n| n.get().to_string()).unwrap_or_default()),
    ];
    if cuda {
        rows.push(("device 0".into(), crate::runtime::cuda_device_name().unwrap_or_else(|| "unknown".into())));
    }
    rows
}

pub fn run(json: bool) -> Result<()> {
    let rows = report();
    if json {
        let map: serde_json::Map<String, serde_json::Value> = rows.into_iter().map(|(k, v)| (k, v.into())).collect();
        println!("{}", serde_json::to_string_pretty(&map)?);
    } else {
        for (k, v) in rows {
            println!("{k:<22} {v}");
        }
    }
    Ok(())
}

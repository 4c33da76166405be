//! Checks and benchmarks the communicator of however this process was launched.
//!
//! ```text
//! cargo run --release --features mpi --example dist_selftest -- collectives [--device cpu|cuda]
//! mpirun --allow-run-as-root -np 2 target/release/examples/dist_selftest collectives
//! target/release/examples/dist_selftest nccl            # one GPU: NCCL checks + stream-ordering proof
//! mpirun -np 2 target/release/examples/dist_selftest bench --device cuda --iters 20
//! ```
//! `collectives` runs `pwm::dist::check_collectives` on the communicator `from_environment_on`
//! picks (`--backend` overrides `dist.backend`); `bench` prints one JSON line per size on rank 0.

use anyhow::{bail, Result};
use clap::{Parser, Subcommand};
use pwm::config::{Backend, DistConfig};
use pwm::dist;
use tch::Device;

#[derive(Parser)]
struct Args {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Every collective on this launch, checked exactly.
    Collectives {
        #[arg(long, default_value = "cpu")]
        device: String,
        #[arg(long, default_value = "auto")]
        backend: Backend,
        #[arg(long, default_value_t = 60.0)]
        timeout_s: f64,
    },
    /// NCCL self-test on GPU 0 with one rank (no launcher needed).
    Nccl,
    /// All-reduce bandwidth (1 MiB to 1 GiB unless --sizes-mib is given).
    Bench {
        #[arg(long, default_value = "cpu")]
        device: String,
        #[arg(long, default_value = "auto")]
        backend: Backend,
        #[arg(long, default_value_t = 10)]
        iters: usize,
        /// Sizes in MiB, comma-separated.
        #[arg(long, value_delimiter = ',')]
        sizes_mib: Vec<usize>,
    },
}

/// `cuda:<local rank>` for `cuda`, as the engine selects it.
fn device(name: &str) -> Result<Device> {
    match name {
        "cpu" => Ok(Device::Cpu),
        "cuda" => Ok(Device::Cuda(dist::launcher_local_rank())),
        other => bail!("--device {other:?}: expected cpu or cuda"),
    }
}

fn main() -> Result<()> {
    match Args::parse().command {
        Cmd::Collectives { device: d, backend, timeout_s } => {
            let dev = device(&d)?;
            let comm = dist::from_environment_on(&DistConfig { backend, timeout_s, ..Default::default() }, dev)?;
            let msg = dist::check_collectives(comm.as_ref(), dev)?;
            println!("rank {} of {}: {msg}", comm.rank(), comm.world_size());
        }
        Cmd::Nccl => println!("{}", dist::nccl_self_test()?),
        Cmd::Bench { device: d, backend, iters, sizes_mib } => {
            let dev = device(&d)?;
            let comm = dist::from_environment_on(&DistConfig { backend, ..Default::default() }, dev)?;
            let sizes = if sizes_mib.is_empty() { dist::default_bench_sizes() } else { sizes_mib.iter().map(|m| m << 20).collect() };
            for rec in dist::bench_comm(comm.as_ref(), dev, &sizes, iters)? {
                if comm.rank() == 0 {
                    println!("{rec}");
                }
            }
        }
    }
    Ok(())
}

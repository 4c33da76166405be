//! Choosing the communicator from how the process was launched and `[dist]`.
//!
//! | launch                                   | `backend`       | device | communicator            |
//! |------------------------------------------|-----------------|--------|-------------------------|
//! | none (plain `pwm train`)                 | `auto`, `none`  | any    | [`SingleProcess`]       |
//! | none                                     | `nccl`          | CUDA   | NCCL, 1 rank            |
//! | `mpirun` / `srun` (any world size)       | `auto`, `nccl`  | CUDA   | NCCL, id sent over MPI  |
//! | `mpirun` / `srun`                        | `auto`, `mpi`   | CPU    | MPI                     |
//! | `mpirun` / `srun`                        | `mpi`           | CUDA   | MPI (staged via host)   |
//! | `PWM_RANK`/`PWM_WORLD_SIZE`… (no mpirun) | `auto`, `nccl`  | CUDA   | NCCL, id sent over TCP  |
//!
//! Everything else is a clear error: `none` with several ranks, `mpi` without a launcher (an
//! MPI singleton must spawn its own runtime daemon, which fails in many containers with an exit
//! from inside `MPI_Init`; `mpirun -np 1` is the reliable way to one MPI rank), `nccl` on a CPU device, a
//! `PWM_*` launch on a CPU device (CPU runs use mpirun), and any MPI launch of several ranks in a
//! binary built without the cargo feature `mpi`.

#[cfg(feature = "mpi")]
use super::MpiComm;
use super::{nccl_lib, Communicator, NcclComm, SingleProcess, TcpBootstrap};
use crate::config::{Backend, DistConfig};
use anyhow::{bail, Result};
use tch::Device;

fn first_env(keys: &[&str]) -> Option<usize> {
    keys.iter().find_map(|k| std::env::var(k).ok().and_then(|v| v.trim().parse().ok()))
}

/// Variables an MPI launcher sets: Open MPI's mpirun, MPICH/Hydra and Slurm PMI2 (`PMI_*`),
/// and an `srun` job step (with PMIx, `srun --mpi=pmix`, only the step variables say the size) (`SLURM_STEP_*`; not `SLURM_NTASKS`, which a
/// batch script's own shell has too).
const MPI_WORLD: &[&str] = &["OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "SLURM_STEP_NUM_TASKS"];
const MPI_RANK: &[&str] = &["OMPI_COMM_WORLD_RANK", "PMI_RANK", "PMIX_RANK"];
const LOCAL_RANK: &[&str] = &["OMPI_COMM_WORLD_LOCAL_RANK", "MPI_LOCALRANKID", "PMI_LOCAL_RANK", "SLURM_LOCALID", "PWM_LOCAL_RANK"];

/// World size announced by a launcher (`mpirun`, `srun`, or `PWM_WORLD_SIZE`), if any.
pub fn launcher_world_size() -> Option<usize> {
    first_env(MPI_WORLD).or_else(|| first_env(&["PWM_WORLD_SIZE"]))
}

/// This process's rank as announced by the launcher, if any.
pub fn launcher_rank() -> Option<usize> {
    let slurm_step = std::env::var_os("SLURM_STEP_ID").is_some();
    first_env(MPI_RANK).or_else(|| if slurm_step { first_env(&["SLURM_PROCID"]) } else { None }).or_else(|| first_env(&["PWM_RANK"]))
}

/// Rank within the node as announced by the launcher (0 without one). Known before any
/// communicator exists, so the caller can pick the GPU (`cuda:<local rank>`) it passes to
/// [`from_environment_on`]; under MPI it equals the communicator's `local_rank()`.
pub fn launcher_local_rank() -> usize {
    first_env(LOCAL_RANK).unwrap_or(0)
}

fn mpi_launched() -> bool {
    first_env(MPI_WORLD).is_some()
}

/// One line for `pwm env`.
pub fn mpi_status() -> String {
    let compiled = cfg!(feature = "mpi");
    let launched = launcher_world_size().map(|n| format!(", launched with world size {n}")).unwrap_or_default();
    format!("{}{launched}", if compiled { "compiled in (Open MPI)" } else { "not compiled in (cargo feature `mpi`)" })
}

/// One line for `pwm env`: the NCCL library NCCL collectives would use, or why there is none.
pub fn nccl_status() -> String {
    match nccl_lib::nccl() {
        Ok(lib) => format!("NCCL {} ({})", lib.version().unwrap_or_else(|e| format!("? ({e:#})")), lib.origin),
        Err(e) => format!("not available: {e:#}"),
    }
}

/// The communicator for a process whose tensors live on the CPU: [`from_environment_on`] with
/// `Device::Cpu` (MPI under a launcher, else single-process).
pub fn from_environment(cfg: &DistConfig) -> Result<Box<dyn Communicator>> {
    from_environment_on(cfg, Device::Cpu)
}

/// The communicator for this process (see the module doc for the rules).
///
/// `device` is the device this rank computes on; for `Device::Cuda(i)` an NCCL communicator
/// binds to GPU `i`, which should be `cuda:<launcher_local_rank()>`, the GPU the engine then
/// selects from `comm.local_rank()`. Collectives wait at most `cfg.timeout_s` seconds.
pub fn from_environment_on(cfg: &DistConfig, device: Device) -> Result<Box<dyn Communicator>> {
    let backend = cfg.backend;
    let gpu = match device {
        Device::Cuda(i) => Some(i),
        _ => None,
    };
    let world_hint = launcher_world_size().unwrap_or(1);
    if backend == Backend::Single {
        if world_hint > 1 {
            bail!("dist.backend = \"none\" but the launcher started {world_hint} ranks; use dist.backend = \"auto\" (or launch one process)");
        }
        return Ok(Box::new(SingleProcess));
    }
    if backend == Backend::Nccl && gpu.is_none() {
        bail!("dist.backend = \"nccl\" needs run.device = \"cuda\" (NCCL moves CUDA tensors); use \"mpi\" or \"auto\" on the CPU");
    }

    if !mpi_launched() {
        if let Some(boot) = TcpBootstrap::from_env()? {
            if backend == Backend::Mpi {
                bail!("dist.backend = \"mpi\" needs a launch by mpirun/srun, not PWM_RANK/PWM_WORLD_SIZE");
            }
            let Some(gpu) = gpu else {
                bail!("a launch by PWM_RANK/PWM_WORLD_SIZE runs every collective over NCCL and needs run.device = \"cuda\"; launch CPU runs with mpirun");
            };
            return Ok(Box::new(NcclComm::over_tcp(&boot, gpu, cfg.timeout_s)?));
        }
        match (backend, gpu) {
            (Backend::Auto, _) => return Ok(Box::new(SingleProcess)),
            (Backend::Nccl, Some(gpu)) => return Ok(Box::new(NcclComm::single(gpu, cfg.timeout_s)?)),
            (Backend::Mpi | Backend::Nccl | Backend::Single, _) => bail!("dist.backend = \"mpi\" needs a launch by mpirun or srun (for one rank: mpirun -np 1)"),
        }
    }
    with_mpi(cfg, gpu, world_hint)
}

/// The MPI-launched cases.
#[cfg(feature = "mpi")]
fn with_mpi(cfg: &DistConfig, gpu: Option<usize>, world_hint: usize) -> Result<Box<dyn Communicator>> {
    let mpi = MpiComm::init(cfg.timeout_s)?;
    if mpi_launched() && mpi.world_size() != world_hint {
        bail!(
            "the launcher announced {world_hint} ranks but MPI sees {} (under srun use --mpi=pmix, or start with mpirun)",
            mpi.world_size()
        );
    }
    match (cfg.backend, gpu) {
        (Backend::Auto | Backend::Nccl, Some(gpu)) => Ok(Box::new(NcclComm::over(Box::new(mpi), gpu, cfg.timeout_s)?)),
        _ => Ok(Box::new(mpi)),
    }
}

#[cfg(not(feature = "mpi"))]
fn with_mpi(cfg: &DistConfig, _gpu: Option<usize>, world_hint: usize) -> Result<Box<dyn Communicator>> {
    if world_hint == 1 && cfg.backend == Backend::Auto {
        // mpirun -np 1 of a binary without MPI: one process is what it is.
        return Ok(Box::new(SingleProcess));
    }
    bail!(
        "dist.backend = \"{}\" with a launcher world size of {world_hint}: this binary was built without MPI; rebuild with `cargo build --release --features mpi` (or launch with PWM_RANK/PWM_WORLD_SIZE on CUDA)",
        cfg.backend
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(backend: Backend) -> DistConfig {
        DistConfig { backend, timeout_s: 5.0, ..Default::default() }
    }

    /// These cases need no launcher variables; the test process has none (cargo does not
    /// run tests under mpirun).
    #[test]
    fn plain_launch_selection() {
        if launcher_world_size().is_some() {
            eprintln!("skipped: launched under a launcher");
            return;
        }
        assert_eq!(from_environment_on(&cfg(Backend::Auto), Device::Cpu).unwrap().backend(), "single");
        assert_eq!(from_environment_on(&cfg(Backend::Single), Device::Cpu).unwrap().backend(), "single");
        assert_eq!(from_environment_on(&cfg(Backend::Auto), Device::Cuda(0)).unwrap().backend(), "single");
        let e = from_environment_on(&cfg(Backend::Nccl), Device::Cpu).err().unwrap().to_string();
        assert!(e.contains("needs run.device"), "{e}");
    }

    #[test]
    fn local_rank_defaults_to_zero() {
        if first_env(LOCAL_RANK).is_none() {
            assert_eq!(launcher_local_rank(), 0);
        }
    }
}

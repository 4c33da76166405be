//! Choosing the communicator from how the process was launched.

use super::{Communicator, SingleProcess};
use crate::config::DistConfig;
use anyhow::{bail, Result};

/// World size announced by a launcher (Open MPI's `mpirun`, Slurm's `srun`), if any.
pub fn launcher_world_size() -> Option<usize> {
    ["OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "SLURM_NTASKS"]
        .iter()
        .find_map(|k| std::env::var(k).ok().and_then(|v| v.parse().ok()))
}

/// One line for `pwm env`.
pub fn mpi_status() -> String {
    let compiled = cfg!(feature = "mpi");
    let launched = launcher_world_size().map(|n| format!(", launched with world size {n}")).unwrap_or_default();
    format!("{}{launched}", if compiled { "compiled in (Open MPI)" } else { "not compiled in (cargo feature `mpi`)" })
}

/// The communicator for this process: single-process unless a launcher started several.
pub fn from_environment(cfg: &DistConfig) -> Result<Box<dyn Communicator>> {
    let world = launcher_world_size().unwrap_or(1);
    match (cfg.backend.as_str(), world) {
        ("none", _) | ("auto", 1) => Ok(Box::new(SingleProcess)),
        (backend, n) => bail!(
            "dist.backend = {backend:?} with world size {n}: this build has no multi-process back-end yet (build with the `mpi` feature)"
        ),
    }
}

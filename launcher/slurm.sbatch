#!/usr/bin/env bash
# Slurm batch template for `pwm train`: one process per GPU, inside the allocation.
#
#   cd <repo> && sbatch launcher/slurm.sbatch --config configs/paper/pretrain.toml [--set key=value]...
#   sbatch --nodes=4 launcher/slurm.sbatch --config ...      # command-line #SBATCH overrides
#
# Submit from the repository root (Slurm runs a copy of this script, so the repo is found through
# $SLURM_SUBMIT_DIR, or $PWM_ROOT when set). The binary is $PWM_BIN, default
# target/release/pwm, built with `cargo build --release --features mpi`.
#
# Launch: PWM_LAUNCH=srun (default) runs `srun --mpi=pmix` (Slurm and Open MPI need PMIx
# support; `srun --mpi=list` shows what this cluster has). PWM_LAUNCH=mpirun runs Open MPI's
# mpirun inside the allocation instead (it reads the node list from Slurm), with the same
# placement as launcher/mpirun-hosts.
# GPUs: every task must see all GPUs of its node (rank r takes GPU <local rank>), so no
# --gpus-per-task / --gpu-bind here.
# Preemption: Slurm sends SIGUSR1 to every rank 300 s before the time limit; pwm then saves a
# checkpoint at the next step boundary and exits, and --requeue restarts the job, which resumes
# from the newest checkpoint in its run directory (same command line).
#SBATCH --job-name=pwm
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=8
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=12
#SBATCH --time=48:00:00
#SBATCH --signal=USR1@300
#SBATCH --requeue
#SBATCH --output=%x-%j.out
set -euo pipefail

ROOT="${PWM_ROOT:-${SLURM_SUBMIT_DIR:-$(pwd)}}"
cd "$ROOT"
BIN="${PWM_BIN:-$ROOT/target/release/pwm}"
if [ ! -x "$BIN" ]; then
  echo "slurm.sbatch: no binary at $BIN (build with 'cargo build --release --features mpi', or set PWM_BIN)" >&2
  exit 2
fi
PER_NODE="${SLURM_NTASKS_PER_NODE:-1}"
PER_NODE="${PER_NODE%%(*}" # Slurm may write "8(x2)"
echo "slurm.sbatch: job ${SLURM_JOB_ID:-?} on ${SLURM_JOB_NUM_NODES:-?} node(s), ${SLURM_NTASKS:-?} ranks, launcher ${PWM_LAUNCH:-srun}" >&2

case "${PWM_LAUNCH:-srun}" in
  srun)
    # --kill-on-bad-exit: one failed rank ends the step at once instead of at dist.timeout_s.
    exec srun --mpi=pmix --kill-on-bad-exit=1 --cpu-bind=none "$BIN" train "$@"
    ;;
  mpirun)
    ROOTFLAG=(); [ "$(id -u)" -eq 0 ] && ROOTFLAG=(--allow-run-as-root)
    XS=()
    while IFS= read -r v; do XS+=(-x "$v"); done < <(compgen -e | grep -E '^(NCCL_|PWM_|UCX_|OMP_|LD_LIBRARY_PATH$|PATH$|RUST_LOG$)' || true)
    exec mpirun "${ROOTFLAG[@]}" -np "${SLURM_NTASKS:?}" --map-by "ppr:${PER_NODE}:node" --bind-to none "${XS[@]}" "$BIN" train "$@"
    ;;
  *)
    echo "slurm.sbatch: PWM_LAUNCH=${PWM_LAUNCH} (expected srun or mpirun)" >&2
    exit 2
    ;;
esac

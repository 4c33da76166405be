#!/usr/bin/env bash
# GPU smoke test: pwm sees CUDA; the engine test model trains in bf16 on CUDA and tracks the
# fp32 CPU loss curve of the same config. Results land in $OUT.
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/env.sh
$PWM env | tee "$OUT/env.txt"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee -a "$OUT/env.txt"
for dev in cuda cpu; do
  prec=$([ $dev = cuda ] && echo bf16 || echo fp32)
  $PWM train --config configs/debug/engine.toml --run-dir /tmp/smoke-$dev \
    --set run.device=$dev --set run.precision=$prec --set logging.progress=false 2>&1 | tail -3
  cp /tmp/smoke-$dev/metrics.jsonl "$OUT/smoke-$dev.jsonl"
done
python - "$OUT" <<'PY'
import json, sys
out = sys.argv[1]
cur = lambda f: [json.loads(l)["loss"] for l in open(f"{out}/{f}")]
g, c = cur("smoke-cuda.jsonl"), cur("smoke-cpu.jsonl")
d = max(abs(a - b) for a, b in zip(g, c))
print(f"engine LM loss: cuda bf16 final {g[-1]:.4f}, cpu fp32 final {c[-1]:.4f}, max |diff| over logged steps {d:.4f}")
PY
# NCCL on libtorch's stream, world size 1: equals the CPU/MPI result and is ordered after the
# kernels that produced the tensor.
if [ -x .device/dist_selftest ]; then
  .device/dist_selftest nccl 2>&1 | tee "$OUT/nccl.txt"
  .device/dist_selftest collectives --backend nccl --device cuda 2>&1 | tail -5 | tee -a "$OUT/nccl.txt"
  .device/dist_selftest bench --backend nccl --device cuda 2>&1 | tail -12 | tee "$OUT/comm_bench.jsonl"
fi

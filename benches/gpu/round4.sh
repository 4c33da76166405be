#!/usr/bin/env bash
# One device call for what no lease has measured yet (issue 19 items 2-5, issue 16 item 5), in
# order of what must not be lost if the call is cut short:
#   A. the NCCL and fused-kernel GPU tests; the fine-tuning step fused / unfused / prefix
#      attention (what decides the defaults); the kernel and attention A/Bs; gradient reduction
#      during backward; the eager PyTorch step for the same shapes; the checkpoint stall. Every
#      step is capped to the time the call has left (TOTAL_S), so a short lease keeps the first;
#   B. the small GPU study grid with the rest of the call (resumable: every finished cell's
#      result.json comes back in study.tgz).
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/fused_ops", ".device/dist_selftest", ".device/shards"]> bash benches/gpu/round4.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
# NCCL on one GPU, with the stream-ordering proofs (default stream and the communication stream
# of the deferred bucket reductions).
[ -x .device/dist_selftest ] && { timeout 60 .device/dist_selftest nccl 2>&1 | tail -12 | tee "$OUT/nccl_selftest.txt"; }
[ -x .device/fused_ops ] && { timeout 60 .device/fused_ops --nocapture 2>&1 | tail -25 | tee "$OUT/fused_test.txt"; }
run 60 "$PWM" bench train --device cuda --size paper --steps 10
run 60 "$PWM" bench train --device cuda --size paper --steps 10 --unfused
run 60 "$PWM" bench train --device cuda --size paper --steps 10 --attention prefix
run 60 "$PWM" bench fused --device cuda
run 60 "$PWM" bench attention --device cuda
run 60 "$PWM" bench train --device cuda --size paper --steps 10 --grad-reduce overlap
run 90 "$PYTHON" benches/reference/pwm_reference.py train --device cuda --size paper --commit "$COMMIT"
run 60 "$PWM" bench train --device cuda --size paper --steps 3 --profile /tmp/pwm-profile
# Two async saves (the first pins its buffers) and one sync save, about 38 s each on a lease's disk.
run 150 "$PWM" bench checkpoint --device cuda --size paper --steps 1
LEFT=$((TOTAL - (SECONDS - START) - 25))
echo "== study with ${LEFT} s left" | tee -a "$OUT/logs.txt"
if [ "$LEFT" -gt 60 ]; then
  S=/tmp/pwm-study
  timeout --kill-after=5 "$LEFT" "$PWM" study configs/study/grids/gpu.toml --out "$S" \
    --set study.shards=.device/shards/study --set study.eval_shards=.device/shards/study-anticipation >"$OUT/study-log.txt" 2>&1
  echo "study exit $?" >>"$OUT/study-log.txt"
  pack_study "$S"
fi
ls -la "$OUT"

#!/usr/bin/env bash
# The session's final call: the bounded forward through wgmma on sm_90 (PWM_BOUNDED_WGMMA_FWD=0:
# mma.sync), the 32-row warps only on grids of four waves, the kernels in their own files. The
# bounded GPU test in all modes first (when it fails, PWM_BOUNDED_WGMMA_FWD=0 from there on); the
# fine-tuning step against the strongest PyTorch anchor in the same call; then the A/B, planning,
# forecasting and pretraining.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/bounded_attention"]> TOTAL_S=590 bash benches/gpu/round46.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
REF=benches/reference/pwm_reference.py
gpu_test bounded_attention 100 16
if ! grep -q "test result: ok" "$OUT/bounded_attention.txt" 2>/dev/null; then
  echo "== the bounded test did not pass: PWM_BOUNDED_WGMMA_FWD=0 from here on" | tee -a "$OUT/logs.txt"
  export PWM_BOUNDED_WGMMA_FWD=0
fi
TRAIN=(bench train --device cuda --size paper --steps 10)
run 30 "$PWM" "${TRAIN[@]}"
run 210 "$PYTHON" $REF train --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
run 30 "$PWM" "${TRAIN[@]}"
ATT=(bench attention --device cuda --size paper)
run 40 "$PWM" "${ATT[@]}"
run 40 env PWM_BOUNDED_WGMMA_FWD=0 "$PWM" "${ATT[@]}"
run 35 "$PWM" bench plan --device cuda --size paper --batch 1
run 25 "$PWM" bench forecast --device cuda --size paper
run 30 env PWM_BOUNDED_WGMMA_FWD=0 "$PWM" "${TRAIN[@]}"
run 35 "$PWM" bench pretrain --device cuda --size paper --steps 10
ls -la "$OUT"

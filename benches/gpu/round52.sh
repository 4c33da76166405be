#!/usr/bin/env bash
# The fourteenth session's first call: the fused cross-entropy's per-row GPU test with its fix
# (round 51 stopped on the test's own bug) and the bounded test's twelfth mode (the exact
# default); then both training steps with the fused cross-entropy against PWM_FUSED_CE=0 (the
# forward overlap now off by default). No anchors: they are round 51's, the next call repeats them.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/bounded_attention", ".device/fused_ops"]> TOTAL_S=240 bash benches/gpu/round52.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
gpu_test fused_ops 60 40
gpu_test bounded_attention 60 8
if ! grep -q "test result: ok" "$OUT/fused_ops.txt" 2>/dev/null; then
  echo "== the fused-op tests did not pass: PWM_FUSED_CE=0 from here on" | tee -a "$OUT/logs.txt"
  export PWM_FUSED_CE=0
fi
TRAIN=(bench train --device cuda --size paper --steps 10)
PRETRAIN=(bench pretrain --device cuda --size paper --steps 10)
run 30 env PWM_FUSED_CE=1 "$PWM" "${TRAIN[@]}"
run 30 env PWM_FUSED_CE=0 "$PWM" "${TRAIN[@]}"
run 30 env PWM_FUSED_CE=1 "$PWM" "${PRETRAIN[@]}"
run 30 env PWM_FUSED_CE=0 "$PWM" "${PRETRAIN[@]}"
run 30 env PWM_FUSED_CE=1 "$PWM" "${TRAIN[@]}"
ls -la "$OUT"

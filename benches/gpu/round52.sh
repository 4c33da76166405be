#!/usr/bin/env bash
# The fourteenth session's first call: the fused cross-entropy's per-row GPU test with its fix
# (round 51 stopped on the test's own bug), the bounded test's twelfth mode (the exact
# default) and the new test of the optimizer step beside the next forward
# (tests/optimizer_overlap.rs); then both training steps with the fused cross-entropy against
# PWM_FUSED_CE=0, and with the optimizer beside the next forward (PWM_OPTIMIZER_OVERLAP=1) on
# 24, 40 and 66 multiprocessors. Each step line carries the per-step (synchronised) time and
# the back-to-back one, which is where the overlap shows. No anchors: the next call has them.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/bounded_attention", ".device/fused_ops", ".device/optimizer_overlap"]> TOTAL_S=300 bash benches/gpu/round52.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
gpu_test fused_ops 60 40
gpu_test optimizer_overlap 60 12
gpu_test bounded_attention 60 8
CE=1
if ! grep -q "test result: ok" "$OUT/fused_ops.txt" 2>/dev/null; then
  echo "== the fused-op tests did not pass: PWM_FUSED_CE=0 from here on" | tee -a "$OUT/logs.txt"
  CE=0
fi
OV=1
if ! grep -q "test result: ok" "$OUT/optimizer_overlap.txt" 2>/dev/null; then
  echo "== the optimizer overlap test did not pass: PWM_OPTIMIZER_OVERLAP=0 from here on" | tee -a "$OUT/logs.txt"
  OV=0
fi
TRAIN=(bench train --device cuda --size paper --steps 10)
PRETRAIN=(bench pretrain --device cuda --size paper --steps 10)
run 30 env PWM_FUSED_CE=$CE PWM_OPTIMIZER_OVERLAP=0 "$PWM" "${TRAIN[@]}"
run 30 env PWM_FUSED_CE=0 PWM_OPTIMIZER_OVERLAP=0 "$PWM" "${TRAIN[@]}"
for sms in 40 24 66; do
  run 30 env PWM_FUSED_CE=$CE PWM_OPTIMIZER_OVERLAP=$OV PWM_OPTIMIZER_OVERLAP_SMS=$sms "$PWM" "${TRAIN[@]}"
done
run 30 env PWM_FUSED_CE=$CE PWM_OPTIMIZER_OVERLAP=0 "$PWM" "${PRETRAIN[@]}"
run 30 env PWM_FUSED_CE=0 PWM_OPTIMIZER_OVERLAP=0 "$PWM" "${PRETRAIN[@]}"
for sms in 40 24; do
  run 30 env PWM_FUSED_CE=$CE PWM_OPTIMIZER_OVERLAP=$OV PWM_OPTIMIZER_OVERLAP_SMS=$sms "$PWM" "${PRETRAIN[@]}"
done
# Where the overlapped step's time goes (kernels of both streams, the gaps).
PWM_FUSED_CE=$CE PWM_OPTIMIZER_OVERLAP=$OV profile_train 40
ls -la "$OUT"

#!/usr/bin/env bash
# The fourteenth session's first call, with its anchors (one call: the session's device time
# allows few): the fused cross-entropy's per-row GPU test with its fix (round 51 stopped on the
# test's own bug), the new test of the optimizer step beside the next forward
# (tests/optimizer_overlap.rs); then both training steps with the fused cross-entropy against
# PWM_FUSED_CE=0, and with the optimizer beside the next forward (PWM_OPTIMIZER_OVERLAP=1) on 40
# and 24 multiprocessors, the strongest PyTorch anchors (sparse logits + torch.compile +
# FlexAttention) in the same call, planning and forecasting between them. Each step line carries
# the per-step (synchronised) time and the back-to-back one, which is where the overlap shows.
# Every setting is named on its line, so the lines do not depend on this binary's defaults.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/fused_ops", ".device/optimizer_overlap"]> TOTAL_S=570 bash benches/gpu/round52.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
REF=benches/reference/pwm_reference.py
gpu_test fused_ops 50 40
gpu_test optimizer_overlap 40 12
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
NEW=(env PWM_FUSED_CE=$CE PWM_OPTIMIZER_OVERLAP=$OV PWM_OPTIMIZER_OVERLAP_SMS=40)
run 30 "${NEW[@]}" "$PWM" "${TRAIN[@]}"
run 30 env PWM_FUSED_CE=$CE PWM_OPTIMIZER_OVERLAP=0 "$PWM" "${TRAIN[@]}"
run 30 env PWM_FUSED_CE=0 PWM_OPTIMIZER_OVERLAP=0 "$PWM" "${TRAIN[@]}"
run 30 env PWM_FUSED_CE=$CE PWM_OPTIMIZER_OVERLAP=$OV PWM_OPTIMIZER_OVERLAP_SMS=24 "$PWM" "${TRAIN[@]}"
run 200 "$PYTHON" $REF train --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
run 30 "${NEW[@]}" "$PWM" "${TRAIN[@]}"
run 30 "${NEW[@]}" "$PWM" bench plan --device cuda --size paper --batch 1
run 20 "${NEW[@]}" "$PWM" bench forecast --device cuda --size paper
run 30 "${NEW[@]}" "$PWM" "${PRETRAIN[@]}"
run 30 env PWM_FUSED_CE=$CE PWM_OPTIMIZER_OVERLAP=0 "$PWM" "${PRETRAIN[@]}"
run 200 "$PYTHON" $REF pretrain --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
run 30 "${NEW[@]}" "$PWM" "${PRETRAIN[@]}"
run 30 env PWM_FUSED_CE=0 PWM_OPTIMIZER_OVERLAP=0 "$PWM" "${PRETRAIN[@]}"
# Where the overlapped step's time goes (kernels of both streams, the gaps), if time is left.
PWM_FUSED_CE=$CE PWM_OPTIMIZER_OVERLAP=$OV profile_train 40
ls -la "$OUT"

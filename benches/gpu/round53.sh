#!/usr/bin/env bash
# The fourteenth session's measurement against the strongest PyTorch anchors (sparse logits +
# torch.compile + FlexAttention), everything in one call: the GPU tests of this binary first,
# then both training steps with this binary's defaults (the fused cross-entropy and, where round
# 52 measured it faster, the optimizer beside the next forward) and with round 51's
# configuration (PWM_FUSED_CE=0 PWM_OPTIMIZER_OVERLAP=0), the anchors in the same call (each
# line with its per-step and back-to-back times), planning and forecasting between them.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/fused_ops", ".device/optimizer_overlap"]> TOTAL_S=570 bash benches/gpu/round53.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
REF=benches/reference/pwm_reference.py
gpu_test fused_ops 50 6
gpu_test optimizer_overlap 40 6
TRAIN=(bench train --device cuda --size paper --steps 10)
PRETRAIN=(bench pretrain --device cuda --size paper --steps 10)
run 30 "$PWM" "${TRAIN[@]}"
run 30 env PWM_FUSED_CE=0 PWM_OPTIMIZER_OVERLAP=0 "$PWM" "${TRAIN[@]}"
run 240 "$PYTHON" $REF train --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
run 30 "$PWM" "${TRAIN[@]}"
run 30 "$PWM" bench plan --device cuda --size paper --batch 1
run 20 "$PWM" bench forecast --device cuda --size paper
run 30 "$PWM" "${PRETRAIN[@]}"
run 240 "$PYTHON" $REF pretrain --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
run 30 "$PWM" "${PRETRAIN[@]}"
run 30 env PWM_FUSED_CE=0 PWM_OPTIMIZER_OVERLAP=0 "$PWM" "${PRETRAIN[@]}"
ls -la "$OUT"

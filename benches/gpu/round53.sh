#!/usr/bin/env bash
# The fourteenth session's second call, on the binary with the fused cross-entropy on by default
# (its GPU test passed in round 52): the GPU tests first, then both training steps with this
# binary's defaults, with the optimizer beside the next forward (PWM_OPTIMIZER_OVERLAP=1) on 40,
# 66 and 100 multiprocessors and with round 51's configuration (PWM_FUSED_CE=0), the strongest
# PyTorch anchors (sparse logits + torch.compile + FlexAttention) in the same call, planning and
# forecasting; last, the trainer itself on the GPU with optim.overlap_next_forward off, on, and
# on with a resume halfway (benches/gpu/trainer_overlap.sh: the logged losses compared).
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/fused_ops", ".device/optimizer_overlap"]> TOTAL_S=560 bash benches/gpu/round53.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
REF=benches/reference/pwm_reference.py
gpu_test fused_ops 50 6
gpu_test optimizer_overlap 40 6
TRAIN=(bench train --device cuda --size paper --steps 10)
PRETRAIN=(bench pretrain --device cuda --size paper --steps 10)
OV=(env PWM_OPTIMIZER_OVERLAP=1)
run 30 "$PWM" "${TRAIN[@]}"
for sms in 40 66 100; do run 30 "${OV[@]}" PWM_OPTIMIZER_OVERLAP_SMS=$sms "$PWM" "${TRAIN[@]}"; done
run 30 env PWM_FUSED_CE=0 "$PWM" "${TRAIN[@]}"
run 200 "$PYTHON" $REF train --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
run 30 "$PWM" "${TRAIN[@]}"
run 30 "${OV[@]}" PWM_OPTIMIZER_OVERLAP_SMS=40 "$PWM" "${TRAIN[@]}"
run 30 "$PWM" "${PRETRAIN[@]}"
for sms in 40 66 100; do run 30 "${OV[@]}" PWM_OPTIMIZER_OVERLAP_SMS=$sms "$PWM" "${PRETRAIN[@]}"; done
run 30 env PWM_FUSED_CE=0 "$PWM" "${PRETRAIN[@]}"
run 200 "$PYTHON" $REF pretrain --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
run 30 "$PWM" "${PRETRAIN[@]}"
run 30 "${OV[@]}" PWM_OPTIMIZER_OVERLAP_SMS=40 "$PWM" "${PRETRAIN[@]}"
run 30 "$PWM" bench plan --device cuda --size paper --batch 1
run 20 "$PWM" bench forecast --device cuda --size paper
[ "$(left)" -gt 40 ] && timeout "$(left)" bash benches/gpu/trainer_overlap.sh > "$OUT/trainer_overlap.txt" 2>&1
ls -la "$OUT"

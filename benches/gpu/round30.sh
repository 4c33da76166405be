#!/usr/bin/env bash
# The session's anchor call: the fine-tuning and pretraining steps with this session's defaults
# (rounds 28-29) against the strongest PyTorch anchors (sparse logits + torch.compile +
# FlexAttention) in the same call, pwm before and after each anchor; planning and forecasting.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm"]> TOTAL_S=585 bash benches/gpu/round30.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
REF=benches/reference/pwm_reference.py
TRAIN=(bench train --device cuda --size paper --steps 10)
PRETRAIN=(bench pretrain --device cuda --size paper --steps 10)
run 60 "$PWM" "${TRAIN[@]}"
run 210 "$PYTHON" $REF train --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
run 60 "$PWM" "${TRAIN[@]}"
run 60 "$PWM" "${PRETRAIN[@]}"
run 210 "$PYTHON" $REF pretrain --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
run 60 "$PWM" "${PRETRAIN[@]}"
run 35 "$PWM" bench plan --device cuda --size paper --batch 1
run 35 "$PWM" bench forecast --device cuda --size paper
ls -la "$OUT"

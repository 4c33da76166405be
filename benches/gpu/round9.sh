#!/usr/bin/env bash
# One device call after round 8 made the bounded kernel the default: the kernel's GPU tests
# (fp32 references, both load paths, strided inputs, the model), one layer against the masked
# SDPA, the fine-tuning and pretraining steps with the default (bounded) and with the mask, and
# the strongest PyTorch anchors rerun in the same call (sparse logits + torch.compile +
# FlexAttention for both), then the bounded step's profile.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/bounded_attention", ".device/fused_ops"]> bash benches/gpu/round9.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
REF=benches/reference/pwm_reference.py
gpu_test bounded_attention 120 12
run 60 "$PWM" bench attention --device cuda --size paper
run 60 "$PWM" bench train --device cuda --size paper --steps 10
run 60 "$PWM" bench train --device cuda --size paper --steps 10 --attention mask
run 60 "$PWM" bench pretrain --device cuda --size paper --steps 5
run 60 "$PWM" bench pretrain --device cuda --size paper --steps 5 --attention mask
run 200 "$PYTHON" $REF train --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
run 60 "$PWM" bench train --device cuda --size paper --steps 3 --profile /tmp/pwm-profile
run 200 "$PYTHON" $REF pretrain --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
ls -la "$OUT"

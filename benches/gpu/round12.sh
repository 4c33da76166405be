#!/usr/bin/env bash
# The planning half of round 11 again (its plan runs failed: the async token read used
# `_copy_from`, which CUDA tensors do not implement), now reading tokens with a non-blocking copy
# and a stream marker: planning with the reworked decode kernel and packed q|k|v (the
# defaults), with the masked SDPA (PWM_DECODE_KERNEL=0), and round 10's binary in the same call
# when carried (.device/pwm-r10); planning's profile with the operators behind its kernels; and
# the pretraining step against its strongest PyTorch anchor on the same card.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/pwm-r10"]> bash benches/gpu/round12.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
REF=benches/reference/pwm_reference.py
run 60 "$PWM" bench plan --device cuda --size paper --batch 16
run 60 env PWM_DECODE_KERNEL=0 "$PWM" bench plan --device cuda --size paper --batch 1
[ -x .device/pwm-r10 ] && run 60 env PWM_DECODE_KERNEL=1 .device/pwm-r10 bench plan --device cuda --size paper --batch 1
run 60 "$PWM" bench plan --device cuda --size paper --batch 1 --steps 3 --profile /tmp/pwm-plan-profile
T=/tmp/pwm-plan-profile/plan-plan.trace.json
[ -f "$T" ] && "$PYTHON" benches/gpu/trace_ops.py "$T" --top 40 > "$OUT/trace_plan.jsonl"
run 60 "$PWM" bench pretrain --device cuda --size paper --steps 10
[ -z "${NO_ANCHOR:-}" ] && run 200 "$PYTHON" $REF pretrain --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
ls -la "$OUT"

#!/usr/bin/env bash
# After round 12 (written when the session's device time ran out; not run yet): the GPU tests of
# the fused decode q/k/v kernel (packed projection in, q out, k and v written straight into the
# KV cache; opt-in with PWM_DECODE_QKV=1 until these pass) and of a packed model's decoder steps;
# planning and forecasting with it and without it, with the decode kernel kept for steps of 2
# rows or more (text tokens on cuDNN's SDPA), with the masked SDPA everywhere
# (PWM_DECODE_KERNEL=0), and round 10's binary in the same call when carried; planning's profile.
# If the tests pass and PWM_DECODE_QKV=1 plans faster, make it the default
# (`fused_ops::qkv_decode_enabled`) and drop the switch here and in benches/record.py.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/fused_ops", ".device/decode_attention", ".device/pwm-r10"]> bash benches/gpu/round13.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
gpu_test decode_attention 60 12
gpu_test fused_ops 90 12
run 60 env PWM_DECODE_QKV=1 "$PWM" bench plan --device cuda --size paper --batch 1
run 60 "$PWM" bench plan --device cuda --size paper --batch 1
run 60 env PWM_DECODE_KERNEL=0 "$PWM" bench plan --device cuda --size paper --batch 1
[ -x .device/pwm-r10 ] && run 60 env PWM_DECODE_KERNEL=1 .device/pwm-r10 bench plan --device cuda --size paper --batch 1
run 45 env PWM_DECODE_QKV=1 "$PWM" bench forecast --device cuda --size paper
run 45 "$PWM" bench forecast --device cuda --size paper
run 60 env PWM_DECODE_QKV=1 "$PWM" bench plan --device cuda --size paper --batch 1 --steps 3 --profile /tmp/pwm-plan-profile
T=/tmp/pwm-plan-profile/plan-plan.trace.json
[ -f "$T" ] && "$PYTHON" benches/gpu/trace_ops.py "$T" --top 30 > "$OUT/trace_plan.jsonl"
ls -la "$OUT"

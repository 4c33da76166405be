#!/usr/bin/env bash
# One device call after round 10, most wanted first (the capped runner skips what the call has
# no time left for): the GPU tests of the reworked decode kernel (all loads issued up front, the
# merge reading the split statistics from shared memory) and of the qk kernel reading a packed
# q|k|v projection in place; planning and forecasting with both (the defaults now) against the
# masked SDPA (PWM_DECODE_KERNEL=0, packing still on) and against round 10's binary in the same
# call when it is carried (.device/pwm-r10, its decode kernel switched on); planning's profile
# with the operators behind its kernels (benches/gpu/trace_ops.py); a training step to show the
# qk kernel's change cost nothing there; the strongest PyTorch anchor last (same card).
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/fused_ops", ".device/decode_attention", ".device/pwm-r10"]> bash benches/gpu/round11.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
REF=benches/reference/pwm_reference.py
gpu_test decode_attention 60 20
gpu_test fused_ops 90 30
run 60 "$PWM" bench plan --device cuda --size paper --batch 16
run 60 env PWM_DECODE_KERNEL=0 "$PWM" bench plan --device cuda --size paper --batch 16
[ -x .device/pwm-r10 ] && run 60 env PWM_DECODE_KERNEL=1 .device/pwm-r10 bench plan --device cuda --size paper --batch 16
run 45 "$PWM" bench forecast --device cuda --size paper
run 45 env PWM_DECODE_KERNEL=0 "$PWM" bench forecast --device cuda --size paper
[ -x .device/pwm-r10 ] && run 45 env PWM_DECODE_KERNEL=1 .device/pwm-r10 bench forecast --device cuda --size paper
run 60 "$PWM" bench plan --device cuda --size paper --batch 1 --steps 3 --profile /tmp/pwm-plan-profile
T=/tmp/pwm-plan-profile/plan-plan.trace.json
[ -f "$T" ] && "$PYTHON" benches/gpu/trace_ops.py "$T" --top 40 > "$OUT/trace_plan.jsonl"
run 60 "$PWM" bench train --device cuda --size paper --steps 10
# NO_ANCHOR=1 leaves the anchor out where the call has too little device time for it (145 s).
[ -z "${NO_ANCHOR:-}" ] && run 200 "$PYTHON" $REF train --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
ls -la "$OUT"

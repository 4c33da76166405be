#!/usr/bin/env bash
# Round 14 left two questions: PWM_DECODE_QKV=1 took no effect (the profile showed no
# qkv_decode kernel, and the two qk kernels and index_copy at every step), and planning's
# answer and frame phases were ~5 and ~3 ms slower than round 12's binary (3d394fe) measured
# on an H200, while round 10's binary measured the same as then. So: the GPU tests (the
# decode test now asserts the kernel is taken; the run's stderr says why a step declines it),
# then HEAD against round 12's binary (.device/pwm-r12, built at 3d394fe) in one call,
# planning with each opt-in, forecasting, and both binaries' planning profiles by kernel.
#   benches/gpu/prepare.sh && <build 3d394fe's pwm into .device/pwm-r12> && <device run, carry
#   [".device/pwm", ".device/fused_ops", ".device/decode_attention", ".device/pwm-r12"]> bash benches/gpu/round15.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
PLAN=(bench plan --device cuda --size paper --batch 1)
gpu_test decode_attention 60 14
gpu_test fused_ops 90 20
[ -x .device/pwm-r12 ] && run 50 .device/pwm-r12 "${PLAN[@]}"
run 50 "$PWM" "${PLAN[@]}"
run 50 env PWM_DECODE_QKV=1 "$PWM" "${PLAN[@]}"
run 50 env PWM_RESIDUAL_NORM=1 "$PWM" "${PLAN[@]}"
run 50 env PWM_DECODE_QKV=1 PWM_RESIDUAL_NORM=1 "$PWM" "${PLAN[@]}"
run 40 "$PWM" bench forecast --device cuda --size paper
[ -x .device/pwm-r12 ] && run 40 .device/pwm-r12 bench forecast --device cuda --size paper
profile() { local name="$1"; shift; rm -rf /tmp/prof; run 60 "$@" "${PLAN[@]}" --steps 3 --profile /tmp/prof
  [ -f /tmp/prof/plan-plan.trace.json ] && "$PYTHON" benches/gpu/trace_ops.py /tmp/prof/plan-plan.trace.json --top 40 > "$OUT/trace_$name.jsonl"; }
profile head "$PWM"
[ -x .device/pwm-r12 ] && profile r12 .device/pwm-r12
[ -x .device/pwm-r12 ] && run 50 .device/pwm-r12 "${PLAN[@]}"
run 50 "$PWM" "${PLAN[@]}"
ls -la "$OUT"

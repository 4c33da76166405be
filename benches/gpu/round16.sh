#!/usr/bin/env bash
# Round 15 found why the inference packing measured nothing since round 12: the no-gradient
# test read the stacked view's requires_grad (set by as_strided even under no_grad), so every
# layer ran separate GEMMs and the fused decode q/k/v kernel (which reads the packed columns)
# never ran. With that fixed: the decode test (asserts the kernel is taken), then planning with
# HEAD's default (q|k|v|fc1 packed), fc1 apart, each opt-in and both, against round 12's binary
# (.device/pwm-r12, 3d394fe) in the same call; forecasting; the planning profile with both.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/decode_attention", ".device/pwm-r12"]> bash benches/gpu/round16.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
PLAN=(bench plan --device cuda --size paper --batch 1)
FORECAST=(bench forecast --device cuda --size paper)
BOTH=(PWM_DECODE_QKV=1 PWM_RESIDUAL_NORM=1)
gpu_test decode_attention 60 30
[ -x .device/pwm-r12 ] && run 50 .device/pwm-r12 "${PLAN[@]}"
run 50 "$PWM" "${PLAN[@]}"
run 50 env PWM_PACK_MLP=0 "$PWM" "${PLAN[@]}"
run 50 env PWM_DECODE_QKV=1 "$PWM" "${PLAN[@]}"
run 50 env PWM_RESIDUAL_NORM=1 "$PWM" "${PLAN[@]}"
run 50 env "${BOTH[@]}" "$PWM" "${PLAN[@]}"
[ -x .device/pwm-r12 ] && run 40 .device/pwm-r12 "${FORECAST[@]}"
run 40 "$PWM" "${FORECAST[@]}"
run 40 env "${BOTH[@]}" "$PWM" "${FORECAST[@]}"
run 40 env PWM_PACK_MLP=0 "$PWM" "${FORECAST[@]}"
rm -rf /tmp/prof; run 60 env "${BOTH[@]}" "$PWM" "${PLAN[@]}" --steps 3 --profile /tmp/prof
[ -f /tmp/prof/plan-plan.trace.json ] && "$PYTHON" benches/gpu/trace_ops.py /tmp/prof/plan-plan.trace.json --top 40 > "$OUT/trace_plan.jsonl"
run 50 env "${BOTH[@]}" "$PWM" "${PLAN[@]}"
[ -x .device/pwm-r12 ] && run 50 .device/pwm-r12 "${PLAN[@]}"
run 50 "$PWM" "${PLAN[@]}"
ls -la "$OUT"

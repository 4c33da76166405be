#!/usr/bin/env bash
# Round 13's measurements (not run: the device refused every start) plus the packed block
# inputs: q|k|v|fc1 as one GEMM a layer (default; PWM_PACK_MLP=0 keeps fc1 apart), with the
# fused decode q/k/v kernel reading its q|k|v columns in place. First the GPU tests of that
# kernel (contiguous and row-strided q|k|v) and of a packed model's decoder steps; then
# planning and forecasting: default, fc1 apart, the fused decode q/k/v (PWM_DECODE_QKV=1), the
# masked SDPA everywhere (PWM_DECODE_KERNEL=0), round 10's binary when carried; the profile.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/fused_ops", ".device/decode_attention", ".device/pwm-r10"]> bash benches/gpu/round14.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
PLAN=(bench plan --device cuda --size paper --batch 1)
gpu_test decode_attention 60 12
gpu_test fused_ops 90 14
run 50 "$PWM" "${PLAN[@]}"
run 50 env PWM_DECODE_QKV=1 "$PWM" "${PLAN[@]}"
run 50 env PWM_PACK_MLP=0 "$PWM" "${PLAN[@]}"
run 50 env PWM_DECODE_KERNEL=0 "$PWM" "${PLAN[@]}"
[ -x .device/pwm-r10 ] && run 50 env PWM_DECODE_KERNEL=1 .device/pwm-r10 "${PLAN[@]}"
run 40 "$PWM" bench forecast --device cuda --size paper
run 40 env PWM_DECODE_QKV=1 "$PWM" bench forecast --device cuda --size paper
run 40 env PWM_PACK_MLP=0 "$PWM" bench forecast --device cuda --size paper
run 60 env PWM_DECODE_QKV=1 "$PWM" "${PLAN[@]}" --steps 3 --profile /tmp/pwm-plan-profile
T=/tmp/pwm-plan-profile/plan-plan.trace.json
[ -f "$T" ] && "$PYTHON" benches/gpu/trace_ops.py "$T" --top 30 > "$OUT/trace_plan.jsonl"
ls -la "$OUT"

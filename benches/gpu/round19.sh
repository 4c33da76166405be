#!/usr/bin/env bash
# The tensor-core split kernel as the default, third version (V's operand through ldmatrix.trans
# from a row-major tile, where round 18 stored a transposed copy with 8-way conflicted stores):
# its GPU test, then planning and forecasting against the CUDA-core kernel (PWM_DECODE_MMA=0),
# twice, and the planning profile.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/decode_attention"]> bash benches/gpu/round19.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
PLAN=(bench plan --device cuda --size paper --batch 1)
FORECAST=(bench forecast --device cuda --size paper)
gpu_test decode_attention 60 40
for _ in 1 2; do
  run 50 "$PWM" "${PLAN[@]}"
  run 50 env PWM_DECODE_MMA=0 "$PWM" "${PLAN[@]}"
done
run 40 "$PWM" "${FORECAST[@]}"
run 40 env PWM_DECODE_MMA=0 "$PWM" "${FORECAST[@]}"
rm -rf /tmp/prof; run 60 "$PWM" "${PLAN[@]}" --steps 3 --profile /tmp/prof
[ -f /tmp/prof/plan-plan.trace.json ] && "$PYTHON" benches/gpu/trace_ops.py /tmp/prof/plan-plan.trace.json --top 25 > "$OUT/trace_plan.jsonl"
ls -la "$OUT"

#!/usr/bin/env bash
# The tensor-core split kernel, second version (scores in K's buffer: 23 KiB a CTA, eight CTAs
# an SM, so a paper-size cache's 832 split CTAs are one wave; the mask loaded during the first
# product): its GPU test, then planning and forecasting with and without it (and with one-row
# steps on it), twice.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/decode_attention"]> bash benches/gpu/round18.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
PLAN=(bench plan --device cuda --size paper --batch 1)
FORECAST=(bench forecast --device cuda --size paper)
gpu_test decode_attention 60 40
for _ in 1 2; do
  run 50 "$PWM" "${PLAN[@]}"
  run 50 env PWM_DECODE_MMA=1 "$PWM" "${PLAN[@]}"
  run 50 env PWM_DECODE_MMA=1 PWM_DECODE_ONE_ROW=1 "$PWM" "${PLAN[@]}"
done
run 40 "$PWM" "${FORECAST[@]}"
run 40 env PWM_DECODE_MMA=1 "$PWM" "${FORECAST[@]}"
rm -rf /tmp/prof; run 60 env PWM_DECODE_MMA=1 PWM_DECODE_ONE_ROW=1 "$PWM" "${PLAN[@]}" --steps 3 --profile /tmp/prof
[ -f /tmp/prof/plan-plan.trace.json ] && "$PYTHON" benches/gpu/trace_ops.py /tmp/prof/plan-plan.trace.json --top 25 > "$OUT/trace_plan.jsonl"
ls -la "$OUT"

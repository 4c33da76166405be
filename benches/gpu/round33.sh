#!/usr/bin/env bash
# A planning profile on the final binary (the last one is round 22's, on an H200, before the
# few-row GEMM kernel and the prefill through the bounded kernel): which kernels the 67-69 ms of
# a batch-1 plan go to, for the next step on the ≤ 60 ms target. Also planning and forecasting.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm"]> TOTAL_S=150 bash benches/gpu/round33.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
PLAN=(bench plan --device cuda --size paper --batch 1)
run 35 "$PWM" "${PLAN[@]}"
rm -rf /tmp/prof; run 60 "$PWM" "${PLAN[@]}" --steps 3 --profile /tmp/prof
[ -f /tmp/prof/plan-plan.trace.json ] && "$PYTHON" benches/gpu/trace_ops.py /tmp/prof/plan-plan.trace.json --top 40 > "$OUT/trace_plan.jsonl"
run 35 "$PWM" bench forecast --device cuda --size paper
ls -la "$OUT"

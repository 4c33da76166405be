#!/usr/bin/env bash
# The tensor-core split kernel for decode attention (PWM_DECODE_MMA=1; csrc/decode_attention.cu
# decode_split_mma_kernel): its GPU test (both kernels on every case, a packed decoder on it
# with one-row steps included), then planning and forecasting with the new defaults (packed
# q|k|v|fc1, fused decode q/k/v, fused residual norm) against the tensor-core kernel, with and
# without one-row steps on it (PWM_DECODE_ONE_ROW=1); the profile of the faster; and the
# strongest PyTorch anchors for the same shapes (StaticCache + CUDA graphs, `--compile`).
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/decode_attention"]> bash benches/gpu/round17.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
PLAN=(bench plan --device cuda --size paper --batch 1)
FORECAST=(bench forecast --device cuda --size paper)
REF=benches/reference/pwm_reference.py
gpu_test decode_attention 60 40
run 50 "$PWM" "${PLAN[@]}"
run 50 env PWM_DECODE_MMA=1 "$PWM" "${PLAN[@]}"
run 50 env PWM_DECODE_MMA=1 PWM_DECODE_ONE_ROW=1 "$PWM" "${PLAN[@]}"
run 40 "$PWM" "${FORECAST[@]}"
run 40 env PWM_DECODE_MMA=1 "$PWM" "${FORECAST[@]}"
rm -rf /tmp/prof; run 60 env PWM_DECODE_MMA=1 PWM_DECODE_ONE_ROW=1 "$PWM" "${PLAN[@]}" --steps 3 --profile /tmp/prof
[ -f /tmp/prof/plan-plan.trace.json ] && "$PYTHON" benches/gpu/trace_ops.py /tmp/prof/plan-plan.trace.json --top 40 > "$OUT/trace_plan.jsonl"
run 50 "$PWM" "${PLAN[@]}"
run 50 env PWM_DECODE_MMA=1 "$PWM" "${PLAN[@]}"
run 50 env PWM_DECODE_MMA=1 PWM_DECODE_ONE_ROW=1 "$PWM" "${PLAN[@]}"
run 150 "$PYTHON" $REF plan --device cuda --size paper --commit "$COMMIT" --compile --steps 5 --warmup 2
run 150 "$PYTHON" $REF forecast --device cuda --size paper --commit "$COMMIT" --compile --steps 5 --warmup 2
ls -la "$OUT"

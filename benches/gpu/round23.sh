#!/usr/bin/env bash
# Round 22's profile showed the packed output path's residual sum falling back to two adds and a
# LayerNorm (dense's bias, a variable, reported requires_grad under no_grad and the fused
# residual-norm kernel refused it). Fixed, with a call counter the decode test asserts; the GELU
# in the fused decode q/k/v kernel at one element a thread. New: the few-row GEMM kernel for the
# two packed GEMMs of one-row steps (csrc/row_gemv.cu, opt-in: PWM_ROW_GEMV=1) and its
# tensor-core sibling for the frame steps' 28-30 rows (csrc/row_mma.cu, opt-in: PWM_ROW_MMA=1).
# Their GPU tests and the decode test, planning with them against cuBLAS (twice) and PWM_PACK_OUTPUT=0,
# forecasting; the fine-tuning step with the weight gradients accumulated by their GEMMs
# (csrc/linear_grad.cpp) against autograd's add; then the other tests, a profile and the
# remaining switches where time is left, and the fine-tuning step's profile.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/row_gemv", ".device/decode_attention", ".device/fused_ops", ".device/greedy_head"]> TOTAL_S=570 bash benches/gpu/round23.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
PLAN=(bench plan --device cuda --size paper --batch 1)
FORECAST=(bench forecast --device cuda --size paper)
gpu_test row_gemv 40 24
gpu_test decode_attention 40 12
# What counts first (the call may be short): the new kernels against cuBLAS (text steps on the
# CUDA-core few-row GEMM, then frame steps on the tensor-core one as well), forecasting, and
# the weight gradients accumulated by their own GEMMs (csrc/linear_grad.cpp, default on)
# against AccumulateGrad's separate add (PWM_GRAD_INTO_SLOT=0); then each again.
run 40 "$PWM" "${PLAN[@]}"
run 40 env PWM_ROW_GEMV=1 "$PWM" "${PLAN[@]}"
run 40 env PWM_ROW_GEMV=1 PWM_ROW_MMA=1 "$PWM" "${PLAN[@]}"
run 40 "$PWM" "${FORECAST[@]}"
run 40 env PWM_ROW_MMA=1 "$PWM" "${FORECAST[@]}"
run 75 "$PWM" bench train --device cuda --size paper --steps 10
run 75 env PWM_GRAD_INTO_SLOT=0 "$PWM" bench train --device cuda --size paper --steps 10
run 40 "$PWM" "${PLAN[@]}"
run 40 env PWM_ROW_GEMV=1 "$PWM" "${PLAN[@]}"
run 40 env PWM_ROW_GEMV=1 PWM_ROW_MMA=1 "$PWM" "${PLAN[@]}"
run 40 env PWM_PACK_OUTPUT=0 "$PWM" "${PLAN[@]}"
gpu_test greedy_head 30 8
rm -rf /tmp/prof; run 60 env PWM_ROW_GEMV=1 PWM_ROW_MMA=1 "$PWM" "${PLAN[@]}" --steps 3 --profile /tmp/prof
[ -f /tmp/prof/plan-plan.trace.json ] && "$PYTHON" benches/gpu/trace_ops.py /tmp/prof/plan-plan.trace.json --top 25 > "$OUT/trace_plan.jsonl"
gpu_test fused_ops 40 8
run 40 env PWM_PACK_OUTPUT=0 "$PWM" "${PLAN[@]}"
# One-row steps on the split kernel again: its merge now writes into the output GEMM's input,
# where cuDNN's result is copied there.
run 40 env PWM_DECODE_ONE_ROW=1 "$PWM" "${PLAN[@]}"
run 40 env PWM_DECODE_GELU=0 "$PWM" "${PLAN[@]}"
run 40 env PWM_ROW_GEMV=1 PWM_ROW_MMA=1 PWM_PACK_OUTPUT=0 "$PWM" "${PLAN[@]}"
# The fine-tuning step's profile (the last one is round 9's): where its 145 ms go now. The three
# tests' outputs share one file so the call stays within the 8 files that come back.
for t in greedy_head fused_ops; do [ -f "$OUT/$t.txt" ] && { echo "== $t"; cat "$OUT/$t.txt"; rm "$OUT/$t.txt"; }; done >>"$OUT/tests.txt"
rm -rf /tmp/proft; run 90 "$PWM" bench train --device cuda --size paper --steps 3 --profile /tmp/proft
T=/tmp/proft/train-step.trace.json
[ -f "$T" ] && { "$PYTHON" benches/gpu/trace_ops.py "$T" --top 40 > "$OUT/trace_train.jsonl"; "$PYTHON" benches/gpu/trace_ops.py "$T" --match elementwise --top 15 >> "$OUT/trace_train.jsonl"; }
ls -la "$OUT"

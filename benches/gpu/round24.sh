#!/usr/bin/env bash
# The first call after round 23, most wanted first (the capped runner skips what the call has no
# time left for). New since round 23, each default on with an A/B switch: the LM head's logits in
# 16-byte aligned rows in training (csrc/linear_grad.cpp, PWM_ALIGN_ROWS=0: rows of 66 690
# elements on cutlass's align-2 kernels), the planning / forecasting prefill through the bounded
# kernel instead of the masked SDPA (Phi::prefill_batch, PWM_PREFILL_SPANS=0), and the few-row
# GEMM for 1- and 2-row steps only (round 23 estimated 70.7 ms on an H100 from its phases). Then
# the strongest PyTorch anchor of the fine-tuning step in the same call, the GPU tests whose
# assertions have not run on a GPU yet (row_gemv's "7 rows stay on cuBLAS"), forecasting, and
# the fine-tuning step's profile. round25.sh has the pretraining step and its anchor.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/linear_grad", ".device/row_gemv"]> TOTAL_S=585 bash benches/gpu/round24.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
REF=benches/reference/pwm_reference.py
PLAN=(bench plan --device cuda --size paper --batch 1)
TRAIN=(bench train --device cuda --size paper --steps 10)
gpu_test linear_grad 25 6
run 35 "$PWM" "${PLAN[@]}"
run 35 env PWM_PREFILL_SPANS=0 "$PWM" "${PLAN[@]}"
run 60 "$PWM" "${TRAIN[@]}"
run 60 env PWM_ALIGN_ROWS=0 "$PWM" "${TRAIN[@]}"
run 200 "$PYTHON" $REF train --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
run 35 "$PWM" "${PLAN[@]}"
run 35 "$PWM" bench forecast --device cuda --size paper
gpu_test row_gemv 25 24
for t in linear_grad row_gemv; do [ -f "$OUT/$t.txt" ] && { echo "== $t"; cat "$OUT/$t.txt"; rm "$OUT/$t.txt"; }; done >>"$OUT/tests.txt"
rm -rf /tmp/proft; run 60 "$PWM" bench train --device cuda --size paper --steps 3 --profile /tmp/proft
T=/tmp/proft/train-step.trace.json
[ -f "$T" ] && "$PYTHON" benches/gpu/trace_ops.py "$T" --top 40 > "$OUT/trace_train.jsonl"
ls -la "$OUT"

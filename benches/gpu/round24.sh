#!/usr/bin/env bash
# The first call after round 23: what round 23 could not fit. The same-call PyTorch anchors
# (sparse logits + torch.compile + FlexAttention) for the fine-tuning and the pretraining step,
# against pwm's current defaults (weight gradients accumulated by their GEMMs, the few-row GEMM
# for 1- and 2-row steps only); the row_gemv GPU test's new "7 rows stay on cuBLAS" assertion,
# which has not run on a GPU; planning with the new defaults (round 23 estimated 70.7 ms on an
# H100 from its phases).
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/row_gemv"]> TOTAL_S=590 bash benches/gpu/round24.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
REF=benches/reference/pwm_reference.py
gpu_test row_gemv 30 24
run 35 "$PWM" bench plan --device cuda --size paper --batch 1
run 60 "$PWM" bench train --device cuda --size paper --steps 10
run 200 "$PYTHON" $REF train --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
run 60 "$PWM" bench pretrain --device cuda --size paper --steps 10
run 200 "$PYTHON" $REF pretrain --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
ls -la "$OUT"

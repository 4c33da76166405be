#!/usr/bin/env bash
# Programmatic dependent launch between a decode step's kernels (csrc/pdl.cuh): the decode GPU
# tests with it on (the default on sm_90), then planning against PWM_PDL=0 in the same call,
# and forecasting; also the training residual norm's new finish kernel (fine-tuning against
# PWM_TRAIN_RESIDUAL_NORM=0).
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/decode_attention", ".device/row_gemv", ".device/greedy_head", ".device/fused_ops"]> TOTAL_S=200 bash benches/gpu/round38.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
gpu_test decode_attention 40 8
gpu_test row_gemv 30 8
gpu_test greedy_head 30 8
gpu_test fused_ops 45 12
PLAN=(bench plan --device cuda --size paper --batch 1)
run 35 "$PWM" "${PLAN[@]}"
run 35 env PWM_PDL=0 "$PWM" "${PLAN[@]}"
run 35 "$PWM" "${PLAN[@]}"
run 25 "$PWM" bench forecast --device cuda --size paper
T=(bench train --device cuda --size paper --steps 10)
run 30 "$PWM" "${T[@]}"
run 30 env PWM_TRAIN_RESIDUAL_NORM=0 "$PWM" "${T[@]}"
ls -la "$OUT"

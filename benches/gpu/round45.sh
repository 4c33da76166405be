#!/usr/bin/env bash
# The bounded forward's 32-row warps only on grids of four waves (a batch-1 prefill keeps 16-row
# warps; PWM_BOUNDED_FWD_ROWS32=2 forces them), and the kernels split into their own files. The
# bounded GPU test in all modes, planning against the forced 32-row warps, forecasting, and the
# fine-tuning and pretraining steps.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/bounded_attention"]> TOTAL_S=300 bash benches/gpu/round45.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
gpu_test bounded_attention 100 16
PLAN=(bench plan --device cuda --size paper --batch 1)
run 35 "$PWM" "${PLAN[@]}"
run 35 env PWM_BOUNDED_FWD_ROWS32=2 "$PWM" "${PLAN[@]}"
run 35 "$PWM" "${PLAN[@]}"
run 25 "$PWM" bench forecast --device cuda --size paper
run 30 "$PWM" bench train --device cuda --size paper --steps 10
run 35 "$PWM" bench pretrain --device cuda --size paper --steps 10
ls -la "$OUT"

#!/usr/bin/env bash
# fc1's bias gradient in the MLP backward GEMM's epilogue (DGELU_BGRAD): its GPU test
# (tests/linear_grad.rs), then the fine-tuning step against PWM_GELU_BGRAD=0 in the same call.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/linear_grad"]> TOTAL_S=110 bash benches/gpu/round40.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
gpu_test linear_grad 30 12
T=(bench train --device cuda --size paper --steps 10)
run 20 "$PWM" "${T[@]}"
run 20 env PWM_GELU_BGRAD=0 "$PWM" "${T[@]}"
run 20 "$PWM" "${T[@]}"
run 20 env PWM_GELU_BGRAD=0 "$PWM" "${T[@]}"
ls -la "$OUT"

#!/usr/bin/env bash
# The bounded kernels' new defaults: 32-row forward warps (PWM_BOUNDED_FWD_ROWS32=0 for 16), one
# barrier a backward step (PWM_BOUNDED_ONE_BARRIER=0 for two), and the heads-fastest grids with
# the costliest tiles first (no switch). The bounded GPU test in all modes first; when it fails,
# the old paths from there on. Then one layer's forward + backward and the fine-tuning and
# pretraining steps, each against the switches off, and Nsight Compute on the two kernels.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/bounded_attention"]> TOTAL_S=330 bash benches/gpu/round41.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
gpu_test bounded_attention 90 14
if ! grep -q "test result: ok" "$OUT/bounded_attention.txt" 2>/dev/null; then
  echo "== the bounded test did not pass: the old paths from here on" | tee -a "$OUT/logs.txt"
  export PWM_BOUNDED_FWD_ROWS32=0 PWM_BOUNDED_ONE_BARRIER=0
fi
ATT=(bench attention --device cuda --size paper)
run 40 "$PWM" "${ATT[@]}"
run 40 env PWM_BOUNDED_FWD_ROWS32=0 "$PWM" "${ATT[@]}"
run 40 env PWM_BOUNDED_ONE_BARRIER=0 "$PWM" "${ATT[@]}"
T=(bench train --device cuda --size paper --steps 10)
run 30 "$PWM" "${T[@]}"
run 30 env PWM_BOUNDED_FWD_ROWS32=0 PWM_BOUNDED_ONE_BARRIER=0 "$PWM" "${T[@]}"
run 30 "$PWM" "${T[@]}"
run 35 "$PWM" bench pretrain --device cuda --size paper --steps 10
profile_train 40
ncu_kernel bounded_forward_kernel 45 "$PWM" "${ATT[@]}" --steps 2
ncu_kernel bounded_backward_kernel 45 "$PWM" "${ATT[@]}" --steps 2
ls -la "$OUT"

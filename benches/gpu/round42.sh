#!/usr/bin/env bash
# The bounded backward's products two at a time (PWM_BOUNDED_BWD_PAIRED=0: one at a time) and
# without the bound test away from the diagonal (PWM_BOUNDED_MASK_SKIP=0: everywhere), and the
# step's host reads in one copy. The bounded GPU test in all modes first (when it fails, the
# switches off from there on), one layer's attention and the fine-tuning and pretraining steps
# against the switches off, a profile with the idle gaps, Nsight Compute on the backward.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/bounded_attention"]> TOTAL_S=300 bash benches/gpu/round42.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
gpu_test bounded_attention 90 14
if ! grep -q "test result: ok" "$OUT/bounded_attention.txt" 2>/dev/null; then
  echo "== the bounded test did not pass: the new switches off from here on" | tee -a "$OUT/logs.txt"
  export PWM_BOUNDED_BWD_PAIRED=0 PWM_BOUNDED_MASK_SKIP=0
fi
ATT=(bench attention --device cuda --size paper)
run 40 "$PWM" "${ATT[@]}"
run 40 env PWM_BOUNDED_BWD_PAIRED=0 "$PWM" "${ATT[@]}"
run 40 env PWM_BOUNDED_MASK_SKIP=0 "$PWM" "${ATT[@]}"
T=(bench train --device cuda --size paper --steps 10)
run 30 "$PWM" "${T[@]}"
run 30 env PWM_BOUNDED_BWD_PAIRED=0 PWM_BOUNDED_MASK_SKIP=0 "$PWM" "${T[@]}"
run 30 "$PWM" "${T[@]}"
run 35 "$PWM" bench pretrain --device cuda --size paper --steps 10
profile_train 40
ncu_kernel bounded_backward_kernel 45 "$PWM" "${ATT[@]}" --steps 2
ls -la "$OUT"

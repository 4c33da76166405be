#!/usr/bin/env bash
# The bounded backward's Sᵀ and dPᵀ through wgmma on sm_90 (PWM_BOUNDED_WGMMA=0: mma.sync), the
# held K and V fragments of the mma.sync path (PWM_BOUNDED_BWD_HOLD_KV=0), and the LM head's
# weight gradient split at its last multiple of 8 rows (PWM_WGRAD_SPLIT=0). The bounded and
# linear_grad GPU tests first (when the bounded one fails, PWM_BOUNDED_WGMMA=0 from there on),
# one layer's attention and the fine-tuning step against the switches, a profile, Nsight Compute
# on the wgmma backward.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/bounded_attention", ".device/linear_grad"]> TOTAL_S=330 bash benches/gpu/round43.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
gpu_test bounded_attention 100 16
if ! grep -q "test result: ok" "$OUT/bounded_attention.txt" 2>/dev/null; then
  echo "== the bounded test did not pass: PWM_BOUNDED_WGMMA=0 from here on" | tee -a "$OUT/logs.txt"
  export PWM_BOUNDED_WGMMA=0
fi
gpu_test linear_grad 40 8
ATT=(bench attention --device cuda --size paper)
run 40 "$PWM" "${ATT[@]}"
run 40 env PWM_BOUNDED_WGMMA=0 "$PWM" "${ATT[@]}"
run 40 env PWM_BOUNDED_WGMMA=0 PWM_BOUNDED_BWD_HOLD_KV=0 "$PWM" "${ATT[@]}"
T=(bench train --device cuda --size paper --steps 10)
run 30 "$PWM" "${T[@]}"
run 30 env PWM_BOUNDED_WGMMA=0 "$PWM" "${T[@]}"
run 30 env PWM_WGRAD_SPLIT=0 "$PWM" "${T[@]}"
run 30 "$PWM" "${T[@]}"
profile_train 40
ncu_kernel bounded_backward_kernel 45 "$PWM" "${ATT[@]}" --steps 2
ls -la "$OUT"

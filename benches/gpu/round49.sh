#!/usr/bin/env bash
# dQ through wgmma in the bounded backward (PWM_BOUNDED_WGMMA_DQ=0: mma.sync) and the forward's
# softmax beside O += P V (PWM_BOUNDED_FWD_OVERLAP=0: one after the other). The bounded GPU test
# in all modes first (when it fails, the switch of the failing part is turned off from there
# on: a wrong output points at the forward, a wrong dq at the backward); one layer's attention
# and both training steps against each switch; Nsight Compute on both kernels; a profile.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/bounded_attention"]> TOTAL_S=480 bash benches/gpu/round49.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
gpu_test bounded_attention 100 40
if ! grep -q "test result: ok" "$OUT/bounded_attention.txt" 2>/dev/null; then
  if grep -q " out: kernel" "$OUT/bounded_attention.txt"; then
    echo "== the bounded test's outputs are off: PWM_BOUNDED_FWD_OVERLAP=0 from here on" | tee -a "$OUT/logs.txt"
    export PWM_BOUNDED_FWD_OVERLAP=0
  fi
  if grep -q " dq: kernel" "$OUT/bounded_attention.txt"; then
    echo "== the bounded test's dq is off: PWM_BOUNDED_WGMMA_DQ=0 from here on" | tee -a "$OUT/logs.txt"
    export PWM_BOUNDED_WGMMA_DQ=0
  fi
fi
ATT=(bench attention --device cuda --size paper)
run 40 "$PWM" "${ATT[@]}"
run 40 env PWM_BOUNDED_WGMMA_DQ=0 "$PWM" "${ATT[@]}"
run 40 env PWM_BOUNDED_FWD_OVERLAP=0 "$PWM" "${ATT[@]}"
TRAIN=(bench train --device cuda --size paper --steps 10)
PRETRAIN=(bench pretrain --device cuda --size paper --steps 10)
run 30 "$PWM" "${TRAIN[@]}"
run 30 env PWM_BOUNDED_WGMMA_DQ=0 PWM_BOUNDED_FWD_OVERLAP=0 "$PWM" "${TRAIN[@]}"
run 30 "$PWM" "${TRAIN[@]}"
run 35 "$PWM" "${PRETRAIN[@]}"
run 35 env PWM_BOUNDED_WGMMA_DQ=0 PWM_BOUNDED_FWD_OVERLAP=0 "$PWM" "${PRETRAIN[@]}"
ncu_kernel bounded_forward_kernel 60 "$PWM" "${ATT[@]}"
ncu_kernel bounded_backward_kernel 60 "$PWM" "${ATT[@]}"
profile_train 60
ls -la "$OUT"

#!/usr/bin/env bash
# Why round 46's plan prefill took 15.0 ms (round 44: 10.7, another H200): planning and
# forecasting with the wgmma forward (the default) against PWM_BOUNDED_WGMMA_FWD=0 (at batch 1
# the 16-row mma.sync forward) in one call, and Nsight Compute on one prefill launch of each.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm"]> TOTAL_S=240 bash benches/gpu/round47.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
PLAN=(bench plan --device cuda --size paper --batch 1)
run 35 "$PWM" "${PLAN[@]}"
run 35 env PWM_BOUNDED_WGMMA_FWD=0 "$PWM" "${PLAN[@]}"
run 25 "$PWM" bench forecast --device cuda --size paper
run 25 env PWM_BOUNDED_WGMMA_FWD=0 "$PWM" bench forecast --device cuda --size paper
ncu_kernel bounded_forward_kernel 40 "$PWM" "${PLAN[@]}" --steps 1 --warmup 0
ls -la "$OUT"

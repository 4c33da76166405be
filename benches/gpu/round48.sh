#!/usr/bin/env bash
# The wgmma kernels' training steps on an H100 (rounds 43-46 ran on H200s): fine-tuning with the
# defaults against the mma.sync kernels (PWM_BOUNDED_WGMMA=0 PWM_BOUNDED_WGMMA_FWD=0) in one
# call. No PyTorch anchor (device time).
#   benches/gpu/prepare.sh && <device run, kind nvidia-h100-x1, carry [".device/pwm"]> TOTAL_S=95 bash benches/gpu/round48.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
T=(bench train --device cuda --size paper --steps 10)
run 28 "$PWM" "${T[@]}"
run 28 env PWM_BOUNDED_WGMMA=0 PWM_BOUNDED_WGMMA_FWD=0 "$PWM" "${T[@]}"

ls -la "$OUT"

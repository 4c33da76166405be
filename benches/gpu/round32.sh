#!/usr/bin/env bash
# The session's last call: the GPU tests of the final binary after a refactor that touched the
# kernels' host code (one multiprocessor-count helper, AdamW's element step in one helper, one
# launch dispatcher for the bounded kernels, the shims' helpers in csrc/fused_shim.h), and one
# fine-tuning and one pretraining step as a check that nothing moved.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/fused_ops", ".device/linear_grad", ".device/bounded_attention", ".device/decode_attention"]> TOTAL_S=300 bash benches/gpu/round32.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
gpu_test fused_ops 60 4
gpu_test linear_grad 40 4
gpu_test bounded_attention 90 4
gpu_test decode_attention 90 4
run 60 "$PWM" bench train --device cuda --size paper --steps 10
run 60 "$PWM" bench pretrain --device cuda --size paper --steps 10
ls -la "$OUT"

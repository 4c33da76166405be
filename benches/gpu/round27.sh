#!/usr/bin/env bash
# The session's final binary on a GPU (after round 26 the shims' error wrapper moved into
# csrc/shim_error.h, the dW accumulation of both linear_grad nodes into one helper, and the
# bias-GEMV switch was removed): the GPU tests of the fused kernels, the decode kernels and the
# padded head, then the fine-tuning step, planning and forecasting once each.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/fused_ops", ".device/decode_attention", ".device/linear_grad", ".device/bounded_attention"]> TOTAL_S=400 bash benches/gpu/round27.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
gpu_test linear_grad 25 4
gpu_test fused_ops 60 6
gpu_test decode_attention 40 4
gpu_test bounded_attention 60 4
for t in linear_grad fused_ops decode_attention bounded_attention; do [ -f "$OUT/$t.txt" ] && { echo "== $t"; cat "$OUT/$t.txt"; rm "$OUT/$t.txt"; }; done >>"$OUT/tests.txt"
run 60 "$PWM" bench train --device cuda --size paper --steps 10
run 35 "$PWM" bench plan --device cuda --size paper --batch 1
run 35 "$PWM" bench forecast --device cuda --size paper
ls -la "$OUT"

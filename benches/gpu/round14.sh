#!/usr/bin/env bash
# Round 13's measurements (not run: the device refused every start) plus this session's
# inference work: q|k|v|fc1 as one GEMM a layer (default; PWM_PACK_MLP=0 keeps fc1 apart), the
# fused decode q/k/v kernel reading its q|k|v columns in place (PWM_DECODE_QKV=1), and each
# block's residual sum fused with the next LayerNorm (PWM_RESIDUAL_NORM=1). First the GPU tests
# of those kernels and of a packed model's decoder steps with both opt-ins; then planning and
# forecasting with each switch, the masked SDPA everywhere (PWM_DECODE_KERNEL=0), round 10's
# binary when carried, and planning's profile with both opt-ins. If the tests pass and the
# opt-ins plan faster, make them the default (`fused_ops::qkv_decode_enabled`,
# `fused_ops::residual_norm_enabled`).
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/fused_ops", ".device/decode_attention", ".device/pwm-r10"]> bash benches/gpu/round14.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
PLAN=(bench plan --device cuda --size paper --batch 1)
BOTH=(PWM_DECODE_QKV=1 PWM_RESIDUAL_NORM=1)
gpu_test decode_attention 60 12
gpu_test fused_ops 90 18
run 50 "$PWM" "${PLAN[@]}"
run 50 env "${BOTH[@]}" "$PWM" "${PLAN[@]}"
run 50 env PWM_DECODE_QKV=1 "$PWM" "${PLAN[@]}"
run 50 env PWM_RESIDUAL_NORM=1 "$PWM" "${PLAN[@]}"
run 50 env PWM_PACK_MLP=0 "$PWM" "${PLAN[@]}"
run 50 env PWM_DECODE_KERNEL=0 "$PWM" "${PLAN[@]}"
run 40 "$PWM" bench forecast --device cuda --size paper
run 40 env "${BOTH[@]}" "$PWM" bench forecast --device cuda --size paper
run 60 env "${BOTH[@]}" "$PWM" "${PLAN[@]}" --steps 3 --profile /tmp/pwm-plan-profile
T=/tmp/pwm-plan-profile/plan-plan.trace.json
[ -f "$T" ] && "$PYTHON" benches/gpu/trace_ops.py "$T" --top 30 > "$OUT/trace_plan.jsonl"
[ -x .device/pwm-r10 ] && run 50 env PWM_DECODE_KERNEL=1 .device/pwm-r10 "${PLAN[@]}"
run 40 env PWM_PACK_MLP=0 "$PWM" bench forecast --device cuda --size paper
ls -la "$OUT"

#!/usr/bin/env bash
# dense and fc2 as one [D, D + F] GEMM (PWM_PACK_OUTPUT, the default; the decode kernel writes
# the heads into that GEMM's input, dense's bias rides in the residual-norm kernel) and the
# greedy text head (PWM_GREEDY_HEAD, the default) and the MLP's GELU inside the fused decode
# q/k/v kernel (PWM_DECODE_GELU, the default): the GPU tests of the decode kernels, the
# greedy head and the fused ops (which cover the row_stats refactor, not yet run on a card),
# planning against each switch off, forecasting against PWM_PACK_OUTPUT=0, a planning profile,
# and a second pass of the switches where time is left.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/decode_attention", ".device/fused_ops", ".device/greedy_head"]> bash benches/gpu/round22.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
PLAN=(bench plan --device cuda --size paper --batch 1)
FORECAST=(bench forecast --device cuda --size paper)
gpu_test decode_attention 60 40
gpu_test greedy_head 40 20
gpu_test fused_ops 60 20
# Each switch off once between two default runs, then forecasting; a second pass and the
# profile where the call has time left (machines are scarce: the first pass is what counts).
run 50 "$PWM" "${PLAN[@]}"
# libtorch's own GEMM autotuner (TunableOp: cuBLAS / cuBLASLt solutions timed per shape on
# first use, here in the steps' warm-up runs before their graph capture).
run 90 env PYTORCH_TUNABLEOP_ENABLED=1 PYTORCH_TUNABLEOP_FILENAME="$OUT/tunableop.csv" "$PWM" "${PLAN[@]}"
run 50 env PWM_PACK_OUTPUT=0 "$PWM" "${PLAN[@]}"
run 50 env PWM_GREEDY_HEAD=0 "$PWM" "${PLAN[@]}"
run 50 env PWM_DECODE_GELU=0 "$PWM" "${PLAN[@]}"
run 50 "$PWM" "${PLAN[@]}"
run 40 "$PWM" "${FORECAST[@]}"
run 40 env PWM_PACK_OUTPUT=0 "$PWM" "${FORECAST[@]}"
rm -rf /tmp/prof; run 60 "$PWM" "${PLAN[@]}" --steps 3 --profile /tmp/prof
[ -f /tmp/prof/plan-plan.trace.json ] && "$PYTHON" benches/gpu/trace_ops.py /tmp/prof/plan-plan.trace.json --top 25 > "$OUT/trace_plan.jsonl"
run 50 env PWM_PACK_OUTPUT=0 "$PWM" "${PLAN[@]}"
run 50 env PWM_GREEDY_HEAD=0 "$PWM" "${PLAN[@]}"
run 50 env PWM_DECODE_GELU=0 "$PWM" "${PLAN[@]}"
ls -la "$OUT"

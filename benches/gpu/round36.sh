#!/usr/bin/env bash
# The training residual sum + LayerNorm node and the GELU epilogue GEMMs with timed algorithm
# choice: their GPU tests (tests/fused_ops.rs, tests/linear_grad.rs), the fine-tuning and
# pretraining steps against each switch, and a profile of the new step.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/fused_ops", ".device/linear_grad"]> TOTAL_S=300 bash benches/gpu/round36.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
gpu_test fused_ops 90 30
gpu_test linear_grad 60 12
T=(bench train --device cuda --size paper --steps 10)
P=(bench pretrain --device cuda --size paper --steps 10)
run 40 "$PWM" "${T[@]}"
run 40 env PWM_TRAIN_RESIDUAL_NORM=0 "$PWM" "${T[@]}"
run 40 env PWM_GELU_EPILOGUE=0 "$PWM" "${T[@]}"
run 40 env PWM_SHARED_INPUT_MLP=0 PWM_TRAIN_RESIDUAL_NORM=0 "$PWM" "${T[@]}"
run 40 "$PWM" "${P[@]}"
run 40 env PWM_SHARED_INPUT_MLP=0 PWM_TRAIN_RESIDUAL_NORM=0 "$PWM" "${P[@]}"
run 40 "$PWM" "${T[@]}"
rm -rf /tmp/proft; run 60 "$PWM" bench train --device cuda --size paper --steps 3 --profile /tmp/proft
if [ -f /tmp/proft/train-step.trace.json ]; then
  "$PYTHON" benches/gpu/trace_ops.py /tmp/proft/train-step.trace.json --top 45 > "$OUT/trace_train.jsonl"
  "$PYTHON" benches/gpu/gaps.py /tmp/proft/train-step.trace.json --marker adamw --top 12 > "$OUT/gaps_train.jsonl"
fi
ls -la "$OUT"

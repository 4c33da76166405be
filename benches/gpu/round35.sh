#!/usr/bin/env bash
# The MLP inside the shared-input training node with GELU in cuBLASLt's epilogues: its GPU test,
# then the fine-tuning and pretraining steps against the switches (PWM_GELU_EPILOGUE=0: GELU as
# kernels of its own inside the node; PWM_SHARED_INPUT_MLP=0: the node without the MLP, as in
# round 31), a profile of the new step and its idle gaps (the forward's host-to-device copy no
# longer blocks), and planning / forecasting on the new uploads.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/linear_grad"]> TOTAL_S=300 bash benches/gpu/round35.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
gpu_test linear_grad 60 40
T=(bench train --device cuda --size paper --steps 10)
P=(bench pretrain --device cuda --size paper --steps 10)
run 40 "$PWM" "${T[@]}"
run 40 env PWM_GELU_EPILOGUE=0 "$PWM" "${T[@]}"
run 40 env PWM_SHARED_INPUT_MLP=0 "$PWM" "${T[@]}"
run 40 "$PWM" "${P[@]}"
run 40 env PWM_SHARED_INPUT_MLP=0 "$PWM" "${P[@]}"
run 40 "$PWM" "${T[@]}"
rm -rf /tmp/proft; run 60 "$PWM" bench train --device cuda --size paper --steps 3 --profile /tmp/proft
if [ -f /tmp/proft/train-step.trace.json ]; then
  "$PYTHON" benches/gpu/trace_ops.py /tmp/proft/train-step.trace.json --top 45 > "$OUT/trace_train.jsonl"
  "$PYTHON" benches/gpu/gaps.py /tmp/proft/train-step.trace.json --marker adamw --top 12 > "$OUT/gaps_train.jsonl"
fi
run 35 "$PWM" bench plan --device cuda --size paper --batch 1
run 35 "$PWM" bench forecast --device cuda --size paper
ls -la "$OUT"

#!/usr/bin/env bash
# The session's measurement call: the training residual sum + LayerNorm node and the GELU
# epilogue GEMMs with a timed algorithm choice, their GPU tests (a failing one turns its switch
# off for the rest of the call), the fine-tuning and pretraining steps against each switch and
# against the strongest PyTorch anchors in the same call, a profile, planning and forecasting.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/fused_ops", ".device/linear_grad"]> TOTAL_S=585 bash benches/gpu/round37.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
REF=benches/reference/pwm_reference.py
T=(bench train --device cuda --size paper --steps 10)
P=(bench pretrain --device cuda --size paper --steps 10)
gpu_test fused_ops 90 30
if ! grep -q "test result: ok" "$OUT/fused_ops.txt" 2>/dev/null; then
  echo "== tests/fused_ops.rs did not pass: PWM_TRAIN_RESIDUAL_NORM=0 from here on" | tee -a "$OUT/logs.txt"
  export PWM_TRAIN_RESIDUAL_NORM=0
fi
gpu_test linear_grad 60 12
if ! grep -q "test result: ok" "$OUT/linear_grad.txt" 2>/dev/null; then
  echo "== tests/linear_grad.rs did not pass: PWM_GELU_EPILOGUE=0 from here on" | tee -a "$OUT/logs.txt"
  export PWM_GELU_EPILOGUE=0
fi
run 40 "$PWM" "${T[@]}"
run 40 env PWM_TRAIN_RESIDUAL_NORM=0 "$PWM" "${T[@]}"
run 40 env PWM_GELU_EPILOGUE=0 "$PWM" "${T[@]}"
run 40 env PWM_SHARED_INPUT_MLP=0 PWM_TRAIN_RESIDUAL_NORM=0 "$PWM" "${T[@]}"
run 210 "$PYTHON" $REF train --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
run 40 "$PWM" "${T[@]}"
run 40 "$PWM" "${P[@]}"
run 40 env PWM_SHARED_INPUT_MLP=0 PWM_TRAIN_RESIDUAL_NORM=0 "$PWM" "${P[@]}"
run 210 "$PYTHON" $REF pretrain --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
run 40 "$PWM" "${P[@]}"
profile_train 45
run 35 "$PWM" bench plan --device cuda --size paper --batch 1
run 30 "$PWM" bench forecast --device cuda --size paper
ls -la "$OUT"

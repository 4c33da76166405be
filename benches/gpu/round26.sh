#!/usr/bin/env bash
# The third call after round 23: the fine-tuning step with round 25's defaults (the padded LM
# head, the shared-input node) against the strongest PyTorch anchor in the same call, which
# round 25 did not run; the bias gradients as cuBLAS GEMVs with ones (PWM_BIAS_GRAD_GEMV=1,
# opt-in) against libtorch's reductions, each twice, with its GPU test and a profile.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/linear_grad"]> TOTAL_S=585 bash benches/gpu/round26.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
REF=benches/reference/pwm_reference.py
TRAIN=(bench train --device cuda --size paper --steps 10)
gpu_test linear_grad 25 8
run 60 "$PWM" "${TRAIN[@]}"
run 60 env PWM_BIAS_GRAD_GEMV=1 "$PWM" "${TRAIN[@]}"
run 200 "$PYTHON" $REF train --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
run 60 "$PWM" "${TRAIN[@]}"
run 60 env PWM_BIAS_GRAD_GEMV=1 "$PWM" "${TRAIN[@]}"
rm -rf /tmp/proft; run 60 env PWM_BIAS_GRAD_GEMV=1 "$PWM" bench train --device cuda --size paper --steps 3 --profile /tmp/proft
T=/tmp/proft/train-step.trace.json
[ -f "$T" ] && "$PYTHON" benches/gpu/trace_ops.py "$T" --top 45 > "$OUT/trace_train.jsonl"
run 35 "$PWM" bench plan --device cuda --size paper --batch 1
run 35 "$PWM" bench forecast --device cuda --size paper
ls -la "$OUT"

#!/usr/bin/env bash
# The second call after round 23. Round 24 (same H100 kind) showed the LM head's padded leading
# dimensions move only its dW GEMM to an align-8 kernel (-0.85 ms a step): cutlass needs the
# extents to be multiples of 8 too. Now the head multiplies by a zero-padded weight copy (every
# extent 66 696), and a block's q, k, v and fc1 run as one autograd node summing their input
# gradients inside its GEMMs (PWM_SHARED_INPUT_GRAD=0: autograd's adds). The GPU test of the
# padded path, the fine-tuning step with each switch off, the pretraining step and its strongest
# PyTorch anchor in the same call, the fine-tuning profile, planning.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/linear_grad"]> TOTAL_S=585 bash benches/gpu/round25.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
REF=benches/reference/pwm_reference.py
TRAIN=(bench train --device cuda --size paper --steps 10)
gpu_test linear_grad 25 6
run 60 "$PWM" "${TRAIN[@]}"
run 60 env PWM_ALIGN_ROWS=0 "$PWM" "${TRAIN[@]}"
run 60 env PWM_SHARED_INPUT_GRAD=0 "$PWM" "${TRAIN[@]}"
run 60 "$PWM" bench pretrain --device cuda --size paper --steps 10
run 200 "$PYTHON" $REF pretrain --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
run 60 "$PWM" "${TRAIN[@]}"
rm -rf /tmp/proft; run 60 "$PWM" bench train --device cuda --size paper --steps 3 --profile /tmp/proft
T=/tmp/proft/train-step.trace.json
[ -f "$T" ] && "$PYTHON" benches/gpu/trace_ops.py "$T" --top 45 > "$OUT/trace_train.jsonl"
run 60 env PWM_ALIGN_ROWS=0 PWM_SHARED_INPUT_GRAD=0 "$PWM" "${TRAIN[@]}"
run 35 "$PWM" bench plan --device cuda --size paper --batch 1
ls -la "$OUT"

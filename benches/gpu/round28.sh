#!/usr/bin/env bash
# The first call of the tenth session: the qk kernels' vector form (csrc/fused_qk_vec.cuh,
# PWM_QK_VECTOR=0 for the one-warp-a-row kernels) and the bounded backward's own passes for its
# row statistics, dQ conversion and dV layout (PWM_BOUNDED_PREP=0: libtorch's ops), and AdamW
# four elements a thread (PWM_ADAMW_VECTOR=0: one), all on by default. Their GPU tests (each
# form against the composition / the masked SDPA / the other form), the op-level
# timing of `pwm bench fused`, the fine-tuning step with each switch off, a profile, pretraining.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/fused_ops", ".device/bounded_attention"]> TOTAL_S=585 bash benches/gpu/round28.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
TRAIN=(bench train --device cuda --size paper --steps 10)
gpu_test fused_ops 90 24
gpu_test bounded_attention 60 10
run 40 "$PWM" bench fused --device cuda --size paper
run 40 env PWM_QK_VECTOR=0 "$PWM" bench fused --device cuda --size paper
run 60 "$PWM" "${TRAIN[@]}"
run 60 env PWM_QK_VECTOR=0 "$PWM" "${TRAIN[@]}"
run 60 env PWM_BOUNDED_PREP=0 "$PWM" "${TRAIN[@]}"
run 60 env PWM_ADAMW_VECTOR=0 "$PWM" "${TRAIN[@]}"
run 60 env PWM_QK_VECTOR=0 PWM_BOUNDED_PREP=0 PWM_ADAMW_VECTOR=0 "$PWM" "${TRAIN[@]}"
run 60 "$PWM" "${TRAIN[@]}"
rm -rf /tmp/proft; run 60 "$PWM" bench train --device cuda --size paper --steps 3 --profile /tmp/proft
T=/tmp/proft/train-step.trace.json
[ -f "$T" ] && "$PYTHON" benches/gpu/trace_ops.py "$T" --top 45 > "$OUT/trace_train.jsonl"
run 60 "$PWM" bench pretrain --device cuda --size paper --steps 10
run 35 "$PWM" bench plan --device cuda --size paper --batch 1
ls -la "$OUT"

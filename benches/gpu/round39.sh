#!/usr/bin/env bash
# The final binary (round 38's: PDL decode steps, the LayerNorm node's new finish kernel) against
# the fine-tuning anchor in the same call, and its pretraining step.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm"]> TOTAL_S=260 bash benches/gpu/round39.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
T=(bench train --device cuda --size paper --steps 10)
run 30 "$PWM" "${T[@]}"
run 200 "$PYTHON" benches/reference/pwm_reference.py train --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
run 30 "$PWM" "${T[@]}"
run 30 "$PWM" bench pretrain --device cuda --size paper --steps 10
ls -la "$OUT"

#!/usr/bin/env bash
# The second call after round 23: the pretraining step against its strongest PyTorch anchor
# (sparse logits + torch.compile + FlexAttention) in the same call, with and without the LM
# head's aligned rows (PWM_ALIGN_ROWS=0); then the planning profile with the prefill through the
# bounded kernel, and the prefill A/B again.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm"]> TOTAL_S=585 bash benches/gpu/round25.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
REF=benches/reference/pwm_reference.py
PLAN=(bench plan --device cuda --size paper --batch 1)
run 60 "$PWM" bench pretrain --device cuda --size paper --steps 10
run 60 env PWM_ALIGN_ROWS=0 "$PWM" bench pretrain --device cuda --size paper --steps 10
run 220 "$PYTHON" $REF pretrain --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
run 35 "$PWM" "${PLAN[@]}"
run 35 env PWM_PREFILL_SPANS=0 "$PWM" "${PLAN[@]}"
rm -rf /tmp/prof; run 60 "$PWM" "${PLAN[@]}" --steps 3 --profile /tmp/prof
[ -f /tmp/prof/plan-plan.trace.json ] && "$PYTHON" benches/gpu/trace_ops.py /tmp/prof/plan-plan.trace.json --top 30 > "$OUT/trace_plan.jsonl"
ls -la "$OUT"

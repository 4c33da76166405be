#!/usr/bin/env bash
# One device call after round 9, most wanted first (the capped runner skips what the call has
# no time left for): the decode kernel's and the fused ops' GPU tests; the fine-tuning and pretraining
# steps (default attention, i.e. bounded, and the mask) with the gradient norm read straight from
# the bf16 buffer and the clipping factor applied by the AdamW kernel (tests/fused_ops.rs checks it
# against the composition first); the fine-tuning step's profile with the operators behind its
# costliest kernels (benches/gpu/trace_ops.py); planning and forecasting with the split-key decode
# attention and without it (tests/decode_attention.rs first), and planning's profile; and the strongest
# PyTorch fine-tuning anchor rerun last (the card may differ from round 9's).
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/bounded_attention", ".device/fused_ops", ".device/decode_attention"]> bash benches/gpu/round10.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
REF=benches/reference/pwm_reference.py
gpu_test decode_attention 60 20
gpu_test fused_ops 90 40
# Planning at batch 1 (112 ms against the 60 ms target) and forecasting: the split-key decode
# attention (opt-in, PWM_DECODE_KERNEL=1) against the masked SDPA, first: they are new.
run 60 env PWM_DECODE_KERNEL=1 "$PWM" bench plan --device cuda --size paper --batch 16
run 60 "$PWM" bench plan --device cuda --size paper --batch 16
run 45 env PWM_DECODE_KERNEL=1 "$PWM" bench forecast --device cuda --size paper
run 45 "$PWM" bench forecast --device cuda --size paper
run 60 "$PWM" bench train --device cuda --size paper --steps 10
run 60 "$PWM" bench pretrain --device cuda --size paper --steps 5
run 60 "$PWM" bench train --device cuda --size paper --steps 3 --profile /tmp/pwm-profile
T=/tmp/pwm-profile/train-step.trace.json
[ -f "$T" ] && { "$PYTHON" benches/gpu/trace_ops.py "$T" --top 25 > "$OUT/trace_ops.jsonl"; "$PYTHON" benches/gpu/trace_ops.py "$T" --match direct_copy --top 10 > "$OUT/trace_copies.jsonl"; }
# Where planning's time goes.
run 60 env PWM_DECODE_KERNEL=1 "$PWM" bench plan --device cuda --size paper --batch 1 --steps 3 --profile /tmp/pwm-plan-profile
# The mask A/B and the bounded kernel's tests (both measured in rounds 8 and 9) where time is left.
run 60 "$PWM" bench train --device cuda --size paper --steps 10 --attention mask
gpu_test bounded_attention 120 4
# NO_ANCHOR=1 leaves the anchor out where the call has too little device time for it (145 s).
[ -z "${NO_ANCHOR:-}" ] && run 200 "$PYTHON" $REF train --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
ls -la "$OUT"

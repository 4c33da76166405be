#!/usr/bin/env bash
# One device call for the bounded attention kernel and what the earlier rounds left unmeasured,
# in order of what must not be lost if the call is cut short: the kernel's GPU tests, its A/B
# against the masked SDPA (`bench attention`, the fine-tuning step with `--attention bounded`),
# the GPU rows of `pwm bench data` (issues 14 / 15), the batch-1
# plan and the batched planner's sweep with the eager PyTorch plan beside them, forecasting
# beside its eager reference, the fine-tuning step beside the strongest PyTorch anchor
# (sparse logits + torch.compile + FlexAttention), and the first-save checkpoint stall with the
# snapshot buffers pinned at start. Every step is capped to what the call has left (TOTAL_S).
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/bounded_attention"]> bash benches/gpu/round7.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
REF=benches/reference/pwm_reference.py
gpu_test bounded_attention 90 30
run 90 "$PWM" bench attention --device cuda --size paper
run 60 "$PWM" bench train --device cuda --size paper --steps 10 --attention bounded
run 60 "$PWM" bench train --device cuda --size paper --steps 10
run 90 "$PWM" bench data --device cuda
run 90 "$PWM" bench plan --device cuda --size paper
run 60 env PWM_BOUNDED_LDMATRIX=0 "$PWM" bench attention --device cuda --size paper
run 60 "$PWM" bench train --device cuda --size paper --steps 3 --attention bounded --profile /tmp/pwm-profile
run 60 "$PYTHON" $REF plan --device cuda --size paper --commit "$COMMIT"
run 60 "$PWM" bench forecast --device cuda --size paper
run 60 "$PYTHON" $REF forecast --device cuda --size paper --commit "$COMMIT"
run 240 "$PYTHON" $REF train --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
# Two async saves (the first after the pinning that `prepare` started) and one sync save.
run 150 "$PWM" bench checkpoint --device cuda --size paper --steps 1
ls -la "$OUT"

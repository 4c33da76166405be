#!/usr/bin/env bash
# The session's one call with everything (round 50's script never got a machine): the GPU tests
# of the bounded kernels, the fused ops and the linear layer first (a failing part's switch is
# turned off from there on); one layer's attention against the forward overlap's switch
# (PWM_BOUNDED_FWD_OVERLAP=0; round 49's overlap was serialized by ptxas) and the backward's
# scores ahead (PWM_BOUNDED_BWD_AHEAD=0); both training steps against the fused cross-entropy
# (PWM_FUSED_CE=0) and against the strongest PyTorch anchors (sparse logits + torch.compile +
# FlexAttention) in the same call, planning and forecasting between them (the pretraining
# anchor, last, is the first to go when the call's time runs short); then a profile.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/bounded_attention", ".device/fused_ops", ".device/linear_grad"]> TOTAL_S=570 bash benches/gpu/round51.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
REF=benches/reference/pwm_reference.py
gpu_test bounded_attention 60 6
if ! grep -q "test result: ok" "$OUT/bounded_attention.txt" 2>/dev/null; then
  echo "== the bounded test did not pass: PWM_BOUNDED_FWD_OVERLAP=0 PWM_BOUNDED_BWD_AHEAD=0 from here on" | tee -a "$OUT/logs.txt"
  export PWM_BOUNDED_FWD_OVERLAP=0 PWM_BOUNDED_BWD_AHEAD=0
fi
gpu_test fused_ops 60 12
gpu_test linear_grad 40 4
cat "$OUT/linear_grad.txt" >> "$OUT/fused_ops.txt"; rm -f "$OUT/linear_grad.txt"
if ! grep -q "test result: ok" "$OUT/fused_ops.txt" 2>/dev/null || grep -q "test result: FAILED" "$OUT/fused_ops.txt"; then
  echo "== a fused-op or linear test did not pass: PWM_FUSED_CE=0 PWM_PADDED_GRAD_IN_PLACE=0 from here on" | tee -a "$OUT/logs.txt"
  export PWM_FUSED_CE=0 PWM_PADDED_GRAD_IN_PLACE=0
fi
ATT=(bench attention --device cuda --size paper)
run 30 "$PWM" "${ATT[@]}"
run 30 env PWM_BOUNDED_FWD_OVERLAP=0 "$PWM" "${ATT[@]}"
run 30 env PWM_BOUNDED_BWD_AHEAD=0 "$PWM" "${ATT[@]}"
TRAIN=(bench train --device cuda --size paper --steps 10)
PRETRAIN=(bench pretrain --device cuda --size paper --steps 10)
run 30 "$PWM" "${TRAIN[@]}"
run 30 env PWM_FUSED_CE=0 PWM_PADDED_GRAD_IN_PLACE=0 "$PWM" "${TRAIN[@]}"
run 30 "$PWM" "${PRETRAIN[@]}"
run 30 env PWM_FUSED_CE=0 PWM_PADDED_GRAD_IN_PLACE=0 "$PWM" "${PRETRAIN[@]}"
run 240 "$PYTHON" $REF train --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
run 30 "$PWM" "${TRAIN[@]}"
run 30 "$PWM" bench plan --device cuda --size paper --batch 1
run 20 "$PWM" bench forecast --device cuda --size paper
run 240 "$PYTHON" $REF pretrain --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
run 30 "$PWM" "${PRETRAIN[@]}"
# The pretraining step's kernels (the fine-tuning step's are in earlier rounds).
rm -rf /tmp/profp; run 40 "$PWM" bench pretrain --device cuda --size paper --steps 3 --profile /tmp/profp
[ -f /tmp/profp/pretrain-step.trace.json ] && "$PYTHON" benches/gpu/trace_ops.py /tmp/profp/pretrain-step.trace.json --top 45 > "$OUT/trace_pretrain.jsonl"
ls -la "$OUT"

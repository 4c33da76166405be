#!/usr/bin/env bash
# The third call of the tenth session. New since round 29: the bounded forward in 128-row CTAs
# of 8 warps, each warp skipping the key tiles past its own rows (PWM_BOUNDED_WIDE_FWD=0: the
# 64-row CTAs), and dQ added in 16-byte vector atomics on sm_90 (PWM_BOUNDED_DQ_VEC4=0: 8-byte
# ones); round 29's Nsight Compute profile had both kernels bound by L2 traffic. Also the
# backward in 128-key CTAs of 8 warps, opt-in (PWM_BOUNDED_WIDE_BWD=1) until measured. The bounded
# GPU test first: if it fails, both switches go off for the rest of the call, so the anchors
# below measure a correct binary. Then the A/B, a profile, and the fine-tuning and pretraining
# steps against the strongest PyTorch anchors (sparse logits + torch.compile + FlexAttention)
# in the same call, pwm before and after each; planning and forecasting.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/bounded_attention", ".device/fused_ops"]> TOTAL_S=585 bash benches/gpu/round30.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
REF=benches/reference/pwm_reference.py
TRAIN=(bench train --device cuda --size paper --steps 10)
PRETRAIN=(bench pretrain --device cuda --size paper --steps 10)
gpu_test bounded_attention 90 30
if ! grep -q "test result: ok" "$OUT/bounded_attention.txt" 2>/dev/null; then
  echo "== the bounded test did not pass: PWM_BOUNDED_WIDE_FWD=0 PWM_BOUNDED_DQ_VEC4=0 from here on" | tee -a "$OUT/logs.txt"
  export PWM_BOUNDED_WIDE_FWD=0 PWM_BOUNDED_DQ_VEC4=0
fi
gpu_test fused_ops 60 6
run 60 "$PWM" "${TRAIN[@]}"
run 60 env PWM_BOUNDED_WIDE_FWD=0 "$PWM" "${TRAIN[@]}"
run 60 env PWM_BOUNDED_DQ_VEC4=0 "$PWM" "${TRAIN[@]}"
grep -q "test result: ok" "$OUT/bounded_attention.txt" 2>/dev/null && run 60 env PWM_BOUNDED_WIDE_BWD=1 "$PWM" "${TRAIN[@]}"
run 60 "$PWM" bench attention --device cuda --size paper
run 60 env PWM_BOUNDED_WIDE_FWD=0 PWM_BOUNDED_DQ_VEC4=0 "$PWM" bench attention --device cuda --size paper
grep -q "test result: ok" "$OUT/bounded_attention.txt" 2>/dev/null && run 60 env PWM_BOUNDED_WIDE_BWD=1 "$PWM" bench attention --device cuda --size paper
rm -rf /tmp/proft; run 60 "$PWM" bench train --device cuda --size paper --steps 3 --profile /tmp/proft
T=/tmp/proft/train-step.trace.json
[ -f "$T" ] && "$PYTHON" benches/gpu/trace_ops.py "$T" --top 45 > "$OUT/trace_train.jsonl"
run 60 "$PWM" "${TRAIN[@]}"
run 210 "$PYTHON" $REF train --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
run 60 "$PWM" "${TRAIN[@]}"
run 60 "$PWM" "${PRETRAIN[@]}"
run 210 "$PYTHON" $REF pretrain --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
run 60 "$PWM" "${PRETRAIN[@]}"
run 35 "$PWM" bench plan --device cuda --size paper --batch 1
run 35 "$PWM" bench forecast --device cuda --size paper
ls -la "$OUT"

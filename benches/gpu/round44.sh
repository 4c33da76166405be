#!/usr/bin/env bash
# The session's final call: the bounded backward with dV and dK through wgmma too
# (PWM_BOUNDED_WGMMA_RS=0: mma.sync, round 43's kernel). The bounded GPU test in all modes first
# (when it fails, PWM_BOUNDED_WGMMA_RS=0 from there on); one layer's attention and the
# fine-tuning step against the switch; then both steps against the strongest PyTorch anchors
# (sparse logits + torch.compile + FlexAttention) in the same call; planning and forecasting.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/bounded_attention"]> TOTAL_S=700 bash benches/gpu/round44.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
REF=benches/reference/pwm_reference.py
gpu_test bounded_attention 100 16
if ! grep -q "test result: ok" "$OUT/bounded_attention.txt" 2>/dev/null; then
  echo "== the bounded test did not pass: PWM_BOUNDED_WGMMA_RS=0 from here on" | tee -a "$OUT/logs.txt"
  export PWM_BOUNDED_WGMMA_RS=0
fi
ATT=(bench attention --device cuda --size paper)
run 40 "$PWM" "${ATT[@]}"
run 40 env PWM_BOUNDED_WGMMA_RS=0 "$PWM" "${ATT[@]}"
TRAIN=(bench train --device cuda --size paper --steps 10)
PRETRAIN=(bench pretrain --device cuda --size paper --steps 10)
run 30 "$PWM" "${TRAIN[@]}"
run 30 env PWM_BOUNDED_WGMMA_RS=0 "$PWM" "${TRAIN[@]}"
run 210 "$PYTHON" $REF train --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
run 30 "$PWM" "${TRAIN[@]}"
run 35 "$PWM" "${PRETRAIN[@]}"
run 210 "$PYTHON" $REF pretrain --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
run 35 "$PWM" "${PRETRAIN[@]}"
run 35 "$PWM" bench plan --device cuda --size paper --batch 1
run 25 "$PWM" bench forecast --device cuda --size paper
ls -la "$OUT"

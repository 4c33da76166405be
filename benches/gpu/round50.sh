#!/usr/bin/env bash
# The forward overlap without ptxas's serialization (round 49's kernel waited for every wgmma,
# C7520), the backward's next scores issued behind dQ (PWM_BOUNDED_BWD_AHEAD=0: at the step's
# start), and the fused per-row cross-entropy (PWM_FUSED_CE=0: libtorch's ops on an fp32 copy).
# The bounded and fused-op GPU tests first (a failing part's switch is turned off from there on);
# one layer's attention against the two attention switches; both training steps against the fused
# cross-entropy's; profiles of both steps (eight files come back: no Nsight Compute this time).
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/bounded_attention", ".device/fused_ops"]> TOTAL_S=450 bash benches/gpu/round50.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
gpu_test bounded_attention 100 40
if ! grep -q "test result: ok" "$OUT/bounded_attention.txt" 2>/dev/null; then
  if grep -q " out: kernel" "$OUT/bounded_attention.txt"; then
    echo "== the bounded test's outputs are off: PWM_BOUNDED_FWD_OVERLAP=0 from here on" | tee -a "$OUT/logs.txt"
    export PWM_BOUNDED_FWD_OVERLAP=0
  fi
  if grep -q " d[qkv]: kernel" "$OUT/bounded_attention.txt"; then
    echo "== the bounded test's gradients are off: PWM_BOUNDED_BWD_AHEAD=0 from here on" | tee -a "$OUT/logs.txt"
    export PWM_BOUNDED_BWD_AHEAD=0
  fi
fi
gpu_test fused_ops 80 30
if ! grep -q "test result: ok" "$OUT/fused_ops.txt" 2>/dev/null; then
  echo "== the fused-op test did not pass: PWM_FUSED_CE=0 from here on" | tee -a "$OUT/logs.txt"
  export PWM_FUSED_CE=0
fi
ATT=(bench attention --device cuda --size paper)
run 40 "$PWM" "${ATT[@]}"
run 40 env PWM_BOUNDED_FWD_OVERLAP=0 "$PWM" "${ATT[@]}"
run 40 env PWM_BOUNDED_BWD_AHEAD=0 "$PWM" "${ATT[@]}"
TRAIN=(bench train --device cuda --size paper --steps 10)
PRETRAIN=(bench pretrain --device cuda --size paper --steps 10)
run 30 "$PWM" "${TRAIN[@]}"
run 30 env PWM_FUSED_CE=0 "$PWM" "${TRAIN[@]}"
run 30 "$PWM" "${TRAIN[@]}"
run 35 "$PWM" "${PRETRAIN[@]}"
run 35 env PWM_FUSED_CE=0 "$PWM" "${PRETRAIN[@]}"
run 35 "$PWM" "${PRETRAIN[@]}"
profile_train 60
# The pretraining step's kernels, as profile_train lists the fine-tuning step's.
rm -rf /tmp/profp; run 60 "$PWM" bench pretrain --device cuda --size paper --steps 3 --profile /tmp/profp
[ -f /tmp/profp/pretrain-step.trace.json ] && "$PYTHON" benches/gpu/trace_ops.py /tmp/profp/pretrain-step.trace.json --top 45 > "$OUT/trace_pretrain.jsonl"
ls -la "$OUT" /tmp/profp 2>/dev/null

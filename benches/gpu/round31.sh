#!/usr/bin/env bash
# The session's final call: the 128-key bounded backward as the default (round 30: 1.8 ms faster
# a fine-tuning step; PWM_BOUNDED_WIDE_BWD=0 for 64 keys), now also skipping a warp's query steps
# that none of its keys reach. The bounded GPU test (all modes), the fine-tuning and pretraining
# steps against the strongest PyTorch anchors in the same call, the A/B, a profile, Nsight
# Compute on the new backward kernel (one launch), planning and forecasting.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/bounded_attention"]> TOTAL_S=585 bash benches/gpu/round31.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
REF=benches/reference/pwm_reference.py
TRAIN=(bench train --device cuda --size paper --steps 10)
PRETRAIN=(bench pretrain --device cuda --size paper --steps 10)
gpu_test bounded_attention 90 12
if ! grep -q "test result: ok" "$OUT/bounded_attention.txt" 2>/dev/null; then
  echo "== the bounded test did not pass: PWM_BOUNDED_WIDE_BWD=0 from here on" | tee -a "$OUT/logs.txt"
  export PWM_BOUNDED_WIDE_BWD=0
fi
run 60 "$PWM" "${TRAIN[@]}"
run 60 env PWM_BOUNDED_WIDE_BWD=0 "$PWM" "${TRAIN[@]}"
run 210 "$PYTHON" $REF train --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
run 60 "$PWM" "${TRAIN[@]}"
run 60 "$PWM" "${PRETRAIN[@]}"
run 60 env PWM_BOUNDED_WIDE_BWD=0 "$PWM" "${PRETRAIN[@]}"
run 210 "$PYTHON" $REF pretrain --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
run 60 "$PWM" "${PRETRAIN[@]}"
rm -rf /tmp/proft; run 60 "$PWM" bench train --device cuda --size paper --steps 3 --profile /tmp/proft
T=/tmp/proft/train-step.trace.json
[ -f "$T" ] && "$PYTHON" benches/gpu/trace_ops.py "$T" --top 45 > "$OUT/trace_train.jsonl"
SECTIONS=(--section SpeedOfLight --section Occupancy --section LaunchStats --section WarpStateStats --section ComputeWorkloadAnalysis --section MemoryWorkloadAnalysis --section SchedulerStats)
l="$(left)"; if [ "$l" -gt 40 ]; then
  timeout 60 ncu --clock-control none -k "regex:bounded_backward_kernel" -c 1 "${SECTIONS[@]}" "$PWM" bench attention --device cuda --size paper --steps 2 > "$OUT/ncu_bounded_backward_kernel.txt" 2>&1
  echo "== ncu bounded_backward_kernel (exit $?, $((SECONDS-START)) s)" >> "$OUT/logs.txt"
fi
run 35 "$PWM" bench plan --device cuda --size paper --batch 1
run 35 "$PWM" bench forecast --device cuda --size paper
ls -la "$OUT"

#!/usr/bin/env bash
# The second call of the tenth session. New since round 28: the bias gradients' column sums in
# pwm's kernel, added into `.grad` in place (csrc/column_sum.cu; PWM_BIAS_COLUMN_SUM=0 for
# libtorch's reductions), AdamW's roundings spelled out so its two kernels agree bit for bit
# (round 28's fused_ops test failed on that), and the residual sum eight values a thread. The GPU tests, the fine-tuning step with the column
# sums on and off, then Nsight Compute on the bounded attention kernels at the paper's training
# shapes (one launch each way) to see what bounds them, and pretraining.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/fused_ops", ".device/linear_grad"]> TOTAL_S=585 bash benches/gpu/round29.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
TRAIN=(bench train --device cuda --size paper --steps 10)
gpu_test fused_ops 90 80
gpu_test linear_grad 40 12
run 60 "$PWM" "${TRAIN[@]}"
run 60 env PWM_BIAS_COLUMN_SUM=0 "$PWM" "${TRAIN[@]}"
run 60 "$PWM" "${TRAIN[@]}"
run 60 env PWM_BIAS_COLUMN_SUM=0 "$PWM" "${TRAIN[@]}"
# Nsight Compute: one launch of each bounded kernel in `pwm bench attention` (the training
# batch's layout, paper heads), the clocks left alone.
SECTIONS=(--section SpeedOfLight --section Occupancy --section LaunchStats --section WarpStateStats --section ComputeWorkloadAnalysis --section MemoryWorkloadAnalysis --section SchedulerStats --section InstructionStats)
for k in bounded_backward_kernel bounded_forward_kernel; do
  l="$(left)"; [ "$l" -lt 30 ] && break
  timeout $((l < 90 ? l : 90)) ncu --clock-control none -k "regex:$k" -c 1 "${SECTIONS[@]}" "$PWM" bench attention --device cuda --size paper --steps 2 > "$OUT/ncu_$k.txt" 2>&1
  echo "== ncu $k (exit $?, $((SECONDS-START)) s)" >> "$OUT/logs.txt"
done
rm -rf /tmp/proft; run 60 "$PWM" bench train --device cuda --size paper --steps 3 --profile /tmp/proft
T=/tmp/proft/train-step.trace.json
[ -f "$T" ] && "$PYTHON" benches/gpu/trace_ops.py "$T" --top 45 > "$OUT/trace_train.jsonl"
run 60 "$PWM" bench pretrain --device cuda --size paper --steps 10
ls -la "$OUT"

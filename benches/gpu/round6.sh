#!/usr/bin/env bash
# One device call for the two fixes after round 5's profile: aligned flat-buffer slots (the
# forward GEMMs' bias epilogue) and the one-kernel AdamW. The fused-kernel tests, the step with
# and without the fused AdamW, the eager PyTorch step for the same shapes, a profile of the step,
# and the bias-alignment probe in PyTorch alone. Lines in $OUT/results.jsonl.
#   benches/gpu/prepare.sh && <device run, carry [".device"]> bash benches/gpu/round6.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/env.sh
R="$OUT/results.jsonl"; : >"$R"
commit=$(git rev-parse --short=12 HEAD 2>/dev/null || echo unknown)
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/nvidia-smi.txt"
run() { echo "== $*" | tee -a "$OUT/logs.txt"; timeout 150 "$@" 2>>"$OUT/logs.txt" | tee -a "$R" | cut -c1-400; }
timeout 90 .device/fused_ops --nocapture 2>&1 | grep -v "^\s*$" | tail -30 | tee "$OUT/fused_test.txt"
run "$PYTHON" benches/gpu/bias_alignment.py
run "$PWM" bench train --device cuda --size paper --steps 10
run "$PWM" bench train --device cuda --size paper --steps 10 --unfused-adamw
run "$PYTHON" benches/reference/pwm_reference.py train --device cuda --size paper --commit "$commit"
run "$PWM" bench train --device cuda --size paper --steps 3 --profile /tmp/pwm-profile
ls -la "$OUT"

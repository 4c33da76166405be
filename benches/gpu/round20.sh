#!/usr/bin/env bash
# Planning against the strongest PyTorch anchor for the same shapes in one call: pwm's default
# (round 19's binary) and the reference with a StaticCache and its decode steps as CUDA graphs
# (`--compile`), which round 17's 150 s cap cut off during compilation.
#   <device run, carry [".device/pwm"]> bash benches/gpu/round20.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
run 50 "$PWM" bench plan --device cuda --size paper --batch 1
run 400 "$PYTHON" benches/reference/pwm_reference.py plan --device cuda --size paper --commit "$COMMIT" --compile --steps 3 --warmup 1
run 50 "$PWM" bench plan --device cuda --size paper --batch 1
ls -la "$OUT"

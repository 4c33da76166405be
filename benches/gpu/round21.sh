#!/usr/bin/env bash
# After a refactor of the split kernels' loads (one helper, issue_split_loads): their GPU test
# and one plan and one forecast with the default (tensor-core) kernel.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/decode_attention"]> bash benches/gpu/round21.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
gpu_test decode_attention 60 40
run 40 "$PWM" bench plan --device cuda --size paper --batch 1
run 30 "$PWM" bench forecast --device cuda --size paper

#!/usr/bin/env bash
# One device call for the double-buffered bounded attention kernels (cp.async, ldmatrix for every
# operand, three backward CTAs an SM): their GPU tests first (kernel against fp32, both load
# paths, strided inputs; the model against an fp32 reference), then the A/B that decides the
# default: one layer (`bench attention`, both load paths), the fine-tuning and pretraining steps
# with `--attention bounded` beside the mask in the same call, and the bounded step's profile.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/bounded_attention", ".device/fused_ops"]> bash benches/gpu/round8.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
gpu_test bounded_attention 120 30
run 90 "$PWM" bench attention --device cuda --size paper
run 60 "$PWM" bench train --device cuda --size paper --steps 10 --attention bounded
run 60 "$PWM" bench train --device cuda --size paper --steps 10
run 60 env PWM_BOUNDED_LDMATRIX=0 "$PWM" bench attention --device cuda --size paper
run 60 "$PWM" bench train --device cuda --size paper --steps 3 --attention bounded --profile /tmp/pwm-profile
run 60 "$PWM" bench pretrain --device cuda --size paper --steps 5 --attention bounded
run 60 "$PWM" bench pretrain --device cuda --size paper --steps 5
gpu_test fused_ops 60 4
ls -la "$OUT"

#!/usr/bin/env bash
# The small GPU study (configs/study/grids/gpu.toml) in one device call. The study world's shards
# travel with the binary (tokenised here: `pwm study` makes them on first use, into
# checkpoints/shards/; copy both folders to .device/shards/), so the call spends its time on
# training and evaluation. The study is resumable, so a call cut short still returns every
# finished cell: $OUT/study.tgz holds each cell's result.json (merge them into a local --out
# folder and run `pwm study` there to get the table), and table.md / table.json / the plots when
# the grid completed.
#   <device run, carry [".device"]> bash benches/gpu/study.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/env.sh
S=/tmp/pwm-study
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/study-log.txt"
timeout --kill-after=10 "${LIMIT_S:-540}" "$PWM" study configs/study/grids/gpu.toml --out "$S" \
  --set study.shards=.device/shards/study --set study.eval_shards=.device/shards/study-anticipation "$@" 2>&1 | tee -a "$OUT/study-log.txt" | grep -v "^\s*$" | tail -30
echo "exit ${PIPESTATUS[0]}" | tee -a "$OUT/study-log.txt"
pack_study "$S"
ls -la "$OUT"

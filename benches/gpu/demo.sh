#!/usr/bin/env bash
# `pwm demo --scale gpu` in one device call: tokenizer, pretraining, four fine-tuning runs and the
# claims on the 510-scene held-out split, all on `cuda`. Brings back report.md (the claims with
# their intervals, each stage's wall time), the log, and every stage's metrics.json / jsonl logs.
#   <device run, carry [".device"]> bash benches/gpu/demo.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/env.sh
D=/tmp/pwm-demo
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/demo-log.txt"
start=$(date +%s)
timeout --kill-after=10 "${LIMIT_S:-560}" "$PWM" demo --scale gpu --out "$D" "$@" 2>&1 \
  | tee -a "$OUT/demo-log.txt" | grep -v "^\s*$" | tail -25
echo "exit ${PIPESTATUS[0]} after $(( $(date +%s) - start )) s" | tee -a "$OUT/demo-log.txt"
[ -f "$D/report.md" ] && cp "$D/report.md" "$OUT/"
tar czf "$OUT/demo.tgz" -C "$D" $(cd "$D" && find . \( -name "*.md" -o -name "*.json" -o -name "*.jsonl" -o -name "*.png" \) | grep -v checkpoints/ ) 2>/dev/null
ls -la "$OUT"

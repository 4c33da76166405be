#!/usr/bin/env bash
# Where the device idles: each step's wall time against its kernels' time (round 31: 133.4 ms a
# fine-tuning step against 123.8 ms of kernels). Runs the fine-tuning, pretraining and planning
# benches under Nsight Systems (CUDA trace only, graph nodes traced) when the machine has nsys,
# else under pwm's own profiler, and summarises the gaps with benches/gpu/gaps.py.
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm"]> TOTAL_S=240 bash benches/gpu/round34.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/capped.sh
NSYS="$(command -v nsys || ls /usr/local/cuda*/bin/nsys /opt/nvidia/nsight-systems*/*/bin/nsys /opt/nvidia/nsight-systems*/bin/nsys 2>/dev/null | head -1)"
echo "nsys: ${NSYS:-none} $([ -n "$NSYS" ] && "$NSYS" --version)" | tee -a "$OUT/logs.txt"
run 40 "$PWM" bench train --device cuda --size paper --steps 10
# `gaps NAME MARKER ARGS...`: the bench ARGS under nsys (or --profile), gaps summary in $OUT/gaps_NAME.jsonl.
gaps() { local name="$1" marker="$2"; shift 2; local l; l="$(left)"; [ "$l" -lt 40 ] && { echo "== skipped (time): gaps $name" >>"$OUT/logs.txt"; return; }
  local m=(); [ -n "$marker" ] && m=(--marker "$marker")
  if [ -n "$NSYS" ]; then
    rm -f /tmp/ns_$name.*
    timeout 90 "$NSYS" profile -t cuda --sample=none --cpuctxsw=none --cuda-graph-trace=node --force-overwrite=true -o /tmp/ns_$name "$PWM" "$@" 2>&1 | grep '^{' >> "$OUT/gaps_runs.jsonl"
    timeout 60 "$NSYS" export --type sqlite --force-overwrite=true -o /tmp/ns_$name.sqlite /tmp/ns_$name.nsys-rep > /dev/null 2>&1
    timeout 60 "$PYTHON" benches/gpu/gaps.py /tmp/ns_$name.sqlite "${m[@]}" --last 3 --top 20 > "$OUT/gaps_$name.jsonl" 2>&1
  else
    rm -rf /tmp/prof_$name
    timeout 90 "$PWM" "$@" --profile /tmp/prof_$name 2>/dev/null | grep '^{' >> "$OUT/gaps_runs.jsonl"
    timeout 60 "$PYTHON" benches/gpu/gaps.py "$(ls /tmp/prof_$name/*.trace.json | head -1)" "${m[@]}" --last 3 --top 20 > "$OUT/gaps_$name.jsonl" 2>&1
  fi
  echo "== gaps $name (exit $?, $((SECONDS-START)) s)" >> "$OUT/logs.txt"; }
gaps train adamw bench train --device cuda --size paper --steps 4 --warmup 2
gaps pretrain adamw bench pretrain --device cuda --size paper --steps 4 --warmup 2
gaps plan "" bench plan --device cuda --size paper --batch 1 --steps 3 --warmup 1
ls -la "$OUT"

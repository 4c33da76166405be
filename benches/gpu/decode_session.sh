#!/usr/bin/env bash
# One short GPU call for the decode work of issue 8, most important first: the graph-vs-eager-
# vs-CPU correctness check, the forecast, plan and tokenizer benchmarks side by side with
# PyTorch, and pwm eager (PWM_CUDA_GRAPHS=0) on the forecast and plan shapes. Scratch
# output goes to /tmp/decode-session; the few files that matter are copied to $OUT after each stage, so a call cut short still returns them.
#   benches/gpu/prepare.sh && <device run, carry [".device"]> bash benches/gpu/decode_session.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
KEEP="${OUT:-/tmp/out}"; mkdir -p "$KEEP"
export OUT=/tmp/decode-session; rm -rf "$OUT"; mkdir -p "$OUT"
source benches/gpu/env.sh
keep() { for f in "$@"; do [ -f "$OUT/$f" ] && cp "$OUT/$f" "$KEEP/"; done; true; }
# Results are copied every few seconds too, so a call killed mid-benchmark keeps what was done.
( while sleep 5; do keep results.jsonl bench.log decode_check.log; done ) &
COPIER=$!

timeout "${CHECK_S:-70}" bash benches/gpu/decode_check.sh >"$OUT/decode_check.log" 2>&1
keep decode_check.txt decode_check.log
# The torch anchors for decoding (ANCHORS=compile: StaticCache + CUDA graphs) compile in their warm-up.
BUDGET_S="${BUDGET_S:-380}" LIMIT_S="${LIMIT_S:-50}" COMPILE_LIMIT_S="${COMPILE_LIMIT_S:-170}" ANCHORS="${ANCHORS-compile}" \
  BENCHES="${BENCHES:-forecast plan tokenizer}" bash benches/gpu/bench.sh >"$OUT/bench.log" 2>&1
keep results.jsonl bench.log bench-logs.txt nvidia-smi.txt
for b in forecast plan; do
  [ "$SECONDS" -lt "${EAGER_BEFORE_S:-480}" ] || { echo "no time left for the eager $b run" >>"$OUT/eager.err"; continue; }
  PWM_CUDA_GRAPHS=0 timeout 45 "$PWM" bench "$b" --device cuda --size paper >>"$OUT/eager.jsonl" 2>>"$OUT/eager.err"
  keep eager.jsonl eager.err
done
kill $COPIER 2>/dev/null
tail -20 "$OUT/bench.log"; cat "$OUT/decode_check.txt" 2>/dev/null; cat "$OUT/eager.jsonl"

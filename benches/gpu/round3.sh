#!/usr/bin/env bash
# Issue 19, items 4 and 5 on one card: the training stall of a paper-scale checkpoint,
# synchronous vs asynchronous (`pwm bench checkpoint`), and the fine-tuning step with the
# data-parallel gradient reduction over a one-rank NCCL communicator: none, after backward
# (the default engine path) and during backward (`dist.overlap_grad_reduce`, gradient hooks).
# On one card the reduction itself is a copy; what the three lines show is what the hooks and
# the bucket launches cost. Then planning at batch 1 with the current layout (seed frame + 11
# forecast frames), pwm and the eager PyTorch reference, with WITH_PLAN=1.
#   benches/gpu/prepare.sh && <device run, carry [".device"]> bash benches/gpu/round3.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/env.sh
R="$OUT/results.jsonl"; : >>"$R"
COMMIT="$("$PWM" env --json | "$PYTHON" -c 'import json,sys; print(json.load(sys.stdin)["pwm"])')"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee "$OUT/nvidia-smi.txt"
df -h /tmp | tee -a "$OUT/nvidia-smi.txt"
# json lines of a command go to $R tagged with the command; its stderr tail to logs.txt.
run() { echo "== $*"; timeout --kill-after=10 "${LIMIT:-170}" "$@" 2>"/tmp/err.txt" | grep '^{' | "$PYTHON" -c '
import json, sys
cmd, commit = sys.argv[1], sys.argv[2]
for l in sys.stdin:
    d = json.loads(l); d.setdefault("command", cmd); d.setdefault("commit", commit); print(json.dumps(d))' "$*" "$COMMIT" | tee -a "$R"; { echo "== $* (exit ${PIPESTATUS[0]})"; tail -8 /tmp/err.txt; } >>"$OUT/logs.txt"; }
# The fused kernels first: the GPU test (fused vs unfused, forward and every gradient) and the
# bench's A/B at the paper shapes.
[ -x .device/fused_ops ] && { timeout 120 .device/fused_ops --nocapture 2>&1 | tail -25 | tee "$OUT/fused_test.txt"; }
LIMIT=120 run "$PWM" bench fused --device cuda
LIMIT=200 run "$PWM" bench checkpoint --device cuda --size paper --steps 2
run "$PWM" bench train --device cuda --size paper --steps 10 --unfused
for g in none after overlap; do run "$PWM" bench train --device cuda --size paper --steps 10 --grad-reduce $g; done
if [ -n "${WITH_PLAN:-}" ]; then
  run "$PWM" bench plan --device cuda --size paper
  run "$PYTHON" benches/reference/pwm_reference.py plan --device cuda --size paper --commit "$COMMIT"
fi
echo; "$PYTHON" - "$R" <<'PY'
import json, sys
for l in open(sys.argv[1]):
    d = json.loads(l)
    keep = {k: d[k] for k in ("bench", "impl", "mode", "stall_s", "stall_s_first", "write_s", "grad_reduce", "fused_kernels", "tokens_per_s", "step_ms", "mfu", "latency_ms", "error") if k in d}
    print(keep)
PY

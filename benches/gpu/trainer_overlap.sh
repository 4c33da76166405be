#!/usr/bin/env bash
# The trainer on the GPU with the optimizer step beside the next forward: tiny pretraining on
# debug shards (bf16, deterministic kernels), optim.overlap_next_forward off, on, and on again
# stopped at step 6 (train.stop_at) and resumed to 12 (checkpoints every 6 steps, so the step's join before a
# save runs too). The logged loss and gradient norm of every step and the evaluation must be
# the same in all three runs. Sourced environment: benches/gpu/env.sh ($PWM, $PYTHON).
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/env.sh
T=/tmp/pwm-trainer-overlap; rm -rf "$T"; mkdir -p "$T"
"$PWM" tokenize --config configs/debug/tokenize.toml --set data.out="$T/shards" --set data.synth.scenes=120 --set logging.progress=false 2>&1 | tail -1
train() { local dir="$1"; shift
  "$PWM" train --config configs/debug/pretrain.toml --run-dir "$T/$dir" --set data.shards="$T/shards" \
    --set run.device=cuda --set run.precision=bf16 --set optim.warmup_steps=2 --set train.log_every=1 \
    --set train.eval_every=12 --set checkpoint.every=6 --set data.eval_clips=8 --set logging.progress=false "$@" 2>&1 \
    | grep -E "beside the next forward|overlap_next_forward|error|finished" ; }
train off --set train.steps=12 --set optim.overlap_next_forward=false
train on --set train.steps=12 --set optim.overlap_next_forward=true
train resumed --set train.steps=12 --set train.stop_at=6 --set optim.overlap_next_forward=true
train resumed --set train.steps=12 --set optim.overlap_next_forward=true
"$PYTHON" - "$T" <<'PY'
import json, sys, pathlib
root = pathlib.Path(sys.argv[1])
def steps(run):
    p = root / run / "metrics.jsonl"
    return {d["step"]: (d["loss"], d["grad_norm"]) for d in map(json.loads, p.read_text().splitlines())} if p.exists() else {}
def evals(run):
    p = root / run / "eval.jsonl"
    return [json.loads(l) for l in p.read_text().splitlines()] if p.exists() else []
base = steps("off")
print("steps logged:", {r: len(steps(r)) for r in ("off", "on", "resumed")})
for run in ("on", "resumed"):
    s = steps(run)
    diffs = [max(abs(a - b) for a, b in zip(s[k], base[k])) for k in base if k in s]
    print(f"{run} vs off: {len(diffs)} common steps, max |loss or grad-norm difference| {max(diffs) if diffs else None}, identical {bool(diffs) and max(diffs) == 0.0}")
    print(f"{run} eval == off eval: {evals(run)[-1:] == evals('off')[-1:]} ({evals(run)[-1:]})")
print("off eval:", evals("off")[-1:])
PY

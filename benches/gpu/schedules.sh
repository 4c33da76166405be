#!/usr/bin/env bash
# Every schedule and inference command on CUDA with the debug configs (shortened), plus the
# forecast equality check of issue 8: the same fp32 checkpoint forecasts the same tokens on CUDA
# as on the CPU. Results (logs, forecast JSON, a summary) land in $OUT.
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/env.sh
W=/tmp/pwm-schedules; rm -rf "$W"; mkdir -p "$W"
step $PWM tokenize --config configs/debug/tokenize.toml --set data.out=$W/shards $q
step $PWM train --config configs/debug/tokenizer_high.toml --run-dir $W/tok-high --set run.device=cuda --set train.steps=20 $q
step $PWM train --config configs/debug/pretrain.toml --run-dir $W/pre --set data.shards=$W/shards --set run.device=cuda --set run.precision=bf16 --set train.steps=40 $q
step $PWM forecast --checkpoint $W/pre --set forecast.device=cuda --set forecast.out=$W/fc-cuda --set forecast.clips=4
step $PWM forecast --checkpoint $W/pre --set forecast.device=cpu --set forecast.out=$W/fc-cpu --set forecast.clips=4
step $PWM train --config configs/debug/finetune_nuscenes.toml --run-dir $W/ft --set data.shards=$W/shards --set checkpoint.init_from=$W/pre --set run.device=cuda --set run.precision=bf16 --set train.steps=40 $q
step $PWM plan --checkpoint $W/ft --set plan.device=cuda --set plan.clips=2
step $PWM eval --checkpoint $W/ft --set eval.device=cuda --set eval.mlp_scenes=0 --set eval.clips=8
python - "$W" <<'PY' | tee "$OUT/summary.txt"
import json, sys
w = sys.argv[1]
a, b = (json.load(open(f"{w}/fc-{d}/forecast.json")) for d in ("cuda", "cpu"))
same = sum(x == y for ca, cb in zip(a, b) for fa, fb in zip(ca["forecast"], cb["forecast"]) for x, y in zip(fa, fb))
total = sum(len(f) for c in a for f in c["forecast"])
print(f"fp32 forecast tokens equal on CUDA and CPU: {same}/{total}")
plan = json.load(open(f"{w}/ft/plan/plan.json"))
print(f"plan on cuda: {len(plan)} clips, {plan[0]['forward_calls']} forward calls, {plan[0]['latency_ms']:.1f} ms")
m = json.load(open(f"{w}/ft/eval/metrics.json"))
print("eval on cuda:", [(r["method"], r["l2_m"]["default"]["avg"]) for r in m["methods"]])
PY
cp $W/fc-cuda/forecast.json "$OUT/forecast-cuda.json"; cp $W/fc-cpu/forecast.json "$OUT/forecast-cpu.json"

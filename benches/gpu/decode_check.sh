#!/usr/bin/env bash
# Correctness of the CUDA-graph decoder (issue 8) on the GPU machine: a tiny fp32 pretraining and
# fine-tuning run on CUDA, then `pwm forecast` and `pwm plan` three ways on the same checkpoints:
# CUDA with graphs, CUDA eager (PWM_CUDA_GRAPHS=0) and the CPU. The forecast tokens, the answers
# and the waypoints must agree. Summary in $OUT/decode_check.txt.
#   benches/gpu/prepare.sh && <device run, carry [".device"]> bash benches/gpu/decode_check.sh
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
source benches/gpu/env.sh
W=/tmp/pwm-decode; rm -rf "$W"; mkdir -p "$W"
step $PWM tokenize --config configs/debug/tokenize.toml --set data.out=$W/shards --set data.synth.scenes=300 $q
step $PWM train --config configs/debug/pretrain.toml --run-dir $W/pre --set data.shards=$W/shards --set run.device=cuda --set train.steps=40 $q
step $PWM train --config configs/debug/finetune_nuscenes.toml --run-dir $W/ft --set data.shards=$W/shards --set checkpoint.init_from=$W/pre --set run.device=cuda --set train.steps=30 $q
for mode in graphs eager cpu; do
  dev=cuda; [ $mode = cpu ] && dev=cpu
  g=1; [ $mode = eager ] && g=0
  PWM_CUDA_GRAPHS=$g step $PWM forecast --checkpoint $W/pre --set forecast.device=$dev --set forecast.out=$W/fc-$mode --set forecast.clips=4 --set forecast.frames=8
  PWM_CUDA_GRAPHS=$g step $PWM plan --checkpoint $W/ft --set plan.device=$dev --set plan.clips=3 --set plan.out=$W/plan-$mode
done
python - "$W" <<'PY' | tee "$OUT/decode_check.txt"
import json, sys
w = sys.argv[1]
fc = {m: json.load(open(f"{w}/fc-{m}/forecast.json")) for m in ("graphs", "eager", "cpu")}
tokens = lambda m: [t for c in fc[m] for f in c["forecast"] for t in f]
for a, b in (("graphs", "eager"), ("graphs", "cpu")):
    x, y = tokens(a), tokens(b)
    print(f"fp32 forecast tokens, CUDA {a} vs {b}: {sum(p == q for p, q in zip(x, y))}/{len(x)} equal")
pl = {m: json.load(open(f"{w}/plan-{m}/plan.json")) for m in ("graphs", "eager", "cpu")}
for a, b in (("graphs", "eager"), ("graphs", "cpu")):
    same_answer = sum(p["answer"] == q["answer"] for p, q in zip(pl[a], pl[b]))
    same_frames = sum(p["forecast"] == q["forecast"] for p, q in zip(pl[a], pl[b]))
    dw = max(abs(u - v) for p, q in zip(pl[a], pl[b]) for wa, wb in zip(p["waypoints"], q["waypoints"]) for u, v in zip(wa, wb))
    print(f"plan {a} vs {b}: answers equal {same_answer}/{len(pl[a])}, forecasts equal {same_frames}/{len(pl[a])}, max |waypoint difference| {dw:.2e} m")
print("plan latency ms:", {m: [round(c["latency_ms"], 1) for c in pl[m]] for m in pl})
print("forecast frames/s:", {m: [round(c["frames_per_s"], 1) for c in fc[m]] for m in fc})
PY

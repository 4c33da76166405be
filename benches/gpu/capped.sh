# Sourced by the round scripts (benches/gpu/round*.sh) after they cd to the repository root: the
# machine's environment (env.sh), the call's time budget (TOTAL_S, default 570 s) and the
# capped step runner. Lines of every command go to $OUT/results.jsonl, tagged with the command
# and pwm's commit; the tail of its stderr to $OUT/logs.txt.
START=$SECONDS
TOTAL="${TOTAL_S:-570}"
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
R="$OUT/results.jsonl"; : >>"$R"
COMMIT="$("$PWM" env --json | "$PYTHON" -c 'import json,sys; print(json.load(sys.stdin)["pwm"])')"
nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv | tee "$OUT/nvidia-smi.txt"
# json lines of a command go to $R tagged with the command; its stderr tail to logs.txt.
# `run LIMIT CMD...`: each step gets at most LIMIT seconds and never more than the call has left
# (TOTAL minus a 20 s margin for packing up), and is skipped when under 15 s remain.
left() { echo $((TOTAL - (SECONDS - START) - 20)); }
run() { local lim="$1"; shift; local l; l="$(left)"; [ "$l" -lt "$lim" ] && lim="$l"
  [ "$lim" -lt 15 ] && { echo "== skipped (time): $*" | tee -a "$OUT/logs.txt"; return; }
  echo "== $*"; timeout --kill-after=5 "$lim" "$@" 2>"/tmp/err.txt" | grep '^{' | "$PYTHON" -c '
import json, sys
cmd, commit = sys.argv[1], sys.argv[2]
for l in sys.stdin:
    d = json.loads(l); d.setdefault("command", cmd); d.setdefault("commit", commit); print(json.dumps(d))' "$*" "$COMMIT" | tee -a "$R"; { echo "== $* (exit ${PIPESTATUS[0]}, $((SECONDS-START)) s)"; grep -v "^frame #" /tmp/err.txt | tail -6; } >>"$OUT/logs.txt"; }
# `gpu_test NAME LIMIT LINES`: the staged test binary .device/NAME (prepare.sh), when carried,
# with its output's last LINES non-empty lines kept in $OUT/NAME.txt.
# Capped like `run`.
gpu_test() { local name="$1" lim="$2" lines="$3" l; [ -x ".device/$name" ] || return 0
  l="$(left)"; [ "$l" -lt "$lim" ] && lim="$l"
  [ "$lim" -lt 15 ] && { echo "== skipped (time): $name" | tee -a "$OUT/logs.txt"; return; }
  timeout "$lim" ".device/$name" --nocapture 2>&1 | grep -v "^\s*$" | tail -"$lines" | tee "$OUT/$name.txt"; }
# `profile_train LIMIT`: three fine-tuning steps under pwm's profiler, with the costliest kernels
# by operator ($OUT/trace_train.jsonl) and the step's idle gaps ($OUT/gaps_train.jsonl).
profile_train() { rm -rf /tmp/proft; run "$1" "$PWM" bench train --device cuda --size paper --steps 3 --profile /tmp/proft
  local t=/tmp/proft/train-step.trace.json; [ -f "$t" ] || return 0
  "$PYTHON" benches/gpu/trace_ops.py "$t" --top 45 > "$OUT/trace_train.jsonl"
  "$PYTHON" benches/gpu/gaps.py "$t" --marker adamw --top 12 > "$OUT/gaps_train.jsonl"; }
# `ncu_kernel REGEX LIMIT CMD...`: Nsight Compute on one launch of the kernels matching REGEX
# while CMD runs (clocks left alone; the sections the rounds compare), into $OUT/ncu_REGEX.txt.
# Skipped unless LIMIT seconds are left.
ncu_kernel() { local k="$1" lim="$2"; shift 2; [ "$(left)" -gt "$lim" ] || return 0
  timeout "$lim" ncu --clock-control none -k "regex:$k" -c 1 --section SpeedOfLight --section Occupancy --section LaunchStats \
    --section WarpStateStats --section ComputeWorkloadAnalysis --section MemoryWorkloadAnalysis --section SchedulerStats "$@" > "$OUT/ncu_$k.txt" 2>&1
  echo "== ncu $k (exit $?, $((SECONDS-START)) s)" >> "$OUT/logs.txt"; }

#!/usr/bin/env bash
# Fault trials a user can repeat on their own machine: kill, corrupt, preempt, disk full, a
# second trainer. Each trial injects one fault into a tiny CPU training run and checks the
# guarantee of README's "Reliability" section; the last line is the summary
# "N passed, M failed" (", K skipped" when a trial cannot run here).
#
#   tests/faults/run.sh [--kills N] [--quick] [--keep]
#
#   PWM=path/to/pwm   the binary (default target/release/pwm, else target/debug/pwm)
#   --kills N         random SIGKILL trials (default 5; --quick: 1)
#   --quick           one trial of each kind (what tests/faults.rs runs in CI)
#   --keep            keep the scratch folder (its path is printed) to look at the runs
#
# Every run is compared with an uninterrupted reference run of the same config: a resumed run
# must end with byte-identical weights and optimizer state and the same loss curve. The disk-full
# trial needs `unshare -m` (root, or user namespaces) to mount a small tmpfs; without it it is
# skipped. Runs take seconds each on 2 cores.
set -u
here=$(cd "$(dirname "$0")" && pwd)
root=$(cd "$here/../.." && pwd)
kills=5 keep=0
while [ $# -gt 0 ]; do
  case $1 in
    --kills) kills=$2; shift ;;
    --quick) kills=1 ;;
    --keep) keep=1 ;;
    *) echo "unknown option $1 (see the header of $0)"; exit 2 ;;
  esac
  shift
done
pwm=${PWM:-}
[ -n "$pwm" ] || for p in "$root/target/release/pwm" "$root/target/debug/pwm"; do [ -x "$p" ] && { pwm=$p; break; }; done
[ -x "${pwm:-}" ] || { echo "no pwm binary: build it (cargo build --release) or set PWM"; exit 2; }
work=$(mktemp -d /tmp/pwm-faults.XXXXXX)
[ "$keep" = 1 ] && echo "scratch folder: $work" || trap 'rm -rf "$work"' EXIT
passed=0 failed=0 skipped=0
pass() { passed=$((passed + 1)); echo "PASS  $1"; }
fail() { failed=$((failed + 1)); echo "FAIL  $1: $2"; }
skip() { skipped=$((skipped + 1)); echo "SKIP  $1: $2"; }

cfg="$work/engine.toml"
cat >"$cfg" <<'EOF'
[run]
name = "faults"
schedule = "engine"
seed = 3
precision = "fp32"
threads = 1
[train]
steps = 24
batch_size = 4
grad_accum = 2
log_every = 1
[optim]
lr = 3e-3
min_lr = 1e-4
warmup_steps = 3
decay = "cosine"
[checkpoint]
every = 3
keep = 3
[logging]
tensorboard = false
progress = false
[model]
hidden_size = 32
num_layers = 1
num_heads = 2
seq_len = 16
dropout = 0.1
EOF
train() { local run=$1; shift; "$pwm" train --config "$cfg" --run-dir "$run" "$@"; }
# The same in the background, as a plain command so that $! is pwm's own pid.
train_bg() { local run=$1 log=$2; shift 2; "$pwm" train --config "$cfg" --run-dir "$run" "$@" >"$log" 2>&1 & }
final() { echo "$1/checkpoints/step-00000024"; }
# Same final weights, optimizer state and losses as the reference.
same_as_ref() {
  local run=$1
  cmp -s "$(final "$ref")/model.safetensors" "$(final "$run")/model.safetensors" &&
    cmp -s "$(final "$ref")/optim-rank00000.safetensors" "$(final "$run")/optim-rank00000.safetensors" &&
    [ "$(losses "$run")" = "$(losses "$ref")" ]
}
losses() { grep -o '"step":[0-9]*,"loss":[^,]*' "$1/metrics.jsonl"; }
# Runs the same command until the run reports it finished (at most 5 times).
finish() {
  local run=$1 i
  for i in 1 2 3 4 5; do
    train "$run" >"$run.log" 2>&1 && grep -q "finished at step 24\|nothing to train" "$run.log" && return 0
  done
  return 1
}

ref="$work/ref"
train "$ref" >"$work/ref.log" 2>&1 || { echo "the reference run failed:"; cat "$work/ref.log"; exit 1; }

# Blocks until run $1 has logged step $2 (at most a minute).
wait_step() { for _ in $(seq 3000); do grep -q "\"step\":$2," "$1/metrics.jsonl" 2>/dev/null && return; sleep 0.02; done; }

# 1. SIGKILL at a random step (steps take ~25 ms here, so the kill lands a step or two later,
#    sometimes inside a save), then the same command until done: bit-identical.
for i in $(seq 1 "$kills"); do
  run="$work/kill-$i" at=$((1 + RANDOM % 20))
  train_bg "$run" "$run.first.log"
  pid=$!
  wait_step "$run" "$at"
  kill -9 "$pid" 2>/dev/null
  wait "$pid" 2>/dev/null
  status=$?
  if [ "$status" != 137 ]; then fail "kill -9 after step $at" "the run was not killed (exit $status)"; continue; fi
  if finish "$run" && same_as_ref "$run"; then pass "kill -9 after step $at"; else fail "kill -9 after step $at" "see $run.log"; fi
done

# 2. SIGKILL inside a save, at each failpoint.
for point in checkpoint.after_shards checkpoint.before_rename; do
  run="$work/save-$point"
  train "$run" --set train.stop_at=6 >"$run.log" 2>&1
  export PWM_FAILPOINT=$point
  train_bg "$run" "$run.fp.log"
  pid=$!
  unset PWM_FAILPOINT
  for _ in $(seq 600); do grep -q PWM_FAILPOINT "$run.fp.log" && break; sleep 0.1; done
  kill -9 "$pid" 2>/dev/null
  wait "$pid" 2>/dev/null
  if finish "$run" && same_as_ref "$run"; then pass "kill -9 inside a save ($point)"; else fail "kill -9 inside a save ($point)" "see $run.log"; fi
done

# 3. Preemption (SIGTERM): a checkpoint and exit 0, then a bit-identical resume.
run="$work/preempt"
train_bg "$run" "$run.first.log"
pid=$!
wait_step "$run" 2
kill -TERM "$pid"
if wait "$pid" && grep -q "preemption signal" "$run.first.log" && finish "$run" && same_as_ref "$run"; then pass "SIGTERM preemption"; else fail "SIGTERM preemption" "see $run.first.log and $run.log"; fi

# 4. Corruption of the newest checkpoint: named and refused, or fallen back from.
corrupt() { # name, how (a shell snippet on $ck), expected message
  local name=$1 how=$2 msg=$3 run="$work/corrupt-$1" ck
  train "$run" --set train.stop_at=12 >"$run.log" 2>&1
  ck="$run/checkpoints/step-00000012"
  eval "$how"
  if train "$run" --set checkpoint.on_corrupt=refuse >"$run.refuse.log" 2>&1; then fail "corrupt: $name" "trained under on_corrupt = refuse"; return; fi
  grep -q "$msg" "$run.refuse.log" || { fail "corrupt: $name" "refusal does not say '$msg' (see $run.refuse.log)"; return; }
  if finish "$run" && grep -q "skipping damaged checkpoint" "$run.log" && same_as_ref "$run"; then pass "corrupt: $name"; else fail "corrupt: $name" "no clean fallback (see $run.log)"; fi
}
corrupt "flipped weight byte" 'printf "\xff" | dd of="$ck/model.safetensors" bs=1 seek=200 conv=notrunc 2>/dev/null' "corrupt"
corrupt "truncated optimizer file" 'truncate -s 100 "$ck/optim-rank00000.safetensors"' "truncated"
corrupt "deleted manifest" 'rm "$ck/manifest.json"' "no readable manifest"
corrupt "edited data cursor" 'sed -i "s/\"cursor\": 96/\"cursor\": 100/" "$ck/manifest.json"' "changed after it was written"

# 5. A second trainer on a live run directory is refused, naming the holder.
run="$work/second"
train_bg "$run" "$run.first.log" --set train.steps=100000 --set checkpoint.every=0
pid=$!
for _ in $(seq 600); do grep -q '"pid"' "$run/pwm.lock" 2>/dev/null && break; sleep 0.1; done
if train "$run" >"$run.log" 2>&1; then fail "second trainer" "it trained"; elif grep -q "pid $pid" "$run.log"; then pass "second trainer refused"; else fail "second trainer" "no pid in $run.log"; fi
kill -9 "$pid" 2>/dev/null
wait "$pid" 2>/dev/null

# 6. Disk full (a tmpfs in a private mount namespace).
if unshare -m true 2>/dev/null; then
  mkdir -p "$work/disk"
  dcfg="$work/disk.toml"
  sed -e 's/^steps = 24/steps = 12/' -e 's/^every = 3/every = 4/' "$cfg" >"$dcfg"
  out=$(unshare -m bash "$here/disk_full.sh" "$work/disk" "$pwm" "$dcfg" 2>&1)
  case $? in
    0) pass "disk full" ;;
    77) skip "disk full" "$out" ;;
    *) fail "disk full" "$(echo "$out" | head -3)" ;;
  esac
else
  skip "disk full" "needs unshare -m (root or user namespaces)"
fi

echo "$passed passed, $failed failed$([ "$skipped" -gt 0 ] && echo ", $skipped skipped")"
[ "$failed" = 0 ]

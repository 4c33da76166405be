#!/usr/bin/env bash
# One disk-full trial: a run directory on a small tmpfs that is filled up.
#
#   unshare -m bash tests/faults/disk_full.sh MOUNT_DIR PWM_BINARY CONFIG
#
# Run it inside a private mount namespace (`unshare -m`, as root or with user namespaces), so
# the tmpfs mounted on MOUNT_DIR vanishes with the trial. CONFIG is a tiny config of 12 steps
# that checkpoints every 4. Exits 0 when every guarantee held, 77 when no tmpfs can be mounted,
# 1 otherwise, printing what happened:
# 1. a run stops at step 4 with a checkpoint;
# 2. with less room left than a checkpoint needs, the next save fails with ENOSPC, and the
#    failed save leaves no .tmp-step-* directory or temporary file behind;
# 3. with the disk completely full, the next start is refused before the first step;
# 4. with room again, the same command resumes from step 4 and finishes, no clean-up by hand.
set -u
mnt=$1 pwm=$2 cfg=$3
mount -t tmpfs -o size=4m tmpfs "$mnt" || { echo "cannot mount a tmpfs on $mnt"; exit 77; }
run="$mnt/run" log="$mnt/../disk_full.log"
fail() { echo "FAILED: $*"; cat "$log"; exit 1; }
train() { "$pwm" train --config "$cfg" --run-dir "$run" --set logging.tensorboard=false "$@" >"$log" 2>&1; }
avail() { df --output=avail -B1 "$mnt" | tail -1 | tr -d ' '; }

train --set train.stop_at=4 || fail "the first run did not reach step 4"
ckpt_bytes=$(du -sb "$run/checkpoints/step-00000004" | cut -f1)

# 2. Leave room for the start-up probe (64 KiB) and the log lines, not for a checkpoint.
room=$((96 * 1024))
[ "$ckpt_bytes" -gt $((room + 32 * 1024)) ] || fail "checkpoint of $ckpt_bytes bytes is too small for this trial"
fallocate -l $(($(avail) - room)) "$mnt/fill" || fail "cannot fill the disk"
if train; then fail "the run finished on a full disk"; fi
grep -q "No space left on device" "$log" || fail "the failed save did not say why"
echo "save failed: No space left on device"
left=$(find "$run" -name '.tmp-step-*' -o -name '.*.tmp-*' -o -name '.prune-*')
[ -z "$left" ] || fail "temporaries left behind: $left"
echo "no temporaries left"

# 3. Completely full: refused before the first step (no new metrics line).
lines=$(wc -l <"$run/metrics.jsonl")
fallocate -l $(($(avail))) "$mnt/fill2" 2>/dev/null || dd if=/dev/zero of="$mnt/fill2" bs=4096 2>/dev/null
if train; then fail "the run started on a full disk"; fi
grep -q "not writable (checked before the first step)" "$log" || fail "a full disk was not refused at start"
[ "$(wc -l <"$run/metrics.jsonl")" = "$lines" ] || fail "steps ran on a full disk"
echo "refused before the first step"

# 4. Room again: the same command resumes and finishes.
rm -f "$mnt/fill" "$mnt/fill2"
train || fail "the run did not restart after space was freed"
grep -q "step-00000004" "$log" && grep -q "finished at step 12" "$log" || fail "did not resume from step 4 and finish"
echo "resumed and finished"

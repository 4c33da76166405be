#!/usr/bin/env bash
# Builds the release binary here and stages what a GPU-machine run needs in .device/
# (git-ignored): the stripped binary and the configs. The device tool carries `.device`.
#   benches/gpu/prepare.sh && <device run with carry [".device"]> bash benches/gpu/<script>.sh
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
# The shims and kernels fall back to the unfused ops when they do not compile (a build
# warning, not an error): a GPU run must not measure such a binary, so say so and stop.
cargo build --release --no-default-features --bin pwm --example dist_selftest 2>&1 | tee /tmp/pwm-prepare-build.log
if grep -E "did not compile|nvcc failed|not found .*; |wgmma serialized" /tmp/pwm-prepare-build.log; then
  echo "a shim or the CUDA kernels did not build, or ptxas serialized a kernel's wgmma (above): not staging this binary" >&2
  exit 1
fi
mkdir -p .device
cp target/release/pwm .device/pwm
# The NCCL self-test on one GPU (stream-ordering proofs), which round4.sh runs first.
cp target/release/examples/dist_selftest .device/dist_selftest
# The GPU tests of the fused kernels and of the two attention kernels (tests/fused_ops.rs,
# tests/bounded_attention.rs, tests/decode_attention.rs, tests/greedy_head.rs, tests/row_gemv.rs, tests/linear_grad.rs, tests/optimizer_overlap.rs, tests/deferred_zero.rs), which the round scripts run on the GPU: rebuilt and staged here
# every time, so a stale test binary never runs against a newer pwm.
for t in fused_ops bounded_attention decode_attention greedy_head row_gemv linear_grad optimizer_overlap deferred_zero; do
  exe=$(cargo test --release --no-default-features --test "$t" --no-run --message-format=json 2>/dev/null \
    | python3 -c 'import json,sys; t=sys.argv[1]; print([m["executable"] for m in map(json.loads, sys.stdin) if m.get("executable") and m["target"]["name"] == t][-1])' "$t")
  cp "$exe" ".device/$t"
done
strip .device/pwm .device/dist_selftest .device/fused_ops .device/bounded_attention .device/decode_attention .device/greedy_head .device/row_gemv .device/linear_grad .device/optimizer_overlap .device/deferred_zero 2>/dev/null || true
ldd .device/pwm | grep libtorch_cuda.so >/dev/null || { echo "the binary does not link libtorch_cuda.so: it would run on the CPU there" >&2; exit 1; }
ls -la .device

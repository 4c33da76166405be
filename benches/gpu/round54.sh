#!/usr/bin/env bash
# The fifteenth session's calls, on the binary with deferred gradient zeroing on by default (the
# weight-gradient GEMMs overwrite their slots; only the rest of the flat buffer is zeroed):
#   `train`: the GPU tests (tests/deferred_zero.rs in bf16, and tests/bounded_attention.rs with
#   its twelfth mode, the exact default, never yet run on a GPU), the fine-tuning step with the
#   deferral against PWM_DEFER_GRAD_ZERO=0 (interleaved, twice each), the strongest PyTorch
#   anchor in the same call, planning, forecasting, and the trainer on the GPU
#   (trainer_overlap.sh: with the deferral the overlap-off run must still log what the
#   overlap-on run and the resumed run log);
#   `pretrain`: the pretraining step the same way, its anchor, and its profile;
#   `both`: the tests and both steps' A/Bs and anchors in one call (machines scarce).
#   benches/gpu/prepare.sh && <device run, carry [".device/pwm", ".device/deferred_zero", ".device/bounded_attention"]> TOTAL_S=570 bash benches/gpu/round54.sh train
set -uo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/../.."
MODE="${1:?usage: round54.sh train|pretrain|both}"
source benches/gpu/capped.sh
REF=benches/reference/pwm_reference.py
ON=(env PWM_DEFER_GRAD_ZERO=1)
OFF=(env PWM_DEFER_GRAD_ZERO=0)
case "$MODE" in
  train)
    gpu_test deferred_zero 40 12
    gpu_test bounded_attention 70 30
    STEP=(bench train --device cuda --size paper --steps 10)
    ANCHOR=("$PYTHON" $REF train --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex)
    ;;
  pretrain)
    STEP=(bench pretrain --device cuda --size paper --steps 10)
    ANCHOR=("$PYTHON" $REF pretrain --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex)
    ;;
  both)
    # One call for everything when machines are scarce, the most needed first: the tests, both
    # A/Bs, then each anchor followed by a second A/B (the capped runner skips what no longer fits).
    gpu_test deferred_zero 40 12
    gpu_test bounded_attention 70 30
    TRAIN=(bench train --device cuda --size paper --steps 10)
    PRETRAIN=(bench pretrain --device cuda --size paper --steps 10)
    for s in TRAIN PRETRAIN; do
      declare -n S=$s
      run 30 "${ON[@]}" "$PWM" "${S[@]}"
      run 30 "${OFF[@]}" "$PWM" "${S[@]}"
    done
    run 200 "$PYTHON" $REF train --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
    run 30 "${ON[@]}" "$PWM" "${TRAIN[@]}"
    run 30 "${OFF[@]}" "$PWM" "${TRAIN[@]}"
    run 200 "$PYTHON" $REF pretrain --device cuda --size paper --commit "$COMMIT" --sparse-logits --compile --attention flex
    run 30 "${ON[@]}" "$PWM" "${PRETRAIN[@]}"
    run 30 "${OFF[@]}" "$PWM" "${PRETRAIN[@]}"
    ls -la "$OUT"
    exit 0
    ;;
  *) echo "unknown mode $MODE" >&2; exit 2 ;;
esac
run 30 "${ON[@]}" "$PWM" "${STEP[@]}"
run 30 "${OFF[@]}" "$PWM" "${STEP[@]}"
run 200 "${ANCHOR[@]}"
run 30 "${ON[@]}" "$PWM" "${STEP[@]}"
run 30 "${OFF[@]}" "$PWM" "${STEP[@]}"
if [ "$MODE" = train ]; then
  run 30 "$PWM" bench plan --device cuda --size paper --batch 1
  run 20 "$PWM" bench forecast --device cuda --size paper
  [ "$(left)" -gt 40 ] && timeout "$(left)" bash benches/gpu/trainer_overlap.sh > "$OUT/trainer_overlap.txt" 2>&1
else
  run 30 "${ON[@]}" "$PWM" "${STEP[@]}"
  # Where the pretraining step's time goes now (kernels by operator, idle gaps).
  rm -rf /tmp/profp; run 50 "$PWM" bench pretrain --device cuda --size paper --steps 3 --profile /tmp/profp
  t=/tmp/profp/pretrain-step.trace.json
  if [ -f "$t" ]; then
    "$PYTHON" benches/gpu/trace_ops.py "$t" --top 45 > "$OUT/trace_pretrain.jsonl"
    "$PYTHON" benches/gpu/gaps.py "$t" --marker adamw --top 12 > "$OUT/gaps_pretrain.jsonl"
  fi
fi
ls -la "$OUT"

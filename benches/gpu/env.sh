# Sourced by the GPU-machine scripts: point the loader at that machine's own libtorch 2.11.
# PYTHON (default `python`, the machine's torch environment) and PWM (default .device/pwm, staged
# by prepare.sh) can be overridden, e.g. to try a script on the development machine.
export PYTHON="${PYTHON:-python}"
TORCH_DIR="$("$PYTHON" -c 'import torch,os;print(os.path.dirname(torch.__file__))')"
# The fused kernels link libcudart.so.13 directly: take the one libtorch loads (the wheel's
# nvidia/cu13/lib), never a second copy.
export LD_LIBRARY_PATH="$TORCH_DIR/lib:$(ls -d "$TORCH_DIR"/../nvidia/cu*/lib 2>/dev/null | head -1):${LD_LIBRARY_PATH:-}"
export PWM="${PWM:-.device/pwm}"
OUT="${OUT:-/tmp/out}"; mkdir -p "$OUT"
# For the scripts that run pwm commands in a scratch folder $W: `step CMD...` runs one, keeping
# its log in $W/last.log and printing its tail and exit status; $q quiets progress bars.
q="--set logging.progress=false"
step() { echo "== $*"; "$@" >"$W/last.log" 2>&1; local rc=$?; tail -2 "$W/last.log"; echo "rc=$rc"; }
# `pack_study DIR`: a study folder's results into $OUT/study.tgz (every finished cell's
# result.json, the runs' and the pretraining runs' jsonl logs, the table and plots; no
# checkpoints), and table.md / table.json into $OUT when the grid completed.
pack_study() {
  local S="$1"
  tar czf "$OUT/study.tgz" -C "$S" $(cd "$S" && find . \( -name result.json -o -name study.toml -o -name "table.*" -o -name "*.png" -o -name "*.jsonl" \) | grep -v checkpoints) 2>/dev/null
  for f in table.md table.json; do [ -f "$S/$f" ] && cp "$S/$f" "$OUT/"; done
}

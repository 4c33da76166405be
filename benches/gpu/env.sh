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

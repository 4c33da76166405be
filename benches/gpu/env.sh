# Sourced by the GPU-machine scripts: point the loader at that machine's own libtorch 2.11.
export LD_LIBRARY_PATH="$(python -c 'import torch,os;print(os.path.dirname(torch.__file__))')/lib:${LD_LIBRARY_PATH:-}"
export PWM=.device/pwm
OUT="${OUT:-/tmp/out}"; mkdir -p "$OUT"

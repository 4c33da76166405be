"""What every PyTorch reference bench shares with `pwm bench` (src/bench/mod.rs, cuda_mem.rs):
the command-line conventions and defaults, median timing between device synchronisations, the
peak-memory probe and the JSON line header. Only torch and the standard library.
"""
import json
import os
import subprocess
import time

import torch

SIZES = ("paper", "tiny")


def sync(device):
    if device == "cuda":
        torch.cuda.synchronize()


def device_name(device):
    return torch.cuda.get_device_name(0) if device == "cuda" else "cpu"


def median(xs):
    return sorted(xs)[len(xs) // 2]


def time_steps(device, warmup, steps, f, probe=None):
    """`f` warmup times unmeasured, then steps times, each timed (ms) from a synchronised device
    to a synchronised device; the probe (if any) is told when the warm-up ends."""
    for _ in range(warmup):
        f()
    sync(device)
    if probe is not None:
        probe.after_warmup()
    ms = []
    for _ in range(steps):
        sync(device)
        t0 = time.perf_counter()
        f()
        sync(device)
        ms.append((time.perf_counter() - t0) * 1e3)
    return ms


def time_back_to_back(device, steps, f):
    """The mean time (ms) of `steps` runs of `f` back to back, from one synchronised device to
    the next (after time_steps' warm-up): pwm's `time_back_to_back`, the time a step takes in a
    run, where nothing forces the device idle between steps."""
    sync(device)
    t0 = time.perf_counter()
    for _ in range(steps):
        f()
    sync(device)
    return (time.perf_counter() - t0) * 1e3 / max(steps, 1)


def host_peak():
    try:
        for line in open("/proc/self/status"):
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return None


class MemProbe:
    """Peak memory over the whole run (warm-up included) and over the measured steps:
    torch.cuda.max_memory_allocated, or the peak RSS (VmHWM) on the CPU (src/bench/cuda_mem.rs)."""

    def __init__(self, device):
        self.device = device
        self.warmup_peak = None
        self.reset = self._reset()

    def _reset(self):
        if self.device == "cuda":
            torch.cuda.reset_peak_memory_stats()
            return True
        try:
            with open("/proc/self/clear_refs", "w") as f:
                f.write("5")
            return True
        except OSError:
            return False

    def _read(self):
        return torch.cuda.max_memory_allocated() if self.device == "cuda" else host_peak()

    def after_warmup(self):
        self.warmup_peak = self._read()
        self._reset()

    def finish(self):
        steady = self._read()
        seen = [x for x in (self.warmup_peak, steady) if x is not None]
        whole = max(seen) if seen else None
        out = dict(peak_mem_bytes=whole, peak_mem_steady_bytes=steady)
        if self.device == "cuda":
            out.update(peak_reserved_bytes=torch.cuda.max_memory_reserved(), peak_mem_method="torch.cuda.max_memory_allocated")
        else:
            out.update(peak_mem_method="VmHWM (peak RSS of the process, reset before the benchmark)" if self.reset
                       else "VmHWM (peak RSS since process start)")
        return out


def commit(args):
    if args.commit:
        return args.commit
    if os.environ.get("PWM_COMMIT"):
        return os.environ["PWM_COMMIT"]
    try:
        here = os.path.dirname(os.path.abspath(__file__))
        return subprocess.run(["git", "describe", "--always", "--dirty", "--abbrev=12"], cwd=here, capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def emit(args, bench, fields, versions=None):
    """Prints the JSON line: the header pwm's lines carry (`impl` = "torch"), library versions,
    then `fields`."""
    line = dict(bench=bench, impl="torch", device=device_name(args.device), date=time.strftime("%Y-%m-%d", time.gmtime()),
                commit=commit(args), torch=torch.__version__, **(versions or {}), threads=torch.get_num_threads())
    line.update(fields)
    print(json.dumps(line), flush=True)
    return line


def rounded(x, d):
    return None if x is None else round(x, d)


def add_common_args(ap):
    """The options every reference shares with `pwm bench` (same names, same defaults)."""
    ap.add_argument("--size", choices=SIZES)
    ap.add_argument("--device", choices=["cpu", "cuda"], help="default: cuda when torch sees a GPU")
    ap.add_argument("--batch", type=int)
    ap.add_argument("--steps", type=int)
    ap.add_argument("--warmup", type=int)
    ap.add_argument("--threads", type=int)
    ap.add_argument("--commit")


def resolve_common(ap, a, low_precision):
    """Defaults of `pwm bench` (src/bench/mod.rs, `Ctx::new`): paper size on CUDA, tiny on the
    CPU; `low_precision` (the reference's name for bf16) on CUDA and for the paper size, else
    "fp32"; 10 measured steps after 3 warm-up ones on CUDA, 3 after 1 on the CPU."""
    a.device = a.device or ("cuda" if torch.cuda.is_available() else "cpu")
    if a.device == "cuda" and not torch.cuda.is_available():
        ap.error("--device cuda but torch sees no CUDA device")
    cuda = a.device == "cuda"
    a.size = a.size or ("paper" if cuda else "tiny")
    a.dtype = a.dtype or (low_precision if cuda or a.size == "paper" else "fp32")
    a.steps = max(1, a.steps or (10 if cuda else 3))
    a.warmup = a.warmup if a.warmup is not None else (3 if cuda else 1)
    if a.threads:
        torch.set_num_threads(a.threads)
    if cuda:
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    return a

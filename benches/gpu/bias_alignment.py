"""Does a misaligned bias slow F.linear down? The forward GEMMs of the paper model on a bias at
element offset 0, 2 and 8 of a larger buffer (what a packed flat parameter buffer gives), and the
kernel cuBLAS(Lt) picks for each. One JSON line per case.

  python benches/gpu/bias_alignment.py
"""
import json

import torch
import torch.nn.functional as F
from torch.profiler import ProfilerActivity, profile


def time_ms(fn, iters=50):
    for _ in range(5):
        fn()
    torch.cuda.synchronize()
    start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
    start.record()
    for _ in range(iters):
        fn()
    end.record()
    torch.cuda.synchronize()
    return start.elapsed_time(end) / iters


def top_kernel(fn):
    with profile(activities=[ProfilerActivity.CUDA]) as p:
        fn()
        torch.cuda.synchronize()
    events = [e for e in p.key_averages() if e.device_type == torch.autograd.DeviceType.CUDA]
    return max(events, key=lambda e: e.self_device_time_total).key[:90] if events else "?"


def main():
    torch.manual_seed(0)
    m, k = 4 * 1651, 2048  # the fine-tuning batch: B4 L1651, hidden 2048
    x = torch.randn(m, k, device="cuda", dtype=torch.bfloat16)
    for name, n in [("q/k/v/dense", 2048), ("fc1", 8192)]:
        w = torch.randn(n, k, device="cuda", dtype=torch.bfloat16) * 0.02
        buf = torch.zeros(n + 64, device="cuda", dtype=torch.bfloat16)
        for offset in [0, 2, 8]:
            b = buf[offset:offset + n]
            fn = lambda: F.linear(x, w, b)
            ms = time_ms(fn)
            print(json.dumps({"bench": "bias_alignment", "gemm": name, "m": m, "n": n, "k": k, "bias_offset_elems": offset,
                              "bias_align_bytes": (b.data_ptr() & -b.data_ptr()), "ms": round(ms, 4),
                              "tflops": round(2 * m * n * k / ms / 1e9, 1), "kernel": top_kernel(fn)}), flush=True)


if __name__ == "__main__":
    main()

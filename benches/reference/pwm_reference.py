"""PyTorch reference for pwm's GPU benchmarks: the paper's Python stack on the same shapes.

Hugging Face `PhiForCausalLM` with qk_layernorm and partial rotary (Show-o's transformer),
vocabulary 66690, the PWM block mask of the nuScenes fine-tuning sequence, bf16 autocast over
fp32 parameters with fused AdamW (the Accelerate / DeepSpeed-free baseline), and KV-cached
frame-at-a-time forecasting. Prints one JSON object per line.

  python benches/reference/pwm_reference.py train    [--size paper|tiny] [--batch 4] [--steps 10]
  python benches/reference/pwm_reference.py plan     [--size paper|tiny] [--iters 10]
"""
import argparse
import json
import time

import torch
from transformers import PhiConfig, PhiForCausalLM

SIZES = {
    "paper": dict(hidden_size=2048, num_hidden_layers=24, num_attention_heads=32, intermediate_size=8192),
    "tiny": dict(hidden_size=64, num_hidden_layers=2, num_attention_heads=4, intermediate_size=256),
}
VOCAB = 66690
SOI, EOI, SOD, EOD = 50296, 50297, 50298, 50299


def nuscenes_layout(ctx=448, dyn=28, hist=11, future=11, prompt=28, answer=20, acts=7):
    """Segments of the nuScenes fine-tuning sequence: (kind, length); kind 'img' is a frame."""
    seg = [("text", 2 + prompt), ("img", ctx + 2)]
    seg += [("img", dyn + 2)] * hist
    seg += [("img", ctx + 2), ("text", 2 + 1 + answer)]
    first_future = sum(n for _, n in seg)
    seg += [("img", dyn + 2)] * future
    seg += [("text", acts)]
    return seg, first_future


def block_mask(segments, device):
    """Boolean [L, L], True = may attend: causal, plus full attention inside each frame."""
    L = sum(n for _, n in segments)
    m = torch.ones(L, L, dtype=torch.bool, device=device).tril()
    pos = 0
    for kind, n in segments:
        if kind == "img":
            m[pos:pos + n, pos:pos + n] = True
        pos += n
    return m


def model_and_config(size, device, dtype=torch.float32):
    cfg = PhiConfig(vocab_size=VOCAB, max_position_embeddings=4096, partial_rotary_factor=0.5,
                    qk_layernorm=True, resid_pdrop=0.0, embd_pdrop=0.0, attention_dropout=0.0,
                    **SIZES[size])
    cfg._attn_implementation = "sdpa"
    model = PhiForCausalLM(cfg).to(device=device, dtype=dtype)
    return model, cfg


def flops_per_token(cfg, L, n):
    # 6N for the dense layers (forward + backward) plus attention scores and values:
    # 12 · layers · hidden · L (dense, unmasked count, as Megatron's formula).
    return 6 * n + 12 * cfg.num_hidden_layers * cfg.hidden_size * L


def sync():
    if torch.cuda.is_available():
        torch.cuda.synchronize()


def device_name():
    return torch.cuda.get_device_name(0) if torch.cuda.is_available() else "cpu"


def bench_train(args):
    device = "cuda" if torch.cuda.is_available() else "cpu"
    torch.backends.cuda.matmul.allow_tf32 = True
    torch.backends.cudnn.allow_tf32 = True
    model, cfg = model_and_config(args.size, device)
    N_PARAMS = sum(p.numel() for p in model.parameters())
    seg, _ = nuscenes_layout()
    L = sum(n for _, n in seg)
    B = args.batch
    mask = block_mask(seg, device)[None, None].expand(B, 1, L, L)
    ids = torch.randint(0, VOCAB, (B, L), device=device)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-5, betas=(0.9, 0.999), weight_decay=0.01,
                            fused=device == "cuda")
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    times = []
    for step in range(args.warmup + args.steps):
        sync()
        t0 = time.perf_counter()
        with torch.autocast(device_type=device, dtype=torch.bfloat16):
            out = model(input_ids=ids, attention_mask=mask, labels=ids)
        out.loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 4.0)
        opt.step()
        opt.zero_grad(set_to_none=True)
        sync()
        if step >= args.warmup:
            times.append(time.perf_counter() - t0)
    step_s = sorted(times)[len(times) // 2]
    tok_s = B * L / step_s
    tflops = tok_s * flops_per_token(cfg, L, N_PARAMS) / 1e12
    peak_mem = torch.cuda.max_memory_allocated() / 2**30 if device == "cuda" else 0.0
    print(json.dumps(dict(bench="train", impl="torch", device=device_name(), size=args.size, batch=B,
                          seq_len=L, dtype="bf16-autocast", params=N_PARAMS, step_time_s=step_s,
                          tokens_per_s=tok_s, tflops=tflops, peak_mem_gib=peak_mem)), flush=True)


@torch.no_grad()
def bench_plan(args):
    device = "cuda" if torch.cuda.is_available() else "cpu"
    model, cfg = model_and_config(args.size, device, torch.bfloat16 if device == "cuda" else torch.float32)
    model.eval()
    seg, first_future = nuscenes_layout()
    mask = block_mask(seg, device)
    L = sum(n for _, n in seg)
    ids = torch.randint(0, 50295, (1, L), device=device)
    frame = 30
    n_future = 11

    def run():
        from transformers import DynamicCache
        cache = DynamicCache()
        t0 = time.perf_counter()
        pre = model(input_ids=ids[:, :first_future], attention_mask=mask[None, None, :first_future, :first_future],
                    past_key_values=cache, use_cache=True)
        prev = ids[:, first_future - frame:first_future]
        logits = pre.logits[:, -frame:]
        sync()
        t_prefill = time.perf_counter() - t0
        pos = first_future
        for _ in range(n_future):
            # Each future frame is one forward step of 30 tokens fed with the previous frame's
            # argmax codes (dynamic-code slice of the vocabulary).
            nxt = logits[..., 58498:].argmax(-1) + 58498
            step_mask = mask[None, None, pos:pos + frame, :pos + frame]
            out = model(input_ids=nxt, attention_mask=step_mask, past_key_values=cache, use_cache=True)
            logits = out.logits
            pos += frame
        sync()
        t_forecast = time.perf_counter() - t0 - t_prefill
        model(input_ids=ids[:, -7:], attention_mask=mask[None, None, pos:pos + 7, :pos + 7],
              past_key_values=cache, use_cache=True)
        sync()
        return t_prefill, t_forecast, time.perf_counter() - t0

    for _ in range(args.warmup):
        run()
    res = [run() for _ in range(args.iters)]
    med = lambda i: sorted(r[i] for r in res)[len(res) // 2]
    print(json.dumps(dict(bench="plan", impl="torch", device=device_name(), size=args.size, batch=1,
                          seq_len=L, dtype=str(next(model.parameters()).dtype).replace("torch.", ""),
                          prefill_s=med(0), forecast_s=med(1), latency_s=med(2),
                          forecast_frames_per_s=n_future / med(1))), flush=True)


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("bench", choices=["train", "plan"])
    ap.add_argument("--size", default="paper", choices=list(SIZES))
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=3)
    a = ap.parse_args()
    {"train": bench_train, "plan": bench_plan}[a.bench](a)

"""PyTorch reference for pwm's benchmarks: the paper's Python stack on the same shapes.

Hugging Face `PhiForCausalLM` with qk_layernorm and partial rotary (Show-o's transformer), the
PWM vocabulary (66690 ids at the paper size), the PWM block mask (causal, full inside every
image frame), bf16 autocast over fp32 parameters with fused AdamW (the Accelerate-style
baseline), and KV-cached (DynamicCache) frame-at-a-time forecasting. The sequences, losses,
planning heads, step recipe and FLOP formula are those of `pwm bench` (src/bench/), so each
line compares with the pwm line of the same `bench` and `size`.

  python benches/reference/pwm_reference.py pretrain  [--size paper|tiny] [--batch 4] [--frames 24] [--sparse-logits] [--compile] [--attention sdpa|flex]
  python benches/reference/pwm_reference.py train     [--size paper|tiny] [--batch 4] [--sparse-logits] [--compile] [--attention sdpa|flex]
  python benches/reference/pwm_reference.py forecast  [--size paper|tiny] [--frames 24]
  python benches/reference/pwm_reference.py plan      [--size paper|tiny]
  python benches/reference/pwm_reference.py selfcheck            # tiny, CPU: mask and cache checks
  common: [--device cpu|cuda] [--steps N] [--warmup N] [--commit REV] [--threads N]

The training benches project every position to the vocabulary by default, as the paper's
Hugging Face stack does (`logits` = "full" in the line). `--sparse-logits` applies lm_head and
the CE at the supervised rows only, in chunks, as pwm trains (`logits` = "supervised"), for a
like-for-like comparison.

The strongest anchor a PyTorch user could run instead: `--compile` wraps the forward + losses in
`torch.compile` (Inductor; backward through AOTAutograd), and `--attention flex` replaces the
boolean-mask SDPA by FlexAttention with a BlockMask of the PWM rule (each row sees a prefix of
the keys: up to the end of its frame for frame tokens, up to itself otherwise), so tiles above
every row's bound are skipped. The line records both (`compiled`, `attention`).

Prints one JSON object per line (`impl` = "torch"). Needs only torch, transformers and
safetensors (no network). Random, seeded weights.
"""
import argparse
import inspect
import sys
import time

import torch
import transformers
from transformers import DynamicCache, PhiConfig, PhiForCausalLM

import bench_common as common
from bench_common import MemProbe, device_name, median, rounded, sync, time_back_to_back, time_steps
from pwm_losses import IGNORE, vocab_losses

SIZES = {
    "paper": dict(hidden_size=2048, num_hidden_layers=24, num_attention_heads=32, intermediate_size=8192),
    "tiny": dict(hidden_size=64, num_hidden_layers=2, num_attention_heads=4, intermediate_size=256),
}
# Vocabulary layouts (src/vocab.rs): text ids, [PAD], 9 specials, context codes, mask, dynamic codes.
VOCABS = {
    "paper": dict(text=50295, sot_eot=50256, ctx=8192, dyn=8192),
    "tiny": dict(text=512, sot_eot=511, ctx=512, dyn=512),
}
HEADS_HIDDEN = {"paper": 1024, "tiny": 64}
# Dense bf16 peak TFLOP/s (src/observe/sink.rs).
PEAK_TFLOPS = [("H200", 989.0), ("H100", 989.0), ("A800", 312.0), ("A100", 312.0)]
CTX_TOKENS, DYN_TOKENS, CONTEXT_EVERY = 448, 28, 10
SEED = 0


class Vocab:
    def __init__(self, text, sot_eot, ctx, dyn):
        self.text, self.eot, self.ctx, self.dyn = text, sot_eot, ctx, dyn
        self.pad = text
        (self.soi, self.eoi, self.sod, self.eod, self.t2i, self.mmu, self.t2d, self.act,
         self.lvg) = range(text + 1, text + 10)
        self.ctx_off = text + 10
        self.dyn_off = self.ctx_off + ctx + 1  # after Show-o's mask token
        self.total = self.dyn_off + dyn


class Seq:
    """A sequence under construction: ids, labels and image blocks (start, end)."""

    def __init__(self):
        self.ids, self.text_labels, self.frame_labels, self.blocks = [], [], [], []

    def causal(self, ids, supervised=False):
        start = len(self.ids)
        self.ids += list(ids)
        self.text_labels += list(ids) if supervised else [IGNORE] * len(ids)
        self.frame_labels += [IGNORE] * len(ids)
        return start, len(self.ids)

    def block(self, ids):
        span = self.causal(ids)
        self.blocks.append(span)
        return span

    def link(self, a, b):
        """Outputs of frame a are trained on the tokens of frame b (next-frame labels)."""
        for i in range(a[1] - a[0]):
            self.frame_labels[a[0] + i] = self.ids[b[0] + i]

    def unchanged(self):
        return [l == t and l != IGNORE for l, t in zip(self.frame_labels, self.ids)]


def block_mask(blocks, length, device):
    """Boolean [L, L], True = may attend: causal, plus full attention inside each image block."""
    m = torch.ones(length, length, dtype=torch.bool, device=device).tril()
    for s, e in blocks:
        m[s:e, s:e] = True
    return m


def key_bounds(blocks, length):
    """The PWM mask as a per-row bound: row q may attend to keys 0..=bound[q]."""
    bound = torch.arange(length)
    for s, e in blocks:
        bound[s:e] = e - 1
    return bound


def attention_mask(args, blocks, length, batch):
    """What the model is given as its mask: a boolean [B, 1, L, L] for SDPA, or a FlexAttention
    BlockMask of the same rule (one for the whole batch: every row has the same layout)."""
    dev = args.device
    if args.attention == "flex":
        from torch.nn.attention.flex_attention import create_block_mask
        bound = key_bounds(blocks, length).to(dev)
        return create_block_mask(lambda b, h, q, kv: kv <= bound[q], None, None, length, length, device=dev)
    return block_mask(blocks, length, dev)[None, None].expand(batch, 1, length, length)


def random_frames(g, v, n):
    """n dynamic frames; each code kept from the previous frame with probability 0.6."""
    prev = torch.randint(0, v.dyn, (DYN_TOKENS,), generator=g)
    out = []
    for t in range(n):
        if t > 0:
            keep = torch.rand(DYN_TOKENS, generator=g) < 0.6
            prev = torch.where(keep, prev, torch.randint(0, v.dyn, (DYN_TOKENS,), generator=g))
        out.append(prev.tolist())
    return out


def ctx_codes(g, v):
    return (torch.randint(0, v.ctx, (CTX_TOKENS,), generator=g) + v.ctx_off).tolist()


def dyn_ids(v, codes):
    return [v.sod] + [c + v.dyn_off for c in codes] + [v.eod]


def video_sequence(g, v, frames):
    """The pretraining video sample (src/sequence/video.rs)."""
    s = Seq()
    spans = []
    for t, codes in enumerate(random_frames(g, v, frames)):
        if t % CONTEXT_EVERY == 0:
            s.block([v.soi] + ctx_codes(g, v) + [v.eoi])
        spans.append(s.block(dyn_ids(v, codes)))
    for a, b in zip(spans, spans[1:]):
        s.link(a, b)
    return s


def random_text(g, v, n):
    out = []
    while len(out) < n:
        t = int(torch.randint(0, v.text, (1,), generator=g))
        if t != v.eot:
            out.append(t)
    return out


def planning_sequence(g, v, prompt=28, history=11, future=11, answer=20, num_act=7, queries=6):
    """The nuScenes planning sample (src/sequence/planning.rs) and its slot positions. `future`
    counts the forecast frames; the future block holds one more, the input-only seed frame."""
    s = Seq()
    s.causal([v.mmu, v.t2d])
    s.causal(random_text(g, v, prompt))
    s.block([v.soi] + ctx_codes(g, v) + [v.eoi])
    frames = random_frames(g, v, history + future + 1)
    for codes in frames[:history]:
        s.block(dyn_ids(v, codes))
    s.block([v.soi] + ctx_codes(g, v) + [v.eoi])
    cmd = s.causal([v.act])[0]
    ego = s.causal([v.act])[0]
    sot = s.causal([v.eot])[0]
    s.causal(random_text(g, v, answer), supervised=True)
    s.causal([v.eot], supervised=True)
    fut = [s.block(dyn_ids(v, codes)) for codes in frames[history:]]
    for a, b in zip(fut, fut[1:]):
        s.link(a, b)
    acts = s.causal([v.act] * num_act)
    slots = dict(command=cmd, ego=ego, sot=sot, future=fut, queries=list(range(acts[1] - queries, acts[1])))
    return s, slots


class PlanningHeads(torch.nn.Module):
    """Command embedding, ego MLP, action queries and action head (src/planner/heads.rs)."""

    def __init__(self, hidden, ego_dim=13, queries=6, out=2, width=1024):
        super().__init__()
        self.command_embed = torch.nn.Parameter(torch.randn(3, hidden) * 0.02)
        self.ego_mlp = torch.nn.Sequential(torch.nn.Linear(ego_dim, width), torch.nn.SiLU(), torch.nn.Linear(width, hidden))
        self.action_queries = torch.nn.Parameter(torch.zeros(queries, hidden))
        self.action_head = torch.nn.Sequential(torch.nn.Linear(hidden, width), torch.nn.SiLU(), torch.nn.Linear(width, width),
                                               torch.nn.SiLU(), torch.nn.Linear(width, out))


def hf_model(size, v, device, dtype=torch.float32, attention="sdpa"):
    cfg = PhiConfig(vocab_size=v.total, max_position_embeddings=3000, partial_rotary_factor=0.5, qk_layernorm=True,
                    resid_pdrop=0.0, embd_pdrop=0.0, attention_dropout=0.0, tie_word_embeddings=False, **SIZES[size])
    cfg._attn_implementation = {"sdpa": "sdpa", "flex": "flex_attention"}[attention]
    torch.manual_seed(SEED)
    with torch.device(device):  # initialise on the device (a 1.49 B CPU init takes long)
        model = PhiForCausalLM(cfg)
    return model.to(dtype=dtype), cfg


CACHE_KW = "cache" if "cache" in inspect.signature(transformers.PhiModel.forward).parameters else "past_key_values"


def new_cache(cfg):
    try:
        return DynamicCache(config=cfg)
    except TypeError:
        return DynamicCache()


def body(model, cache=None, **kw):
    """Final-LayerNorm hidden states of the Phi body (lm_head applied by the caller)."""
    if cache is not None:
        kw[CACHE_KW] = cache
        kw["use_cache"] = True
    return model.model(**kw).last_hidden_state


def param_counts(modules):
    n = sum(p.numel() for m in modules for p in m.parameters())
    embed = modules[0].model.embed_tokens.weight.numel()
    return n, n - embed


def train_flops_per_token(cfg, matmul_params, seq_len):
    return 6 * matmul_params + 12 * cfg.num_hidden_layers * cfg.hidden_size * seq_len


def forward_flops(cfg, matmul_params, tokens, keys):
    return tokens * (2 * matmul_params + 4 * cfg.num_hidden_layers * cfg.hidden_size * keys)


def peak_tflops(name):
    return next((v for k, v in PEAK_TFLOPS if k in name), None)


def emit(args, bench, fields):
    return common.emit(args, bench, fields, dict(transformers=transformers.__version__))


def amp(args):
    """bf16 autocast on CUDA (and for the paper size on the CPU); fp32 otherwise."""
    on = args.dtype == "bf16-autocast"
    return torch.autocast(device_type=args.device, dtype=torch.bfloat16, enabled=on)


def optimizer(modules, lr, device, with_optimizer):
    if not with_optimizer:
        return None
    params = [p for m in modules for p in m.parameters()]
    groups = [dict(params=[p for p in params if p.dim() >= 2], weight_decay=0.01),
              dict(params=[p for p in params if p.dim() < 2], weight_decay=0.0)]
    return torch.optim.AdamW(groups, lr=lr, betas=(0.9, 0.999), eps=1e-8, fused=device == "cuda")


def training_bench(args, bench, modules, cfg, batch, seq_len, loss_fn, lr, clip, extra):
    with_opt = not (args.size == "paper" and args.device == "cpu")
    opt = optimizer(modules, lr, args.device, with_opt)
    params = [p for m in modules for p in m.parameters()]
    if args.compile:
        loss_fn = torch.compile(loss_fn)
    probe = MemProbe(args.device)
    last = [float("nan")]

    def step():
        for p in params:
            p.grad = None
        with amp(args):
            loss = loss_fn()
        loss.backward()
        if opt is not None:
            torch.nn.utils.clip_grad_norm_(params, clip)
            opt.step()
        last[0] = loss.item()

    ms = time_steps(args.device, args.warmup, args.steps, step, probe)
    back_to_back = time_back_to_back(args.device, args.steps, step)
    n, matmul = param_counts(modules)
    step_ms = median(ms)
    tok_s = batch * seq_len / (step_ms / 1e3)
    tflops = tok_s * train_flops_per_token(cfg, matmul, seq_len) / 1e12
    peak = peak_tflops(device_name(args.device)) if args.device == "cuda" else None
    fields = dict(size=args.size, dtype=args.dtype, batch=batch, seq_len=seq_len, params=n, step_ms=round(step_ms, 3),
                  tokens_per_s=round(tok_s, 1), tflops=round(tflops, 4), mfu=rounded(peak and tflops / peak, 4),
                  weights="random (seeded)",
                  optimizer=("torch AdamW (fused)" if args.device == "cuda" else "torch AdamW") if opt else "none",
                  logits="supervised" if args.sparse_logits else "full",
                  compiled=bool(args.compile), attention=args.attention,
                  steps=args.steps, warmup=args.warmup, step_ms_min=round(min(ms), 3), step_ms_max=round(max(ms), 3),
                  step_ms_back_to_back=round(back_to_back, 3), tokens_per_s_back_to_back=round(batch * seq_len / (back_to_back / 1e3), 1),
                  loss=round(last[0], 4))
    fields.update(extra)
    fields.update(probe.finish())
    emit(args, bench, fields)


def default_batch(args):
    return args.batch or (1 if args.size == "paper" and args.device == "cpu" else 4)


def bench_pretrain(args):
    v = Vocab(**VOCABS[args.size])
    g = torch.Generator().manual_seed(SEED)
    frames = args.frames or 24
    B = default_batch(args)
    seqs = [video_sequence(g, v, frames) for _ in range(B)]
    L = len(seqs[0].ids)
    dev = args.device
    ids = torch.tensor([s.ids for s in seqs], device=dev)
    labels = torch.tensor([s.frame_labels for s in seqs], device=dev)
    unchanged = torch.tensor([s.unchanged() for s in seqs], device=dev)
    mask = attention_mask(args, seqs[0].blocks, L, B)
    model, cfg = hf_model(args.size, v, dev, attention=args.attention)
    losses = vocab_losses(args.sparse_logits, model, frame_labels=labels, unchanged=unchanged)

    def loss():
        return losses(body(model, input_ids=ids, attention_mask=mask))[1]

    training_bench(args, "pretrain", [model], cfg, B, L, loss, 1e-4, 1.0,
                   dict(frames=frames, context_every=CONTEXT_EVERY, task="video (DFL)"))


def planning_batch(args, v, B, g):
    dev = args.device
    items = [planning_sequence(g, v) for _ in range(B)]
    s0, slots = items[0]
    L = len(s0.ids)
    t = lambda key: torch.tensor([getattr(s, key) for s, _ in items], device=dev)
    batch = dict(ids=t("ids"), text_labels=t("text_labels"), frame_labels=t("frame_labels"),
                 unchanged=torch.tensor([s.unchanged() for s, _ in items], device=dev),
                 mask=attention_mask(args, s0.blocks, L, B),
                 command=torch.randint(0, 3, (B,), generator=g).to(dev), ego=(torch.rand(B, 13, generator=g) * 2 - 1).to(dev),
                 target=waypoint_targets(B, g).to(dev))
    return batch, slots, L, s0


def waypoint_targets(B, g, m=6):
    """x = 2, 4, … 12 m ahead, y small (as pwm's benchmark)."""
    x = torch.arange(1, m + 1, dtype=torch.float32) * 2.0
    y = (torch.rand(B, m, generator=g) * 0.4 - 0.2) * torch.arange(1, m + 1)
    return torch.stack([x.expand(B, m), y], -1)


def fill_slots(heads, x, slots, command, ego, queries=True):
    """Writes the command embedding, ego MLP output and action queries over their slots."""
    x = x.clone()
    x[:, slots["command"]] = heads.command_embed[command].to(x.dtype)
    x[:, slots["ego"]] = heads.ego_mlp(ego.to(x.dtype)).to(x.dtype)
    if queries:
        x[:, slots["queries"]] = heads.action_queries.to(x.dtype)
    return x


def bench_train(args):
    v = Vocab(**VOCABS[args.size])
    g = torch.Generator().manual_seed(SEED)
    B = default_batch(args)
    b, slots, L, _ = planning_batch(args, v, B, g)
    model, cfg = hf_model(args.size, v, args.device, attention=args.attention)
    heads = PlanningHeads(cfg.hidden_size, width=HEADS_HIDDEN[args.size]).to(args.device)
    losses = vocab_losses(args.sparse_logits, model, b["text_labels"], b["frame_labels"], b["unchanged"])

    def loss():
        x = fill_slots(heads, model.model.embed_tokens(b["ids"]), slots, b["command"], b["ego"])
        h = body(model, inputs_embeds=x, attention_mask=b["mask"])
        text, video = losses(h)
        wp = heads.action_head(h[:, slots["queries"]]).float()
        traj = (wp - b["target"]).abs().mean()
        return traj + 0.1 * text + 0.3 * video

    training_bench(args, "train", [model, heads], cfg, B, L, loss, 3e-5, 4.0,
                   dict(layout="nuscenes", history_frames=11, future_frames=11, answer_tokens=20, waypoints=6,
                        losses="0.1 text CE + 0.3 DFL + 1.0 trajectory L1"))


def next_frame_ids(v, logits_frame, dyn_lo):
    """[1, 30, V] logits of a frame -> the next frame's 30 ids (argmax over the dynamic codes)."""
    codes = logits_frame[:, 1:-1, dyn_lo:dyn_lo + v.dyn].argmax(-1) + dyn_lo
    sod = torch.full((1, 1), v.sod, device=codes.device)
    eod = torch.full((1, 1), v.eod, device=codes.device)
    return torch.cat([sod, codes, eod], 1)


FORECAST_FRAMES = 12


class DynamicDecoder:
    """The Hugging Face default decode loop: a DynamicCache, one eager forward per step."""

    def __init__(self, model, cfg, device):
        self.model, self.cfg, self.device = model, cfg, device
        self.reset()

    def reset(self):
        self.cache = new_cache(cfg=self.cfg)

    def append(self, mask, ids=None, embeds=None):
        n = (ids if embeds is None else embeds).shape[1]
        k = self.cache.get_seq_length() + n
        full = torch.ones(1, 1, n, k, dtype=torch.bool, device=self.device)
        full[..., k - n:] = mask
        kw = dict(input_ids=ids) if embeds is None else dict(inputs_embeds=embeds)
        return body(self.model, self.cache, attention_mask=full, **kw)

    def step(self, ids=None, embeds=None):
        n = (ids if embeds is None else embeds).shape[1]
        if n == 1:  # one token sees every key: no mask needed
            return body(self.model, self.cache, **(dict(input_ids=ids) if embeds is None else dict(inputs_embeds=embeds)))
        return self.append(torch.ones(n, n, dtype=torch.bool, device=self.device), ids, embeds)


class StaticDecoder:
    """The strongest PyTorch decode loop (`--compile` for forecast / plan): a StaticCache of
    fixed capacity, full-capacity masks computed on the device from the cache positions, and
    the fixed-shape steps (a 30-token frame, a 1-token text step) under
    torch.compile(mode="reduce-overhead"), i.e. Inductor kernels replayed as CUDA graphs (the
    analogue of pwm's captured decode steps, src/model/decode.rs). The prefill runs eagerly.
    `compiled=False` runs the same static-cache steps eagerly (the CPU selfcheck)."""

    def __init__(self, model, cfg, capacity, device, compiled):
        from transformers import StaticCache
        self.model, self.capacity, self.device = model, capacity, device
        self.cache = StaticCache(config=cfg, max_cache_len=capacity)
        self.keys = torch.arange(capacity, device=device)
        self.length = 0
        self.compiled = compiled
        self._step = torch.compile(self._forward, mode="reduce-overhead") if compiled else self._forward

    def _forward(self, ids, embeds, positions):
        # Every new row sees the keys up to the last new position: a whole frame sees itself.
        mask = (self.keys[None, :] <= positions[-1]).expand(positions.shape[0], self.capacity)[None, None]
        kw = dict(cache_position=positions, attention_mask=mask, use_cache=True)
        kw[CACHE_KW] = self.cache
        if embeds is None:
            kw["input_ids"] = ids
        else:
            kw["inputs_embeds"] = embeds
        return self.model.model(**kw).last_hidden_state

    def reset(self):
        self.cache.reset()
        self.length = 0

    def append(self, mask, ids=None, embeds=None):
        """n new tokens under their own [n, n] mask, seeing every cached key (eager: the prefill
        and the action chunk run once per plan, each of its own shape)."""
        n = (ids if embeds is None else embeds).shape[1]
        full = torch.zeros(1, 1, n, self.capacity, dtype=torch.bool, device=self.device)
        full[..., :self.length] = True
        full[..., self.length:self.length + n] = mask
        kw = dict(cache_position=torch.arange(self.length, self.length + n, device=self.device), attention_mask=full, use_cache=True)
        kw[CACHE_KW] = self.cache
        kw.update(dict(input_ids=ids) if embeds is None else dict(inputs_embeds=embeds))
        self.length += n
        return self.model.model(**kw).last_hidden_state

    def step(self, ids=None, embeds=None):
        """n new tokens (a frame, or one text token), all visible to each other."""
        n = (ids if embeds is None else embeds).shape[1]
        positions = torch.arange(self.length, self.length + n, device=self.device)
        self.length += n
        if self.compiled:
            torch.compiler.cudagraph_mark_step_begin()
        return self._step(ids, embeds, positions).clone()


@torch.no_grad()
def forecast_once(model, cfg, v, ids, mask, n_future):
    """KV-cached forecast of n_future frames after the prefix `ids` (src/forecast.rs)."""
    cache = new_cache(cfg)
    h = body(model, cache, input_ids=ids, attention_mask=mask)
    logits = model.lm_head(h[:, -(DYN_TOKENS + 2):])
    frames = []
    for i in range(n_future):
        nxt = next_frame_ids(v, logits, v.dyn_off)
        frames.append(nxt)
        if i + 1 < n_future:
            k = cache.get_seq_length() + nxt.shape[1]
            step_mask = torch.ones(1, 1, nxt.shape[1], k, dtype=torch.bool, device=ids.device)
            logits = model.lm_head(body(model, cache, input_ids=nxt, attention_mask=step_mask))
    return frames


def static_forecast_once(dec, model, v, ids, mask, n_future):
    """forecast_once over a StaticDecoder: the same frames."""
    dec.reset()
    logits = model.lm_head(dec.append(mask[0, 0], ids=ids)[:, -(DYN_TOKENS + 2):])
    frames = []
    for i in range(n_future):
        nxt = next_frame_ids(v, logits, v.dyn_off)
        frames.append(nxt)
        if i + 1 < n_future:
            logits = model.lm_head(dec.step(ids=nxt))
    return frames


def inference_dtype(args):
    return torch.bfloat16 if args.dtype == "bf16-autocast" else torch.float32


def bench_forecast(args):
    v = Vocab(**VOCABS[args.size])
    g = torch.Generator().manual_seed(SEED)
    frames = args.frames or 24
    s = video_sequence(g, v, frames)
    L = len(s.ids)
    ids = torch.tensor([s.ids], device=args.device)
    mask = block_mask(s.blocks, L, args.device)[None, None]
    model, cfg = hf_model(args.size, v, args.device, inference_dtype(args))
    model.eval()
    n, matmul = param_counts([model])
    probe = MemProbe(args.device)
    if args.compile:
        dec = StaticDecoder(model, cfg, L + (DYN_TOKENS + 2) * FORECAST_FRAMES, args.device, compiled=True)
        run = torch.no_grad()(lambda k: static_forecast_once(dec, model, v, ids, mask, k))
    else:
        run = lambda k: forecast_once(model, cfg, v, ids, mask, k)
    short = time_steps(args.device, args.warmup, args.steps, lambda: run(1), probe)
    long = time_steps(args.device, args.warmup, args.steps, lambda: run(FORECAST_FRAMES))
    frame_len = DYN_TOKENS + 2
    ms_per_frame = max((median(long) - median(short)) / (FORECAST_FRAMES - 1), 1e-6)
    fps = 1e3 / ms_per_frame
    tflops = forward_flops(cfg, matmul, frame_len, L + frame_len * FORECAST_FRAMES / 2) / (ms_per_frame / 1e3) / 1e12
    peak = peak_tflops(device_name(args.device)) if args.device == "cuda" else None
    fields = dict(size=args.size, dtype=str(inference_dtype(args)).replace("torch.", "").replace("bfloat16", "bf16").replace("float32", "fp32"),
                  batch=1, seq_len=L + frame_len * (FORECAST_FRAMES - 1), params=n, history_frames=frames, history_tokens=L,
                  forecast_frames=FORECAST_FRAMES, frame_tokens=frame_len, forward_calls=FORECAST_FRAMES,
                  step_ms=round(median(long), 3), prefill_ms=round(median(short), 3), ms_per_frame=round(ms_per_frame, 4),
                  frames_per_s=round(fps, 2), frames_per_s_end_to_end=round(FORECAST_FRAMES / (median(long) / 1e3), 2),
                  tokens_per_s=round(fps * frame_len, 1), tflops=round(tflops, 4), mfu=rounded(peak and tflops / peak, 5),
                  steps=args.steps, warmup=args.warmup, sampling="greedy", weights="random (seeded)",
                  compiled=bool(args.compile), cache="static, CUDA graphs (torch.compile reduce-overhead)" if args.compile else "dynamic")
    fields.update(probe.finish())
    emit(args, "forecast", fields)


ANSWER_TOKENS = 20


def bench_plan(args):
    v = Vocab(**VOCABS[args.size])
    g = torch.Generator().manual_seed(SEED)
    b, slots, L, s0 = planning_batch(args, v, 1, g)
    dev = args.device
    model, cfg = hf_model(args.size, v, dev, inference_dtype(args))
    heads = PlanningHeads(cfg.hidden_size, width=HEADS_HIDDEN[args.size]).to(device=dev, dtype=inference_dtype(args))
    model.eval()
    with torch.no_grad():
        model.lm_head.bias[v.eot] = -1e4  # fixed-length answer, as in pwm's benchmark
    n, matmul = param_counts([model, heads])
    prefill = slots["sot"] + 1
    ids = b["ids"]
    full_mask = block_mask(s0.blocks, L, dev)
    seed_frame = ids[:, slots["future"][0][0]:slots["future"][0][1]]
    n_act = 7

    capacity = prefill + ANSWER_TOKENS + 1 + (DYN_TOKENS + 2) * len(slots["future"]) + n_act
    dec = StaticDecoder(model, cfg, capacity, dev, compiled=True) if args.compile else DynamicDecoder(model, cfg, dev)

    @torch.no_grad()
    def plan_once():
        dec.reset()
        times = [time.perf_counter()]
        # 1. prefill (prompt, history, context frames, command and ego slots, <|sot|>).
        x = fill_slots(heads, model.model.embed_tokens(ids[:, :prefill]), slots, b["command"], b["ego"], queries=False)
        h = dec.append(full_mask[:prefill, :prefill], embeds=x)
        last = h[:, -1:]
        # 2. greedy answer (text ids only), then <|eot|>.
        for _ in range(ANSWER_TOKENS):
            tok = model.lm_head(last)[:, :, :v.text].argmax(-1)
            last = dec.step(ids=tok)
        dec.step(ids=torch.full((1, 1), v.eot, device=dev))
        sync(dev)
        times.append(time.perf_counter())
        # 3. the seed frame, then each forecast frame, one forward of 30 tokens each.
        frame = seed_frame
        n_frames = len(slots["future"])
        for k in range(n_frames):
            hf = dec.step(ids=frame)
            if k + 1 < n_frames:
                frame = next_frame_ids(v, model.lm_head(hf), v.dyn_off)
        sync(dev)
        times.append(time.perf_counter())
        # 4. the <|act|> tokens (causal among themselves) with the action queries; waypoints from the action head.
        xa = model.model.embed_tokens(torch.full((1, n_act), v.act, device=dev)).clone()
        xa[:, n_act - 6:] = heads.action_queries.to(xa.dtype)
        ha = dec.append(torch.ones(n_act, n_act, dtype=torch.bool, device=dev).tril(), embeds=xa)
        wp = heads.action_head(ha[:, n_act - 6:]).float().cpu()
        times.append(time.perf_counter())
        assert wp.shape == (1, 6, 2)
        return [(b - a) * 1e3 for a, b in zip(times, times[1:])]

    probe = MemProbe(dev)
    for _ in range(args.warmup):
        plan_once()
    sync(dev)
    probe.after_warmup()
    phases = []
    for _ in range(args.steps):
        sync(dev)
        t0 = time.perf_counter()
        ph = plan_once()
        sync(dev)
        phases.append([(time.perf_counter() - t0) * 1e3] + ph)
    med = lambda i: median([p[i] for p in phases])
    latency = med(0)
    frame_len = DYN_TOKENS + 2
    processed = prefill + ANSWER_TOKENS + 1 + frame_len * len(slots["future"]) + n_act
    rest = processed - prefill
    flops = forward_flops(cfg, matmul, prefill, prefill / 2) + forward_flops(cfg, matmul, rest, prefill + rest / 2)
    tflops = flops / (latency / 1e3) / 1e12
    peak = peak_tflops(device_name(dev)) if dev == "cuda" else None
    fields = dict(size=args.size, dtype="bf16" if inference_dtype(args) == torch.bfloat16 else "fp32", batch=1, seq_len=L, params=n,
                  prefill_tokens=prefill, answer_tokens=ANSWER_TOKENS, forecast_frames=len(slots["future"]) - 1,
                  future_frames=len(slots["future"]), waypoints=6, forward_calls=1 + ANSWER_TOKENS + 1 + len(slots["future"]) + 1,
                  tokens_processed=processed, step_ms=round(latency, 3), latency_ms=round(latency, 3),
                  latency_ms_min=round(min(p[0] for p in phases), 3), latency_ms_max=round(max(p[0] for p in phases), 3),
                  prefill_and_answer_ms=round(med(1), 3), frames_ms=round(med(2), 3), actions_ms=round(med(3), 3),
                  tokens_per_s=round(processed / (latency / 1e3), 1), tflops=round(tflops, 4), mfu=rounded(peak and tflops / peak, 5),
                  steps=args.steps, warmup=args.warmup, weights="random (seeded); eot suppressed for a fixed-length answer",
                  compiled=bool(args.compile), cache="static, CUDA graphs (torch.compile reduce-overhead)" if args.compile else "dynamic")
    fields.update(probe.finish())
    emit(args, "plan", fields)


@torch.no_grad()
def bench_selfcheck(args):
    """Tiny, CPU: the block mask reaches the attention (outputs change inside a frame), the
    KV-cached forecast equals the uncached one (one full forward per frame), and the losses at
    the supervised rows equal the full-logits ones."""
    v = Vocab(**VOCABS["tiny"])
    g = torch.Generator().manual_seed(SEED)
    s = video_sequence(g, v, 4)
    L = len(s.ids)
    ids = torch.tensor([s.ids])
    mask = block_mask(s.blocks, L, "cpu")[None, None]
    model, cfg = hf_model("tiny", v, "cpu")
    model.eval()
    blk = model.lm_head(body(model, input_ids=ids, attention_mask=mask))
    causal = model.lm_head(body(model, input_ids=ids, attention_mask=torch.ones(L, L, dtype=torch.bool).tril()[None, None]))
    first = s.blocks[0][0]
    mask_matters = (blk[0, first] - causal[0, first]).abs().max().item() > 1e-6
    cached = forecast_once(model, cfg, v, ids, mask, 4)
    seq_ids, blocks, ref = list(s.ids), list(s.blocks), []
    for _ in range(4):
        t = torch.tensor([seq_ids])
        m = block_mask(blocks, len(seq_ids), "cpu")[None, None]
        logits = model.lm_head(body(model, input_ids=t, attention_mask=m))
        nxt = next_frame_ids(v, logits[:, -(DYN_TOKENS + 2):], v.dyn_off)
        ref.append(nxt)
        blocks.append((len(seq_ids), len(seq_ids) + nxt.shape[1]))
        seq_ids += nxt[0].tolist()
    cache_equal = all(torch.equal(a, b) for a, b in zip(cached, ref))
    # The static-cache decoder (`--compile` for forecast / plan, here eager) forecasts the same frames.
    dec = StaticDecoder(model, cfg, L + (DYN_TOKENS + 2) * 4, "cpu", compiled=False)
    static_equal = all(torch.equal(a, b) for a, b in zip(static_forecast_once(dec, model, v, ids, mask, 4), ref))
    # --sparse-logits scores the same: text CE and DFL from the supervised rows equal the full logits'.
    plans = [planning_sequence(g, v)[0] for _ in range(2)]
    t = lambda key: torch.tensor([getattr(p, key) for p in plans])
    labels = (t("text_labels"), t("frame_labels"), torch.tensor([p.unchanged() for p in plans]))
    hp = body(model, input_ids=t("ids"), attention_mask=block_mask(plans[0].blocks, len(plans[0].ids), "cpu")[None, None])
    dense, sparse = (vocab_losses(on, model, *labels)(hp) for on in (False, True))
    sparse_equal = all(abs(a.item() - b.item()) <= 1e-5 * max(1.0, abs(a.item())) for a, b in zip(dense, sparse))
    # --attention flex states the same rule: the per-row key bound gives the boolean mask.
    bound = key_bounds(plans[0].blocks, len(plans[0].ids))
    bounds_equal = torch.equal(torch.arange(len(bound))[None, :] <= bound[:, None], block_mask(plans[0].blocks, len(bound), "cpu"))
    ok = mask_matters and cache_equal and static_equal and sparse_equal and bounds_equal
    emit(args, "selfcheck", dict(size="tiny", mask_matters=mask_matters, cache_equal=cache_equal, static_equal=static_equal,
                                 sparse_equal=sparse_equal, bounds_equal=bounds_equal, ok=ok))
    if not ok:
        sys.exit(1)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bench", choices=["pretrain", "train", "forecast", "plan", "selfcheck"])
    common.add_common_args(ap)
    ap.add_argument("--frames", type=int)
    ap.add_argument("--dtype", choices=["bf16-autocast", "fp32"])
    ap.add_argument("--sparse-logits", action="store_true",
                    help="train / pretrain: lm_head and the CE at the supervised rows only (as pwm), not at every position")
    ap.add_argument("--compile", action="store_true", help="train / pretrain: torch.compile the forward and losses; "
                    "forecast / plan: a StaticCache with the decode steps under torch.compile(mode='reduce-overhead'), i.e. CUDA graphs")
    ap.add_argument("--attention", choices=["sdpa", "flex"], default="sdpa",
                    help="train / pretrain: SDPA with a boolean mask (Hugging Face default) or FlexAttention with the PWM BlockMask")
    a = common.resolve_common(ap, ap.parse_args(), "bf16-autocast")
    if a.attention == "flex" and a.bench not in ("train", "pretrain", "selfcheck"):
        ap.error("--attention flex applies to train and pretrain")
    {"pretrain": bench_pretrain, "train": bench_train, "forecast": bench_forecast, "plan": bench_plan,
     "selfcheck": bench_selfcheck}[a.bench](a)


if __name__ == "__main__":
    main()

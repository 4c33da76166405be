"""PyTorch reference for `pwm bench tokenizer` (issue 8): pwm's context-guided tokenizer
(tokenizer_net.py, module for module as src/image_tokenizer/ defines it) timed the way pwm times it
(src/bench/models.rs, src/image_tokenizer/bench.rs), so each line compares with the pwm line of the
same `size` and `res`:

- `res` 128x224 (`branch` "low", Q_l): encode = image -> 28 codes, decode = 28 codes -> image,
  given Q_h features of the T = 2 context frames computed beforehand (once per clip in the data
  path, so outside the timed calls);
- `res` 256x448 (`branch` "high", Q_h): encode = image -> 448 codes (and the features Q_l
  reads), decode = 448 codes -> image.

Same seeded random-weight convention, batch (8; 1 for the paper size on the CPU), parameter
dtype (bf16 weights on CUDA and for the paper size, as pwm's mixed precision; fp32 images go
in), warm-up (encode + decode pairs, unmeasured) and measured steps (median), cuDNN autotuning
on CUDA, autograd off (inference_mode). configs/paper/tokenizer.toml sets no size, so the paper
network is `TokenizerConfig::paper()` (PAPER here).

  python benches/reference/tokenizer_reference.py tokenizer [--size paper|tiny] [--batch N] [--dtype bf16|fp32]
  python benches/reference/tokenizer_reference.py selfcheck [--size tiny|paper] [--pwm PATH] [--checkpoint RUN | --no-checkpoint]
  common: [--device cpu|cuda] [--steps N] [--warmup N] [--commit REV] [--threads N]

`selfcheck` (CPU, fp32) proves it is pwm's network: (1) `pwm bench tokenizer --dump` writes its
config, weights, inputs, codes and decoded images; the config must equal PAPER / TINY, every
weight must load by name and shape (no key missing or left over), parameter counts must match
pwm's lines, and this network must give the same codes from the same images and the same
images from pwm's codes; (2) (tiny) a stage-2 tokenizer checkpoint written by `pwm train`
(trained here for 2 steps unless --checkpoint is given) loads the same way, and `pwm decode` of
random codes gives the same PNG pixels as this network. Prints one JSON line per measurement;
needs only torch, safetensors and numpy.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import tomllib
import zlib

import numpy as np
import torch
from safetensors.torch import load_file

import bench_common as common
from bench_common import MemProbe, median, sync, time_steps
from tokenizer_net import CONFIGS, ContextTokenizer, code_grid, group, latent_grid, load_pwm_weights

SEED = 0  # src/image_tokenizer/bench.rs SEED
BRANCHES = ("low", "high")  # pwm's order: Q_l, then Q_h
DTYPES = dict(bf16=torch.bfloat16, fp32=torch.float32)
REPO = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", ".."))


class TokenizerBench:
    """The tokenizer and its inputs (src/image_tokenizer/bench.rs `TokenizerBench`)."""

    def __init__(self, model, high_img, low_img, context_img):
        self.model, self.high_img, self.low_img = model, high_img, low_img
        t = model.cfg["low"]["context_frames"]
        with torch.inference_mode():
            codes, _, feats = model.encode_context(context_img)
            self.enc_ctx = {k: group(v, t, 1) for k, v in feats.items()}
            # The decoder context comes from the context CODES, as when decoding a forecast.
            self.dec_ctx = {k: group(v, t, 1) for k, v in model.context_decoder_features(codes).items()}

    @classmethod
    def random(cls, cfg, device, dtype, batch):
        torch.manual_seed(SEED)
        with torch.device(device):
            model = ContextTokenizer(cfg).to(dtype).eval()
            hi, a, t = cfg["high"], cfg["low"]["arch"], cfg["low"]["context_frames"]
            image = lambda n, c, size: torch.rand(n, c, *size) * 2 - 1
            return cls(model, image(batch, hi["image_channels"], hi["image_size"]),
                       image(batch, a["image_channels"], a["image_size"]), image(batch * t, hi["image_channels"], hi["image_size"]))

    def batch(self):
        return self.low_img.shape[0]

    def image_size(self, branch):
        cfg = self.model.cfg
        return (cfg["low"]["arch"] if branch == "low" else cfg["high"])["image_size"]

    def codes_per_image(self, branch):
        h, w = code_grid(self.model.cfg["low"]) if branch == "low" else latent_grid(self.model.cfg["high"])
        return h * w

    def params(self, branch):
        ps = self.model.low_parameters() if branch == "low" else list(self.model.context_vq_model.parameters())
        return sum(p.numel() for p in ps)

    def encode(self, branch):
        if branch == "low":
            return self.model.encode_dynamic(self.low_img, self.enc_ctx)
        return self.model.encode_context(self.high_img)[0]

    def decode(self, branch, codes):
        if branch == "low":
            return self.model.decode_dynamic(codes, self.dec_ctx)
        return self.model.decode_context(codes)


def bench_tokenizer(args):
    cuda = args.device == "cuda"
    if cuda:
        torch.backends.cudnn.benchmark = True  # as pwm bench tokenizer
    batch = args.batch or (1 if args.size == "paper" and not cuda else 8)
    bench = TokenizerBench.random(CONFIGS[args.size], args.device, DTYPES[args.dtype], batch)
    cfg = bench.model.cfg
    for branch in BRANCHES:
        probe = MemProbe(args.device)
        with torch.inference_mode():
            codes = [bench.encode(branch)]
            for _ in range(args.warmup):
                codes[0] = bench.encode(branch)
                bench.decode(branch, codes[0])
            sync(args.device)
            probe.after_warmup()
            enc = time_steps(args.device, 0, args.steps, lambda: codes.__setitem__(0, bench.encode(branch)))
            dec = time_steps(args.device, 0, args.steps, lambda: bench.decode(branch, codes[0]))
        h, w = bench.image_size(branch)
        enc_ms, dec_ms = median(enc), median(dec)
        per_s = lambda ms: round(batch / (ms / 1e3), 2)
        fields = dict(size=args.size, dtype=args.dtype, weights="random (seeded)", branch=branch, res=f"{h}x{w}",
                      image_size=[h, w], batch=batch, codes_per_image=bench.codes_per_image(branch),
                      context_frames=cfg["low"]["context_frames"] if branch == "low" else 0, params=bench.params(branch),
                      params_total=bench.params("low") + bench.params("high"), encode_ms=round(enc_ms, 3),
                      decode_ms=round(dec_ms, 3), step_ms=round(enc_ms + dec_ms, 3), encode_images_per_s=per_s(enc_ms),
                      decode_images_per_s=per_s(dec_ms), images_per_s=per_s(enc_ms + dec_ms),
                      encode_ms_min=round(min(enc), 3), encode_ms_max=round(max(enc), 3), decode_ms_min=round(min(dec), 3),
                      decode_ms_max=round(max(dec), 3), steps=args.steps, warmup=args.warmup, cudnn_benchmark=cuda)
        fields.update(probe.finish())
        common.emit(args, "tokenizer", fields)


# ---- selfcheck -------------------------------------------------------------------------------

def run_pwm(args, *cmd):
    out = subprocess.run([args.pwm, *cmd], capture_output=True, text=True)
    if out.returncode != 0:
        sys.exit(f"pwm {' '.join(cmd)} failed ({out.returncode}):\n{out.stderr[-3000:]}")
    return out.stdout


def close(got, want):
    """(max abs error, max abs error / max |want|): the relative form is what parity is judged on."""
    err = (got.double() - want.double()).abs().max().item()
    return err, err / max(want.double().abs().max().item(), 1e-12)


def load_checked(cfg, tensors, report, what):
    """The network of `cfg` with `tensors` loaded; key and shape problems go into `report`."""
    model = ContextTokenizer(cfg).eval()
    missing, unexpected, shape = load_pwm_weights(model, tensors)
    report[f"{what}_tensors"] = len(model.state_dict())
    report[f"{what}_keys_equal"] = not (missing or unexpected or shape)
    for name, keys in (("missing", missing), ("unexpected", unexpected), ("wrong_shape", shape)):
        if keys:
            report[f"{what}_{name}"] = keys[:8]
    return model


def check_bench_dump(args, work, report):
    """(1) pwm's bench network, weights and inputs (`pwm bench tokenizer --dump`) against this one."""
    dump = os.path.join(work, "dump")
    out = run_pwm(args, "bench", "tokenizer", "--device", "cpu", "--size", args.size, "--dtype", "fp32", "--steps", "1",
                  "--warmup", "0", "--batch", "2", "--threads", str(torch.get_num_threads()), "--dump", dump)
    lines = {d["branch"]: d for d in map(json.loads, (l for l in out.splitlines() if l.startswith("{")))}
    cfg = json.load(open(os.path.join(dump, "config.json")))
    report["config_equal"] = cfg == CONFIGS[args.size]
    tensors = load_file(os.path.join(dump, "tokenizer.safetensors"))
    model = load_checked(cfg, tensors, report, "bench")
    io = lambda branch, what: tensors[f"io.{branch}.{what}"]
    bench = TokenizerBench(model, io("high", "image"), io("low", "image"), io("low", "context_image"))
    ok = report["config_equal"] and report["bench_keys_equal"]
    with torch.inference_mode():
        for b in BRANCHES:
            codes = bench.encode(b)
            same = codes == io(b, "codes")
            err, rel = close(bench.decode(b, io(b, "codes")), io(b, "decoded"))
            report[b] = dict(res=lines[b]["res"], codes=same.numel(), codes_differing=int((~same).sum()),
                             decode_max_abs_err=err, decode_rel_err=rel, params=bench.params(b), params_pwm=lines[b]["params"])
            ok &= bool(same.all()) and rel <= 1e-4 and bench.params(b) == lines[b]["params"]
    return ok


def read_png(path):
    """8-bit RGB, non-interlaced PNG (what pwm writes) -> [H, W, 3] uint8, with numpy and zlib only."""
    data = open(path, "rb").read()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", path
    pos, idat = 8, b""
    while pos < len(data):
        n, kind = int.from_bytes(data[pos:pos + 4], "big"), data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + n]
        pos += 12 + n
        if kind == b"IHDR":
            w, h = int.from_bytes(body[:4], "big"), int.from_bytes(body[4:8], "big")
            assert (body[8], body[9], body[12]) == (8, 2, 0), f"{path}: not 8-bit RGB non-interlaced"
        elif kind == b"IDAT":
            idat += body
    raw, stride, bpp = zlib.decompress(idat), w * 3, 3
    prev, out = np.zeros(stride, np.int64), np.zeros((h, stride), np.uint8)
    for y in range(h):
        f = raw[y * (stride + 1)]
        cur = np.frombuffer(raw, np.uint8, stride, y * (stride + 1) + 1).astype(np.int64)
        if f == 2:
            cur = (cur + prev) & 255
        elif f in (1, 3, 4):
            for x in range(stride):
                a = cur[x - bpp] if x >= bpp else 0
                c = prev[x - bpp] if x >= bpp else 0
                if f == 1:
                    pred = a
                elif f == 3:
                    pred = (a + prev[x]) // 2
                else:  # Paeth
                    p = a + prev[x] - c
                    pa, pb, pc = abs(p - a), abs(p - prev[x]), abs(p - c)
                    pred = a if pa <= pb and pa <= pc else (prev[x] if pb <= pc else c)
                cur[x] = (cur[x] + pred) & 255
        prev, out[y] = cur, cur
    return out.reshape(h, w, 3)


def train_checkpoint(args, work):
    """Stage 1 (Q_h) then stage 2 (Q_l) of the debug tokenizer, 2 steps each."""
    short = ["--set", "train.steps=2", "--set", "optim.warmup_steps=1", "--set", "checkpoint.every=2"]
    high, low = os.path.join(work, "high"), os.path.join(work, "low")
    run_pwm(args, "train", "--config", os.path.join(REPO, "configs/debug/tokenizer_high.toml"), "--run-dir", high, *short)
    run_pwm(args, "train", "--config", os.path.join(REPO, "configs/debug/tokenizer.toml"), "--run-dir", low, *short,
            "--set", f"schedule.high_from={high}")
    return low


def check_checkpoint(args, work, report):
    """(2) a `pwm train` tokenizer checkpoint loads by name and shape; `pwm decode` = this decode."""
    run = args.checkpoint or train_checkpoint(args, work)
    ckpts = os.path.join(run, "checkpoints")
    ckpt = run if os.path.exists(os.path.join(run, "manifest.json")) else os.path.join(ckpts, sorted(os.listdir(ckpts))[-1])
    manifest = json.load(open(os.path.join(ckpt, "manifest.json")))
    cfg = tomllib.loads(manifest["config"])["tokenizer"]
    tensors = {**load_file(os.path.join(ckpt, "model.safetensors")), **load_file(os.path.join(ckpt, "extra.safetensors"))}
    model = load_checked(cfg, tensors, report, "checkpoint")
    t, frames = cfg["low"]["context_frames"], 3
    g = torch.Generator().manual_seed(SEED)
    (hh, hw), (gh, gw) = latent_grid(cfg["high"]), code_grid(cfg["low"])
    ctx_codes = torch.randint(0, 2 ** cfg["high"]["latent_channels"], (t, hh * hw), generator=g)
    dyn_codes = torch.randint(0, 2 ** cfg["low"]["arch"]["latent_channels"], (frames, gh * gw), generator=g)
    codes_file, png_dir = os.path.join(work, "codes.json"), os.path.join(work, "decoded")
    json.dump(dict(context=ctx_codes.tolist(), dynamic=dyn_codes.tolist()), open(codes_file, "w"))
    run_pwm(args, "decode", "--checkpoint", ckpt, "--codes", codes_file, "--out", png_dir)
    with torch.inference_mode():
        dec_ctx = {k: group(v, t, frames) for k, v in model.context_decoder_features(ctx_codes).items()}
        img = model.decode_dynamic(dyn_codes, dec_ctx)
    mine = ((img.clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8).permute(0, 2, 3, 1).numpy()  # as pwm's to_image
    theirs = np.stack([read_png(os.path.join(png_dir, f"frame-{i:04}.png")) for i in range(frames)])
    diff = np.abs(mine.astype(np.int64) - theirs.astype(np.int64))
    report["pwm_decode"] = dict(checkpoint=ckpt, frames=frames, pixels=int(diff.size), max_level_diff=int(diff.max()),
                                pixels_differing=int((diff > 0).sum()))
    return report["checkpoint_keys_equal"] and diff.max() <= 1


def selfcheck(args):
    args.pwm = args.pwm or os.path.join(REPO, "target/release/pwm")
    report = dict(size=args.size, pwm=args.pwm)
    with tempfile.TemporaryDirectory(prefix="tokref-") as work:
        ok = check_bench_dump(args, work, report)
        if not args.no_checkpoint and args.size == "tiny":
            ok &= check_checkpoint(args, work, report)
    report["ok"] = bool(ok)
    common.emit(args, "tokenizer-selfcheck", report)
    if not ok:
        sys.exit(1)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bench", choices=["tokenizer", "selfcheck"])
    common.add_common_args(ap)
    ap.add_argument("--dtype", choices=list(DTYPES))
    ap.add_argument("--pwm", help="selfcheck: the pwm binary (default target/release/pwm)")
    ap.add_argument("--checkpoint", help="selfcheck: a stage-2 tokenizer run or checkpoint (default: train one for 2 steps)")
    ap.add_argument("--no-checkpoint", action="store_true", help="selfcheck: only the bench-dump check")
    a = ap.parse_args()
    if a.bench == "selfcheck":
        a.device, a.dtype = a.device or "cpu", a.dtype or "fp32"
        if (a.device, a.dtype) != ("cpu", "fp32"):
            ap.error("selfcheck runs on the CPU in fp32")
    a = common.resolve_common(ap, a, "bf16")
    {"tokenizer": bench_tokenizer, "selfcheck": selfcheck}[a.bench](a)


if __name__ == "__main__":
    main()

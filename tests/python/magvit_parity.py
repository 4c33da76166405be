#!/usr/bin/env python3
"""Reference PyTorch implementation of PWM's two-branch tokenizer, for the Rust parity test.

Builds a small random MAGVIT-v2 (Q_h, Show-o's module layout) and PWM's low-resolution branch
(Q_l, the public `Compressive_magvit_v2` layout) from the JSON form of pwm's `TokenizerConfig`,
saves their weights as safetensors in the PyTorch key layout, runs them on random inputs and
saves inputs and outputs:

  OUT/magvit.safetensors   Q_h weights, Show-o layout (`encoder.*`, `decoder.*`, plus the
                           `quantize.embedding` / `quantize.power_vals` buffers Show-o ships)
  OUT/pwm.safetensors      both branches in PWM's layout (`context_vq_model.*`,
                           `dynamic_vq_model.*`, `dy_quant_l_in.*`, `dy_quant_l_out.*`)
  OUT/io.safetensors       inputs, pre-quant latents, codes, LFQ losses, reconstructions

This is an independent implementation written from the architecture description (MODEL.md §5):
plain torch.nn modules whose attribute names give the state-dict keys. Attention uses the
explicit softmax(q kᵀ/√C) v of the original code. The seed is advanced until every latent value
is at least 1e-4 away from 0, so the code indices are a fair exact comparison.

Usage: magvit_parity.py --config CFG.json --out DIR [--seed N] [--samples S] [--futures F]
"""
import argparse
import json
import os

import torch
import torch.nn as nn
import torch.nn.functional as F
from safetensors.torch import save_file


def group_norm(cfg, c):
    return nn.GroupNorm(cfg["norm_groups"], c, eps=cfg["norm_eps"], affine=True)


class ResnetBlock(nn.Module):
    def __init__(self, cfg, c_in, c_out):
        super().__init__()
        self.norm1 = group_norm(cfg, c_in)
        self.conv1 = nn.Conv2d(c_in, c_out, 3, 1, 1)
        self.norm2 = group_norm(cfg, c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1)
        if c_in != c_out:
            self.nin_shortcut = nn.Conv2d(c_in, c_out, 1, 1, 0)
        self.dropout = nn.Dropout(cfg["dropout"])

    def forward(self, x):
        h = self.conv1(F.silu(self.norm1(x)))
        h = self.conv2(self.dropout(F.silu(self.norm2(h))))
        if hasattr(self, "nin_shortcut"):
            x = self.nin_shortcut(x)
        return x + h


def attention(q, k, v):
    """q [B, L, C], k/v [B, M, C] -> [B, L, C]: softmax(q k^T / sqrt(C)) v."""
    w = torch.bmm(q, k.transpose(1, 2)) * (q.shape[-1] ** -0.5)
    return torch.bmm(torch.softmax(w, dim=-1), v)


class AttnBlock(nn.Module):
    def __init__(self, cfg, c):
        super().__init__()
        self.norm = group_norm(cfg, c)
        self.q, self.k, self.v, self.proj_out = (nn.Conv2d(c, c, 1) for _ in range(4))

    def forward(self, x):
        b, c, h, w = x.shape
        n = self.norm(x)
        rows = lambda t: t.reshape(b, c, h * w).permute(0, 2, 1)
        o = attention(rows(self.q(n)), rows(self.k(n)), rows(self.v(n)))
        return x + self.proj_out(o.permute(0, 2, 1).reshape(b, c, h, w))


class CxAttnBlock(nn.Module):
    """Cross-attention to T context frames; one GroupNorm shared by queries and context."""

    def __init__(self, cfg, c, q_grid, ctx_grid, frames):
        super().__init__()
        self.norm = group_norm(cfg, c)
        self.q, self.k, self.v, self.proj_out = (nn.Conv2d(c, c, 1) for _ in range(4))
        self.q_pos_emb = nn.Parameter(torch.zeros(q_grid[0] * q_grid[1], c))
        self.kv_pos_emb = nn.Parameter(torch.zeros(frames * ctx_grid[0] * ctx_grid[1], c))

    def forward(self, x, ctx):
        b, c, h, w = x.shape
        t, h2, w2 = ctx.shape[1], ctx.shape[3], ctx.shape[4]
        n = self.norm(x)
        y = self.norm(ctx.flatten(0, 1)).reshape(b, t, c, h2, w2).permute(0, 2, 1, 3, 4).reshape(b, c, t * h2, w2)
        q = self.q(n).reshape(b, c, -1).permute(0, 2, 1) + self.q_pos_emb
        k = self.k(y).reshape(b, c, -1).permute(0, 2, 1) + self.kv_pos_emb
        v = self.v(y).reshape(b, c, -1).permute(0, 2, 1)
        o = attention(q, k, v)
        return x + self.proj_out(o.permute(0, 2, 1).reshape(b, c, h, w))


class Downsample(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.conv = nn.Conv2d(c, c, 3, 2, 0)

    def forward(self, x):
        return self.conv(F.pad(x, (0, 1, 0, 1)))


class Upsample(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.conv = nn.Conv2d(c, c, 3, 1, 1)

    def forward(self, x):
        return self.conv(F.interpolate(x, scale_factor=2.0, mode="nearest"))


class Mid(nn.Module):
    def __init__(self, cfg, c):
        super().__init__()
        self.block_1 = ResnetBlock(cfg, c, c)
        self.attn_1 = AttnBlock(cfg, c)
        self.block_2 = ResnetBlock(cfg, c, c)

    def forward(self, x):
        return self.block_2(self.attn_1(self.block_1(x)))


class Encoder(nn.Module):
    """MAGVIT-v2 encoder; `tap(name, h)` may replace the activation at the two taps."""

    def __init__(self, cfg):
        super().__init__()
        ch, mults, blocks = cfg["base_channels"], cfg["encoder_channel_mult"], cfg["encoder_res_blocks"]
        self.conv_in = nn.Conv2d(cfg["image_channels"], ch, 3, 1, 1)
        self.down = nn.ModuleList()
        c = ch
        for i, (m, n) in enumerate(zip(mults, blocks)):
            level = nn.Module()
            level.block = nn.ModuleList()
            for _ in range(n):
                level.block.append(ResnetBlock(cfg, c, ch * m))
                c = ch * m
            if i + 1 < len(mults):
                level.downsample = Downsample(c)
            self.down.append(level)
        self.mid = Mid(cfg, c)
        self.norm_out = group_norm(cfg, c)
        self.conv_out = nn.Conv2d(c, cfg["latent_channels"], 3, 1, 1)
        self.quant_conv = nn.Conv2d(cfg["latent_channels"], cfg["latent_channels"], 1)

    def forward(self, x, tap):
        h = self.conv_in(x)
        last = len(self.down) - 1
        for i, level in enumerate(self.down):
            for b in level.block:
                h = b(h)
            if hasattr(level, "downsample"):
                h = level.downsample(h)
                if i + 1 == last:
                    h = tap("last_down", h)
        h = tap("mid", self.mid(h))
        return self.conv_out(F.silu(self.norm_out(h)))


class Decoder(nn.Module):
    """MAGVIT-v2 decoder; `up[i]` is level i (0 = full resolution), run from the top down."""

    def __init__(self, cfg):
        super().__init__()
        ch, mults, blocks = cfg["base_channels"], cfg["decoder_channel_mult"], cfg["decoder_res_blocks"]
        d = cfg["latent_channels"]
        c = ch * mults[-1]
        self.post_quant_conv = nn.Conv2d(d, d, 1)
        self.conv_in = nn.Conv2d(d, c, 3, 1, 1)
        self.mid = Mid(cfg, c)
        ups = []
        for i in reversed(range(len(mults))):
            level = nn.Module()
            level.block = nn.ModuleList()
            for _ in range(blocks[i]):
                level.block.append(ResnetBlock(cfg, c, ch * mults[i]))
                c = ch * mults[i]
            if i != 0:
                level.upsample = Upsample(c)
            ups.insert(0, level)
        self.up = nn.ModuleList(ups)
        self.norm_out = group_norm(cfg, c)
        self.conv_out = nn.Conv2d(c, cfg["image_channels"], 3, 1, 1)

    def forward(self, z, tap):
        h = tap("mid", self.mid(self.conv_in(z)))
        top = len(self.up) - 1
        for i in reversed(range(len(self.up))):
            for b in self.up[i].block:
                h = b(h)
            if i != 0:
                h = self.up[i].upsample(h)
                if i == top:
                    h = tap("first_up", h)
        return self.conv_out(F.silu(self.norm_out(h)))


def lfq(z, lfq_cfg):
    """Show-o's LFQ: straight-through sign, MSB-first index, commitment and factorised entropy."""
    b, d, h, w = z.shape
    zf = z.permute(0, 2, 3, 1).reshape(-1, d)
    sign = torch.where(zf > 0, torch.ones_like(zf), -torch.ones_like(zf))
    zq = zf + (sign - zf).detach()
    logits = torch.stack([-(zf - 1) ** 2, -(zf + 1) ** 2], dim=-1)
    cat = torch.distributions.Categorical(logits=logits)
    mean_entropy = torch.distributions.Categorical(probs=cat.probs.mean(0)).entropy().mean()
    entropy = (cat.entropy().mean() - mean_entropy) * lfq_cfg["entropy_multiplier"]
    commit = ((zq.detach() - zf) ** 2).mean() + lfq_cfg["beta"] * ((zq - zf.detach()) ** 2).mean()
    powers = 2 ** torch.arange(d - 1, -1, -1)
    codes = ((zf > 0).long() * powers).sum(-1).reshape(b, h * w)
    zq = zq.reshape(b, h, w, d).permute(0, 3, 1, 2).contiguous()
    return zq, codes, commit * lfq_cfg["commit_multiplier"], entropy


def codebook_entry(codes, d, grid):
    powers = 2 ** torch.arange(d - 1, -1, -1)
    bits = (codes.unsqueeze(-1) // powers) % 2
    return (bits.float() * 2 - 1).reshape(codes.shape[0], grid[0], grid[1], d).permute(0, 3, 1, 2).contiguous()


class MAGVITv2(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        self.encoder = Encoder(cfg)
        self.decoder = Decoder(cfg)

    def encode(self, x):
        feats = {}
        keep = lambda name, h: feats.setdefault(name, h)
        z = self.encoder.quant_conv(self.encoder(x, keep))
        return z, feats

    def decode(self, zq):
        feats = {}
        keep = lambda name, h: feats.setdefault(name, h)
        return self.decoder(self.decoder.post_quant_conv(zq), keep), feats


class Mlp(nn.Module):
    """Linear, SiLU, Dropout, Linear, SiLU, Dropout, Linear (indices 0, 3, 6 are the Linears)."""

    def __init__(self, d_in, hidden, d_out, p):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(d_in, hidden), nn.SiLU(), nn.Dropout(p), nn.Linear(hidden, hidden), nn.SiLU(),
                                 nn.Dropout(p), nn.Linear(hidden, d_out))

    def forward(self, x):
        return self.mlp(x)


def context_blocks(module, arch, q_grids, ctx_grids, channels, frames):
    module.sf_att_blocks = nn.ModuleList(AttnBlock(arch, c) for c in channels)
    module.cross_att_blocks = nn.ModuleList(CxAttnBlock(arch, c, q, k, frames) for c, q, k in zip(channels, q_grids, ctx_grids))
    module.post_sf_att_blocks = nn.ModuleList(AttnBlock(arch, c) for c in channels)


def context_attention(module, i, x, ctx):
    return module.post_sf_att_blocks[i](module.cross_att_blocks[i](module.sf_att_blocks[i](x), ctx))


def latent_grid(arch):
    f = 2 ** (len(arch["encoder_channel_mult"]) - 1)
    return arch["image_size"][0] // f, arch["image_size"][1] // f


class Pwm(nn.Module):
    """Both branches in the public PWM key layout."""

    def __init__(self, cfg):
        super().__init__()
        hi, low = cfg["high"], cfg["low"]
        arch = low["arch"]
        self.cfg = cfg
        self.context_vq_model = MAGVITv2(hi)
        self.dynamic_vq_model = MAGVITv2(arch)
        lh, lw = latent_grid(arch)
        hh, hw = latent_grid(hi)
        ch = arch["base_channels"]
        em, dm = arch["encoder_channel_mult"], arch["decoder_channel_mult"]
        t = low["context_frames"]
        context_blocks(self.dynamic_vq_model.encoder, arch, [(lh, lw)] * 2, [(hh, hw)] * 2, [ch * em[-2], ch * em[-1]], t)
        context_blocks(self.dynamic_vq_model.decoder, arch, [(lh, lw), (2 * lh, 2 * lw)], [(hh, hw), (2 * hh, 2 * hw)],
                       [ch * dm[-1]] * 2, t)
        p, d = low["patch_size"], arch["latent_channels"]
        self.dy_quant_l_in = Mlp(p * p * d, low["mlp_hidden"], d, low["mlp_dropout"])
        self.dy_quant_l_out = Mlp(d, low["mlp_hidden"], p * p * d, low["mlp_dropout"])

    def encode_low(self, x, enc_ctx):
        enc = self.dynamic_vq_model.encoder
        taps = {"last_down": 0, "mid": 1}
        ctx = {"last_down": enc_ctx["last_down"], "mid": enc_ctx["mid"]}
        z = enc(x, lambda name, h: context_attention(enc, taps[name], h, ctx[name]))
        p = self.cfg["low"]["patch_size"]
        b, d, h, w = z.shape
        rows = z.reshape(b, d, h // p, p, w // p, p).permute(0, 2, 4, 3, 5, 1).reshape(b, -1, p * p * d)
        r = self.dy_quant_l_in(rows)  # [B, N, D]
        grid = r.permute(0, 2, 1).reshape(b, d, h // p, w // p)
        return enc.quant_conv(grid)

    def decode_low(self, zq, dec_ctx):
        dec = self.dynamic_vq_model.decoder
        p = self.cfg["low"]["patch_size"]
        b, d, gh, gw = zq.shape
        rows = self.dy_quant_l_out(dec.post_quant_conv(zq).flatten(2).permute(0, 2, 1))
        lat = rows.reshape(b, gh, gw, p, p, d).permute(0, 5, 1, 3, 2, 4).reshape(b, d, gh * p, gw * p)
        taps = {"mid": 0, "first_up": 1}
        return dec(lat, lambda name, h: context_attention(dec, taps[name], h, dec_ctx[name]))


def group(x, t, f):
    n = x.shape[0] // t
    return x.reshape(n, 1, t, *x.shape[1:]).expand(n, f, t, *x.shape[1:]).reshape(n * f, t, *x.shape[1:])


def randomise(model, gen):
    """Random values everywhere (norm affines and position embeddings too) so every weight matters."""
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("norm1.weight") or name.endswith("norm2.weight") or name.endswith("norm.weight") or name.endswith("norm_out.weight"):
                p.copy_(1.0 + 0.1 * torch.randn(p.shape, generator=gen))
            elif p.dim() == 1 or name.endswith("pos_emb"):
                p.copy_(0.1 * torch.randn(p.shape, generator=gen))
            else:
                fan_in = p[0].numel()
                p.copy_(torch.randn(p.shape, generator=gen) / fan_in ** 0.5)


def run(cfg, seed, samples, futures):
    torch.manual_seed(seed)
    gen = torch.Generator().manual_seed(seed)
    model = Pwm(cfg).eval()
    randomise(model, gen)
    hi, low = cfg["high"], cfg["low"]
    t = low["context_frames"]
    ctx_img = torch.rand(samples * t, hi["image_channels"], *hi["image_size"], generator=gen) * 2 - 1
    fut_img = torch.rand(samples * futures, low["arch"]["image_channels"], *low["arch"]["image_size"], generator=gen) * 2 - 1
    with torch.no_grad():
        q_h = model.context_vq_model
        z_hi, enc_feats = q_h.encode(ctx_img)
        zq_hi, codes_hi, commit_hi, entropy_hi = lfq(z_hi, hi["lfq"])
        recon_hi, _ = q_h.decode(codebook_entry(codes_hi, hi["latent_channels"], latent_grid(hi)))
        _, dec_feats = q_h.decode(zq_hi)
        enc_ctx = {k: group(v, t, futures) for k, v in enc_feats.items()}
        dec_ctx = {k: group(v, t, futures) for k, v in dec_feats.items()}
        z_lo = model.encode_low(fut_img, enc_ctx)
        zq_lo, codes_lo, commit_lo, entropy_lo = lfq(z_lo, low["arch"]["lfq"])
        recon_lo = model.decode_low(zq_lo, dec_ctx)
    margin = min(z_hi.abs().min().item(), z_lo.abs().min().item())
    io = {
        "ctx_img": ctx_img, "future_img": fut_img,
        "z_hi": z_hi, "codes_hi": codes_hi, "recon_hi": recon_hi,
        "commit_hi": commit_hi.reshape(1), "entropy_hi": entropy_hi.reshape(1),
        "enc_last_down": enc_feats["last_down"], "enc_mid": enc_feats["mid"],
        "dec_mid": dec_feats["mid"], "dec_first_up": dec_feats["first_up"],
        "z_lo": z_lo, "codes_lo": codes_lo, "recon_lo": recon_lo,
        "commit_lo": commit_lo.reshape(1), "entropy_lo": entropy_lo.reshape(1),
    }
    return model, io, margin


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", required=True, help="JSON of pwm's TokenizerConfig")
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--samples", type=int, default=2)
    ap.add_argument("--futures", type=int, default=2)
    args = ap.parse_args()
    with open(args.config) as f:
        cfg = json.load(f)
    seed = args.seed
    for _ in range(100):
        model, io, margin = run(cfg, seed, args.samples, args.futures)
        if margin >= 1e-4:
            break
        seed += 1
    else:
        raise SystemExit("no seed gave latents at least 1e-4 away from zero")
    os.makedirs(args.out, exist_ok=True)
    state = {k: v.contiguous() for k, v in model.state_dict().items()}
    save_file(state, os.path.join(args.out, "pwm.safetensors"))
    showo = {k[len("context_vq_model."):]: v for k, v in state.items() if k.startswith("context_vq_model.")}
    d = cfg["high"]["latent_channels"]
    powers = 2 ** torch.arange(d - 1, -1, -1)
    showo["quantize.power_vals"] = powers
    showo["quantize.embedding"] = (((torch.arange(2 ** d).unsqueeze(1) >> torch.arange(d - 1, -1, -1)) & 1).float() * 2 - 1)
    save_file(showo, os.path.join(args.out, "magvit.safetensors"))
    save_file({k: v.contiguous() for k, v in io.items()}, os.path.join(args.out, "io.safetensors"))
    print(json.dumps({"seed": seed, "margin": margin, "params": len(state)}))


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""PyTorch side of the Rust tokenizer parity test (tests/magvit_parity.rs).

Builds a small random MAGVIT-v2 (Q_h, Show-o's module layout) and PWM's low-resolution branch
(Q_l, the public `Compressive_magvit_v2` layout) from the JSON form of pwm's `TokenizerConfig`,
saves their weights as safetensors in the PyTorch key layout, runs them on random inputs and
saves inputs and outputs:

  OUT/magvit.safetensors   Q_h weights, Show-o layout (`encoder.*`, `decoder.*`, plus the
                           `quantize.embedding` / `quantize.power_vals` buffers Show-o ships)
  OUT/pwm.safetensors      both branches in PWM's layout (`context_vq_model.*`,
                           `dynamic_vq_model.*`, `dy_quant_l_in.*`, `dy_quant_l_out.*`)
  OUT/io.safetensors       inputs, pre-quant latents, codes, LFQ losses, reconstructions

The network is the project's one PyTorch implementation, benches/reference/tokenizer_net.py
(plain torch.nn modules written from docs/MODEL.md §5, whose attribute names give the state-dict
keys), which the tokenizer benchmark also runs. Every weight is randomised, norm affines and
position embeddings included, and the seed is advanced until every latent value is at least
1e-4 away from 0, so the code indices are a fair exact comparison.

Usage: magvit_parity.py --config CFG.json --out DIR [--seed N] [--samples S] [--futures F]
"""
import argparse
import json
import os
import sys

import torch
from safetensors.torch import save_file

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "benches", "reference"))
from tokenizer_net import ContextTokenizer, group  # noqa: E402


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
    model = ContextTokenizer(cfg).eval()
    randomise(model, gen)
    hi, low = cfg["high"], cfg["low"]
    t = low["context_frames"]
    ctx_img = torch.rand(samples * t, hi["image_channels"], *hi["image_size"], generator=gen) * 2 - 1
    fut_img = torch.rand(samples * futures, low["arch"]["image_channels"], *low["arch"]["image_size"], generator=gen) * 2 - 1
    with torch.no_grad():
        q_h = model.context_vq_model
        z_hi, quant_hi, enc_feats = q_h.encode(ctx_img)
        recon_hi, _ = q_h.decode_codes(quant_hi["codes"])
        _, dec_feats = q_h.decode_latent(quant_hi["zq"])
        enc_ctx = {k: group(v, t, futures) for k, v in enc_feats.items()}
        dec_ctx = {k: group(v, t, futures) for k, v in dec_feats.items()}
        z_lo, quant_lo = model.encode_dynamic_full(fut_img, enc_ctx)
        recon_lo = model.decode_dynamic_latent(quant_lo["zq"], dec_ctx)
    margin = min(z_hi.abs().min().item(), z_lo.abs().min().item())
    io = {
        "ctx_img": ctx_img, "future_img": fut_img,
        "z_hi": z_hi, "codes_hi": quant_hi["codes"], "recon_hi": recon_hi,
        "commit_hi": quant_hi["commit_loss"].reshape(1), "entropy_hi": quant_hi["entropy_loss"].reshape(1),
        "enc_last_down": enc_feats["last_down"], "enc_mid": enc_feats["mid"],
        "dec_mid": dec_feats["mid"], "dec_first_up": dec_feats["first_up"],
        "z_lo": z_lo, "codes_lo": quant_lo["codes"], "recon_lo": recon_lo,
        "commit_lo": quant_lo["commit_loss"].reshape(1), "entropy_lo": quant_lo["entropy_loss"].reshape(1),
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

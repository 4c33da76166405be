#!/usr/bin/env python3
"""Reference LPIPS-VGG16 (v0.1) in PyTorch with random weights, for the Rust parity test.

Builds a VGG16-style trunk (`features` = torchvision's nn.Sequential layout: conv, ReLU, ...,
max-pool between stages) with the given stage widths and LPIPS linear heads
(`lin{k}.model` = Sequential(Dropout, Conv2d 1x1 no bias)), saves the weights as ONE safetensors
file in that layout, and the per-sample LPIPS distance of two random image batches in [-1, 1]:

  OUT/lpips.safetensors     weights (`features.{i}.{weight,bias}`, `lin{k}.model.1.weight`)
  OUT/lpips_io.safetensors  x, y, d (per-sample distance)

Written from the LPIPS definition (docs/METRICS.md §3): fixed scaling layer, features after relu1_2,
relu2_2, relu3_3, relu4_3, relu5_3, unit-normalised over channels (eps 1e-10), squared
difference, non-negative 1x1 weights, spatial mean, sum over layers.

Usage: lpips_parity.py --out DIR [--widths 4,8,8,16,16] [--size 32] [--seed N]
"""
import argparse
import os

import torch
import torch.nn as nn
from safetensors.torch import save_file

CONVS = [2, 2, 3, 3, 3]
SHIFT = torch.tensor([-0.030, -0.088, -0.188]).view(1, 3, 1, 1)
SCALE = torch.tensor([0.458, 0.448, 0.450]).view(1, 3, 1, 1)


class Lin(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.model = nn.Sequential(nn.Dropout(), nn.Conv2d(c, 1, 1, bias=False))


class Lpips(nn.Module):
    def __init__(self, widths):
        super().__init__()
        layers, taps, c = [], [], 3
        for s, (w, n) in enumerate(zip(widths, CONVS)):
            if s > 0:
                layers.append(nn.MaxPool2d(2, 2))
            for _ in range(n):
                layers += [nn.Conv2d(c, w, 3, 1, 1), nn.ReLU()]
                c = w
            taps.append(len(layers) - 1)
        self.features = nn.Sequential(*layers)
        self.taps = taps
        for k, w in enumerate(widths):
            setattr(self, f"lin{k}", Lin(w))

    def feats(self, x):
        out, h = [], (x - SHIFT) / SCALE
        for i, layer in enumerate(self.features):
            h = layer(h)
            if i in self.taps:
                out.append(h)
        return out

    def forward(self, x, y):
        unit = lambda f: f / (torch.sqrt((f ** 2).sum(dim=1, keepdim=True)) + 1e-10)
        total = 0
        for k, (a, b) in enumerate(zip(self.feats(x), self.feats(y))):
            d = getattr(self, f"lin{k}").model(((unit(a) - unit(b)) ** 2))
            total = total + d.mean(dim=(2, 3)).squeeze(1)
        return total


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--widths", default="4,8,8,16,16")
    ap.add_argument("--size", type=int, default=32)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    net = Lpips([int(w) for w in args.widths.split(",")]).eval()
    with torch.no_grad():
        for k in range(5):
            getattr(net, f"lin{k}").model[1].weight.uniform_(0.0, 1.0)
        x = torch.rand(3, 3, args.size, args.size) * 2 - 1
        y = torch.rand(3, 3, args.size, args.size) * 2 - 1
        d = net(x, y)
    os.makedirs(args.out, exist_ok=True)
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, os.path.join(args.out, "lpips.safetensors"))
    save_file({"x": x, "y": y, "d": d}, os.path.join(args.out, "lpips_io.safetensors"))


if __name__ == "__main__":
    main()

"""Reference AdamW for tests/adamw_torch.rs: torch.optim.AdamW on the inputs pwm wrote.

Reads  IN.safetensors:  p0 [N], grads [K, N], decay_mask [N] (1 = weight-decayed), hp [5]
       (lr, beta1, beta2, eps, weight_decay).
Writes OUT.safetensors: params, exp_avg, exp_avg_sq after K steps (float32), computed with two
       parameter groups (decayed / not decayed), as a user of torch.optim would.
"""
import sys
import torch
from safetensors.torch import load_file, save_file

inp, out = sys.argv[1], sys.argv[2]
t = load_file(inp)
lr, b1, b2, eps, wd = t["hp"].double().tolist()
mask = t["decay_mask"].bool()
p0 = t["p0"].float()
decayed = torch.nn.Parameter(p0[mask].clone())
plain = torch.nn.Parameter(p0[~mask].clone())
opt = torch.optim.AdamW(
    [{"params": [decayed], "weight_decay": wd}, {"params": [plain], "weight_decay": 0.0}],
    lr=lr, betas=(b1, b2), eps=eps, foreach=False, fused=False,
)
for g in t["grads"].float():
    decayed.grad = g[mask].clone()
    plain.grad = g[~mask].clone()
    opt.step()

def scatter(a, b):
    full = torch.empty_like(p0)
    full[mask] = a
    full[~mask] = b
    return full

state = [opt.state[decayed], opt.state[plain]]
save_file({
    "params": scatter(decayed.detach(), plain.detach()).contiguous(),
    "exp_avg": scatter(state[0]["exp_avg"], state[1]["exp_avg"]).contiguous(),
    "exp_avg_sq": scatter(state[0]["exp_avg_sq"], state[1]["exp_avg_sq"]).contiguous(),
}, out)

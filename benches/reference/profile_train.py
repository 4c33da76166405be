"""Where a paper-scale training step's GPU time goes (the MFU gap): one forward + backward of
the reference model on the 24-frame pretraining sequence (batch 4, bf16 autocast) under
torch.profiler, with the PWM block mask and, for comparison, plain causal attention. Prints the
top CUDA kernels by time for each.

  python benches/reference/profile_train.py
"""
import torch
from torch.profiler import ProfilerActivity, profile

import pwm_reference as ref


def step(model, ids, mask):
    with torch.autocast("cuda", dtype=torch.bfloat16):
        h = ref.body(model, input_ids=ids, attention_mask=mask)
        loss = model.lm_head(h).float().logsumexp(-1).mean()
    loss.backward()


def main():
    v = ref.Vocab(**ref.VOCABS["paper"])
    g = torch.Generator().manual_seed(0)
    seqs = [ref.video_sequence(g, v, 24) for _ in range(4)]
    L = len(seqs[0].ids)
    ids = torch.tensor([s.ids for s in seqs], device="cuda")
    block = ref.block_mask(seqs[0].blocks, L, "cuda")[None, None].expand(4, 1, L, L)
    model, _ = ref.hf_model("paper", v, "cuda")
    for name, mask in [("block mask", block), ("causal (no mask)", None)]:
        for _ in range(2):
            step(model, ids, mask)
        torch.cuda.synchronize()
        with profile(activities=[ProfilerActivity.CUDA]) as prof:
            step(model, ids, mask)
            torch.cuda.synchronize()
        total = sum(e.self_device_time_total for e in prof.key_averages()) / 1e3
        print(f"== {name}: {total:.1f} ms of CUDA kernels per forward+backward")
        print(prof.key_averages().table(sort_by="self_cuda_time_total", row_limit=12, max_name_column_width=70))


if __name__ == "__main__":
    main()

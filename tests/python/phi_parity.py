"""Reference data for the pwm <-> transformers parity test of the Phi / Show-o transformer.

Usage:
  phi_parity.py make OUT_DIR
      Builds a small random transformers PhiForCausalLM (qk_layernorm=True, partial rotary 0.5)
      and writes, under OUT_DIR:
        hf/            save_pretrained() output: config.json + model.safetensors
        showo/         the same weights with every key prefixed "showo.", in
                       pytorch_model.safetensors, plus a Show-o style config.json that describes the
                       wrapper only (no Phi sizes), so pwm has to infer the Phi config from weights
        inputs.safetensors   ids [B, L] int64, mask [B, 1, L, L] bool (true = attend),
                             mask_additive [B, 1, L, L] float32 (0 / finfo(float32).min)
        ref.safetensors      logits_causal (no mask) and logits_masked (with the 4-D mask), float32
        summary.json         config and self-checks
  phi_parity.py logits MODEL_DIR IDS_FILE OUT_FILE
      Loads a Hugging Face directory with transformers (e.g. one written by pwm's save_hf) and
      writes its causal logits for the ids in IDS_FILE to OUT_FILE as "logits".

How transformers 5.x takes a custom 4-D mask (read in the installed source,
transformers/masking_utils.py and models/phi/modeling_phi.py, version 5.27.1):
  - PhiModel.forward calls create_causal_mask(); its _preprocess_mask_arguments() returns early
    ("early_exit") when attention_mask is already 4-D, and the tensor is handed to the attention
    function unchanged (no inversion, no dtype change, no causal mask added on top).
  - eager_attention_forward ADDS it to the scores (attn_weights + attention_mask) before an fp32
    softmax, so with the eager implementation the mask must be additive float (a bool mask would
    be added as 0/1 and silently do nothing useful).
  - sdpa_attention_forward passes it to torch SDPA as attn_mask, where a bool mask means
    "true = attend" and a float mask is additive; is_causal is turned off whenever a mask is given.
  We therefore produce the reference with attn_implementation="eager" and the additive mask, and
  check here that sdpa + the bool mask gives the same logits.
"""

import json
import os
import sys

import torch
from safetensors.torch import load_file, save_file
from transformers import PhiConfig, PhiForCausalLM

SEED = 1234
B, L = 2, 12


def build_model(attn_implementation: str) -> PhiForCausalLM:
    cfg = PhiConfig(
        vocab_size=300,
        hidden_size=64,
        intermediate_size=128,
        num_hidden_layers=2,
        num_attention_heads=4,
        qk_layernorm=True,
        partial_rotary_factor=0.5,
        max_position_embeddings=128,
        tie_word_embeddings=False,
        initializer_range=0.2,
        resid_pdrop=0.0,
        embd_pdrop=0.0,
        attention_dropout=0.0,
    )
    cfg._attn_implementation = attn_implementation
    torch.manual_seed(SEED)
    model = PhiForCausalLM(cfg).eval()
    # HF initialises biases to 0 and LayerNorms to (1, 0): perturb them so that a mis-wired bias
    # or norm parameter cannot go unnoticed.
    with torch.no_grad():
        for name, p in model.named_parameters():
            if name.endswith("bias") or "layernorm" in name:
                p.add_(0.1 * torch.randn_like(p))
    return model


def block_mask(rng: torch.Generator) -> torch.Tensor:
    """Random PWM-style block mask [B, 1, L, L] (bool): random causal / bidirectional segments,
    and a trailing pad segment in row 1 whose columns are hidden (diagonal always kept)."""
    masks = []
    for b in range(B):
        horizon, pad = [], []
        pos = 0
        n_real = L if b == 0 else L - 3
        while pos < n_real:
            n = int(torch.randint(1, 5, (1,), generator=rng))
            n = min(n, n_real - pos)
            bidir = bool(torch.randint(0, 2, (1,), generator=rng))
            for i in range(n):
                horizon.append(pos + n if bidir else pos + i + 1)
                pad.append(False)
            pos += n
        for i in range(pos, L):
            horizon.append(i + 1)
            pad.append(True)
        h = torch.tensor(horizon)
        p = torch.tensor(pad)
        cols = torch.arange(L)
        m = (cols[None, :] < h[:, None]) & ~p[None, :]
        m |= torch.eye(L, dtype=torch.bool)
        masks.append(m)
    return torch.stack(masks)[:, None]


def make(out: str) -> None:
    os.makedirs(out, exist_ok=True)
    model = build_model("eager")
    hf_dir = os.path.join(out, "hf")
    model.save_pretrained(hf_dir, safe_serialization=True)

    state = load_file(os.path.join(hf_dir, "model.safetensors"))
    showo_dir = os.path.join(out, "showo")
    os.makedirs(showo_dir, exist_ok=True)
    save_file({"showo." + k: v.contiguous() for k, v in state.items()}, os.path.join(showo_dir, "pytorch_model.safetensors"))
    with open(os.path.join(showo_dir, "config.json"), "w") as f:
        # Shape of Show-o's own config.json: the wrapper's fields, not the Phi inside.
        json.dump({"_class_name": "Showo", "vocab_size": 300, "llm_vocab_size": 250, "llm_model_path": "microsoft/phi-1_5",
                   "codebook_size": 32, "num_vq_tokens": 16, "num_new_special_tokens": 10, "w_clip_vit": False}, f)

    rng = torch.Generator().manual_seed(SEED + 1)
    ids = torch.randint(0, 300, (B, L), generator=rng, dtype=torch.int64)
    mask = block_mask(rng)
    additive = torch.zeros(mask.shape, dtype=torch.float32).masked_fill(~mask, torch.finfo(torch.float32).min)
    save_file({"ids": ids, "mask": mask.contiguous(), "mask_additive": additive.contiguous()}, os.path.join(out, "inputs.safetensors"))
    # The logits tool reads a tensor named "mask": write each form on its own as well.
    save_file({"mask": mask.contiguous()}, os.path.join(out, "mask_bool.safetensors"))
    save_file({"mask": additive.contiguous()}, os.path.join(out, "mask_additive.safetensors"))
    save_file({"ids": ids}, os.path.join(out, "ids.safetensors"))

    with torch.no_grad():
        causal = model(input_ids=ids).logits.float()
        masked = model(input_ids=ids, attention_mask=additive).logits.float()
        sdpa = build_model("sdpa")
        sdpa.load_state_dict(model.state_dict())
        sdpa_masked = sdpa(input_ids=ids, attention_mask=mask).logits.float()
    save_file({"logits_causal": causal.contiguous(), "logits_masked": masked.contiguous()}, os.path.join(out, "ref.safetensors"))

    def rel(a, b):
        return float((a - b).abs().max() / b.abs().max())

    summary = {
        "transformers_config": json.load(open(os.path.join(hf_dir, "config.json"))),
        "files_hf": sorted(os.listdir(hf_dir)),
        "sdpa_bool_vs_eager_additive_max_rel": rel(sdpa_masked, masked),
        "masked_vs_causal_max_rel": rel(masked, causal),
    }
    with open(os.path.join(out, "summary.json"), "w") as f:
        json.dump(summary, f, indent=1)
    assert summary["sdpa_bool_vs_eager_additive_max_rel"] < 1e-5, summary
    assert summary["masked_vs_causal_max_rel"] > 1e-3, "the mask must change the logits for the test to mean anything"
    print(json.dumps({k: v for k, v in summary.items() if k != "transformers_config"}))


def logits(model_dir: str, ids_file: str, out_file: str) -> None:
    model = PhiForCausalLM.from_pretrained(model_dir, attn_implementation="eager").eval().float()
    ids = load_file(ids_file)["ids"]
    with torch.no_grad():
        out = model(input_ids=ids).logits.float()
    save_file({"logits": out.contiguous()}, out_file)
    print(json.dumps({"rope_parameters": getattr(model.config, "rope_parameters", None), "qk_layernorm": model.config.qk_layernorm}))


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "make":
        make(sys.argv[2])
    elif len(sys.argv) == 5 and sys.argv[1] == "logits":
        logits(sys.argv[2], sys.argv[3], sys.argv[4])
    else:
        sys.exit(__doc__)

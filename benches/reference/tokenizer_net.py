"""PWM's two-branch context-guided tokenizer in PyTorch, module for module as pwm defines it
(src/image_tokenizer/: magvit.rs, blocks.rs, layers.rs, lfq.rs, lowres.rs, context.rs, config.rs).

- Q_h (`context_vq_model`): Show-o's MAGVIT-v2, the frozen high-resolution branch
  (256x448 -> 16x28 = 448 codes of 2^13).
- Q_l (`dynamic_vq_model`, `dy_quant_l_in`, `dy_quant_l_out`): the low-resolution branch
  (128x224 -> 8x14 latent -> 2x2 patches -> 4x7 = 28 codes), with self -> cross -> self
  attention to Q_h features of T = 2 context frames at two taps of its encoder and decoder.

Attribute names give the state-dict keys, so they equal pwm's checkpoint layout (Q_l in
`model.safetensors`, Q_h under `context_vq_model.` in `extra.safetensors`). Attention runs
through F.scaled_dot_product_attention, as pwm's (`attend` in blocks.rs), and the quantiser
computes its losses on every call, as pwm's `Lfq::forward` does, so both do the same work.
Configs are the serde JSON form of pwm's `TokenizerConfig` (PAPER and TINY mirror
`TokenizerConfig::paper()` / `::tiny()`; the selfcheck compares them with pwm's). Initial
values follow torch's defaults: benchmarks use random weights, the selfcheck loads pwm's. The
Rust parity test (tests/magvit_parity.rs, through tests/python/magvit_parity.py) runs this
network with random weights at a small config and compares pwm's outputs with it.

Shape legend: B batch, T context frames, C channels, D latent channels (= bits), H/W grid.
"""
import torch
import torch.nn as nn
import torch.nn.functional as F

LFQ_DEFAULT = dict(beta=0.25, commit_multiplier=0.1, entropy_multiplier=0.1, entropy="per_bit")


def _arch(image_size, base, enc_mult, enc_blocks, dec_mult, dec_blocks, bits, groups):
    return dict(image_size=image_size, base_channels=base, image_channels=3, encoder_channel_mult=enc_mult,
                encoder_res_blocks=enc_blocks, decoder_channel_mult=dec_mult, decoder_res_blocks=dec_blocks,
                latent_channels=bits, norm_groups=groups, norm_eps=1e-6, dropout=0.0, lfq=dict(LFQ_DEFAULT))


def _config(high, low_size, mlp_hidden, mlp_dropout, pos_init):
    low = dict(arch=dict(high, image_size=low_size, lfq=dict(high["lfq"])), patch_size=2, mlp_hidden=mlp_hidden,
               mlp_dropout=mlp_dropout, context_frames=2, context_pos_init=pos_init, context_pos_peak_logit=16.0)
    return dict(high=high, low=low, train_high=False)


# TokenizerConfig::paper() (config.rs): MAGVIT-v2 with 5 levels at 128 base channels, both branches.
PAPER = _config(_arch([256, 448], 128, [1, 2, 2, 4, 4], [4, 3, 4, 3, 4], [1, 1, 2, 2, 4], [4, 4, 3, 4, 3], 13, 32),
                [128, 224], 512, 0.005, "zeros")
# TokenizerConfig::tiny(): the same structure with 3 levels of 8 base channels and 6-bit codebooks.
TINY = _config(_arch([32, 64], 8, [1, 2, 2], [1, 1, 1], [1, 1, 2], [1, 1, 1], 6, 4), [16, 32], 32, 0.0, "sincos")
CONFIGS = dict(paper=PAPER, tiny=TINY)


def levels(a):
    return len(a["encoder_channel_mult"])


def latent_grid(a):
    f = 2 ** (levels(a) - 1)
    return a["image_size"][0] // f, a["image_size"][1] // f


def code_grid(low):
    h, w = latent_grid(low["arch"])
    return h // low["patch_size"], w // low["patch_size"]


def group_norm(a, c):
    return nn.GroupNorm(a["norm_groups"], c, eps=a["norm_eps"])


class ResnetBlock(nn.Module):
    """x + conv2(drop(swish(norm2(conv1(swish(norm1(x))))))), 1x1 nin_shortcut on a width change."""

    def __init__(self, a, c_in, c_out):
        super().__init__()
        self.norm1, self.conv1 = group_norm(a, c_in), nn.Conv2d(c_in, c_out, 3, 1, 1)
        self.norm2, self.conv2 = group_norm(a, c_out), nn.Conv2d(c_out, c_out, 3, 1, 1)
        self.nin_shortcut = nn.Conv2d(c_in, c_out, 1) if c_in != c_out else None
        self.dropout = nn.Dropout(a["dropout"])

    def forward(self, x):
        h = self.conv2(self.dropout(F.silu(self.norm2(self.conv1(F.silu(self.norm1(x)))))))
        return (x if self.nin_shortcut is None else self.nin_shortcut(x)) + h


def rows(x):
    """[B, C, H, W] -> [B, H*W, C]."""
    return x.flatten(2).transpose(1, 2)


def attend(q, k, v):
    """Single-head softmax(q k^T / sqrt(C)) v of rows, through the fused kernel (as pwm)."""
    return F.scaled_dot_product_attention(q.unsqueeze(1), k.unsqueeze(1), v.unsqueeze(1)).squeeze(1)


class AttnBlock(nn.Module):
    """Spatial self-attention: x + proj_out(attn(q, k, v of norm(x)))."""

    def __init__(self, a, c):
        super().__init__()
        self.norm = group_norm(a, c)
        self.q, self.k, self.v, self.proj_out = (nn.Conv2d(c, c, 1) for _ in range(4))

    def forward(self, x):
        h = self.norm(x)
        o = attend(rows(self.q(h)), rows(self.k(h)), rows(self.v(h)))
        return x + self.proj_out(o.transpose(1, 2).reshape(x.shape))


class CrossAttnBlock(nn.Module):
    """PWM's CxAttnBlock: queries attend to T context frames stacked along the rows; one GroupNorm
    for both; learned position embeddings on q ([H*W, C]) and k ([T*H2*W2, C])."""

    def __init__(self, a, c, q_grid, ctx_grid, frames):
        super().__init__()
        self.norm = group_norm(a, c)
        self.q, self.k, self.v, self.proj_out = (nn.Conv2d(c, c, 1) for _ in range(4))
        self.q_pos_emb = nn.Parameter(torch.zeros(q_grid[0] * q_grid[1], c))
        self.kv_pos_emb = nn.Parameter(torch.zeros(frames * ctx_grid[0] * ctx_grid[1], c))

    def forward(self, x, ctx):
        b, c = x.shape[:2]
        t, h2, w2 = ctx.shape[1], ctx.shape[3], ctx.shape[4]
        h = self.norm(x)
        # Q_h may run in another dtype than Q_l; [B, T, C, H2, W2] -> one image [B, C, T*H2, W2].
        y = self.norm(ctx.flatten(0, 1).to(x.dtype)).view(b, t, c, h2, w2).permute(0, 2, 1, 3, 4).reshape(b, c, t * h2, w2)
        o = attend(rows(self.q(h)) + self.q_pos_emb, rows(self.k(y)) + self.kv_pos_emb, rows(self.v(y)))
        return x + self.proj_out(o.transpose(1, 2).reshape(x.shape))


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


class MidBlock(nn.Module):
    def __init__(self, a, c):
        super().__init__()
        self.block_1, self.attn_1, self.block_2 = ResnetBlock(a, c, c), AttnBlock(a, c), ResnetBlock(a, c, c)

    def forward(self, x):
        return self.block_2(self.attn_1(self.block_1(x)))


def level(blocks, resample=None, name=None):
    m = nn.Module()
    m.block = nn.ModuleList(blocks)
    if resample is not None:
        setattr(m, name, resample)
    return m


def identity_tap(name, h):
    return h


class Encoder(nn.Module):
    """MAGVIT-v2 encoder up to conv_out; `tap(name, h)` returns what continues at the output of
    the last downsample ("last_down") and of the mid block ("mid")."""

    def __init__(self, a):
        super().__init__()
        ch, n = a["base_channels"], levels(a)
        self.conv_in = nn.Conv2d(a["image_channels"], ch, 3, 1, 1)
        self.down, c = nn.ModuleList(), ch
        for i, (mult, nb) in enumerate(zip(a["encoder_channel_mult"], a["encoder_res_blocks"])):
            blocks = []
            for _ in range(nb):
                blocks.append(ResnetBlock(a, c, ch * mult))
                c = ch * mult
            self.down.append(level(blocks, Downsample(c) if i + 1 < n else None, "downsample"))
        self.mid = MidBlock(a, c)
        self.norm_out = group_norm(a, c)
        self.conv_out = nn.Conv2d(c, a["latent_channels"], 3, 1, 1)
        self.quant_conv = nn.Conv2d(a["latent_channels"], a["latent_channels"], 1)

    def forward_taps(self, x, tap=identity_tap):
        h = self.conv_in(x)
        last = len(self.down) - 1
        for i, lv in enumerate(self.down):
            for b in lv.block:
                h = b(h)
            if hasattr(lv, "downsample"):
                h = lv.downsample(h)
                if i + 1 == last:
                    h = tap("last_down", h)
        h = tap("mid", self.mid(h))
        return self.conv_out(F.silu(self.norm_out(h)))


class Decoder(nn.Module):
    """MAGVIT-v2 decoder from conv_in; `up[i]` is level i (0 = full resolution), run from the
    top down; taps at the mid block ("mid") and the first upsample ("first_up")."""

    def __init__(self, a):
        super().__init__()
        ch, n, d = a["base_channels"], levels(a), a["latent_channels"]
        c = ch * a["decoder_channel_mult"][-1]
        self.post_quant_conv = nn.Conv2d(d, d, 1)
        self.conv_in = nn.Conv2d(d, c, 3, 1, 1)
        self.mid = MidBlock(a, c)
        ups = [None] * n
        for i in reversed(range(n)):
            c_out = ch * a["decoder_channel_mult"][i]
            blocks = []
            for _ in range(a["decoder_res_blocks"][i]):
                blocks.append(ResnetBlock(a, c, c_out))
                c = c_out
            ups[i] = level(blocks, Upsample(c) if i != 0 else None, "upsample")
        self.up = nn.ModuleList(ups)
        self.norm_out = group_norm(a, c)
        self.conv_out = nn.Conv2d(c, a["image_channels"], 3, 1, 1)

    def forward_taps(self, z, tap=identity_tap):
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

    def tap_features(self, z):
        """Only the two tap activations (what Q_l reads), stopping after the first upsample."""
        mid = self.mid(self.conv_in(z))
        top, h = self.up[-1], mid
        for b in top.block:
            h = b(h)
        return dict(mid=mid, first_up=top.upsample(h))


class Lfq:
    """Lookup-free quantiser (lfq.rs): sign code, channel 0 the most significant bit, the
    commitment and entropy losses computed in fp32 on every call."""

    def __init__(self, bits, cfg):
        self.bits, self.cfg = bits, cfg

    def powers(self, device):
        return 2 ** torch.arange(self.bits - 1, -1, -1, device=device)

    def forward(self, z):
        b, d, h, w = z.shape
        z_nd = z.permute(0, 2, 3, 1).reshape(-1, d)
        positive = z_nd > 0
        sign = positive.to(z.dtype) * 2 - 1
        zq_nd = z_nd + (sign - z_nd).detach()
        z32, zq32 = z_nd.float(), zq_nd.float()
        commit = ((zq32.detach() - z32).square().mean() + (zq32 - z32.detach()).square().mean() * self.cfg["beta"]) \
            * self.cfg["commit_multiplier"]
        if self.cfg["entropy"] == "per_bit":
            logits = torch.stack([-(z32 - 1).square(), -(z32 + 1).square()], -1)
        else:  # "codebook": 2 z.c over all 2^D codes
            k = 2 ** self.bits
            c_dk = self.codebook_entry(torch.arange(k, device=z.device).view(1, -1), (1, k)).view(d, -1)
            logits = z32 @ c_dk * 2
        logp = logits.log_softmax(-1)
        p = logp.exp()
        sample_entropy = -(p * logp).sum(-1).mean()
        mean_p = p.mean(0)
        eps = torch.finfo(torch.float32).eps
        mean_entropy = -(mean_p * mean_p.clamp(eps, 1 - eps).log()).sum(-1).mean()
        entropy = (sample_entropy - mean_entropy) * self.cfg["entropy_multiplier"]
        codes = (positive.long() * self.powers(z.device)).sum(-1).view(b, h * w)
        zq = zq_nd.view(b, h, w, d).permute(0, 3, 1, 2).contiguous()
        return dict(zq=zq, codes=codes, commit_loss=commit, entropy_loss=entropy)

    def codebook_entry(self, codes, grid):
        """Codes [B, N] -> entries [B, D, h, w] (float, +-1); a bad id is an error (one host sync)."""
        b, n = codes.shape
        if n != grid[0] * grid[1]:
            raise ValueError(f"{n} codes per frame do not fill the {grid[0]}x{grid[1]} code grid")
        if codes.numel() and (int(codes.min()) < 0 or int(codes.max()) >= 2 ** self.bits):
            raise ValueError(f"code ids must be in 0..{2 ** self.bits}")
        bits = torch.div(codes.long().unsqueeze(-1), self.powers(codes.device), rounding_mode="floor").remainder(2)
        return (bits.float() * 2 - 1).view(b, grid[0], grid[1], self.bits).permute(0, 3, 1, 2).contiguous()


def param_dtype(module):
    return next(module.parameters()).dtype


class MagvitV2(nn.Module):
    """Q_h (magvit.rs `MagvitV2`)."""

    def __init__(self, a):
        super().__init__()
        self.a = a
        self.encoder, self.decoder = Encoder(a), Decoder(a)
        self.lfq = Lfq(a["latent_channels"], a["lfq"])

    def encode(self, img):
        """Images in [-1, 1] (any float dtype) -> latent, quantisation and the features Q_l reads."""
        feats = {}
        h = self.encoder.forward_taps(img.to(param_dtype(self)), lambda name, x: feats.setdefault(name, x))
        latent = self.encoder.quant_conv(h)
        return latent, self.lfq.forward(latent), feats

    def decode_latent(self, zq):
        feats = {}
        img = self.decoder.forward_taps(self.decoder.post_quant_conv(zq), lambda name, x: feats.setdefault(name, x))
        return img, feats

    def entries(self, codes):
        return self.lfq.codebook_entry(codes, latent_grid(self.a)).to(param_dtype(self))

    def decode_codes(self, codes):
        return self.decode_latent(self.entries(codes))

    def decoder_features(self, zq):
        return self.decoder.tap_features(self.decoder.post_quant_conv(zq))


class CompressionMlp(nn.Module):
    """Linear, SiLU, Dropout, Linear, SiLU, Dropout, Linear (keys mlp.0, mlp.3, mlp.6)."""

    def __init__(self, d_in, hidden, d_out, p):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(d_in, hidden), nn.SiLU(), nn.Dropout(p), nn.Linear(hidden, hidden), nn.SiLU(),
                                 nn.Dropout(p), nn.Linear(hidden, d_out))

    def forward(self, x):
        return self.mlp(x)


def patchify(x, p):
    """[B, D, H, W] -> [B, (H/p)*(W/p), p*p*D], features (row in patch, column in patch, channel)."""
    b, d, h, w = x.shape
    return x.view(b, d, h // p, p, w // p, p).permute(0, 2, 4, 3, 5, 1).reshape(b, (h // p) * (w // p), p * p * d)


def unpatchify(r, p, grid):
    b, _, f = r.shape
    h, w = grid
    d = f // (p * p)
    return r.view(b, h, w, p, p, d).permute(0, 5, 1, 3, 2, 4).reshape(b, d, h * p, w * p)


def add_context_attention(module, a, specs, frames):
    """The self -> cross -> self triples PWM inserts at two taps (`sf_att_blocks[i]`,
    `cross_att_blocks[i]`, `post_sf_att_blocks[i]`); specs = [(channels, query grid, context grid)]."""
    module.sf_att_blocks = nn.ModuleList(AttnBlock(a, c) for c, _, _ in specs)
    module.cross_att_blocks = nn.ModuleList(CrossAttnBlock(a, c, q, k, frames) for c, q, k in specs)
    module.post_sf_att_blocks = nn.ModuleList(AttnBlock(a, c) for c, _, _ in specs)


def context_attention(module, i, x, ctx):
    return module.post_sf_att_blocks[i](module.cross_att_blocks[i](module.sf_att_blocks[i](x), ctx))


def group(x, t, f):
    """[S*T, C, H, W] -> [S*F, T, C, H, W]: each of a sample's F frames sees its T context frames."""
    n = x.shape[0] // t
    return x.view(n, 1, t, *x.shape[1:]).expand(n, f, t, *x.shape[1:]).reshape(n * f, t, *x.shape[1:])


class ContextTokenizer(nn.Module):
    """Both branches (context.rs `ContextTokenizer` + lowres.rs `LowResBranch`)."""

    def __init__(self, cfg):
        super().__init__()
        hi, low = cfg["high"], cfg["low"]
        a = low["arch"]
        self.cfg = cfg
        self.context_vq_model = MagvitV2(hi)
        self.dynamic_vq_model = nn.Module()
        self.dynamic_vq_model.encoder, self.dynamic_vq_model.decoder = Encoder(a), Decoder(a)
        (lh, lw), (hh, hw) = latent_grid(a), latent_grid(hi)
        ch, em, dm, t = a["base_channels"], a["encoder_channel_mult"], a["decoder_channel_mult"], low["context_frames"]
        add_context_attention(self.dynamic_vq_model.encoder, a,
                              [(ch * em[-2], (lh, lw), (hh, hw)), (ch * em[-1], (lh, lw), (hh, hw))], t)
        add_context_attention(self.dynamic_vq_model.decoder, a,
                              [(ch * dm[-1], (lh, lw), (hh, hw)), (ch * dm[-1], (2 * lh, 2 * lw), (2 * hh, 2 * hw))], t)
        p, d = low["patch_size"], a["latent_channels"]
        self.dy_quant_l_in = CompressionMlp(p * p * d, low["mlp_hidden"], d, low["mlp_dropout"])
        self.dy_quant_l_out = CompressionMlp(d, low["mlp_hidden"], p * p * d, low["mlp_dropout"])
        self.low_lfq = Lfq(d, a["lfq"])

    def low_parameters(self):
        return [p for n, p in self.named_parameters() if not n.startswith("context_vq_model.")]

    # Q_h
    def encode_context(self, img):
        """Context images [S*T, 3, 256, 448] -> (codes [S*T, 448], quantised latent, encoder features)."""
        _, q, feats = self.context_vq_model.encode(img)
        return q["codes"], q["zq"], feats

    def decode_context(self, codes):
        return self.context_vq_model.decode_codes(codes)[0]

    def context_decoder_features(self, codes):
        q_h = self.context_vq_model
        return q_h.decoder_features(q_h.entries(codes))

    # Q_l
    def encode_dynamic_full(self, img, enc_ctx):
        """Frames [B, 3, 128, 224] with their grouped Q_h encoder features -> (latent, quantisation)."""
        enc, low = self.dynamic_vq_model.encoder, self.cfg["low"]
        z = enc.forward_taps(img.to(param_dtype(enc)), lambda name, x: context_attention(
            enc, 0 if name == "last_down" else 1, x, enc_ctx[name]))
        r = self.dy_quant_l_in(patchify(z, low["patch_size"]))  # [B, N, D]
        gh, gw = code_grid(low)
        latent = enc.quant_conv(r.transpose(1, 2).reshape(r.shape[0], r.shape[2], gh, gw))
        return latent, self.low_lfq.forward(latent)

    def encode_dynamic(self, img, enc_ctx):
        return self.encode_dynamic_full(img, enc_ctx)[1]["codes"]

    def decode_dynamic_latent(self, zq, dec_ctx):
        dec, low = self.dynamic_vq_model.decoder, self.cfg["low"]
        r = self.dy_quant_l_out(dec.post_quant_conv(zq).flatten(2).transpose(1, 2))  # [B, N, p*p*D]
        latent = unpatchify(r, low["patch_size"], code_grid(low))
        return dec.forward_taps(latent, lambda name, x: context_attention(dec, 0 if name == "mid" else 1, x, dec_ctx[name]))

    def decode_dynamic(self, codes, dec_ctx):
        zq = self.low_lfq.codebook_entry(codes, code_grid(self.cfg["low"])).to(param_dtype(self.dynamic_vq_model))
        return self.decode_dynamic_latent(zq, dec_ctx)


def load_pwm_weights(model, tensors):
    """Copies pwm's tensors (checkpoint key layout) into `model`, converting dtype. Returns
    (missing, unexpected, wrong shape) key lists; keys outside the tokenizer's prefixes (the
    discriminator, dump inputs) are not the model's and are left out of `unexpected`."""
    own = model.state_dict()
    mine = ("context_vq_model.", "dynamic_vq_model.", "dy_quant_l_in.", "dy_quant_l_out.")
    theirs = {k: v for k, v in tensors.items() if k.startswith(mine)}
    missing = sorted(set(own) - set(theirs))
    unexpected = sorted(set(theirs) - set(own))
    shape = sorted(k for k in set(own) & set(theirs) if tuple(own[k].shape) != tuple(theirs[k].shape))
    with torch.no_grad():
        for k in set(own) & set(theirs):
            if k not in shape:
                own[k].copy_(theirs[k])
    return missing, unexpected, shape

"""The training losses of pwm's benches in PyTorch (src/loss/): the Dynamic Focal Loss and the
shifted text CE, from full logits (the Hugging Face way, the reference's default) or from
lm_head applied at the supervised rows only (`--sparse-logits`, what pwm trains with).
"""
import torch
import torch.nn.functional as F

IGNORE = -100
DFL_ALPHA, DFL_BETA = 1.0, 0.4
# Rows projected to the vocabulary at once at the supervised rows (src/loss/sparse.rs CHUNK_ROWS).
CHUNK_ROWS = 1024


def dfl(logits, labels, unchanged, alpha=DFL_ALPHA, beta=DFL_BETA):
    """Dynamic Focal Loss (src/loss/dfl.rs): CE weighted alpha (changed) / beta (unchanged)."""
    v = logits.shape[-1]
    ce = F.cross_entropy(logits.float().reshape(-1, v), labels.reshape(-1), ignore_index=IGNORE, reduction="none")
    sup = (labels.reshape(-1) != IGNORE).float()
    w = torch.where(unchanged.reshape(-1), beta, alpha) * sup
    return (ce * w).sum() / sup.sum().clamp_min(1.0)


def shifted_ce(logits, labels):
    v = logits.shape[-1]
    return F.cross_entropy(logits[:, :-1].float().reshape(-1, v), labels[:, 1:].reshape(-1), ignore_index=IGNORE)


def supervised_rows(labels, shift, unchanged=None):
    """Flat rows b·L + i whose output is scored, their labels and unchanged flags: output i vs
    label i + 1 (shift, text) or label i (frames). Listed once before the timing, as pwm's
    collate does on the host (src/sequence/rows.rs)."""
    L = labels.shape[1]
    lab = labels[:, 1:] if shift else labels
    b, i = (lab != IGNORE).nonzero(as_tuple=True)
    same = unchanged[b, i] if unchanged is not None else torch.zeros_like(b, dtype=torch.bool)
    return b * L + i, lab[b, i], same


def rows_ce_sum(model, h, rows, labels, weights=None):
    """Σ w · CE of lm_head at `rows` of h (fp32 softmax), CHUNK_ROWS rows at a time."""
    h_nd = h.reshape(-1, h.shape[-1])[rows]
    total = h_nd.new_zeros((), dtype=torch.float32)
    for s in range(0, len(rows), CHUNK_ROWS):
        ce = F.cross_entropy(model.lm_head(h_nd[s:s + CHUNK_ROWS]).float(), labels[s:s + CHUNK_ROWS], reduction="none")
        total = total + (ce if weights is None else ce * weights[s:s + CHUNK_ROWS]).sum()
    return total


def vocab_losses(sparse, model, text_labels=None, frame_labels=None, unchanged=None):
    """f(h) -> (shifted text CE, DFL) from final hidden states, None for a label kind not given:
    from full logits [B, L, V], or with `sparse` from lm_head at the supervised rows only (the
    same values, src/loss/sparse.rs)."""
    if not sparse:
        def full(h):
            logits = model.lm_head(h)
            return (None if text_labels is None else shifted_ce(logits, text_labels),
                    None if frame_labels is None else dfl(logits, frame_labels, unchanged))
        return full

    def at_rows(labels, shift, weighted):
        if labels is None:
            return lambda h: None
        rows, targets, same = supervised_rows(labels, shift, unchanged if weighted else None)
        weights = torch.where(same, DFL_BETA, DFL_ALPHA) if weighted else None
        return lambda h: rows_ce_sum(model, h, rows, targets, weights) / max(len(rows), 1)

    text, frame = at_rows(text_labels, True, False), at_rows(frame_labels, False, True)
    return lambda h: (text(h), frame(h))

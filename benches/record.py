#!/usr/bin/env python3
"""Records benchmark results: merges JSON lines into benches/results.jsonl and regenerates the
tables of benches/RESULTS.md from it.

  python3 benches/record.py RUN.jsonl [RUN2.jsonl ...] [--card NAME] [--commit REV]
  python3 benches/record.py --render            # only regenerate RESULTS.md

Each merged line gets `date`, `commit` and `card` when it lacks them (`card` defaults to the
line's `device`; give --card for CPU runs, e.g. "cpu: 2-core dev machine"). Lines already in
results.jsonl are not added twice. RESULTS.md keeps its hand-written text; only the part
between the `results:begin` / `results:end` markers is rewritten: per card, the latest pwm and
torch line of each (bench, size), their headline figures and the ratio pwm / torch, and the
commands that produced them. Standard library only.
"""
import argparse
import datetime
import json
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
RESULTS = os.path.join(HERE, "results.jsonl")
MARKDOWN = os.path.join(HERE, "RESULTS.md")
BEGIN, END = "<!-- results:begin -->", "<!-- results:end -->"
GiB = 2 ** 30

# bench: [(field, label, scale)] — the figures shown, in order.
METRICS = {
    "train": [("tokens_per_s", "tokens/s", 1), ("step_ms", "step ms", 1), ("tflops", "TFLOP/s", 1), ("mfu", "MFU", 1),
              ("peak_mem_bytes", "peak memory GiB", GiB)],
    "pretrain": [("tokens_per_s", "tokens/s", 1), ("step_ms", "step ms", 1), ("tflops", "TFLOP/s", 1), ("mfu", "MFU", 1),
                 ("peak_mem_bytes", "peak memory GiB", GiB)],
    "forecast": [("frames_per_s", "frames/s", 1), ("ms_per_frame", "ms per frame", 1), ("prefill_ms", "prefill + 1st frame ms", 1),
                 ("peak_mem_bytes", "peak memory GiB", GiB)],
    "plan": [("latency_ms", "latency ms", 1), ("tokens_per_s", "tokens/s", 1), ("peak_mem_bytes", "peak memory GiB", GiB)],
    "tokenizer": [("encode_ms", "encode ms", 1), ("decode_ms", "decode ms", 1), ("encode_images_per_s", "encode images/s", 1),
                  ("decode_images_per_s", "decode images/s", 1), ("peak_mem_bytes", "peak memory GiB", GiB)],
    "matmul": [("tflops", "TFLOP/s (8192³ bf16)", 1)],
}
ORDER = ["train", "pretrain", "forecast", "plan", "tokenizer", "matmul"]


def git_commit():
    try:
        return subprocess.run(["git", "describe", "--always", "--dirty", "--abbrev=12"], cwd=HERE, capture_output=True,
                              text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def load(path):
    if not os.path.exists(path):
        return []
    out = []
    for n, line in enumerate(open(path), 1):
        line = line.strip()
        if not line:
            continue
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError as e:
            sys.exit(f"{path}:{n}: not JSON: {e}")
    return out


def merge(inputs, card, commit):
    have = load(RESULTS)
    # A line's identity leaves out its `run` (which merge assigns), so a file merged twice adds nothing.
    same_line = lambda d: json.dumps({k: v for k, v in d.items() if k != "run"}, sort_keys=True)
    seen = {same_line(d) for d in have}
    now = datetime.datetime.now(datetime.timezone.utc)
    today = now.strftime("%Y-%m-%d")
    added = 0
    with open(RESULTS, "a") as f:
        for path in inputs:
            # One input file is one device call: its lines share a `run`, which is what lets the
            # tables prefer pwm and anchor lines of the same call (see `render`).
            run = f"{now.strftime('%Y-%m-%dT%H:%M:%SZ')} {os.path.basename(path)}"
            for d in load(path):
                # Profile summaries (`pwm bench --profile`) are not results: they stay with their traces.
                if "bench" not in d or "impl" not in d or "profile" in d:
                    continue
                d.setdefault("date", today)
                if not d.get("commit") or d["commit"] == "unknown":
                    d["commit"] = commit or git_commit()
                d.setdefault("card", card or d.get("device") or "unknown")
                key = same_line(d)
                if key in seen:
                    continue
                seen.add(key)
                d.setdefault("run", run)
                f.write(json.dumps(d) + "\n")
                added += 1
    print(f"{added} new line(s) in {os.path.relpath(RESULTS)}")


def fmt(v, scale=1):
    if not isinstance(v, (int, float)) or isinstance(v, bool):
        return "–"
    v = v / scale
    if abs(v) >= 100:
        return f"{v:,.0f}"
    if abs(v) >= 10:
        return f"{v:.1f}"
    return f"{v:.3g}" if abs(v) >= 0.01 else f"{v:.2e}"


def kind(d):
    """Which implementation made a line: "pwm", or the reference and its anchor flags:
    "torch" (the Hugging Face default), "torch sparse" (--sparse-logits: lm_head at the supervised
    rows, as pwm does), "torch sparse compile" (+ --compile) and "torch sparse compile flex"
    (+ --attention flex: FlexAttention with the PWM BlockMask); for forecast / plan, "torch compile"
    (a StaticCache with the decode steps as CUDA graphs)."""
    if d.get("impl") != "torch":
        # pwm's A/B switches make variants of their own, so that the headline row is the default
        # configuration (fused kernels, bounded attention, no gradient reduction, no profiler
        # attached). The masked SDPA was the default until 2026-12-24: a run's mask line is the
        # headline only where the run has no bounded one (see `pwm_line` in `render`).
        cmd = d.get("command", "")
        args = cmd.split()
        flags = [("profiled", "--profile" in args),
                 # an earlier round's binary run as the same call's baseline (.device/pwm-r12)
                 ("baseline", any(a.startswith(".device/pwm-r") for a in args)),
                 ("unfused", "--unfused" in args),
                 ("unfused-adamw", "--unfused-adamw" in args),
                 ("prefix", d.get("attention") == "prefix"),
                 # (decoding's attention is the mask or the decode kernel, whatever a forecast /
                 # plan line's `attention` records)
                 ("mask", d.get("attention") == "mask" and d.get("bench") in ("train", "pretrain")),
                 ("reduce " + str(d.get("grad_reduce")), d.get("grad_reduce") not in (None, "none")),
                 # decode steps: binaries before 3d394fe ran the masked SDPA unless
                 # PWM_DECODE_KERNEL=1; later ones run the split-key kernel by default, record
                 # it as `decode_kernel`, and take PWM_DECODE_KERNEL=0 for the masked SDPA
                 ("decode-kernel", "decode_kernel" not in d and "PWM_DECODE_KERNEL=1" in args),
                 ("decode-sdpa", d.get("decode_kernel") is False and bool(d.get("fused_kernels"))),
                 # the fused decode q/k/v kernel and the fused residual sum + next LayerNorm:
                 # the default since round 16 (2026-12-24), so a line is a variant where it
                 # records either off (PWM_DECODE_QKV=0 / PWM_RESIDUAL_NORM=0, or a binary from
                 # rounds 14-16 run without the then opt-ins); older lines lack the fields
                 ("no-decode-qkv", d.get("decode_qkv") is False),
                 ("no-residual-norm", d.get("residual_norm") is False),
                 # the tensor-core split kernel, the default since round 18 (PWM_DECODE_MMA=0
                 # for the CUDA-core one), and one-row steps on the kernel (PWM_DECODE_ONE_ROW=1)
                 ("no-decode-mma", d.get("decode_mma") is False),
                 ("decode-one-row", d.get("decode_one_row") is True),
                 # binaries from 2026-12-24 on run q|k|v|fc1 as one GEMM; PWM_PACK_MLP=0 keeps
                 # fc1 apart (lines before them have no `mlp_packed`)
                 ("mlp-apart", d.get("mlp_packed") is False and d.get("qkv_packed") is True),
                 # from round 22 (2026-12-24) dense|fc2 run as one GEMM; PWM_PACK_OUTPUT=0
                 # keeps them apart (older lines have no `output_packed`)
                 ("outputs-apart", d.get("output_packed") is False and d.get("qkv_packed") is True),
                 # from round 22 the greedy text head kernel (PWM_GREEDY_HEAD=0: linear + argmax)
                 ("no-greedy-head", d.get("greedy_head") is False),
                 # and the MLP's GELU in the fused decode q/k/v kernel (PWM_DECODE_GELU=0 apart)
                 ("no-decode-gelu", d.get("decode_gelu") is False and d.get("output_packed") is True),
                 # the packed GEMMs of few-row steps on the few-row GEMM kernel: opt-in in
                 # round 23 (whose PWM_ROW_GEMV=1 lines also ran the 7-row action step on it),
                 # the default after it (PWM_ROW_GEMV=0 keeps cuBLAS); older lines have no
                 # `row_gemv` and ran cuBLAS
                 ("no-row-gemv", d.get("row_gemv") is False),
                 # and those of 9 to 32 rows (frame steps) on the tensor-core kernel (opt-in,
                 # PWM_ROW_MMA=1, from round 23)
                 ("row-mma", d.get("row_mma") is True),
                 # the prefill through the training attention kernel, the default from round
                 # 25 (PWM_PREFILL_SPANS=0: the masked SDPA; older lines lack the field)
                 ("masked-prefill", d.get("prefill_spans") is False),
                 # training: weight gradients accumulated by their own GEMMs, the default from
                 # round 23 (PWM_GRAD_INTO_SLOT=0: autograd's separate add; older lines lack it)
                 ("grad-add", d.get("grad_into_slot") is False),
                 # and a block's q, k, v and fc1 as one node summing their input gradients in its
                 # GEMMs, the default from round 25 (PWM_SHARED_INPUT_GRAD=0: autograd's adds)
                 ("input-grad-adds", d.get("shared_input_grad") is False and d.get("grad_into_slot") is True),
                 # and the bias gradients as cuBLAS GEMVs with ones (round 26's opt-in
                 # PWM_BIAS_GRAD_GEMV=1; slower, removed after it)
                 ("bias-gemv", d.get("bias_grad_gemv") is True),
                 # and the LM head's logits in 16-byte aligned rows, the default from round 25
                 # (PWM_ALIGN_ROWS=0: rows of 66 690 elements; older lines lack the field)
                 ("unaligned-rows", d.get("aligned_rows") is False and d.get("grad_into_slot") is True),
                 # the losses' fused cross-entropy, the default from round 53 (PWM_FUSED_CE=0:
                 # libtorch's log-softmax on an fp32 copy; older binaries ran that by default)
                 ("no-fused-ce", "PWM_FUSED_CE=0" in args),
                 # gradients their GEMMs overwrite left unzeroed, the default from round 54
                 # (PWM_DEFER_GRAD_ZERO=0: the whole buffer zeroed before each step)
                 ("eager-grad-zero", "PWM_DEFER_GRAD_ZERO=0" in args),
                 # the optimizer step beside the next forward (opt-in: PWM_OPTIMIZER_OVERLAP=1,
                 # optim.overlap_next_forward)
                 ("optimizer-overlap", d.get("optimizer_overlap") is True),
                 # libtorch's GEMMs autotuned by TunableOp (an environment switch of libtorch)
                 ("tunableop", "PYTORCH_TUNABLEOP_ENABLED=1" in args)]
        return " ".join([d.get("impl", "?")] + [name for name, on in flags if on])
    cmd = d.get("command", "")
    flags = [("sparse", d.get("logits") == "supervised" or "--sparse-logits" in cmd),
             ("compile", bool(d.get("compiled")) or "--compile" in cmd),
             ("flex", d.get("attention") == "flex" or "--attention flex" in cmd)]
    return " ".join(["torch"] + [name for name, on in flags if on])


# The note after the figure for each reference variant (the plain reference has none).
KIND_NOTES = {"torch compile": " (torch StaticCache + CUDA graphs)", "torch sparse": " (torch `--sparse-logits`)", "torch sparse compile": " (torch sparse + `torch.compile`)",
              "torch sparse compile flex": " (torch sparse + compile + FlexAttention)"}


def variant(d):
    """The `size` column: the size, and the resolution where a bench measures several (tokenizer:
    one line per branch, 128x224 and 256x448 at the paper size)."""
    return " ".join(str(x) for x in (d.get("size", ""), d.get("res")) if x)


def shape(d):
    bits = []
    if d.get("batch") is not None:
        bits.append(f"B{d['batch']}")
    if d.get("seq_len") is not None:
        bits.append(f"L{d['seq_len']}")
    if d.get("dtype"):
        bits.append(str(d["dtype"]))
    return " ".join(bits)


def render():
    rows = load(RESULTS)
    cards = []
    for d in rows:
        c = d.get("card") or d.get("device") or "unknown"
        if c not in cards:
            cards.append(c)
    out = []
    for card in cards:
        mine = [d for d in rows if (d.get("card") or d.get("device") or "unknown") == card]
        out.append(f"### {card}\n")
        out.append("| bench | size | figure | pwm | torch | pwm / torch | shape (pwm) | date | commit |")
        out.append("|---|---|---|---|---|---|---|---|---|")
        commands = []
        keys = []
        for d in mine:
            k = (d["bench"], variant(d))
            if k not in keys:
                keys.append(k)
        keys.sort(key=lambda k: (ORDER.index(k[0]) if k[0] in ORDER else len(ORDER), k[0], k[1]))
        for bench, size in keys:
            same = [d for d in mine if d["bench"] == bench and variant(d) == size]
            # Every reference variant gets rows of its own; the plain torch rows are the Hugging
            # Face default, the others the stronger anchors (sparse logits, torch.compile, FlexAttention).
            latest = lambda k, run=None: next((d for d in reversed(same) if kind(d) == k and (run is None or d.get("run") == run)), None)
            variants = ["torch"] + [k for k in dict.fromkeys(kind(d) for d in same) if k.startswith("torch ")]
            # pwm's headline: the default configuration, a profiled line only where the run has
            # no unprofiled one (the profiler's own cost is small, but a plain line is cleaner).
            pwm_line = lambda run=None: latest("pwm", run) or latest("pwm mask", run) or latest("pwm profiled", run) or latest("pwm mask profiled", run)
            p = pwm_line()
            refs = {k: latest(k) for k in variants}
            # Prefer the lines of the latest run that has pwm and a reference (one device call, one card).
            runs = [d.get("run") for d in same if d.get("run")]
            for run in reversed(runs):
                if pwm_line(run) and any(latest(k, run) for k in variants):
                    p = pwm_line(run)
                    # An anchor this run did not measure keeps its latest line from an earlier
                    # run, dated in its label.
                    refs = {k: latest(k, run) or latest(k) for k in variants}
                    break
            ref = p or next((d for d in refs.values() if d), None)
            if ref is None:
                continue
            for k in variants:
                other, note = refs[k], KIND_NOTES.get(k, f" ({k})" if k != "torch" else "")
                if other is not None and p is not None and other.get("date") != p.get("date"):
                    note = (note[:-1] + f", {other.get('date')})") if note else f" ({other.get('date')})"
                if other is None and k != "torch":
                    continue
                for field, label, scale in METRICS.get(bench, [("step_ms", "step ms", 1)]):
                    pv = p.get(field) if p else None
                    tv = other.get(field) if other else None
                    if pv is None and tv is None and not (p and p.get("error")) and not (other and other.get("error")):
                        continue
                    num = lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)
                    ratio = f"{pv / tv:.2f}×" if num(pv) and num(tv) and tv else "–"
                    pcell = f"failed: {p['error']}" if p and p.get("error") else fmt(pv, scale)
                    tcell = f"failed: {other['error']}" if other and other.get("error") else fmt(tv, scale)
                    out.append(f"| {bench} | {size} | {label}{note} | {pcell} | {tcell} | {ratio} | {shape(ref)} | "
                               f"{ref.get('date', '')} | `{ref.get('commit', '')}` |")
            for d in [p] + [refs[k] for k in variants]:
                # One command can measure several variants (the tokenizer's two resolutions).
                if d and d.get("command") and not any(f"({kind(d)}): `{d['command']}`" in c for c in commands):
                    commands.append(f"- {bench} {size} ({kind(d)}): `{d['command']}`")
        if commands:
            out.append("\nCommands:\n")
            out.extend(commands)
        out.append("")
    return "\n".join(out)


def write_markdown():
    body = render()
    text = open(MARKDOWN).read() if os.path.exists(MARKDOWN) else f"# Benchmark results\n\n{BEGIN}\n{END}\n"
    if BEGIN not in text or END not in text:
        text = text.rstrip() + f"\n\n{BEGIN}\n{END}\n"
    head, rest = text.split(BEGIN, 1)
    _, tail = rest.split(END, 1)
    text = f"{head}{BEGIN}\n<!-- generated by benches/record.py from benches/results.jsonl; edit outside the markers -->\n\n{body}\n{END}{tail}"
    with open(MARKDOWN, "w") as f:
        f.write(text)
    print(f"wrote {os.path.relpath(MARKDOWN)}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("inputs", nargs="*", help="JSON-lines files to merge (e.g. the fetched $OUT/results.jsonl)")
    ap.add_argument("--card", help="card name for lines without one (default: the line's device)")
    ap.add_argument("--commit", help="commit for lines without one (default: git describe here)")
    ap.add_argument("--render", action="store_true", help="only regenerate RESULTS.md")
    a = ap.parse_args()
    if not a.render and not a.inputs:
        ap.error("give result files to merge, or --render")
    if a.inputs:
        merge(a.inputs, a.card, a.commit)
    write_markdown()


if __name__ == "__main__":
    main()

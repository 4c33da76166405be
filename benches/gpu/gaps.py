"""Where the device sits idle in a run: the gaps between kernels, and what the host did then.

  python benches/gpu/gaps.py RUN.sqlite   [--marker adamw] [--last 3]   # nsys export --type sqlite
  python benches/gpu/gaps.py TRACE.json   [--marker adamw] [--last 3]   # pwm bench ... --profile DIR

A step's wall time minus its kernels' time is device idle: host launch latency, host syncs,
allocator calls. This script splits the device timeline into steps (at the end of each kernel
whose name contains --marker; without one, at idle stretches over --split-ms), keeps the last
--last of them, and prints JSON lines:
  - one per step: span, busy and idle ms, idle by gap size;
  - the largest gaps, with the kernels either side, the host runtime calls that overlapped the
    gap (in a chrome trace also the operators around each call, outermost first: which code
    synced or was slow), and whether the next kernel's launch call began only after the gap opened (the host was
    late, i.e. launch-bound) or before it (the device waited on something else);
  - idle summed by the kernel that ended the gap, largest first (which region of the step idles).
Standard library only (it runs on the GPU machine's Python).
"""
import argparse
import collections
import json
import sqlite3


def from_sqlite(path):
    """(device intervals, runtime calls by correlation id, host operators): nsys has no operators."""
    db = sqlite3.connect(path)
    names = dict(db.execute("SELECT id, value FROM StringIds"))
    tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
    dev = []
    if "CUPTI_ACTIVITY_KIND_KERNEL" in tables:
        for s, e, c, n in db.execute("SELECT start, end, correlationId, demangledName FROM CUPTI_ACTIVITY_KIND_KERNEL"):
            dev.append((s / 1e3, e / 1e3, names.get(n, "?"), c))
    for table, label in (("CUPTI_ACTIVITY_KIND_MEMCPY", "[memcpy]"), ("CUPTI_ACTIVITY_KIND_MEMSET", "[memset]")):
        if table in tables:
            for s, e, c in db.execute(f"SELECT start, end, correlationId FROM {table}"):
                dev.append((s / 1e3, e / 1e3, label, c))
    host = {}
    if "CUPTI_ACTIVITY_KIND_RUNTIME" in tables:
        for s, e, c, n in db.execute("SELECT start, end, correlationId, nameId FROM CUPTI_ACTIVITY_KIND_RUNTIME"):
            host[c] = (s / 1e3, e / 1e3, names.get(n, "?"))
    return dev, host, []


def from_chrome(path):
    events = json.load(open(path))["traceEvents"]
    dev, host, ops = [], {}, []
    for e in events:
        cat, args = e.get("cat"), e.get("args", {})
        if e.get("ph") != "X":
            continue
        if cat in ("kernel", "gpu_memcpy", "gpu_memset"):
            name = e["name"] if cat == "kernel" else f"[{cat[4:]}]"
            dev.append((e["ts"], e["ts"] + e["dur"], name, args.get("correlation")))
        elif cat == "cuda_runtime" or cat == "cuda_driver":
            host[args.get("correlation")] = (e["ts"], e["ts"] + e["dur"], e["name"])
        elif cat in ("cpu_op", "user_annotation"):
            ops.append((e["ts"], e["ts"] + e["dur"], e["name"]))
    return dev, host, ops


def stack_at(ops, t, depth=3):
    """The innermost `depth` host operators running at time t, outermost first."""
    around = sorted((o for o in ops if o[0] <= t <= o[1]), key=lambda o: (o[0], -o[1]))
    return " > ".join(o[2] for o in around[-depth:])


def steps_of(dev, marker, split_us):
    """Lists of device intervals, one per step."""
    out, cur = [], []
    for iv in dev:
        if not marker and cur and iv[0] - max(x[1] for x in cur[-8:]) > split_us:
            out.append(cur)
            cur = []
        cur.append(iv)
        if marker and marker in iv[2]:
            out.append(cur)
            cur = []
    if cur and not marker:
        out.append(cur)
    return out


def short(name):
    return name.replace("void ", "").split("(")[0][:80]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run")
    ap.add_argument("--marker", default="")
    ap.add_argument("--last", type=int, default=3)
    ap.add_argument("--split-ms", type=float, default=20.0)
    ap.add_argument("--top", type=int, default=15)
    a = ap.parse_args()
    dev, host, ops = (from_sqlite if a.run.endswith(".sqlite") else from_chrome)(a.run)
    dev.sort()
    steps = steps_of(dev, a.marker, a.split_ms * 1e3)
    # With --marker, each step's idle includes the gap after the previous step's last kernel (the
    # host's sync and reads between steps are part of a measured step); the first "step" runs
    # from the start of the process to the first marker and only gives the second its start.
    starts = [max(x[1] for x in prev) for prev in steps[:-1]] if a.marker else [st[0][0] for st in steps]
    if a.marker:
        steps = steps[1:]
    steps, starts = steps[-a.last:], starts[-a.last:]
    host_by_time = sorted(host.values())
    buckets = [(5, "<5us"), (20, "5-20us"), (100, "20-100us"), (1000, "0.1-1ms"), (float("inf"), ">1ms")]
    gaps_all, by_next = [], collections.defaultdict(lambda: [0, 0.0])
    for i, (step, begin) in enumerate(zip(steps, starts)):
        busy, idle, end = 0.0, 0.0, begin
        by_size = collections.Counter()
        prev = None
        for iv in step:
            s, e = iv[0], iv[1]
            if s > end:
                g = s - end
                idle += g
                by_size[next(lab for lim, lab in buckets if g < lim)] += g
                gaps_all.append((g, end, prev, iv))
                by_next[short(iv[2])][0] += 1
                by_next[short(iv[2])][1] += g
            busy += max(0.0, e - max(s, end))
            if e > end:
                end, prev = e, iv
        span = end - begin
        print(json.dumps({"step": i, "span_ms": round(span / 1e3, 3), "busy_ms": round(busy / 1e3, 3), "idle_ms": round(idle / 1e3, 3),
                          "device_ops": len(step), "idle_ms_by_gap": {k: round(v / 1e3, 3) for k, v in sorted(by_size.items())}}))
    for g, opened, prev, nxt in sorted(gaps_all, key=lambda x: -x[0])[: a.top]:
        launch = host.get(nxt[3])
        during = [(s, n) for s, e, n in host_by_time if s < opened + g and e > opened]
        overlapping = collections.Counter(n for _, n in during)
        line = {"gap_us": round(g, 1), "after": short(prev[2]) if prev else None, "before": short(nxt[2]),
                "launch_began_after_gap_opened_us": round(launch[0] - opened, 1) if launch else None,
                "launch_call": launch[2] if launch else None, "host_calls_during_gap": dict(overlapping.most_common(6))}
        if ops:
            line["host_ops_during_gap"] = dict(collections.Counter(f"{n} in {stack_at(ops, s)}" for s, n in during).most_common(6))
            if launch:
                line["launch_op"] = stack_at(ops, launch[0])
        print(json.dumps(line))
    for name, (n, us) in sorted(by_next.items(), key=lambda kv: -kv[1][1])[: a.top]:
        print(json.dumps({"idle_before": name, "gaps": n, "idle_ms_over_steps": round(us / 1e3, 3)}))


if __name__ == "__main__":
    main()

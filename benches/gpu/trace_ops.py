"""Which operators launched the costliest kernels of a `pwm bench ... --profile DIR` trace.

  python benches/gpu/trace_ops.py DIR/train-step.trace.json [--match SUBSTRING] [--top 12]

For every kernel whose name contains --match (default: all), finds the CPU operator that
launched it (the same "External id") and the operators around that one on its thread, and
prints one JSON line per (kernel, operator chain, input dims) group: calls and device ms over
the whole trace, largest first. Standard library only (it runs on the GPU machine's Python).
"""
import argparse
import bisect
import collections
import json


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("trace")
    ap.add_argument("--match", default="")
    ap.add_argument("--top", type=int, default=12)
    a = ap.parse_args()
    events = json.load(open(a.trace))["traceEvents"]
    ops = [e for e in events if e.get("cat") == "cpu_op" and e.get("ph") == "X"]
    by_id = {e["args"].get("External id"): e for e in ops}
    # Operators of each thread by start time, for the enclosing chain.
    threads = collections.defaultdict(list)
    for e in ops:
        threads[e["tid"]].append(e)
    for t in threads.values():
        t.sort(key=lambda e: e["ts"])
    starts = {tid: [e["ts"] for e in t] for tid, t in threads.items()}

    def chain(op):
        t, s = threads[op["tid"]], starts[op["tid"]]
        outer = [e for e in t[: bisect.bisect_right(s, op["ts"])] if e["ts"] + e["dur"] >= op["ts"] + op["dur"] and e is not op]
        names = [e["name"] for e in outer[-4:]] + [op["name"]]
        return " > ".join(names)

    groups = collections.defaultdict(lambda: [0, 0.0])
    for k in events:
        if k.get("cat") != "kernel" or a.match not in k.get("name", ""):
            continue
        op = by_id.get(k.get("args", {}).get("External id"))
        key = (k["name"][:90], chain(op) if op else "?", json.dumps(op["args"].get("Input Dims")) if op else "")
        groups[key][0] += 1
        groups[key][1] += k["dur"] / 1000.0
    for (kernel, ops_chain, dims), (n, ms) in sorted(groups.items(), key=lambda kv: -kv[1][1])[: a.top]:
        print(json.dumps({"kernel": kernel, "ops": ops_chain, "input_dims": dims[:200], "calls": n, "ms": round(ms, 3)}))


if __name__ == "__main__":
    main()

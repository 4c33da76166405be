"""Writes the pickle fixtures of pwm's pickle-reader unit tests (src/io/pickle/tests.rs):
one object of every supported kind, pickled with protocols 2, 3, 4 and 5 by CPython + numpy,
and the object as JSON (the convention of `expected_json` in the tests) for comparison.

Usage: make_pickle_fixtures.py OUT_DIR   (the committed fixtures live in tests/data/pickle/)
"""
import json
import pickle
import sys
from pathlib import Path

import numpy as np


def fixture_object():
    shared_list = [1, 2]
    shared_array = np.ones(2)
    return {
        "none": None,
        "true": True,
        "false": False,
        "int_small": 7,
        "int_neg": -5,
        "int_16": 300,
        "int_32": -70000,
        "int_big": 2**40,
        "int_neg_big": -(2**62),
        "float": 1.25,
        "str": "h\u00e9llo \u2603",
        "long_str": "x" * 300,
        "bytes": b"\x00\xff",
        "list": [1, [2, 3]],
        "tuple": (1, "a", None, 2.5),
        "empties": ([], (), {}),
        "int_keys": {1: "one", 2: "two"},
        "f64": np.arange(6, dtype=np.float64).reshape(2, 3) * 0.5,
        "f32_fortran": np.asfortranarray(np.arange(6, dtype=np.float32).reshape(2, 3)),
        "i64": np.array([-1, 2**40]),
        "u1": np.array([0, 255], np.uint8),
        "b1": np.array([True, False]),
        "i4_big_endian": np.array([1, -2], dtype=">i4"),
        "names": np.array(["car", "pedestrian"]),
        "bytes_array": np.array([b"ab", b"c"]),
        "no_boxes": np.zeros((0, 7)),
        "zero_d": np.array(3.5),
        "strided": np.arange(12.0).reshape(3, 4)[:, ::2],
        "scalar_f64": np.float64(2.5),
        "scalar_f32": np.float32(0.5),
        "scalar_i64": np.int64(-3),
        "scalar_bool": np.bool_(True),
        "scalar_str": np.str_("x"),
        "shared_list_a": shared_list,
        "shared_list_b": shared_list,
        "shared_array_a": shared_array,
        "shared_array_b": shared_array,
    }


def to_json(v):
    """The JSON convention both sides use: tuples, dicts, bytes and arrays are tagged."""
    if isinstance(v, np.ndarray):
        values = v.ravel(order="C").tolist()
        if v.dtype.kind == "S":
            values = [b.decode() for b in values]
        return {"array": {"dtype": v.dtype.str, "shape": list(v.shape), "values": values}}
    if isinstance(v, np.generic):
        return to_json(v.item())
    if isinstance(v, bytes):
        return {"bytes": v.hex()}
    if isinstance(v, tuple):
        return {"tuple": [to_json(x) for x in v]}
    if isinstance(v, list):
        return [to_json(x) for x in v]
    if isinstance(v, dict):
        return {"dict": [[to_json(k), to_json(x)] for k, x in v.items()]}
    return v


def main() -> None:
    out = Path(sys.argv[1])
    out.mkdir(parents=True, exist_ok=True)
    obj = fixture_object()
    for protocol in (2, 3, 4, 5):
        (out / f"fixture_p{protocol}.pkl").write_bytes(pickle.dumps(obj, protocol=protocol))
    (out / "fixture.json").write_text(json.dumps(to_json(obj), indent=1) + "\n")


if __name__ == "__main__":
    main()

//! Reader against pickles CPython + numpy wrote (tests/data/pickle, made by
//! tests/python/make_pickle_fixtures.py), writer round trips, and refusals of bad input.

use super::opcodes::*;
use super::*;
use serde_json::{json, Value as Json};

const FIXTURES: [(u8, &[u8]); 4] = [
    (2, include_bytes!("../../../tests/data/pickle/fixture_p2.pkl")),
    (3, include_bytes!("../../../tests/data/pickle/fixture_p3.pkl")),
    (4, include_bytes!("../../../tests/data/pickle/fixture_p4.pkl")),
    (5, include_bytes!("../../../tests/data/pickle/fixture_p5.pkl")),
];
const EXPECTED: &str = include_str!("../../../tests/data/pickle/fixture.json");

/// The JSON convention of make_pickle_fixtures.py's `to_json`.
fn to_json(v: &Value) -> Json {
    match v {
        Value::None => Json::Null,
        Value::Bool(b) => json!(b),
        Value::Int(i) => json!(i),
        Value::Float(f) => json!(f),
        Value::Str(s) => json!(s),
        Value::Bytes(b) => json!({"bytes": b.iter().map(|x| format!("{x:02x}")).collect::<String>()}),
        Value::List(items) => Json::Array(items.iter().map(to_json).collect()),
        Value::Tuple(items) => json!({"tuple": items.iter().map(to_json).collect::<Vec<_>>()}),
        Value::Dict(pairs) => json!({"dict": pairs.iter().map(|(k, v)| json!([to_json(k), to_json(v)])).collect::<Vec<_>>()}),
        Value::Array(a) => {
            let values: Vec<Json> = (0..a.len()).map(|i| to_json(&a.element(i).unwrap())).collect();
            json!({"array": {"dtype": a.dtype.to_string(), "shape": a.shape, "values": values}})
        }
    }
}

#[test]
fn every_protocol_rebuilds_what_python_pickled() {
    let expected: Json = serde_json::from_str(EXPECTED).unwrap();
    for (p, bytes) in FIXTURES {
        let v = from_bytes(bytes, &format!("fixture_p{p}.pkl")).unwrap();
        assert_eq!(to_json(&v), expected, "protocol {p}");
    }
}

#[test]
fn shared_objects_are_rebuilt_after_their_build() {
    // numpy memoizes an array before BUILD fills it; the second reference must see the data.
    for (p, bytes) in FIXTURES {
        let v = from_bytes(bytes, "f").unwrap();
        let (a, b) = (v.get("shared_array_a").unwrap(), v.get("shared_array_b").unwrap());
        assert_eq!(a, b, "protocol {p}");
        assert_eq!(a.to_f64_vec().unwrap(), vec![1.0, 1.0]);
    }
}

#[test]
fn numpy2_module_names_are_accepted() {
    let (_, p5) = FIXTURES[3];
    let (_, p2) = FIXTURES[0];
    let original = from_bytes(p5, "p5").unwrap();
    // numpy 2 pickles `numpy._core.*`; frame lengths go stale, which the reader tolerates.
    let renamed = replace(p5, b"\x8c\x12numpy.core.numeric", b"\x8c\x13numpy._core.numeric");
    let renamed = replace(&renamed, b"\x8c\x15numpy.core.multiarray", b"\x8c\x16numpy._core.multiarray");
    assert_ne!(renamed, p5);
    assert_eq!(from_bytes(&renamed, "p5-numpy2").unwrap(), original);
    let renamed = replace(p2, b"cnumpy.core.multiarray\n", b"cnumpy._core.multiarray\n");
    assert_ne!(renamed, p2);
    assert_eq!(from_bytes(&renamed, "p2-numpy2").unwrap(), from_bytes(p2, "p2").unwrap());
}

fn replace(hay: &[u8], from: &[u8], to: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    let mut i = 0;
    while i < hay.len() {
        if hay[i..].starts_with(from) {
            out.extend_from_slice(to);
            i += from.len();
        } else {
            out.push(hay[i]);
            i += 1;
        }
    }
    out
}

#[test]
fn written_pickles_read_back_equal() {
    let v = Value::dict([
        ("none", Value::None),
        ("flags", Value::List(vec![Value::Bool(true), Value::Bool(false)])),
        ("ints", Value::List([0, 255, 256, 65535, 65536, -1, i32::MIN as i64, 1 << 40, -(1 << 62), i64::MIN, i64::MAX].map(Value::Int).to_vec())),
        ("float", Value::Float(-0.1)),
        ("text", Value::Str("é".repeat(300))),
        ("bytes", Value::Bytes(vec![7; 300])),
        ("tuples", Value::List((0..5).map(|n| Value::Tuple(vec![Value::Int(1); n])).collect())),
        ("boxes", Value::Array(NdArray::from_f64(vec![2, 7], &(0..14).map(|i| i as f64 * 0.5).collect::<Vec<_>>()).unwrap())),
        ("no_boxes", Value::Array(NdArray::from_f64(vec![0, 7], &[]).unwrap())),
        ("command", Value::Array(NdArray::from_i64(vec![4], &[0, 1, 0, 0]).unwrap())),
        ("names", Value::Array(NdArray::from_strings(&["vehicle", "pedestrian"]))),
    ]);
    let bytes = to_bytes(&v).unwrap();
    assert_eq!(from_bytes(&bytes, "written").unwrap(), v);
}

fn assert_one_line_error(bytes: &[u8], needles: &[&str]) {
    let e = from_bytes(bytes, "logs/x.pkl").unwrap_err().to_string();
    assert!(!e.contains('\n'), "multi-line error: {e}");
    assert!(e.starts_with("logs/x.pkl: "), "{e}");
    for n in needles {
        assert!(e.contains(n), "`{n}` missing from: {e}");
    }
}

#[test]
fn every_truncation_is_a_one_line_error() {
    for (p, bytes) in FIXTURES {
        for cut in 0..bytes.len() {
            let r = from_bytes(&bytes[..cut], "cut.pkl");
            let e = r.expect_err(&format!("protocol {p} cut at {cut} parsed")).to_string();
            assert!(!e.contains('\n') && e.starts_with("cut.pkl: byte "), "{e}");
        }
    }
    assert_one_line_error(&FIXTURES[3].1[..100], &["truncated"]);
}

#[test]
fn unknown_globals_name_the_global_and_offset() {
    let mut p = vec![PROTO, 4];
    for s in ["collections", "OrderedDict"] {
        p.extend([SHORT_BINUNICODE, s.len() as u8]);
        p.extend(s.as_bytes());
    }
    p.extend([STACK_GLOBAL, EMPTY_TUPLE, REDUCE, STOP]);
    assert_one_line_error(&p, &["byte 28", "STACK_GLOBAL", "`collections.OrderedDict` is not allowed"]);
    let mut p = vec![PROTO, 2, GLOBAL];
    p.extend(b"os\nsystem\n");
    p.push(STOP);
    assert_one_line_error(&p, &["byte 2", "opcode GLOBAL", "`os.system`"]);
}

#[test]
fn unsupported_constructs_are_refused() {
    assert_one_line_error(b"<html>", &["byte 0", "not a pickle opcode"]);
    assert_one_line_error(&[PROTO, 5, NEXT_BUFFER, STOP], &["byte 2", "NEXT_BUFFER", "out-of-band"]);
    assert_one_line_error(&[PROTO, 4, EMPTY_SET, STOP], &["EMPTY_SET", "sets"]);
    assert_one_line_error(&[PROTO, 6, NONE, STOP], &["protocol 6"]);
    assert_one_line_error(&[PROTO, 4, NONE, NONE, STOP], &["2 objects"]);
    assert_one_line_error(&[PROTO, 4, BINGET, 3, STOP], &["memo entry 3"]);
    assert_one_line_error(&[PROTO, 4, EMPTY_LIST, MEMOIZE, BINGET, 0, APPEND, STOP], &["nest deeper"]);
    assert_one_line_error(&[PROTO, 4, NONE, EMPTY_TUPLE, BUILD, STOP], &["BUILD on a None"]);
    // A 9-byte integer that needs more than 64 bits.
    assert_one_line_error(&[PROTO, 4, LONG1, 9, 0, 0, 0, 0, 0, 0, 0, 0, 1, STOP], &["64 bits"]);
}

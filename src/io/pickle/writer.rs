//! Protocol-5 pickles of [`Value`]s, written the way CPython and numpy write them, so that
//! Python's `pickle.load` (with numpy installed) rebuilds the same objects: arrays go through
//! `numpy.core.numeric._frombuffer` over an in-band `BYTEARRAY8` buffer with a `numpy.dtype`
//! rebuilt by `REDUCE` + `BUILD`, exactly as `pickle.dumps(array, protocol=5)` does with
//! numpy 1.x. numpy 2 renamed `numpy.core` to `numpy._core` but keeps `numpy.core` importable
//! (with a DeprecationWarning) so that such pickles still load; numpy 1.x before 1.26 knows only
//! `numpy.core`, so that is the spelling written.
//!
//! No memo and no framing: both are optional for the unpickler.

use super::numpy::{Dtype, DtypeKind, NdArray};
use super::opcodes::*;
use super::Value;
use anyhow::{bail, Result};

/// Serialises `value` as a protocol-5 pickle.
pub fn to_bytes(value: &Value) -> Result<Vec<u8>> {
    let mut out = vec![PROTO, 5];
    write_value(&mut out, value, 0)?;
    out.push(STOP);
    Ok(out)
}

fn write_value(out: &mut Vec<u8>, v: &Value, depth: usize) -> Result<()> {
    if depth > 200 {
        bail!("value nests deeper than 200 levels");
    }
    match v {
        Value::None => out.push(NONE),
        Value::Bool(true) => out.push(NEWTRUE),
        Value::Bool(false) => out.push(NEWFALSE),
        Value::Int(i) => write_int(out, *i),
        Value::Float(f) => {
            out.push(BINFLOAT);
            out.extend(f.to_be_bytes());
        }
        Value::Str(s) => write_str(out, s),
        Value::Bytes(b) => write_sized(out, b, SHORT_BINBYTES, BINBYTES, BINBYTES8),
        Value::List(items) => {
            out.push(EMPTY_LIST);
            if !items.is_empty() {
                out.push(MARK);
                for item in items {
                    write_value(out, item, depth + 1)?;
                }
                out.push(APPENDS);
            }
        }
        Value::Tuple(items) => {
            match items.len() {
                0 => out.push(EMPTY_TUPLE),
                n @ 1..=3 => {
                    for item in items {
                        write_value(out, item, depth + 1)?;
                    }
                    out.push(TUPLE1 + n as u8 - 1);
                }
                _ => {
                    out.push(MARK);
                    for item in items {
                        write_value(out, item, depth + 1)?;
                    }
                    out.push(TUPLE);
                }
            }
        }
        Value::Dict(pairs) => {
            out.push(EMPTY_DICT);
            if !pairs.is_empty() {
                out.push(MARK);
                for (k, v) in pairs {
                    if matches!(k, Value::List(_) | Value::Dict(_) | Value::Array(_)) {
                        bail!("a dict key cannot be a {} (Python keys must be hashable)", k.type_name());
                    }
                    write_value(out, k, depth + 1)?;
                    write_value(out, v, depth + 1)?;
                }
                out.push(SETITEMS);
            }
        }
        Value::Array(a) => write_array(out, a),
    }
    Ok(())
}

fn write_int(out: &mut Vec<u8>, i: i64) {
    match i {
        0..=0xff => out.extend([BININT1, i as u8]),
        0x100..=0xffff => {
            out.push(BININT2);
            out.extend((i as u16).to_le_bytes());
        }
        _ if i32::try_from(i).is_ok() => {
            out.push(BININT);
            out.extend((i as i32).to_le_bytes());
        }
        _ => {
            // Minimal two's-complement little-endian bytes, as Python's encode_long.
            let bytes = i.to_le_bytes();
            let mut n = 8;
            while n > 1 {
                let (last, prev) = (bytes[n - 1], bytes[n - 2]);
                let redundant = (last == 0 && prev & 0x80 == 0) || (last == 0xff && prev & 0x80 != 0);
                if !redundant {
                    break;
                }
                n -= 1;
            }
            out.extend([LONG1, n as u8]);
            out.extend(&bytes[..n]);
        }
    }
}

fn write_sized(out: &mut Vec<u8>, b: &[u8], short: u8, long: u8, huge: u8) {
    if b.len() < 256 {
        out.extend([short, b.len() as u8]);
    } else if let Ok(n) = u32::try_from(b.len()) {
        out.push(long);
        out.extend(n.to_le_bytes());
    } else {
        out.push(huge);
        out.extend((b.len() as u64).to_le_bytes());
    }
    out.extend(b);
}

fn write_str(out: &mut Vec<u8>, s: &str) {
    write_sized(out, s.as_bytes(), SHORT_BINUNICODE, BINUNICODE, BINUNICODE8);
}

fn write_global(out: &mut Vec<u8>, module: &str, name: &str) {
    write_str(out, module);
    write_str(out, name);
    out.push(STACK_GLOBAL);
}

/// `numpy.dtype(code, False, True)` with the state numpy's `__reduce__` gives.
fn write_dtype(out: &mut Vec<u8>, d: &Dtype) {
    write_global(out, "numpy", "dtype");
    write_str(out, &d.code());
    out.extend([NEWFALSE, NEWTRUE, TUPLE3, REDUCE]);
    let order = if !d.has_byte_order() {
        "|"
    } else if d.big_endian {
        ">"
    } else {
        "<"
    };
    // (version 3, byte order, subarray, names, fields, elsize, alignment, flags): flexible
    // (string) dtypes carry their size; numpy flags unicode as "needs init" (8).
    let (elsize, align, flags) = match d.kind {
        DtypeKind::Unicode => (d.itemsize as i64, 4, 8),
        DtypeKind::Bytes => (d.itemsize as i64, 1, 0),
        _ => (-1, -1, 0),
    };
    out.push(MARK);
    write_int(out, 3);
    write_str(out, order);
    out.extend([NONE, NONE, NONE]);
    write_int(out, elsize);
    write_int(out, align);
    write_int(out, flags);
    out.extend([TUPLE, BUILD]);
}

fn write_array(out: &mut Vec<u8>, a: &NdArray) {
    write_global(out, "numpy.core.numeric", "_frombuffer");
    out.push(MARK);
    out.push(BYTEARRAY8);
    out.extend((a.raw().len() as u64).to_le_bytes());
    out.extend(a.raw());
    write_dtype(out, &a.dtype);
    let dims: Vec<Value> = a.shape.iter().map(|&d| Value::Int(d as i64)).collect();
    // Shapes are small ints; writing them cannot fail.
    let _ = write_value(out, &Value::Tuple(dims), 1);
    write_str(out, "C");
    out.extend([TUPLE, REDUCE]);
}

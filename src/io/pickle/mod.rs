//! Python pickles of plain data and numpy arrays, read and written in Rust, so that driving-log
//! pickles (NAVSIM / OpenScene) need no Python at run time.
//!
//! Hand-written rather than built on `serde-pickle`: that crate resolves only a fixed handful of
//! globals (`set`, `bytearray`, `_codecs.encode`, …), drops the `BUILD` state of anything else and
//! cannot rebuild a numpy array or dtype, and its errors name neither the global nor the offset.
//! The logs are mostly numpy arrays, so the reader here is a small pickle machine of its own.
//!
//! What is rebuilt: `None`, `bool`, `int` (up to 64 bits), `float`, `str`, `bytes` / `bytearray`,
//! `list`, `tuple`, `dict`, numpy arrays in both forms numpy pickles them
//! (`numpy.core.multiarray._reconstruct` + `BUILD` state for protocols 2–4, and
//! `numpy.core.numeric._frombuffer` over an in-band buffer for protocol 5; `numpy._core.*` as
//! numpy 2 names them), numpy dtypes and numpy scalars (which become plain bool / int / float /
//! str values), and `_codecs.encode` / `builtins.bytes()`, how protocol 2 writes `bytes`.
//! Anything else (another global, sets, persistent ids, out-of-band buffers, object arrays) is
//! refused with a one-line error naming the file, the opcode or global and the byte offset.
//! See `docs/data/navsim.md`.

mod globals;
pub mod numpy;
mod opcodes;
mod reader;
mod writer;
#[cfg(test)]
mod tests;

pub use numpy::{Dtype, DtypeKind, NdArray};
pub use reader::from_bytes;
pub use writer::to_bytes;

use anyhow::{Context, Result};
use std::path::Path;

/// A value rebuilt from (or to be written to) a pickle.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// `None`.
    None,
    /// `bool` (and numpy bool scalars).
    Bool(bool),
    /// `int` that fits in 64 bits (and numpy integer scalars).
    Int(i64),
    /// `float` (and numpy float scalars).
    Float(f64),
    /// `str` (and numpy string scalars).
    Str(String),
    /// `bytes` or `bytearray`.
    Bytes(Vec<u8>),
    /// `list`.
    List(Vec<Value>),
    /// `tuple`.
    Tuple(Vec<Value>),
    /// `dict`, in insertion order.
    Dict(Vec<(Value, Value)>),
    /// `numpy.ndarray`.
    Array(NdArray),
}

impl Value {
    /// The Python type name, for error messages.
    pub fn type_name(&self) -> &'static str {
        match self {
            Value::None => "None",
            Value::Bool(_) => "bool",
            Value::Int(_) => "int",
            Value::Float(_) => "float",
            Value::Str(_) => "str",
            Value::Bytes(_) => "bytes",
            Value::List(_) => "list",
            Value::Tuple(_) => "tuple",
            Value::Dict(_) => "dict",
            Value::Array(_) => "ndarray",
        }
    }

    /// The entry of a dict under a string key (the last one if the pickle repeats the key).
    pub fn get(&self, key: &str) -> Option<&Value> {
        match self {
            Value::Dict(items) => items.iter().rfind(|(k, _)| matches!(k, Value::Str(s) if s == key)).map(|(_, v)| v),
            _ => None,
        }
    }

    /// A string's text.
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }

    /// A number (int, float, or a one-element numeric array) as f64.
    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Value::Int(i) => Some(*i as f64),
            Value::Float(f) => Some(*f),
            Value::Array(a) if a.len() == 1 => a.to_f64().ok().map(|v| v[0]),
            _ => None,
        }
    }

    /// An integer (int, or a one-element integer array).
    pub fn as_i64(&self) -> Option<i64> {
        match self {
            Value::Int(i) => Some(*i),
            Value::Array(a) if a.len() == 1 && a.dtype.kind != DtypeKind::Float => a.to_i64().ok().map(|v| v[0]),
            _ => None,
        }
    }

    /// The items of a list or tuple.
    pub fn as_seq(&self) -> Option<&[Value]> {
        match self {
            Value::List(v) | Value::Tuple(v) => Some(v),
            _ => None,
        }
    }

    /// A numeric array, or a list / tuple of numbers, flattened in C order.
    pub fn to_f64_vec(&self) -> Option<Vec<f64>> {
        match self {
            Value::Array(a) => a.to_f64().ok(),
            other => other.as_seq()?.iter().map(Value::as_f64).collect(),
        }
    }

    /// A string array, or a list / tuple of strings.
    pub fn to_string_vec(&self) -> Option<Vec<String>> {
        match self {
            Value::Array(a) => a.to_strings().ok(),
            other => other.as_seq()?.iter().map(|v| v.as_str().map(str::to_string)).collect(),
        }
    }

    /// Shorthand for a dict with string keys.
    pub fn dict<K: Into<String>>(items: impl IntoIterator<Item = (K, Value)>) -> Value {
        Value::Dict(items.into_iter().map(|(k, v)| (Value::Str(k.into()), v)).collect())
    }
}

/// Reads and rebuilds the pickle file `path`; errors name the file.
pub fn load(path: &Path) -> Result<Value> {
    let bytes = std::fs::read(path).with_context(|| format!("cannot read pickle {}", path.display()))?;
    from_bytes(&bytes, &path.display().to_string())
}

/// Writes `value` to `path` as a protocol-5 pickle (see [`to_bytes`]).
pub fn save(path: &Path, value: &Value) -> Result<()> {
    let bytes = to_bytes(value)?;
    std::fs::write(path, bytes).with_context(|| format!("writing pickle {}", path.display()))
}

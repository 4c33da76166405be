//! The globals a driving-log pickle may call, and what `REDUCE` and `BUILD` make of them:
//! numpy arrays (both pickled forms), dtypes and scalars, and protocol 2's spellings of `bytes`.

use super::numpy::{Dtype, DtypeKind, NdArray};
use super::reader::{Machine, Node};
use super::Value;

/// The globals a log pickle may name.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Global {
    /// `numpy.core.multiarray._reconstruct`: an empty array that `BUILD` fills.
    Reconstruct,
    /// `numpy.ndarray`, the class argument of `_reconstruct`.
    NdarrayClass,
    /// `numpy.dtype`.
    Dtype,
    /// `numpy.core.multiarray.scalar`: a numpy scalar from a dtype and its bytes.
    Scalar,
    /// `numpy.core.numeric._frombuffer`: an array over a buffer (protocol 5).
    FromBuffer,
    /// `_codecs.encode`: how protocol 2 spells `bytes`.
    CodecsEncode,
    /// `builtins.bytes`: how protocol 2 spells an empty `bytes` (`bytes()`).
    Bytes,
}

impl Global {
    pub(super) fn resolve(module: &str, name: &str) -> Option<Global> {
        let numpy_core = |m: &str, sub: &str| m == format!("numpy.core.{sub}") || m == format!("numpy._core.{sub}");
        match name {
            "_reconstruct" if numpy_core(module, "multiarray") => Some(Global::Reconstruct),
            "scalar" if numpy_core(module, "multiarray") => Some(Global::Scalar),
            "_frombuffer" if numpy_core(module, "numeric") => Some(Global::FromBuffer),
            "ndarray" if module == "numpy" => Some(Global::NdarrayClass),
            "dtype" if module == "numpy" => Some(Global::Dtype),
            "encode" if module == "_codecs" => Some(Global::CodecsEncode),
            "bytes" if module == "builtins" || module == "__builtin__" => Some(Global::Bytes),
            _ => None,
        }
    }
}

impl Machine<'_> {
    pub(super) fn push_global(&mut self, module: &str, name: &str) -> Result<(), String> {
        let g = Global::resolve(module, name).ok_or_else(|| {
            format!("global `{module}.{name}` is not allowed (only numpy arrays, dtypes and scalars are rebuilt)")
        })?;
        self.push(Node::Global(g));
        Ok(())
    }

    fn tuple_items(&self, id: usize, what: &str) -> Result<Vec<usize>, String> {
        match &self.arena[id] {
            Node::Tuple(items) => Ok(items.clone()),
            other => Err(format!("{what} must be a tuple, not a {}", other.kind())),
        }
    }

    fn str_at(&self, id: usize, what: &str) -> Result<String, String> {
        match &self.arena[id] {
            Node::Leaf(Value::Str(s)) => Ok(s.clone()),
            other => Err(format!("{what} must be a str, not a {}", other.kind())),
        }
    }

    fn bytes_at(&self, id: usize, what: &str) -> Result<Vec<u8>, String> {
        match &self.arena[id] {
            Node::Leaf(Value::Bytes(b)) => Ok(b.clone()),
            // Python 2 pickles keep array data in a `str`; its code points are the bytes.
            Node::Leaf(Value::Str(s)) => latin1(s),
            other => Err(format!("{what} must be bytes, not a {}", other.kind())),
        }
    }

    fn dtype_at(&self, id: usize, what: &str) -> Result<Dtype, String> {
        match &self.arena[id] {
            Node::Dtype(d) => Ok(*d),
            other => Err(format!("{what} must be a numpy.dtype, not a {}", other.kind())),
        }
    }

    fn shape_at(&self, id: usize) -> Result<Vec<usize>, String> {
        let items = match &self.arena[id] {
            Node::Tuple(items) | Node::List(items) => items.clone(),
            Node::Leaf(Value::Int(_)) => vec![id],
            other => return Err(format!("an array shape must be a tuple, not a {}", other.kind())),
        };
        items
            .iter()
            .map(|&i| match self.leaf(i) {
                Some(Value::Int(n)) if *n >= 0 => Ok(*n as usize),
                _ => Err(format!("an array dimension must be a non-negative int, not a {}", self.arena[i].kind())),
            })
            .collect()
    }

    fn bool_at(&self, id: usize, what: &str) -> Result<bool, String> {
        match self.leaf(id) {
            Some(Value::Bool(b)) => Ok(*b),
            Some(Value::Int(i)) => Ok(*i != 0),
            _ => Err(format!("{what} must be a bool, not a {}", self.arena[id].kind())),
        }
    }

    pub(super) fn reduce(&mut self, callable: usize, args: usize) -> Result<Node, String> {
        let g = match &self.arena[callable] {
            Node::Global(g) => *g,
            other => return Err(format!("REDUCE calls a {}, not an allowed global", other.kind())),
        };
        let a = self.tuple_items(args, "REDUCE arguments")?;
        let want = |n: usize| -> Result<(), String> {
            if a.len() == n {
                Ok(())
            } else {
                Err(format!("{g:?} takes {n} arguments, the pickle passes {}", a.len()))
            }
        };
        match g {
            Global::Reconstruct => {
                want(3)?;
                if !matches!(self.arena[a[0]], Node::Global(Global::NdarrayClass)) {
                    return Err("_reconstruct is only allowed for numpy.ndarray".into());
                }
                Ok(Node::Array(None))
            }
            Global::Dtype => {
                if a.is_empty() {
                    return Err("numpy.dtype needs a type code".into());
                }
                Ok(Node::Dtype(Dtype::from_code(&self.str_at(a[0], "the dtype code")?)?))
            }
            Global::Scalar => {
                want(2)?;
                let dtype = self.dtype_at(a[0], "the scalar's dtype")?;
                let raw = self.bytes_at(a[1], "the scalar's data")?;
                let one = NdArray::from_raw(dtype, vec![], raw, false)?;
                Ok(Node::Leaf(one.element(0)?))
            }
            Global::FromBuffer => {
                want(4)?;
                let raw = self.bytes_at(a[0], "the array buffer")?;
                let dtype = self.dtype_at(a[1], "the array dtype")?;
                let shape = self.shape_at(a[2])?;
                let fortran = match self.str_at(a[3], "the array order")?.as_str() {
                    "C" => false,
                    "F" => true,
                    o => return Err(format!("array order `{o}` (expected C or F)")),
                };
                Ok(Node::Array(Some(NdArray::from_raw(dtype, shape, raw, fortran)?)))
            }
            Global::CodecsEncode => {
                want(2)?;
                let text = self.str_at(a[0], "the encoded text")?;
                let enc = self.str_at(a[1], "the encoding")?;
                if enc != "latin1" && enc != "latin-1" {
                    return Err(format!("_codecs.encode with encoding `{enc}` (expected latin1)"));
                }
                Ok(Node::Leaf(Value::Bytes(latin1(&text)?)))
            }
            Global::Bytes => match a.as_slice() {
                [] => Ok(Node::Leaf(Value::Bytes(Vec::new()))),
                [b] => Ok(Node::Leaf(Value::Bytes(self.bytes_at(*b, "the bytes argument")?))),
                _ => Err(format!("bytes takes at most 1 argument, the pickle passes {}", a.len())),
            },
            Global::NdarrayClass => Err("numpy.ndarray cannot be called directly".into()),
        }
    }

    pub(super) fn build(&mut self, target: usize, state: usize) -> Result<(), String> {
        let s = self.tuple_items(state, "the BUILD state")?;
        match &self.arena[target] {
            Node::Dtype(d) => {
                // (version, byte order, subarray, names, fields, elsize, alignment, flags[, metadata])
                let mut d = *d;
                if s.len() < 8 {
                    return Err(format!("a dtype state has {} fields (expected 8 or 9)", s.len()));
                }
                let order = self.str_at(s[1], "the dtype byte order")?;
                d.big_endian = match order.as_str() {
                    ">" => true,
                    "<" | "|" | "=" => false,
                    o => return Err(format!("dtype byte order `{o}`")),
                };
                if s[2..5].iter().any(|&i| !matches!(self.leaf(i), Some(Value::None))) {
                    return Err("structured and sub-array dtypes are not supported".into());
                }
                if let Some(Value::Int(elsize)) = self.leaf(s[5]) {
                    if *elsize > 0 && matches!(d.kind, DtypeKind::Unicode | DtypeKind::Bytes) {
                        d.itemsize = *elsize as usize;
                    }
                }
                self.arena[target] = Node::Dtype(d);
                Ok(())
            }
            Node::Array(None) => {
                // (version, shape, dtype, is_fortran, raw data); numpy before 1.0 leaves out the version.
                let s = match s.len() {
                    5 => &s[1..],
                    4 => &s[..],
                    n => return Err(format!("an ndarray state has {n} fields (expected 5)")),
                };
                let shape = self.shape_at(s[0])?;
                let dtype = self.dtype_at(s[1], "the array dtype")?;
                let fortran = self.bool_at(s[2], "the array's Fortran flag")?;
                if matches!(self.arena[s[3]], Node::List(_)) {
                    return Err("object arrays (dtype O) are not supported".into());
                }
                let raw = self.bytes_at(s[3], "the array data")?;
                self.arena[target] = Node::Array(Some(NdArray::from_raw(dtype, shape, raw, fortran)?));
                Ok(())
            }
            other => Err(format!("BUILD on a {} (only numpy arrays and dtypes take a state)", other.kind())),
        }
    }
}

fn latin1(s: &str) -> Result<Vec<u8>, String> {
    s.chars().map(|c| u8::try_from(c as u32).map_err(|_| format!("character {c:?} is not latin-1"))).collect()
}

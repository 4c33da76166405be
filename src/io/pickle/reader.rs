//! The unpickling machine (protocols 2–5) for the value types of [`super::Value`].
//!
//! Objects live in an arena and the stack and memo hold arena indices, as Python holds
//! references: numpy memoizes an array or dtype *before* its `BUILD` fills it in, and later
//! `BINGET`s must see the filled-in object. The arena is turned into owned [`Value`]s at `STOP`.

use super::globals::Global;
use super::numpy::{Dtype, NdArray};
use super::opcodes::{self, *};
use super::Value;
use anyhow::{anyhow, Result};

/// Deepest nesting turned into a [`Value`] (guards against self-referencing containers).
const MAX_DEPTH: usize = 200;
/// Largest memo key accepted (the memo is a dense array, as in CPython).
const MAX_MEMO: usize = 1 << 28;

/// An object under construction.
#[derive(Debug)]
pub(super) enum Node {
    Leaf(Value),
    List(Vec<usize>),
    Tuple(Vec<usize>),
    Dict(Vec<(usize, usize)>),
    Global(Global),
    Dtype(Dtype),
    /// An array from `_reconstruct`, empty until its `BUILD`.
    Array(Option<NdArray>),
}

impl Node {
    pub(super) fn kind(&self) -> &'static str {
        match self {
            Node::Leaf(v) => v.type_name(),
            Node::List(_) => "list",
            Node::Tuple(_) => "tuple",
            Node::Dict(_) => "dict",
            Node::Global(_) => "global",
            Node::Dtype(_) => "numpy.dtype",
            Node::Array(_) => "ndarray",
        }
    }
}

/// The unpickler's state: input and position, the object arena, the stack, marks and memo.
pub(super) struct Machine<'a> {
    data: &'a [u8],
    pos: usize,
    pub(super) arena: Vec<Node>,
    stack: Vec<usize>,
    marks: Vec<usize>,
    /// Memo slots by key; CPython's unpickler also keeps a dense array.
    memo: Vec<Option<usize>>,
    memo_len: usize,
}

/// Rebuilds the pickle `data`; `name` (the file) starts every error message.
pub fn from_bytes(data: &[u8], name: &str) -> Result<Value> {
    let mut m = Machine { data, pos: 0, arena: Vec::new(), stack: Vec::new(), marks: Vec::new(), memo: Vec::new(), memo_len: 0 };
    loop {
        let at = m.pos;
        let Some(&op) = data.get(at) else {
            return Err(anyhow!("{name}: byte {at}: the pickle is truncated (it ends before its STOP opcode)"));
        };
        m.pos += 1;
        match m.step(op) {
            Ok(true) => break,
            Ok(false) => {}
            Err(e) => return Err(anyhow!("{name}: byte {at}: opcode {} (0x{op:02x}): {e}", opcodes::name(op))),
        }
    }
    let at = m.pos - 1;
    let root = match (m.stack.len(), m.marks.is_empty()) {
        (1, true) => m.stack[0],
        (n, _) => return Err(anyhow!("{name}: byte {at}: STOP with {n} objects on the stack (expected exactly one)")),
    };
    m.to_value(root, 0).map_err(|e| anyhow!("{name}: {e}"))
}

impl Machine<'_> {
    fn take(&mut self, n: usize) -> Result<&[u8], String> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.data.len());
        let Some(end) = end else {
            return Err(format!("the pickle is truncated: {n} more bytes needed, {} left", self.data.len() - self.pos));
        };
        let s = &self.data[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn uint(&mut self, n: usize) -> Result<u64, String> {
        let b = self.take(n)?;
        let mut w = [0u8; 8];
        w[..n].copy_from_slice(b);
        Ok(u64::from_le_bytes(w))
    }

    fn size(&mut self, n: usize) -> Result<usize, String> {
        let v = self.uint(n)?;
        usize::try_from(v).map_err(|_| format!("length {v} is too large"))
    }

    fn line(&mut self) -> Result<String, String> {
        let rest = &self.data[self.pos..];
        let Some(end) = rest.iter().position(|&b| b == b'\n') else {
            return Err("the pickle is truncated inside a text line".into());
        };
        let s = std::str::from_utf8(&rest[..end]).map_err(|_| "a text line is not UTF-8".to_string())?.to_string();
        self.pos += end + 1;
        Ok(s)
    }

    pub(super) fn push(&mut self, node: Node) {
        self.arena.push(node);
        self.stack.push(self.arena.len() - 1);
    }

    fn pop(&mut self) -> Result<usize, String> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return Err("the stack is empty".into());
        }
        Ok(self.stack.pop().expect("checked above"))
    }

    fn top(&self) -> Result<usize, String> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return Err("the stack is empty".into());
        }
        Ok(*self.stack.last().expect("checked above"))
    }

    /// Pops everything above the newest mark, and the mark.
    fn pop_mark(&mut self) -> Result<Vec<usize>, String> {
        let mark = self.marks.pop().ok_or("no MARK to pop to")?;
        Ok(self.stack.split_off(mark))
    }

    fn text(&mut self, n: usize) -> Result<Node, String> {
        let b = self.take(n)?;
        let s = std::str::from_utf8(b).map_err(|_| "a string is not valid UTF-8".to_string())?;
        Ok(Node::Leaf(Value::Str(s.to_string())))
    }

    fn bytes(&mut self, n: usize) -> Result<Node, String> {
        Ok(Node::Leaf(Value::Bytes(self.take(n)?.to_vec())))
    }

    fn memo_put(&mut self, key: u64) -> Result<(), String> {
        let top = self.top()?;
        let key = usize::try_from(key).ok().filter(|&k| k < MAX_MEMO).ok_or_else(|| format!("memo key {key} is too large"))?;
        if key >= self.memo.len() {
            self.memo.resize(key + 1, None);
        }
        if self.memo[key].replace(top).is_none() {
            self.memo_len += 1;
        }
        Ok(())
    }

    fn memo_get(&mut self, key: u64) -> Result<(), String> {
        let id = usize::try_from(key)
            .ok()
            .and_then(|k| self.memo.get(k).copied().flatten())
            .ok_or_else(|| format!("memo entry {key} was never stored"))?;
        self.stack.push(id);
        Ok(())
    }

    /// Runs one opcode; true at STOP.
    fn step(&mut self, op: u8) -> Result<bool, String> {
        match op {
            PROTO => {
                let p = self.uint(1)?;
                if p > 5 {
                    return Err(format!("pickle protocol {p} is newer than 5"));
                }
            }
            FRAME => {
                self.uint(8)?;
            }
            STOP => return Ok(true),
            MARK => self.marks.push(self.stack.len()),
            POP => {
                self.pop()?;
            }
            POP_MARK => {
                self.pop_mark()?;
            }
            DUP => {
                let t = self.top()?;
                self.stack.push(t);
            }
            NONE => self.push(Node::Leaf(Value::None)),
            NEWTRUE => self.push(Node::Leaf(Value::Bool(true))),
            NEWFALSE => self.push(Node::Leaf(Value::Bool(false))),
            BININT => {
                let v = self.uint(4)? as u32 as i32;
                self.push(Node::Leaf(Value::Int(v as i64)));
            }
            BININT1 => {
                let v = self.uint(1)?;
                self.push(Node::Leaf(Value::Int(v as i64)));
            }
            BININT2 => {
                let v = self.uint(2)?;
                self.push(Node::Leaf(Value::Int(v as i64)));
            }
            LONG1 | LONG4 => {
                let n = if op == LONG1 { self.size(1)? } else { self.size(4)? };
                let b = self.take(n)?.to_vec();
                self.push(Node::Leaf(Value::Int(long_from_le(&b)?)));
            }
            BINFLOAT => {
                let b = self.take(8)?;
                let v = f64::from_be_bytes(b.try_into().expect("8 bytes"));
                self.push(Node::Leaf(Value::Float(v)));
            }
            BINUNICODE => {
                let n = self.size(4)?;
                let node = self.text(n)?;
                self.push(node);
            }
            SHORT_BINUNICODE => {
                let n = self.size(1)?;
                let node = self.text(n)?;
                self.push(node);
            }
            BINUNICODE8 => {
                let n = self.size(8)?;
                let node = self.text(n)?;
                self.push(node);
            }
            // Python 2 `str`: Python 3 decodes it as text too (ASCII by default).
            SHORT_BINSTRING => {
                let n = self.size(1)?;
                let node = self.text(n)?;
                self.push(node);
            }
            BINSTRING => {
                let n = self.size(4)?;
                let node = self.text(n)?;
                self.push(node);
            }
            SHORT_BINBYTES => {
                let n = self.size(1)?;
                let node = self.bytes(n)?;
                self.push(node);
            }
            BINBYTES => {
                let n = self.size(4)?;
                let node = self.bytes(n)?;
                self.push(node);
            }
            BINBYTES8 | BYTEARRAY8 => {
                let n = self.size(8)?;
                let node = self.bytes(n)?;
                self.push(node);
            }
            EMPTY_LIST => self.push(Node::List(Vec::new())),
            EMPTY_DICT => self.push(Node::Dict(Vec::new())),
            EMPTY_TUPLE => self.push(Node::Tuple(Vec::new())),
            LIST => {
                let items = self.pop_mark()?;
                self.push(Node::List(items));
            }
            TUPLE => {
                let items = self.pop_mark()?;
                self.push(Node::Tuple(items));
            }
            TUPLE1..=TUPLE3 => {
                let n = (op - TUPLE1 + 1) as usize;
                let mut items = Vec::with_capacity(n);
                for _ in 0..n {
                    items.push(self.pop()?);
                }
                items.reverse();
                self.push(Node::Tuple(items));
            }
            DICT => {
                let items = self.pop_mark()?;
                let pairs = pairs_of(&items)?;
                self.push(Node::Dict(pairs));
            }
            APPEND => {
                let v = self.pop()?;
                let list = self.top()?;
                self.list_mut(list)?.push(v);
            }
            APPENDS => {
                let items = self.pop_mark()?;
                let list = self.top()?;
                self.list_mut(list)?.extend(items);
            }
            SETITEM => {
                let v = self.pop()?;
                let k = self.pop()?;
                let dict = self.top()?;
                self.dict_insert(dict, vec![(k, v)])?;
            }
            SETITEMS => {
                let items = self.pop_mark()?;
                let pairs = pairs_of(&items)?;
                let dict = self.top()?;
                self.dict_insert(dict, pairs)?;
            }
            BINPUT => {
                let k = self.uint(1)?;
                self.memo_put(k)?;
            }
            LONG_BINPUT => {
                let k = self.uint(4)?;
                self.memo_put(k)?;
            }
            MEMOIZE => {
                let k = self.memo_len as u64;
                self.memo_put(k)?;
            }
            BINGET => {
                let k = self.uint(1)?;
                self.memo_get(k)?;
            }
            LONG_BINGET => {
                let k = self.uint(4)?;
                self.memo_get(k)?;
            }
            GLOBAL => {
                let module = self.line()?;
                let name = self.line()?;
                self.push_global(&module, &name)?;
            }
            STACK_GLOBAL => {
                let name = self.pop()?;
                let module = self.pop()?;
                let (module, name) = match (&self.arena[module], &self.arena[name]) {
                    (Node::Leaf(Value::Str(m)), Node::Leaf(Value::Str(n))) => (m.clone(), n.clone()),
                    _ => return Err("STACK_GLOBAL needs two strings (module, name)".into()),
                };
                self.push_global(&module, &name)?;
            }
            REDUCE => {
                let args = self.pop()?;
                let callable = self.pop()?;
                let node = self.reduce(callable, args)?;
                self.push(node);
            }
            BUILD => {
                let state = self.pop()?;
                let target = self.top()?;
                self.build(target, state)?;
            }
            NEXT_BUFFER | READONLY_BUFFER => {
                return Err("out-of-band buffers are not supported (write the pickle without a buffer_callback)".into())
            }
            EMPTY_SET | ADDITEMS | FROZENSET => return Err("sets are not supported".into()),
            PERSID | BINPERSID => return Err("persistent ids are not supported".into()),
            NEWOBJ | NEWOBJ_EX | INST | OBJ => return Err("class instances are not supported (only plain data and numpy arrays)".into()),
            EXT1 | EXT2 | EXT4 => return Err("extension-registry globals are not supported".into()),
            FLOAT | INT | LONG | STRING | UNICODE | GET | PUT => {
                return Err("protocol-0 text opcodes are not supported (write the pickle with protocol 2 or newer)".into())
            }
            _ => return Err("not a pickle opcode (is this file a pickle?)".into()),
        }
        Ok(false)
    }

    fn list_mut(&mut self, id: usize) -> Result<&mut Vec<usize>, String> {
        match &mut self.arena[id] {
            Node::List(items) => Ok(items),
            other => Err(format!("appending to a {}, not a list", other.kind())),
        }
    }

    fn dict_insert(&mut self, id: usize, pairs: Vec<(usize, usize)>) -> Result<(), String> {
        for &(k, _) in &pairs {
            if !matches!(self.arena[k], Node::Leaf(_)) {
                return Err(format!("a dict key is a {} (only str, int, float, bool, None and bytes keys)", self.arena[k].kind()));
            }
        }
        // A repeated key is appended again; `Value::get` takes the last one, as Python keeps it.
        match &mut self.arena[id] {
            Node::Dict(items) => {
                items.extend(pairs);
                Ok(())
            }
            other => Err(format!("setting an item of a {}, not a dict", other.kind())),
        }
    }

    pub(super) fn leaf(&self, id: usize) -> Option<&Value> {
        match &self.arena[id] {
            Node::Leaf(v) => Some(v),
            _ => None,
        }
    }

    fn to_value(&self, id: usize, depth: usize) -> Result<Value, String> {
        if depth > MAX_DEPTH {
            return Err(format!("objects nest deeper than {MAX_DEPTH} levels (a container that holds itself?)"));
        }
        let all = |items: &[usize]| items.iter().map(|&i| self.to_value(i, depth + 1)).collect::<Result<Vec<_>, _>>();
        Ok(match &self.arena[id] {
            Node::Leaf(v) => v.clone(),
            Node::List(items) => Value::List(all(items)?),
            Node::Tuple(items) => Value::Tuple(all(items)?),
            Node::Dict(pairs) => Value::Dict(
                pairs
                    .iter()
                    .map(|&(k, v)| Ok((self.to_value(k, depth + 1)?, self.to_value(v, depth + 1)?)))
                    .collect::<Result<_, String>>()?,
            ),
            Node::Array(Some(a)) => Value::Array(a.clone()),
            Node::Array(None) => return Err("a numpy array was never given its state (BUILD missing)".into()),
            Node::Global(g) => return Err(format!("a bare global ({g:?}) is not a value")),
            Node::Dtype(d) => return Err(format!("a bare numpy dtype ({d}) is not supported as a value")),
        })
    }
}

fn pairs_of(items: &[usize]) -> Result<Vec<(usize, usize)>, String> {
    if !items.len().is_multiple_of(2) {
        return Err(format!("{} items for a dict (expected key, value pairs)", items.len()));
    }
    Ok(items.chunks_exact(2).map(|p| (p[0], p[1])).collect())
}

fn long_from_le(b: &[u8]) -> Result<i64, String> {
    if b.is_empty() {
        return Ok(0);
    }
    if b.len() > 8 {
        // Accept sign-extension bytes beyond 8 (Python writes minimal lengths, so this is rare).
        let (lo, hi) = b.split_at(8);
        let neg = lo[7] & 0x80 != 0;
        if !hi.iter().all(|&x| x == if neg { 0xff } else { 0 }) {
            return Err(format!("an integer of {} bytes does not fit in 64 bits", b.len()));
        }
        return long_from_le(lo);
    }
    let neg = b[b.len() - 1] & 0x80 != 0;
    let mut w = [if neg { 0xff } else { 0 }; 8];
    w[..b.len()].copy_from_slice(b);
    Ok(i64::from_le_bytes(w))
}

//! A restricted unpickler: it builds a tree of plain values and never runs code. Globals the caller
//! allows become [`Value::Global`]; "calls" of them (REDUCE, NEWOBJ) and BUILD states are kept as data
//! for the caller to interpret (NumPy arrays here, PyTorch checkpoints in the models crate). Any other
//! global is refused by [`load`] and becomes an inert [`Value::Placeholder`] with [`load_inert`]
//! (for files that also pickle callbacks, hyper-parameters or optimizer objects). Protocols 2–5
//! opcodes used by NumPy and PyTorch pickles are supported.
//!
//! Hostile input: every length is checked against the bytes left, values nest at most
//! [`MAX_DEPTH`] deep (dropping or walking a deeper tree could overflow the stack), and the copies
//! that memo reads make are charged to a budget proportional to the input, so a small pickle that
//! duplicates a memoized value over and over is an error, not an exhausted memory.

use crate::{DType, Error, Result, Tensor};
use std::collections::HashMap;

#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    Tuple(Vec<Value>),
    List(Vec<Value>),
    /// Insertion-ordered key/value pairs.
    Dict(Vec<(Value, Value)>),
    /// An allowed global, by `module.name`.
    Global(String),
    /// A global that was not allowed (by `module.name`), or an object made by calling or building
    /// one: nothing about it is kept but the name. Only [`load_inert`] produces it.
    Placeholder(String),
    /// `callable(*args)` of an allowed global, not evaluated. A placeholder callable is kept here
    /// (rather than folded into a [`Value::Placeholder`]) only when its arguments hold a
    /// persistent id: a storage that reaches an unknown callable is a tensor rebuilt through it,
    /// which the caller must refuse by name.
    Call {
        func: Box<Value>,
        args: Box<Value>,
    },
    /// `obj.__setstate__(state)`, not evaluated.
    Build {
        obj: Box<Value>,
        state: Box<Value>,
    },
    /// A persistent id (PyTorch storages).
    PersId(Box<Value>),
}

impl Value {
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }
    pub fn as_int(&self) -> Option<i64> {
        match self {
            Value::Int(i) => Some(*i),
            Value::Bool(b) => Some(*b as i64),
            _ => None,
        }
    }
    pub fn items(&self) -> Option<&[Value]> {
        match self {
            Value::Tuple(v) | Value::List(v) => Some(v),
            _ => None,
        }
    }

    /// Whether a persistent id (a storage) occurs anywhere inside.
    pub fn holds_persistent_id(&self) -> bool {
        match self {
            Value::PersId(_) => true,
            Value::Tuple(v) | Value::List(v) => v.iter().any(Value::holds_persistent_id),
            Value::Dict(d) => d
                .iter()
                .any(|(k, v)| k.holds_persistent_id() || v.holds_persistent_id()),
            Value::Call { func, args } => func.holds_persistent_id() || args.holds_persistent_id(),
            Value::Build { obj, state } => obj.holds_persistent_id() || state.holds_persistent_id(),
            _ => false,
        }
    }

    /// The first unknown global inside, if any.
    pub fn placeholder(&self) -> Option<&str> {
        match self {
            Value::Placeholder(g) => Some(g),
            Value::Tuple(v) | Value::List(v) => v.iter().find_map(Value::placeholder),
            Value::Dict(d) => d
                .iter()
                .find_map(|(k, v)| k.placeholder().or_else(|| v.placeholder())),
            Value::Call { func, args } => func.placeholder().or_else(|| args.placeholder()),
            Value::Build { obj, state } => obj.placeholder().or_else(|| state.placeholder()),
            Value::PersId(v) => v.placeholder(),
            _ => None,
        }
    }

    /// Approximate heap bytes of a deep copy (what a memo read costs).
    fn weight(&self) -> usize {
        let node = std::mem::size_of::<Value>();
        node + match self {
            Value::Str(s) | Value::Global(s) | Value::Placeholder(s) => s.len(),
            Value::Bytes(b) => b.len(),
            Value::Tuple(v) | Value::List(v) => v.iter().map(Value::weight).sum(),
            Value::Dict(d) => d.iter().map(|(k, v)| k.weight() + v.weight()).sum(),
            Value::Call { func: a, args: b } | Value::Build { obj: a, state: b } => {
                a.weight() + b.weight()
            }
            Value::PersId(v) => v.weight(),
            _ => 0,
        }
    }
}

/// How deep values may nest (real checkpoints stay below 20).
pub const MAX_DEPTH: usize = 256;

/// A stack entry: a value with its nesting depth and the memo slots that refer to it, or a MARK.
enum Item {
    V(Value, usize, Vec<u64>),
    Mark,
}

/// A memo slot. Python's memo shares the object, and a pickler memoizes a dict or list *before*
/// writing its items, so a slot refers to the stack entry while it is still being filled and
/// takes a copy of its final value only when the entry leaves the stack.
enum Memo {
    OnStack(usize),
    Done(Value, usize),
}

/// What to do with a global that is not allowed.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Unknown {
    Refuse,
    Placeholder,
}

/// Parses `data`, accepting only the globals in `allowed` (as `"module.name"`): any other global
/// is an error naming it.
pub fn load(data: &[u8], allowed: &[&str], source: &str) -> Result<Value> {
    parse(data, allowed, Unknown::Refuse, source)
}

/// Parses `data`; globals not in `allowed` become inert [`Value::Placeholder`]s, and calling,
/// building or filling one gives the same placeholder (arguments, state and items are dropped
/// unless the arguments hold a storage, see [`Value::Call`]).
pub fn load_inert(data: &[u8], allowed: &[&str], source: &str) -> Result<Value> {
    parse(data, allowed, Unknown::Placeholder, source)
}

/// The unpickler's stack and memo.
struct Machine<'a> {
    source: &'a str,
    stack: Vec<Item>,
    memo: HashMap<u64, Memo>,
    /// Memo slots that some GET opcode may read: every index following a `h` or `j` byte anywhere
    /// in the data (a superset of the real GETs), so slots never read are never copied.
    read: std::collections::HashSet<u64>,
    /// Bytes that memo copies may still allocate: a generous multiple of the input.
    budget: usize,
}

impl Machine<'_> {
    fn bad(&self, pos: usize, d: impl std::fmt::Display) -> Error {
        Error::file(self.source, format!("pickle at byte {pos}: {d}"))
    }

    fn charge(&mut self, v: &Value, pos: usize) -> Result<()> {
        let w = v.weight();
        if w > self.budget {
            return Err(self.bad(pos, "memo copies exceed what a file of this size can hold"));
        }
        self.budget -= w;
        Ok(())
    }

    /// Removes the top entry, settling the memo slots that refer to it.
    fn pop_item(&mut self, pos: usize) -> Result<Option<(Value, usize)>> {
        let idx = self.stack.len().wrapping_sub(1);
        match self.stack.pop() {
            Some(Item::V(v, d, slots)) => {
                for slot in slots {
                    if !matches!(self.memo.get(&slot), Some(Memo::OnStack(i)) if *i == idx) {
                        continue;
                    }
                    if self.read.contains(&slot) {
                        self.charge(&v, pos)?;
                        self.memo.insert(slot, Memo::Done(v.clone(), d));
                    } else {
                        self.memo.remove(&slot);
                    }
                }
                Ok(Some((v, d)))
            }
            Some(Item::Mark) => Ok(None),
            None => Err(self.bad(pos, "stack underflow")),
        }
    }

    fn pop(&mut self, pos: usize) -> Result<(Value, usize)> {
        self.pop_item(pos)?
            .ok_or_else(|| self.bad(pos, "stack underflow (MARK)"))
    }

    /// The values above the topmost MARK, and the deepest of their depths.
    fn pop_mark(&mut self, pos: usize) -> Result<(Vec<Value>, usize)> {
        let mut out = vec![];
        let mut depth = 0;
        loop {
            if self.stack.is_empty() {
                return Err(self.bad(pos, "missing MARK"));
            }
            match self.pop_item(pos)? {
                Some((v, d)) => {
                    out.push(v);
                    depth = depth.max(d);
                }
                None => break,
            }
        }
        out.reverse();
        Ok((out, depth))
    }

    /// Pushes a value whose deepest child has depth `inner` (`None`: a scalar).
    fn push(&mut self, v: Value, inner: Option<usize>, pos: usize) -> Result<()> {
        self.push_with(v, inner, vec![], pos)
    }

    fn push_with(
        &mut self,
        v: Value,
        inner: Option<usize>,
        slots: Vec<u64>,
        pos: usize,
    ) -> Result<()> {
        let depth = inner.map_or(0, |d| d + 1);
        if depth > MAX_DEPTH {
            return Err(self.bad(pos, format!("values nest deeper than {MAX_DEPTH}")));
        }
        self.stack.push(Item::V(v, depth, slots));
        Ok(())
    }

    fn put(&mut self, slot: u64, pos: usize) -> Result<()> {
        let idx = self.stack.len().wrapping_sub(1);
        match self.stack.last_mut() {
            Some(Item::V(_, _, slots)) => slots.push(slot),
            _ => return Err(self.bad(pos, "memo put on an empty stack")),
        }
        self.memo.insert(slot, Memo::OnStack(idx));
        Ok(())
    }

    fn get(&mut self, slot: u64, pos: usize) -> Result<()> {
        let (v, d) = match self.memo.get(&slot) {
            Some(Memo::Done(v, d)) => (v, *d),
            Some(Memo::OnStack(i)) => match self.stack.get(*i) {
                Some(Item::V(v, d, _)) => (v, *d),
                _ => return Err(self.bad(pos, format!("memo {slot} unset"))),
            },
            None => return Err(self.bad(pos, format!("memo {slot} unset"))),
        };
        let v = v.clone();
        self.charge(&v, pos)?;
        self.stack.push(Item::V(v, d, vec![]));
        Ok(())
    }

    /// Adds items to the container on top of the stack (`dict`: key/value pairs).
    fn extend_top(
        &mut self,
        items: Vec<Value>,
        inner: usize,
        dict: bool,
        pos: usize,
    ) -> Result<()> {
        if inner + 1 > MAX_DEPTH {
            return Err(self.bad(pos, format!("values nest deeper than {MAX_DEPTH}")));
        }
        match self.stack.last_mut() {
            Some(Item::V(Value::List(l), depth, _)) if !dict => {
                *depth = (*depth).max(inner + 1);
                l.extend(items);
            }
            Some(Item::V(Value::Dict(d), depth, _)) if dict => {
                *depth = (*depth).max(inner + 1);
                let mut it = items.into_iter();
                while let (Some(k), Some(v)) = (it.next(), it.next()) {
                    d.push((k, v));
                }
            }
            // A list or dict subclass of an unknown class: its items are dropped with it.
            Some(Item::V(Value::Placeholder(_), _, _)) => {}
            _ if dict => return Err(self.bad(pos, "SETITEM on a non-dict")),
            _ => return Err(self.bad(pos, "APPEND to a non-list")),
        }
        Ok(())
    }
}

fn parse(data: &[u8], allowed: &[&str], unknown: Unknown, source: &str) -> Result<Value> {
    let mut read = std::collections::HashSet::new();
    for (i, &b) in data.iter().enumerate() {
        match b {
            b'h' => {
                if let Some(&n) = data.get(i + 1) {
                    read.insert(n as u64);
                }
            }
            b'j' => {
                if let Some(n) = data.get(i + 1..i + 5) {
                    // invariant: 4 bytes
                    read.insert(u32::from_le_bytes(n.try_into().unwrap()) as u64);
                }
            }
            _ => {}
        }
    }
    let mut m = Machine {
        source,
        stack: Vec::new(),
        memo: HashMap::new(),
        read,
        budget: data.len().saturating_mul(64).saturating_add(64 << 20),
    };
    let mut pos = 0usize;
    macro_rules! take {
        ($n:expr) => {{
            let n: usize = $n;
            if n > data.len() - pos {
                return Err(m.bad(
                    pos,
                    format!("truncated ({n} bytes wanted, {} left)", data.len() - pos),
                ));
            }
            let s = &data[pos..pos + n];
            pos += n;
            s
        }};
    }
    macro_rules! le {
        ($t:ty) => {{
            let b = take!(std::mem::size_of::<$t>());
            <$t>::from_le_bytes(b.try_into().unwrap()) // invariant: exact length taken
        }};
    }
    // A length field as usize (a u64 past usize::MAX cannot be in the file anyway).
    macro_rules! len {
        ($t:ty) => {{
            let n = le!($t);
            usize::try_from(n).unwrap_or(usize::MAX)
        }};
    }
    let utf8 = |b: &[u8], pos: usize| {
        String::from_utf8(b.to_vec()).map_err(|_| {
            Error::file(
                source,
                format!("pickle at byte {pos}: invalid UTF-8 string"),
            )
        })
    };
    loop {
        let at = pos;
        let op = take!(1)[0];
        match op {
            0x80 => {
                let proto = take!(1)[0];
                if proto > 5 {
                    return Err(m.bad(at, format!("unsupported protocol {proto}")));
                }
            }
            0x95 => {
                let _frame_len = le!(u64);
            }
            b'.' => break,
            b'}' => m.push(Value::Dict(vec![]), Some(0), at)?,
            b']' | 0x8f => m.push(Value::List(vec![]), Some(0), at)?,
            b')' => m.push(Value::Tuple(vec![]), Some(0), at)?,
            b'(' => m.stack.push(Item::Mark),
            b'N' => m.push(Value::None, None, at)?,
            0x88 => m.push(Value::Bool(true), None, at)?,
            0x89 => m.push(Value::Bool(false), None, at)?,
            b'J' => {
                let v = le!(i32) as i64;
                m.push(Value::Int(v), None, at)?
            }
            b'K' => {
                let v = take!(1)[0] as i64;
                m.push(Value::Int(v), None, at)?
            }
            b'M' => {
                let v = le!(u16) as i64;
                m.push(Value::Int(v), None, at)?
            }
            0x8a => {
                let n = take!(1)[0] as usize;
                let b = take!(n);
                if n > 8 {
                    return Err(m.bad(at, format!("LONG1 of {n} bytes")));
                }
                let mut v: i64 = 0;
                for (i, &byte) in b.iter().enumerate() {
                    v |= (byte as i64) << (8 * i);
                }
                if n > 0 && n < 8 && b[n - 1] & 0x80 != 0 {
                    v -= 1i64 << (8 * n);
                }
                m.push(Value::Int(v), None, at)?;
            }
            b'G' => {
                let b = take!(8);
                // invariant: 8 bytes taken
                let f = f64::from_be_bytes(b.try_into().unwrap());
                m.push(Value::Float(f), None, at)?;
            }
            b'X' | 0x8c | 0x8d => {
                let n = match op {
                    b'X' => len!(u32),
                    0x8c => take!(1)[0] as usize,
                    _ => len!(u64),
                };
                let s = utf8(take!(n), at)?;
                m.push(Value::Str(s), None, at)?;
            }
            b'B' | b'C' | 0x8e | b'T' | b'U' => {
                let n = match op {
                    b'B' | b'T' => len!(u32),
                    b'C' | b'U' => take!(1)[0] as usize,
                    _ => len!(u64),
                };
                let b = take!(n).to_vec();
                m.push(Value::Bytes(b), None, at)?;
            }
            b'q' | b'r' | 0x94 => {
                let slot = match op {
                    b'q' => take!(1)[0] as u64,
                    b'r' => le!(u32) as u64,
                    _ => m.memo.len() as u64,
                };
                m.put(slot, at)?;
            }
            b'h' | b'j' => {
                let slot = if op == b'h' {
                    take!(1)[0] as u64
                } else {
                    le!(u32) as u64
                };
                m.get(slot, at)?;
            }
            b'0' => {
                m.pop(at)?;
            }
            b'1' => {
                m.pop_mark(at)?;
            }
            b'2' => {
                let (top, depth) = match m.stack.last() {
                    Some(Item::V(v, d, _)) => (v.clone(), *d),
                    _ => return Err(m.bad(at, "DUP on an empty stack")),
                };
                m.charge(&top, at)?;
                m.stack.push(Item::V(top, depth, vec![]));
            }
            b't' | 0x91 => {
                let (items, d) = m.pop_mark(at)?;
                m.push(Value::Tuple(items), Some(d), at)?;
            }
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                let mut items = vec![];
                let mut depth = 0;
                for _ in 0..n {
                    let (v, d) = m.pop(at)?;
                    items.push(v);
                    depth = depth.max(d);
                }
                items.reverse();
                m.push(Value::Tuple(items), Some(depth), at)?;
            }
            b'l' => {
                let (items, d) = m.pop_mark(at)?;
                m.push(Value::List(items), Some(d), at)?;
            }
            b'a' => {
                let (v, d) = m.pop(at)?;
                m.extend_top(vec![v], d, false, at)?;
            }
            b'e' | 0x90 => {
                let (items, d) = m.pop_mark(at)?;
                m.extend_top(items, d, false, at)?;
            }
            b'd' => {
                let (items, d) = m.pop_mark(at)?;
                let mut pairs = vec![];
                let mut it = items.into_iter();
                while let (Some(k), Some(v)) = (it.next(), it.next()) {
                    pairs.push((k, v));
                }
                m.push(Value::Dict(pairs), Some(d), at)?;
            }
            b's' => {
                let (v, dv) = m.pop(at)?;
                let (k, dk) = m.pop(at)?;
                m.extend_top(vec![k, v], dv.max(dk), true, at)?;
            }
            b'u' => {
                let (items, d) = m.pop_mark(at)?;
                m.extend_top(items, d, true, at)?;
            }
            b'c' | 0x93 => {
                let name = if op == b'c' {
                    let line = |pos: &mut usize| -> Result<String> {
                        let rest = &data[*pos..];
                        let n = rest.iter().position(|&b| b == b'\n').ok_or_else(|| {
                            Error::file(source, format!("pickle at byte {at}: truncated GLOBAL"))
                        })?;
                        let s = utf8(&rest[..n], at)?;
                        *pos += n + 1;
                        Ok(s)
                    };
                    let module = line(&mut pos)?;
                    let name = line(&mut pos)?;
                    format!("{module}.{name}")
                } else {
                    let (n, _) = m.pop(at)?;
                    let (module, _) = m.pop(at)?;
                    match (module, n) {
                        (Value::Str(module), Value::Str(n)) => format!("{module}.{n}"),
                        _ => return Err(m.bad(at, "STACK_GLOBAL of non-strings")),
                    }
                };
                if allowed.contains(&name.as_str()) {
                    m.push(Value::Global(name), None, at)?;
                } else if unknown == Unknown::Placeholder {
                    m.push(Value::Placeholder(name), None, at)?;
                } else {
                    return Err(m.bad(
                        at,
                        format!("refusing global `{name}` (not a tensor or collection type)"),
                    ));
                }
            }
            b'R' | 0x81 | 0x92 => {
                if op == 0x92 {
                    // NEWOBJ_EX: cls, args, kwargs; keyword arguments only matter to real calls.
                    m.pop(at)?;
                }
                let (args, da) = m.pop(at)?;
                let (func, _) = m.pop(at)?;
                if let Value::Placeholder(g) = &func {
                    if !args.holds_persistent_id() {
                        m.push(Value::Placeholder(g.clone()), None, at)?;
                        continue;
                    }
                } else if !matches!(func, Value::Global(_)) {
                    return Err(m.bad(at, "call of a non-global"));
                }
                // `collections.OrderedDict()` (every torch state dict) is an empty dict that the
                // following SETITEMS fill, exactly as Python's unpickler builds it.
                if matches!(&func, Value::Global(g) if g == "collections.OrderedDict")
                    && args == Value::Tuple(vec![])
                {
                    m.push(Value::Dict(vec![]), Some(0), at)?;
                    continue;
                }
                let v = Value::Call {
                    func: Box::new(func),
                    args: Box::new(args),
                };
                m.push(v, Some(da), at)?;
            }
            b'b' => {
                let (state, ds) = m.pop(at)?;
                // The built object keeps the memo slots of the object it was built from.
                let (obj, dobj, slots) = match m.stack.pop() {
                    Some(Item::V(v, d, slots)) => (v, d, slots),
                    _ => return Err(m.bad(at, "BUILD without an object")),
                };
                if matches!(obj, Value::Placeholder(_)) {
                    // The state of an unknown object is dropped with it.
                    m.stack.push(Item::V(obj, dobj, slots));
                    continue;
                }
                let v = Value::Build {
                    obj: Box::new(obj),
                    state: Box::new(state),
                };
                m.push_with(v, Some(ds.max(dobj)), slots, at)?;
            }
            b'Q' => {
                let (pid, d) = m.pop(at)?;
                m.push(Value::PersId(Box::new(pid)), Some(d), at)?;
            }
            other => {
                return Err(m.bad(
                    at,
                    format!("unsupported or disallowed opcode 0x{other:02x}"),
                ))
            }
        }
    }
    m.pop(pos).map(|(v, _)| v)
}

/// Globals a pickle of NumPy arrays needs.
pub const NUMPY_GLOBALS: &[&str] = &[
    "numpy.core.multiarray._reconstruct",
    "numpy._core.multiarray._reconstruct",
    "numpy.ndarray",
    "numpy.dtype",
];

fn numpy_dtype(descr: &str) -> Option<(DType, bool)> {
    // (dtype, little-endian)
    let (end, code) = match descr.as_bytes().first()? {
        b'<' | b'|' | b'=' => (true, &descr[1..]),
        b'>' => (false, &descr[1..]),
        _ => (true, descr),
    };
    let dt = match code {
        "f4" => DType::F32,
        "f8" => DType::F64,
        "f2" => DType::F16,
        "u4" => DType::U32,
        "i8" => DType::I64,
        _ => return None,
    };
    Some((dt, end))
}

/// Interprets a NumPy array pickled by `ndarray.__reduce__`:
/// `Build(Call(_reconstruct, (ndarray, (0,), b'b')), (version, shape, dtype, fortran, raw bytes))`.
pub fn numpy_array(v: &Value, source: &str, key: &str) -> Result<Tensor> {
    let bad = |d: &str| Error::file(source, format!("`{key}`: {d}"));
    let Value::Build { obj, state } = v else {
        return Err(bad("not a NumPy array"));
    };
    match &**obj {
        Value::Call { func, .. } if matches!(&**func, Value::Global(g) if g.ends_with("multiarray._reconstruct")) =>
            {}
        _ => return Err(bad("not a NumPy array")),
    }
    let st = state
        .items()
        .ok_or_else(|| bad("array state is not a tuple"))?;
    if st.len() != 5 {
        return Err(bad("unexpected array state"));
    }
    let shape: Vec<usize> = st[1]
        .items()
        .ok_or_else(|| bad("shape"))?
        .iter()
        .map(|d| d.as_int().filter(|&x| x >= 0).map(|x| x as usize))
        .collect::<Option<_>>()
        .ok_or_else(|| bad("shape"))?;
    // dtype: Build(Call(numpy.dtype, ('f4', False, True)), (3, '<', …)).
    // The memo keeps the dtype as first seen, so later arrays may refer to the bare call (the
    // byte order then defaults to little-endian, NumPy's order for the `f4`-style codes it writes).
    let dtype_code = |call: &Value| match call {
        Value::Call { args, .. } => args
            .items()
            .and_then(|a| a.first())
            .and_then(|s| s.as_str())
            .map(str::to_string),
        _ => None,
    };
    let descr = match &st[2] {
        Value::Build { obj, state } => {
            let order = state
                .items()
                .and_then(|s| s.get(1))
                .and_then(|s| s.as_str())
                .unwrap_or("<");
            format!("{order}{}", dtype_code(obj).unwrap_or_default())
        }
        call @ Value::Call { .. } => dtype_code(call).unwrap_or_default(),
        other => return Err(bad(&format!("dtype is {other:?}"))),
    };
    let (dtype, little) =
        numpy_dtype(&descr).ok_or_else(|| bad(&format!("unsupported dtype `{descr}`")))?;
    if !little {
        return Err(bad("big-endian arrays are not supported"));
    }
    if st[3] == Value::Bool(true) {
        return Err(bad("Fortran-ordered arrays are not supported"));
    }
    let raw = match &st[4] {
        Value::Bytes(b) => b,
        _ => return Err(bad("array data is not bytes")),
    };
    let n = shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .and_then(|n| n.checked_mul(dtype.size_in_bytes()).map(|_| n))
        .ok_or_else(|| bad(&format!("shape {shape:?} overflows")))?;
    if raw.len() != n * dtype.size_in_bytes() {
        return Err(bad(&format!(
            "{} data bytes for shape {shape:?} {dtype}",
            raw.len()
        )));
    }
    crate::with_dtype!(dtype, T => {
        let mut v: Vec<T> = vec![<T as crate::Element>::zero_elem(); n];
        bytemuck::cast_slice_mut::<T, u8>(&mut v).copy_from_slice(raw);
        Tensor::from_vec(v, &shape)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refuses_unlisted_globals() {
        // protocol 2: GLOBAL os.system, then STOP.
        let data = b"\x80\x02cos\nsystem\n.";
        let e = load(data, NUMPY_GLOBALS, "evil.pkl")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("refusing global `os.system`") && e.contains("evil.pkl"),
            "{e}"
        );
    }

    #[test]
    fn parses_collections_and_scalars() {
        // {'a': [1, 2.5, 'x'], 'b': (True, None)} pickled with protocol 2 by CPython.
        let data = b"\x80\x02}q\x00(X\x01\x00\x00\x00aq\x01]q\x02(K\x01G@\x04\x00\x00\x00\x00\x00\x00X\x01\x00\x00\x00xq\x03eX\x01\x00\x00\x00bq\x04\x88N\x86q\x05u.";
        let v = load(data, &[], "t").unwrap();
        let Value::Dict(d) = v else { panic!() };
        assert_eq!(d[0].0, Value::Str("a".into()));
        assert_eq!(
            d[0].1,
            Value::List(vec![
                Value::Int(1),
                Value::Float(2.5),
                Value::Str("x".into())
            ])
        );
        assert_eq!(d[1].1, Value::Tuple(vec![Value::Bool(true), Value::None]));
        assert!(load(&data[..20], &[], "t")
            .unwrap_err()
            .to_string()
            .contains("truncated"));
    }

    // What CPython's pickle.dumps(protocol=2) writes for `{'cb': Foo(), 'n': 3}` where
    // `class Foo: pass` with `Foo().x = 1`: GLOBAL, EMPTY_TUPLE, NEWOBJ, then BUILD of its state.
    const OBJECT: &[u8] = b"\x80\x02}q\x00(X\x02\x00\x00\x00cbq\x01c__main__\nFoo\nq\x02)\x81q\x03}q\x04X\x01\x00\x00\x00xq\x05K\x01sbX\x01\x00\x00\x00nq\x06K\x03u.";

    #[test]
    fn unknown_globals_become_inert_placeholders_only_when_asked() {
        let e = load(OBJECT, &[], "cb.pkl").unwrap_err().to_string();
        assert!(e.contains("`__main__.Foo`") && e.contains("cb.pkl"), "{e}");
        let v = load_inert(OBJECT, &[], "cb.pkl").unwrap();
        assert_eq!(
            v,
            Value::Dict(vec![
                (
                    Value::Str("cb".into()),
                    Value::Placeholder("__main__.Foo".into())
                ),
                (Value::Str("n".into()), Value::Int(3)),
            ])
        );
    }

    #[test]
    fn a_storage_handed_to_an_unknown_callable_is_kept_for_the_caller_to_refuse() {
        // evil.rebuild(('storage', 0)) with the tuple a persistent id: a tensor rebuilt by code.
        let data = b"\x80\x02cevil\nrebuild\nX\x07\x00\x00\x00storageK\x00\x86Q\x85R.";
        let v = load_inert(data, &[], "t").unwrap();
        assert!(v.holds_persistent_id(), "{v:?}");
        assert_eq!(v.placeholder(), Some("evil.rebuild"));
        let Value::Call { func, .. } = v else {
            panic!("{v:?}")
        };
        assert_eq!(*func, Value::Placeholder("evil.rebuild".into()));
    }

    #[test]
    fn hostile_lengths_nesting_and_memo_copies_are_errors() {
        let cases: Vec<(Vec<u8>, &str)> = vec![
            // BINUNICODE8 / BINBYTES8 claiming 2^64 − 1 bytes.
            (
                b"\x80\x02\x8d\xff\xff\xff\xff\xff\xff\xff\xff".to_vec(),
                "truncated",
            ),
            (
                b"\x80\x02\x8e\xff\xff\xff\xff\xff\xff\xff\xffab".to_vec(),
                "truncated",
            ),
            (b"\x80\x02X\xff\xff\xff\x7fab".to_vec(), "truncated"),
            (b"\x80\x02cos\nsys".to_vec(), "truncated GLOBAL"),
            // 100 000 nested 1-tuples would overflow the stack when dropped or walked.
            (
                [&b"\x80\x02N"[..], &[0x85; 100_000], b"."].concat(),
                "nest deeper",
            ),
            // [x, x] memoized and re-read 64 times doubles the tree each time: 2^64 nodes.
            (
                [
                    &b"\x80\x02X\x01\x00\x00\x00aq\x00"[..],
                    &b"0h\x00h\x00\x86q\x00".repeat(64),
                    b".",
                ]
                .concat(),
                "memo copies",
            ),
        ];
        for (data, want) in cases {
            let e = load_inert(&data, &[], "h.pkl").unwrap_err().to_string();
            assert!(e.contains(want) && e.contains("h.pkl"), "{want}: {e}");
        }
    }
}

//! A restricted unpickler: it builds a tree of plain values and refuses every global that the caller
//! did not allow. It never runs code; "calls" of allowed globals (REDUCE, NEWOBJ) and BUILD states are
//! kept as data for the caller to interpret (NumPy arrays here, PyTorch checkpoints in the models
//! crate). Protocols 2–5 opcodes used by NumPy and PyTorch pickles are supported.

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
    /// `callable(*args)` of an allowed global, not evaluated.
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
}

enum Item {
    V(Value),
    Mark,
}

/// Parses `data`, accepting only the globals in `allowed` (as `"module.name"`).
pub fn load(data: &[u8], allowed: &[&str], source: &str) -> Result<Value> {
    let bad = |pos: usize, d: String| Error::file(source, format!("pickle at byte {pos}: {d}"));
    let mut stack: Vec<Item> = Vec::new();
    let mut memo: HashMap<u64, Value> = HashMap::new();
    let mut pos = 0usize;
    macro_rules! take {
        ($n:expr) => {{
            let n = $n;
            if pos + n > data.len() {
                return Err(bad(pos, "truncated".into()));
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
    let pop = |stack: &mut Vec<Item>, pos: usize| -> Result<Value> {
        match stack.pop() {
            Some(Item::V(v)) => Ok(v),
            _ => Err(bad(pos, "stack underflow".into())),
        }
    };
    let pop_mark = |stack: &mut Vec<Item>, pos: usize| -> Result<Vec<Value>> {
        let mut out = vec![];
        loop {
            match stack.pop() {
                Some(Item::V(v)) => out.push(v),
                Some(Item::Mark) => break,
                None => return Err(bad(pos, "missing MARK".into())),
            }
        }
        out.reverse();
        Ok(out)
    };
    let utf8 = |b: &[u8], pos: usize| {
        String::from_utf8(b.to_vec()).map_err(|_| bad(pos, "invalid UTF-8 string".into()))
    };
    loop {
        let at = pos;
        let op = *take!(1).first().unwrap(); // invariant: one byte taken
        match op {
            0x80 => {
                let proto = take!(1)[0];
                if proto > 5 {
                    return Err(bad(at, format!("unsupported protocol {proto}")));
                }
            }
            0x95 => {
                let _frame_len = le!(u64);
            }
            b'.' => break,
            b'}' => stack.push(Item::V(Value::Dict(vec![]))),
            b']' => stack.push(Item::V(Value::List(vec![]))),
            b')' => stack.push(Item::V(Value::Tuple(vec![]))),
            b'(' => stack.push(Item::Mark),
            b'N' => stack.push(Item::V(Value::None)),
            0x88 => stack.push(Item::V(Value::Bool(true))),
            0x89 => stack.push(Item::V(Value::Bool(false))),
            b'J' => stack.push(Item::V(Value::Int(le!(i32) as i64))),
            b'K' => stack.push(Item::V(Value::Int(take!(1)[0] as i64))),
            b'M' => stack.push(Item::V(Value::Int(le!(u16) as i64))),
            0x8a => {
                let n = take!(1)[0] as usize;
                let b = take!(n);
                if n > 8 {
                    return Err(bad(at, format!("LONG1 of {n} bytes")));
                }
                let mut v: i64 = 0;
                for (i, &byte) in b.iter().enumerate() {
                    v |= (byte as i64) << (8 * i);
                }
                if n > 0 && n < 8 && b[n - 1] & 0x80 != 0 {
                    v -= 1i64 << (8 * n);
                }
                stack.push(Item::V(Value::Int(v)));
            }
            b'G' => {
                let b = take!(8);
                stack.push(Item::V(Value::Float(f64::from_be_bytes(
                    b.try_into().unwrap(),
                )))); // invariant: 8 bytes
            }
            b'X' => {
                let n = le!(u32) as usize;
                let s = utf8(take!(n), at)?;
                stack.push(Item::V(Value::Str(s)));
            }
            0x8c => {
                let n = take!(1)[0] as usize;
                let s = utf8(take!(n), at)?;
                stack.push(Item::V(Value::Str(s)));
            }
            0x8d => {
                let n = le!(u64) as usize;
                let s = utf8(take!(n), at)?;
                stack.push(Item::V(Value::Str(s)));
            }
            b'B' => {
                let n = le!(u32) as usize;
                stack.push(Item::V(Value::Bytes(take!(n).to_vec())));
            }
            b'C' => {
                let n = take!(1)[0] as usize;
                stack.push(Item::V(Value::Bytes(take!(n).to_vec())));
            }
            0x8e => {
                let n = le!(u64) as usize;
                stack.push(Item::V(Value::Bytes(take!(n).to_vec())));
            }
            b'q' => {
                let i = take!(1)[0] as u64;
                let top = match stack.last() {
                    Some(Item::V(v)) => v.clone(),
                    _ => return Err(bad(at, "BINPUT on an empty stack".into())),
                };
                memo.insert(i, top);
            }
            b'r' => {
                let i = le!(u32) as u64;
                let top = match stack.last() {
                    Some(Item::V(v)) => v.clone(),
                    _ => return Err(bad(at, "LONG_BINPUT on an empty stack".into())),
                };
                memo.insert(i, top);
            }
            0x94 => {
                let i = memo.len() as u64;
                let top = match stack.last() {
                    Some(Item::V(v)) => v.clone(),
                    _ => return Err(bad(at, "MEMOIZE on an empty stack".into())),
                };
                memo.insert(i, top);
            }
            b'h' | b'j' => {
                let i = if op == b'h' {
                    take!(1)[0] as u64
                } else {
                    le!(u32) as u64
                };
                let v = memo
                    .get(&i)
                    .cloned()
                    .ok_or_else(|| bad(at, format!("memo {i} unset")))?;
                stack.push(Item::V(v));
            }
            b't' => {
                let items = pop_mark(&mut stack, at)?;
                stack.push(Item::V(Value::Tuple(items)));
            }
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                let mut items = vec![];
                for _ in 0..n {
                    items.push(pop(&mut stack, at)?);
                }
                items.reverse();
                stack.push(Item::V(Value::Tuple(items)));
            }
            b'l' => {
                let items = pop_mark(&mut stack, at)?;
                stack.push(Item::V(Value::List(items)));
            }
            b'a' | b'e' => {
                let items = if op == b'a' {
                    vec![pop(&mut stack, at)?]
                } else {
                    pop_mark(&mut stack, at)?
                };
                match stack.last_mut() {
                    Some(Item::V(Value::List(l))) => l.extend(items),
                    _ => return Err(bad(at, "APPEND to a non-list".into())),
                }
            }
            b'd' => {
                let items = pop_mark(&mut stack, at)?;
                let mut pairs = vec![];
                let mut it = items.into_iter();
                while let (Some(k), Some(v)) = (it.next(), it.next()) {
                    pairs.push((k, v));
                }
                stack.push(Item::V(Value::Dict(pairs)));
            }
            b's' | b'u' => {
                let items = if op == b's' {
                    let v = pop(&mut stack, at)?;
                    let k = pop(&mut stack, at)?;
                    vec![k, v]
                } else {
                    pop_mark(&mut stack, at)?
                };
                match stack.last_mut() {
                    Some(Item::V(Value::Dict(d))) => {
                        let mut it = items.into_iter();
                        while let (Some(k), Some(v)) = (it.next(), it.next()) {
                            d.push((k, v));
                        }
                    }
                    _ => return Err(bad(at, "SETITEM on a non-dict".into())),
                }
            }
            b'c' | 0x93 => {
                let name = if op == b'c' {
                    let line = |pos: &mut usize| -> Result<String> {
                        let start = *pos;
                        while *pos < data.len() && data[*pos] != b'\n' {
                            *pos += 1;
                        }
                        let s = utf8(&data[start..*pos], at)?;
                        *pos += 1;
                        Ok(s)
                    };
                    let m = line(&mut pos)?;
                    let n = line(&mut pos)?;
                    format!("{m}.{n}")
                } else {
                    let n = pop(&mut stack, at)?;
                    let m = pop(&mut stack, at)?;
                    match (m, n) {
                        (Value::Str(m), Value::Str(n)) => format!("{m}.{n}"),
                        _ => return Err(bad(at, "STACK_GLOBAL of non-strings".into())),
                    }
                };
                if !allowed.contains(&name.as_str()) {
                    return Err(bad(
                        at,
                        format!("refusing global `{name}` (not a tensor or collection type)"),
                    ));
                }
                stack.push(Item::V(Value::Global(name)));
            }
            b'R' | 0x81 => {
                let args = pop(&mut stack, at)?;
                let func = pop(&mut stack, at)?;
                if !matches!(func, Value::Global(_)) {
                    return Err(bad(at, "call of a non-global".into()));
                }
                // `collections.OrderedDict()` (every torch state dict) is an empty dict that the
                // following SETITEMS fill, exactly as Python's unpickler builds it.
                if matches!(&func, Value::Global(g) if g == "collections.OrderedDict")
                    && args == Value::Tuple(vec![])
                {
                    stack.push(Item::V(Value::Dict(vec![])));
                    continue;
                }
                stack.push(Item::V(Value::Call {
                    func: Box::new(func),
                    args: Box::new(args),
                }));
            }
            b'b' => {
                let state = pop(&mut stack, at)?;
                let obj = pop(&mut stack, at)?;
                stack.push(Item::V(Value::Build {
                    obj: Box::new(obj),
                    state: Box::new(state),
                }));
            }
            b'Q' => {
                let pid = pop(&mut stack, at)?;
                stack.push(Item::V(Value::PersId(Box::new(pid))));
            }
            other => {
                return Err(bad(
                    at,
                    format!("unsupported or disallowed opcode 0x{other:02x}"),
                ))
            }
        }
    }
    pop(&mut stack, pos)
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
    let n: usize = shape.iter().product();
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
}

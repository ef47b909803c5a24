//! A pickle reader that never runs code.
//!
//! Python's `pickle` calls whatever callable a file names; asolv reads files from strangers
//! (checkpoints, datasets), so this reader only *describes* calls: `GLOBAL` yields a
//! [`Value::Global`] and `REDUCE`/`NEWOBJ`/`BUILD` yield a [`Value::Object`] recording the
//! callable, its arguments and state. Callers interpret the few classes they trust
//! (`torch._utils._rebuild_tensor_v2`, `argparse.Namespace`, ...). The one class built here is
//! `collections.OrderedDict`, because later opcodes (`SETITEMS`) mutate it as a dict.
//!
//! Malformed input (truncated, unknown opcode, stack underflow, absurd lengths) is an error, never
//! a panic; lengths are checked against the bytes left before anything is allocated.

use std::cell::RefCell;
use std::collections::HashMap;
use std::rc::Rc;

use crate::FormatError;

/// A pickled value. Containers are shared (`Rc<RefCell>`) because pickle's memo lets later
/// opcodes refer to, and mutate, an object created earlier.
#[derive(Debug, Clone)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    Tuple(Rc<Vec<Value>>),
    List(Rc<RefCell<Vec<Value>>>),
    Dict(Rc<RefCell<Vec<(Value, Value)>>>),
    Set(Rc<RefCell<Vec<Value>>>),
    /// A class or function named by the file, never looked up.
    Global { module: String, name: String },
    /// A call the file asks for, recorded instead of executed.
    Object(Rc<RefCell<Object>>),
    /// `persistent_load(pid)` of the pickler's protocol (PyTorch storages).
    PersistentId(Rc<Value>),
}

#[derive(Debug, Clone)]
pub struct Object {
    pub module: String,
    pub name: String,
    pub args: Vec<Value>,
    /// The argument of `BUILD` (usually the instance `__dict__`), if any.
    pub state: Option<Value>,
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

    /// Items of a tuple or list.
    pub fn items(&self) -> Option<Vec<Value>> {
        match self {
            Value::Tuple(t) => Some(t.as_ref().clone()),
            Value::List(l) => Some(l.borrow().clone()),
            _ => None,
        }
    }

    /// The value stored under a string key, for dicts.
    pub fn get(&self, key: &str) -> Option<Value> {
        match self {
            Value::Dict(d) => d
                .borrow()
                .iter()
                .find(|(k, _)| k.as_str() == Some(key))
                .map(|(_, v)| v.clone()),
            _ => None,
        }
    }

    /// `(module, name)` of the class of a recorded object.
    pub fn class(&self) -> Option<(String, String)> {
        match self {
            Value::Object(o) => {
                let o = o.borrow();
                Some((o.module.clone(), o.name.clone()))
            }
            _ => None,
        }
    }

    /// What a value that should have been plain data is instead: the callable the file asks
    /// for (a call recorded, or a bare global), as `module.name`.
    pub fn callable(&self) -> Option<String> {
        match self {
            Value::Global { module, name } => Some(format!("{module}.{name}")),
            Value::Object(o) => {
                let o = o.borrow();
                Some(format!("{}.{}", o.module, o.name))
            }
            _ => None,
        }
    }

    /// `what` (a reason such as "not a list of trajectories"), followed, when the file asked
    /// for a call there, by the callable that was refused.
    pub fn unexpected(&self, what: &str) -> String {
        match self.callable() {
            Some(c) => format!("{what}: the file asks to call {c}, which asolv refuses (pickles are read without running anything)"),
            None => what.to_string(),
        }
    }

    /// Plain data as JSON, for metadata such as an `argparse.Namespace` of training arguments.
    /// Objects become `{"__class__": "module.name", "state": ...}`; depth is bounded so that
    /// a self-referencing (hostile) pickle cannot recurse forever.
    pub fn to_json(&self) -> serde_json::Value {
        self.to_json_depth(0)
    }

    fn to_json_depth(&self, depth: usize) -> serde_json::Value {
        use serde_json::Value as J;
        if depth > 64 {
            return J::String("<nested too deeply>".into());
        }
        let d = depth + 1;
        match self {
            Value::None => J::Null,
            Value::Bool(b) => J::Bool(*b),
            Value::Int(i) => J::from(*i),
            Value::Float(f) => serde_json::Number::from_f64(*f).map(J::Number).unwrap_or(J::Null),
            Value::Str(s) => J::String(s.clone()),
            Value::Bytes(b) => J::String(format!("<{} bytes>", b.len())),
            Value::Tuple(t) => J::Array(t.iter().map(|v| v.to_json_depth(d)).collect()),
            Value::List(l) | Value::Set(l) => {
                J::Array(l.borrow().iter().map(|v| v.to_json_depth(d)).collect())
            }
            Value::Dict(m) => {
                let mut out = serde_json::Map::new();
                for (k, v) in m.borrow().iter() {
                    let key = match k {
                        Value::Str(s) => s.clone(),
                        other => other.to_json_depth(d).to_string(),
                    };
                    out.insert(key, v.to_json_depth(d));
                }
                J::Object(out)
            }
            Value::Global { module, name } => J::String(format!("{module}.{name}")),
            Value::Object(o) => {
                let o = o.borrow();
                let mut out = serde_json::Map::new();
                out.insert("__class__".into(), J::String(format!("{}.{}", o.module, o.name)));
                if let Some(state) = &o.state {
                    out.insert("state".into(), state.to_json_depth(d));
                }
                J::Object(out)
            }
            Value::PersistentId(p) => p.to_json_depth(d),
        }
    }
}

/// Stack entries: values, or the marks that `MARK` pushes.
enum Slot {
    Mark,
    Val(Value),
}

struct Machine<'a> {
    data: &'a [u8],
    pos: usize,
    stack: Vec<Slot>,
    memo: HashMap<u32, Value>,
}

/// Parses one pickle (up to `STOP`) and returns its value.
pub fn parse(data: &[u8]) -> Result<Value, FormatError> {
    let mut m = Machine { data, pos: 0, stack: Vec::new(), memo: HashMap::new() };
    m.run()
}

impl<'a> Machine<'a> {
    fn err<T>(&self, reason: impl Into<String>) -> Result<T, FormatError> {
        Err(FormatError::Pickle { offset: self.pos, reason: reason.into() })
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], FormatError> {
        if n > self.data.len() - self.pos {
            return self.err(format!(
                "needs {n} more bytes but only {} remain (truncated file?)",
                self.data.len() - self.pos
            ));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn u8(&mut self) -> Result<u8, FormatError> {
        Ok(self.take(1)?[0])
    }

    fn le_uint(&mut self, n: usize) -> Result<u64, FormatError> {
        let b = self.take(n)?;
        Ok(b.iter().rev().fold(0u64, |acc, &x| (acc << 8) | x as u64))
    }

    fn len_prefixed(&mut self, width: usize) -> Result<&'a [u8], FormatError> {
        let n = self.le_uint(width)?;
        let n = usize::try_from(n).or_else(|_| self.err("length does not fit in memory"))?;
        self.take(n)
    }

    fn line(&mut self) -> Result<&'a str, FormatError> {
        let rest = &self.data[self.pos..];
        let Some(end) = rest.iter().position(|&b| b == b'\n') else {
            return self.err("unterminated text line");
        };
        self.pos += end + 1;
        std::str::from_utf8(&rest[..end]).or_else(|_| self.err("text line is not UTF-8"))
    }

    fn utf8(&self, b: &[u8]) -> Result<String, FormatError> {
        String::from_utf8(b.to_vec()).or_else(|_| self.err("string is not UTF-8"))
    }

    fn push(&mut self, v: Value) {
        self.stack.push(Slot::Val(v));
    }

    fn pop(&mut self) -> Result<Value, FormatError> {
        match self.stack.pop() {
            Some(Slot::Val(v)) => Ok(v),
            Some(Slot::Mark) => self.err("unexpected MARK on the stack"),
            None => self.err("stack underflow"),
        }
    }

    fn top(&self) -> Result<&Value, FormatError> {
        match self.stack.last() {
            Some(Slot::Val(v)) => Ok(v),
            _ => self.err("stack underflow"),
        }
    }

    /// Pops everything above the topmost mark, and the mark.
    fn pop_mark(&mut self) -> Result<Vec<Value>, FormatError> {
        let Some(mark) = self.stack.iter().rposition(|s| matches!(s, Slot::Mark)) else {
            return self.err("no MARK on the stack");
        };
        let items = self.stack.split_off(mark + 1);
        self.stack.pop();
        Ok(items
            .into_iter()
            .map(|s| match s {
                Slot::Val(v) => v,
                Slot::Mark => unreachable!("rposition found the topmost mark"),
            })
            .collect())
    }

    fn memo_get(&self, key: u32) -> Result<Value, FormatError> {
        match self.memo.get(&key) {
            Some(v) => Ok(v.clone()),
            None => self.err(format!("memo key {key} was never stored")),
        }
    }

    fn memo_put(&mut self, key: u32) -> Result<(), FormatError> {
        let v = self.top()?.clone();
        self.memo.insert(key, v);
        Ok(())
    }

    fn set_items(&mut self, target: &Value, items: Vec<Value>) -> Result<(), FormatError> {
        if items.len() % 2 != 0 {
            return self.err("SETITEMS with an odd number of items");
        }
        let Value::Dict(d) = target else {
            return self.err("SETITEM(S) on something that is not a dict");
        };
        let mut d = d.borrow_mut();
        let mut it = items.into_iter();
        while let (Some(k), Some(v)) = (it.next(), it.next()) {
            d.push((k, v));
        }
        Ok(())
    }

    fn append_items(&mut self, target: &Value, items: Vec<Value>) -> Result<(), FormatError> {
        match target {
            Value::List(l) | Value::Set(l) => {
                l.borrow_mut().extend(items);
                Ok(())
            }
            _ => self.err("APPEND(S) on something that is not a list"),
        }
    }

    /// Records a call; `collections.OrderedDict()` alone is built, as an ordinary dict.
    fn call(&mut self, callable: Value, args: Vec<Value>) -> Result<Value, FormatError> {
        let Value::Global { module, name } = callable else {
            return self.err("REDUCE/NEWOBJ on something that is not a global");
        };
        if module == "collections" && name == "OrderedDict" && args.is_empty() {
            return Ok(Value::Dict(Rc::default()));
        }
        Ok(Value::Object(Rc::new(RefCell::new(Object { module, name, args, state: None }))))
    }

    fn int_from_le_signed(&self, b: &[u8]) -> Result<i64, FormatError> {
        if b.is_empty() {
            return Ok(0);
        }
        if b.len() > 8 {
            // Allow sign-extension bytes beyond 8; anything else is a true big integer.
            let (low, high) = b.split_at(8);
            let neg = low[7] & 0x80 != 0;
            if !high.iter().all(|&x| x == if neg { 0xff } else { 0 }) {
                return self.err("integer wider than 64 bits");
            }
            return self.int_from_le_signed(low);
        }
        let mut buf = if b[b.len() - 1] & 0x80 != 0 { [0xffu8; 8] } else { [0u8; 8] };
        buf[..b.len()].copy_from_slice(b);
        Ok(i64::from_le_bytes(buf))
    }

    fn run(&mut self) -> Result<Value, FormatError> {
        loop {
            let op = self.u8()?;
            match op {
                0x80 => {
                    let proto = self.u8()?;
                    if proto > 5 {
                        return self.err(format!("unsupported pickle protocol {proto}"));
                    }
                }
                0x95 => {
                    self.take(8)?; // FRAME: a length hint only
                }
                b'.' => return self.pop(),
                b'(' => self.stack.push(Slot::Mark),
                b'0' => {
                    self.pop()?;
                }
                b'1' => {
                    self.pop_mark()?;
                }
                b'2' => {
                    let v = self.top()?.clone();
                    self.push(v);
                }
                b'N' => self.push(Value::None),
                0x88 => self.push(Value::Bool(true)),
                0x89 => self.push(Value::Bool(false)),
                b'K' => {
                    let v = self.u8()? as i64;
                    self.push(Value::Int(v));
                }
                b'M' => {
                    let v = self.le_uint(2)? as i64;
                    self.push(Value::Int(v));
                }
                b'J' => {
                    let v = self.le_uint(4)? as u32 as i32 as i64;
                    self.push(Value::Int(v));
                }
                0x8a => {
                    let n = self.u8()? as usize;
                    let b = self.take(n)?;
                    let v = self.int_from_le_signed(b)?;
                    self.push(Value::Int(v));
                }
                0x8b => {
                    let b = self.len_prefixed(4)?;
                    let v = self.int_from_le_signed(b)?;
                    self.push(Value::Int(v));
                }
                b'I' | b'L' => {
                    let line = self.line()?.trim_end_matches('L');
                    let v = match line {
                        "01" => Value::Bool(true),
                        "00" => Value::Bool(false),
                        s => match s.parse::<i64>() {
                            Ok(i) => Value::Int(i),
                            Err(_) => return self.err(format!("bad integer literal {s:?}")),
                        },
                    };
                    self.push(v);
                }
                b'G' => {
                    let b = self.take(8)?;
                    let v = f64::from_be_bytes(b.try_into().expect("took 8 bytes"));
                    self.push(Value::Float(v));
                }
                b'F' => {
                    let line = self.line()?;
                    match line.parse::<f64>() {
                        Ok(v) => self.push(Value::Float(v)),
                        Err(_) => return self.err(format!("bad float literal {line:?}")),
                    }
                }
                b'X' => {
                    let b = self.len_prefixed(4)?;
                    let s = self.utf8(b)?;
                    self.push(Value::Str(s));
                }
                0x8c => {
                    let b = self.len_prefixed(1)?;
                    let s = self.utf8(b)?;
                    self.push(Value::Str(s));
                }
                0x8d => {
                    let b = self.len_prefixed(8)?;
                    let s = self.utf8(b)?;
                    self.push(Value::Str(s));
                }
                b'V' => {
                    let s = self.line()?.to_string();
                    self.push(Value::Str(s));
                }
                b'S' => {
                    let line = self.line()?;
                    let s = line.trim_matches(|c| c == '\'' || c == '"').to_string();
                    self.push(Value::Str(s));
                }
                b'T' | b'U' => {
                    let b = self.len_prefixed(if op == b'T' { 4 } else { 1 })?;
                    // Python 2 byte strings: decoded as Latin-1, like `encoding='latin1'`.
                    let s = b.iter().map(|&c| c as char).collect();
                    self.push(Value::Str(s));
                }
                b'B' | b'C' | 0x8e | 0x96 => {
                    let width = match op {
                        b'B' => 4,
                        b'C' => 1,
                        _ => 8,
                    };
                    let b = self.len_prefixed(width)?.to_vec();
                    self.push(Value::Bytes(b));
                }
                b')' => self.push(Value::Tuple(Rc::new(Vec::new()))),
                b't' => {
                    let items = self.pop_mark()?;
                    self.push(Value::Tuple(Rc::new(items)));
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    let mut items = Vec::with_capacity(n);
                    for _ in 0..n {
                        items.push(self.pop()?);
                    }
                    items.reverse();
                    self.push(Value::Tuple(Rc::new(items)));
                }
                b']' => self.push(Value::List(Rc::default())),
                b'l' => {
                    let items = self.pop_mark()?;
                    self.push(Value::List(Rc::new(RefCell::new(items))));
                }
                b'}' => self.push(Value::Dict(Rc::default())),
                b'd' => {
                    let items = self.pop_mark()?;
                    let dict = Value::Dict(Rc::default());
                    self.set_items(&dict, items)?;
                    self.push(dict);
                }
                0x8f => self.push(Value::Set(Rc::default())),
                0x91 => {
                    let items = self.pop_mark()?;
                    self.push(Value::Set(Rc::new(RefCell::new(items))));
                }
                b'a' => {
                    let v = self.pop()?;
                    let target = self.top()?.clone();
                    self.append_items(&target, vec![v])?;
                }
                b'e' | 0x90 => {
                    let items = self.pop_mark()?;
                    let target = self.top()?.clone();
                    self.append_items(&target, items)?;
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    let target = self.top()?.clone();
                    self.set_items(&target, vec![k, v])?;
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    let target = self.top()?.clone();
                    self.set_items(&target, items)?;
                }
                b'g' => {
                    let line = self.line()?;
                    let Ok(key) = line.parse::<u32>() else {
                        return self.err(format!("bad memo key {line:?}"));
                    };
                    let v = self.memo_get(key)?;
                    self.push(v);
                }
                b'h' => {
                    let key = self.u8()? as u32;
                    let v = self.memo_get(key)?;
                    self.push(v);
                }
                b'j' => {
                    let key = self.le_uint(4)? as u32;
                    let v = self.memo_get(key)?;
                    self.push(v);
                }
                b'p' => {
                    let line = self.line()?;
                    let Ok(key) = line.parse::<u32>() else {
                        return self.err(format!("bad memo key {line:?}"));
                    };
                    self.memo_put(key)?;
                }
                b'q' => {
                    let key = self.u8()? as u32;
                    self.memo_put(key)?;
                }
                b'r' => {
                    let key = self.le_uint(4)? as u32;
                    self.memo_put(key)?;
                }
                0x94 => {
                    let key = self.memo.len() as u32;
                    self.memo_put(key)?;
                }
                b'c' => {
                    let module = self.line()?.to_string();
                    let name = self.line()?.to_string();
                    self.push(Value::Global { module, name });
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    let (Value::Str(module), Value::Str(name)) = (module, name) else {
                        return self.err("STACK_GLOBAL needs two strings");
                    };
                    self.push(Value::Global { module, name });
                }
                b'R' => {
                    let args = self.pop()?;
                    let callable = self.pop()?;
                    let Value::Tuple(args) = args else {
                        return self.err("REDUCE arguments are not a tuple");
                    };
                    let v = self.call(callable, args.as_ref().clone())?;
                    self.push(v);
                }
                0x81 => {
                    let args = self.pop()?;
                    let cls = self.pop()?;
                    let Value::Tuple(args) = args else {
                        return self.err("NEWOBJ arguments are not a tuple");
                    };
                    let v = self.call(cls, args.as_ref().clone())?;
                    self.push(v);
                }
                0x92 => {
                    let _kwargs = self.pop()?;
                    let args = self.pop()?;
                    let cls = self.pop()?;
                    let Value::Tuple(args) = args else {
                        return self.err("NEWOBJ_EX arguments are not a tuple");
                    };
                    let v = self.call(cls, args.as_ref().clone())?;
                    self.push(v);
                }
                b'b' => {
                    let state = self.pop()?;
                    match self.top()? {
                        Value::Object(o) => o.borrow_mut().state = Some(state),
                        // An OrderedDict's instance attributes (e.g. a state_dict's `_metadata`).
                        Value::Dict(_) => {}
                        _ => return self.err("BUILD on something that is not an object"),
                    }
                }
                b'Q' => {
                    let pid = self.pop()?;
                    self.push(Value::PersistentId(Rc::new(pid)));
                }
                b'P' => {
                    let pid = self.line()?.to_string();
                    self.push(Value::PersistentId(Rc::new(Value::Str(pid))));
                }
                b'i' | b'o' | 0x82..=0x84 | 0x97 | 0x98 => {
                    return self.err(format!("opcode 0x{op:02x} is not supported by this safe reader"));
                }
                _ => return self.err(format!("unknown opcode 0x{op:02x}")),
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    // Bytes written by CPython's pickle (protocol 2) for
    // {'a': [1, 2.5, 'x'], 'b': (True, None), 'c': -70000}.
    const SIMPLE: &[u8] = b"\x80\x02}q\x00(X\x01\x00\x00\x00aq\x01]q\x02(K\x01G@\x04\x00\x00\x00\x00\x00\x00X\x01\x00\x00\x00xq\x03eX\x01\x00\x00\x00bq\x04\x88N\x86q\x05X\x01\x00\x00\x00cq\x06J\x90\xee\xfe\xffu.";

    #[test]
    fn parses_plain_data() {
        let v = parse(SIMPLE).unwrap();
        assert_eq!(
            v.to_json(),
            serde_json::json!({"a": [1, 2.5, "x"], "b": [true, null], "c": -70000})
        );
    }

    #[test]
    fn every_truncation_is_an_error_not_a_panic() {
        for n in 0..SIMPLE.len() {
            assert!(parse(&SIMPLE[..n]).is_err(), "prefix of {n} bytes parsed");
        }
    }

    #[test]
    fn calls_are_recorded_not_executed() {
        // cos\nsystem\n(S'echo pwned'\ntR.  -- the classic malicious pickle.
        let v = parse(b"cos\nsystem\n(S'echo pwned'\ntR.").unwrap();
        assert_eq!(v.class(), Some(("os".into(), "system".into())));
    }

    #[test]
    fn memo_shares_mutated_containers() {
        // EMPTY_DICT, BINPUT 0, MARK, 'k', 1, SETITEMS, POP, BINGET 0, STOP
        let v = parse(b"\x80\x02}q\x00(X\x01\x00\x00\x00kK\x01u0h\x00.").unwrap();
        assert_eq!(v.to_json(), serde_json::json!({"k": 1}));
    }

    #[test]
    fn hostile_lengths_and_opcodes_are_rejected() {
        // BINUNICODE claiming 4 GiB.
        assert!(parse(b"\x80\x02X\xff\xff\xff\xff").is_err());
        // Unknown opcode, stack underflow, SETITEMS on a list, BINGET of a missing memo key.
        assert!(parse(b"\xff").is_err());
        assert!(parse(b"t.").is_err());
        assert!(parse(b"](K\x01K\x02u.").is_err());
        assert!(parse(b"h\x07.").is_err());
        // INST would instantiate by name.
        assert!(parse(b"(ios\nsystem\n.").is_err());
    }
}

//! A safe pickle reader (protocols 0–5) that rebuilds any object graph into a [`Value`] tree
//! without running code, plus converters from the objects that hold arrays to [`NdArray`]:
//! numpy arrays and scalars, chumpy `Ch`, scipy `csc_matrix`/`csr_matrix`, and torch tensors
//! pickled with plain pickle (`torch.storage._load_from_bytes`).
//!
//! Why our own: the maintained crates do not fit. `serde-pickle` maps only built-in types
//! and replaces an object by its `BUILD` state, so `numpy.dtype('f8')` loses its type code and
//! unknown globals (`numpy.core.multiarray._reconstruct`, `chumpy.ch.Ch`, scipy) are errors
//! or `None`; `pytorch-reader` (burn) keeps every non-torch object opaque
//! (`Object::Opaque(name)`, its state dropped). FLAME's `generic_model.pkl` needs all three.
//!
//! Hardening: no globals are ever imported or called; truncated input, unknown opcodes, stack
//! underflow, cycles and over-deep nesting are [`SmirkError::Format`], never a panic; shared
//! sub-objects are copied at most within a size budget (no exponential blow-up).

use std::borrow::Cow;
use std::collections::{BTreeMap, HashMap};
use std::io::Read;

use super::npy::{Dtype, decode};
use super::{ArrayData, NdArray, in_key, strided_indices};
use crate::error::{Result, SmirkError};

/// A Python object as rebuilt from a pickle.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    /// An integer beyond `i64`: little-endian two's complement, as LONG1/LONG4 store it.
    BigInt(Vec<u8>),
    Float(f64),
    /// `str`; Python 2 byte strings are decoded as latin1 (see [`Value::bytes`]).
    Str(String),
    /// `bytes` and `bytearray`.
    Bytes(Vec<u8>),
    Tuple(Vec<Value>),
    List(Vec<Value>),
    /// `set` and `frozenset`, in pickle order.
    Set(Vec<Value>),
    /// `dict`, in insertion order (keys need not be strings).
    Dict(Vec<(Value, Value)>),
    /// A reference to a module-level name (class or function), never resolved.
    Global {
        module: String,
        name: String,
    },
    /// The result of calling something (REDUCE, NEWOBJ, INST, OBJ), with what BUILD gave it.
    Object(Box<Object>),
    /// A persistent id (torch archives use these for storages).
    PersistentId(Box<Value>),
}

/// An object a pickle constructs: `callable(*args, **kwargs)`, then `__setstate__(state)`,
/// plus items appended (`list` subclasses) or set (`dict` subclasses) afterwards.
#[derive(Debug, Clone, PartialEq)]
pub struct Object {
    pub callable: Value,
    pub args: Value,
    pub kwargs: Option<Value>,
    pub state: Option<Value>,
    pub list_items: Vec<Value>,
    pub dict_items: Vec<(Value, Value)>,
}

impl Value {
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }

    /// An integer (bools count as 0/1, as in Python).
    pub fn as_int(&self) -> Option<i64> {
        match self {
            Value::Int(i) => Some(*i),
            Value::Bool(b) => Some(*b as i64),
            _ => None,
        }
    }

    /// The items of a tuple or list.
    pub fn as_seq(&self) -> Option<&[Value]> {
        match self {
            Value::Tuple(v) | Value::List(v) => Some(v),
            _ => None,
        }
    }

    /// `(module, name)` of a global.
    pub fn global(&self) -> Option<(&str, &str)> {
        match self {
            Value::Global { module, name } => Some((module, name)),
            _ => None,
        }
    }

    pub fn as_object(&self) -> Option<&Object> {
        match self {
            Value::Object(o) => Some(o),
            _ => None,
        }
    }

    /// `module.name` of the class or function that built this object.
    pub fn type_name(&self) -> Option<String> {
        let (m, n) = self.as_object()?.callable.global()?;
        Some(format!("{m}.{n}"))
    }

    /// Raw bytes of `bytes`, or of a Python 2 string decoded as latin1 (lossless: chars
    /// 0–255 are the original bytes). `None` for other values.
    pub fn bytes(&self) -> Option<Cow<'_, [u8]>> {
        match self {
            Value::Bytes(b) => Some(Cow::Borrowed(b)),
            Value::Str(s) if s.is_ascii() => Some(Cow::Borrowed(s.as_bytes())),
            Value::Str(s) => s.chars().map(|c| u8::try_from(c as u32).ok()).collect(),
            _ => None,
        }
    }

    /// The entry under a string key of a dict, or of an object's state dict.
    pub fn get(&self, key: &str) -> Option<&Value> {
        fn find<'v>(items: &'v [(Value, Value)], key: &str) -> Option<&'v Value> {
            items
                .iter()
                .find(|(k, _)| k.as_str() == Some(key))
                .map(|(_, v)| v)
        }
        match self {
            Value::Dict(items) => find(items, key),
            Value::Object(o) => match &o.state {
                Some(Value::Dict(items)) => find(items, key),
                _ => find(&o.dict_items, key),
            },
            _ => None,
        }
    }
}

fn err(msg: impl Into<String>) -> SmirkError {
    SmirkError::format("pickle", msg)
}

/// Parses a whole pickle (the first one in `bytes`; anything after STOP is ignored).
pub fn loads(bytes: &[u8]) -> Result<Value> {
    loads_prefix(bytes).map(|(v, _)| v)
}

/// Parses one pickle from the start of `bytes`; returns it and the number of bytes it used.
pub(crate) fn loads_prefix(bytes: &[u8]) -> Result<(Value, usize)> {
    let mut vm = Vm {
        r: Reader { b: bytes, pos: 0 },
        ..Vm::default()
    };
    let root = vm.run()?;
    let budget = 4 * vm.nodes.len() + 1_000_000;
    let byte_budget = 2 * bytes.len() + (256 << 20);
    let mut m = Materializer {
        vm: &mut vm,
        nodes_left: budget,
        bytes_left: byte_budget,
    };
    let value = m.value(root, 0, true)?;
    Ok((value, vm.r.pos))
}

#[derive(Default)]
struct Reader<'a> {
    b: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.b.len());
        let end = end.ok_or_else(|| err(format!("truncated: {n} bytes wanted at {}", self.pos)))?;
        let s = &self.b[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    fn arr<const N: usize>(&mut self) -> Result<[u8; N]> {
        Ok(self.take(N)?.try_into().expect("take returns N bytes"))
    }
    fn u8(&mut self) -> Result<u8> {
        Ok(self.arr::<1>()?[0])
    }
    fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(self.arr()?))
    }
    fn len8(&mut self) -> Result<usize> {
        usize::try_from(u64::from_le_bytes(self.arr()?)).map_err(|_| err("length overflow"))
    }
    fn len4_signed(&mut self) -> Result<usize> {
        usize::try_from(i32::from_le_bytes(self.arr()?)).map_err(|_| err("negative length"))
    }
    /// A text argument up to (not including) the next newline.
    fn line(&mut self) -> Result<&'a [u8]> {
        let rest = &self.b[self.pos..];
        let n = rest
            .iter()
            .position(|&c| c == b'\n')
            .ok_or_else(|| err("truncated line"))?;
        self.pos += n + 1;
        Ok(&rest[..n])
    }
    fn line_str(&mut self) -> Result<&'a str> {
        let l = self.line()?;
        std::str::from_utf8(l)
            .map(|s| s.trim_end_matches('\r'))
            .map_err(|_| err("bad text"))
    }
}

/// Arena node: containers refer to other nodes by index so that BUILD/APPEND/SETITEM after a
/// memo PUT are seen by later GETs (Python's memo aliases objects).
#[derive(Clone)]
enum Node {
    Leaf(Value),
    Tuple(Vec<usize>),
    List(Vec<usize>),
    Set(Vec<usize>),
    Dict(Vec<(usize, usize)>),
    Obj {
        callable: usize,
        args: usize,
        kwargs: Option<usize>,
        state: Option<usize>,
        list: Vec<usize>,
        dict: Vec<(usize, usize)>,
    },
    Pers(usize),
}

#[derive(Default)]
struct Vm<'a> {
    r: Reader<'a>,
    nodes: Vec<Node>,
    /// How many places refer to each node: the last one may move its value out.
    refs: Vec<u32>,
    stack: Vec<usize>,
    marks: Vec<usize>,
    memo: HashMap<u64, usize>,
}

impl Vm<'_> {
    fn node(&mut self, n: Node) -> usize {
        let uses: Vec<usize> = match &n {
            Node::Leaf(_) => vec![],
            Node::Tuple(v) | Node::List(v) | Node::Set(v) => v.clone(),
            Node::Dict(kv) => kv.iter().flat_map(|&(k, v)| [k, v]).collect(),
            Node::Obj {
                callable,
                args,
                kwargs,
                ..
            } => [*callable, *args].into_iter().chain(*kwargs).collect(),
            Node::Pers(i) => vec![*i],
        };
        self.nodes.push(n);
        self.refs.push(0);
        self.uses(&uses);
        self.nodes.len() - 1
    }
    fn uses(&mut self, ids: &[usize]) {
        for &i in ids {
            self.refs[i] = self.refs[i].saturating_add(1);
        }
    }
    fn push(&mut self, n: Node) {
        let id = self.node(n);
        self.stack.push(id);
    }
    fn leaf(&mut self, v: Value) {
        self.push(Node::Leaf(v));
    }
    fn floor(&self) -> usize {
        self.marks.last().copied().unwrap_or(0)
    }
    fn pop(&mut self) -> Result<usize> {
        if self.stack.len() <= self.floor() {
            return Err(err(format!("stack underflow at {}", self.r.pos)));
        }
        Ok(self.stack.pop().expect("checked above"))
    }
    fn top(&self) -> Result<usize> {
        match self.stack.last() {
            Some(&t) if self.stack.len() > self.floor() => Ok(t),
            _ => Err(err(format!("stack underflow at {}", self.r.pos))),
        }
    }
    /// Everything pushed since the last MARK, which is removed.
    fn pop_mark(&mut self) -> Result<Vec<usize>> {
        let m = self
            .marks
            .pop()
            .ok_or_else(|| err(format!("no MARK at {}", self.r.pos)))?;
        Ok(self.stack.split_off(m))
    }
    fn pairs(items: Vec<usize>) -> Result<Vec<(usize, usize)>> {
        if !items.len().is_multiple_of(2) {
            return Err(err("odd number of dict items"));
        }
        Ok(items.chunks(2).map(|c| (c[0], c[1])).collect())
    }
    fn leaf_ref(&self, id: usize) -> Option<&Value> {
        match &self.nodes[id] {
            Node::Leaf(v) => Some(v),
            _ => None,
        }
    }
    fn str_at(&self, id: usize) -> Option<&str> {
        self.leaf_ref(id).and_then(Value::as_str)
    }
    fn memo_get(&mut self, k: u64) -> Result<()> {
        let id = *self
            .memo
            .get(&k)
            .ok_or_else(|| err(format!("memo key {k} missing")))?;
        self.stack.push(id);
        Ok(())
    }
    fn memo_put(&mut self, k: u64) -> Result<()> {
        let t = self.top()?;
        self.memo.insert(k, t);
        Ok(())
    }
    fn global(&mut self, module: &str, name: &str) {
        let g = Value::Global {
            module: module.into(),
            name: name.into(),
        };
        self.leaf(g);
    }
    fn obj(callable: usize, args: usize, kwargs: Option<usize>) -> Node {
        Node::Obj {
            callable,
            args,
            kwargs,
            state: None,
            list: vec![],
            dict: vec![],
        }
    }

    /// REDUCE: a few builtins become plain values (bytes, sets, OrderedDict); the rest objects.
    fn reduce(&mut self, callable: usize, args: usize) -> Node {
        let name = self.leaf_ref(callable).and_then(Value::global);
        let arg_ids: Vec<usize> = match &self.nodes[args] {
            Node::Tuple(v) => v.clone(),
            _ => return Self::obj(callable, args, None),
        };
        let arg = |i: usize| arg_ids.get(i).and_then(|&a| self.leaf_ref(a));
        let builtin = |m: &str| m == "builtins" || m == "__builtin__";
        let special = match name {
            Some(("_codecs", "encode")) => match (arg(0), arg(1).and_then(Value::as_str)) {
                (Some(Value::Str(s)), Some(enc)) => {
                    encode(s, enc).map(Value::Bytes).map(Node::Leaf)
                }
                _ => None,
            },
            // `bytes()`: how protocol 2 writes an empty `bytes` (e.g. an empty array's data).
            Some((m, "bytes")) if builtin(m) && arg_ids.is_empty() => {
                Some(Node::Leaf(Value::Bytes(vec![])))
            }
            Some((m, "bytearray")) if builtin(m) => match (arg_ids.len(), arg(0)) {
                (0, _) => Some(Node::Leaf(Value::Bytes(vec![]))),
                (1, Some(Value::Bytes(b))) => Some(Node::Leaf(Value::Bytes(b.clone()))),
                _ => None,
            },
            Some((m, "set" | "frozenset")) if builtin(m) => match arg_ids.first() {
                None => Some(Node::Set(vec![])),
                Some(&a) => match &self.nodes[a] {
                    Node::List(v) | Node::Tuple(v) => Some(Node::Set(v.clone())),
                    _ => None,
                },
            },
            Some(("collections", "OrderedDict")) if arg_ids.is_empty() => Some(Node::Dict(vec![])),
            _ => None,
        };
        special.unwrap_or_else(|| Self::obj(callable, args, None))
    }

    fn build(&mut self, target: usize, state: usize) -> Result<()> {
        let dict_state = match &self.nodes[state] {
            Node::Dict(kv) => Some(kv.clone()),
            _ => None,
        };
        match &mut self.nodes[target] {
            Node::Obj { state: s, .. } => *s = Some(state),
            Node::Dict(kv) => kv.extend(dict_state.ok_or_else(|| err("BUILD on dict"))?),
            _ => return Err(err(format!("BUILD on a non-object at {}", self.r.pos))),
        }
        self.uses(&[state]);
        Ok(())
    }

    fn append(&mut self, target: usize, items: Vec<usize>) -> Result<()> {
        match &mut self.nodes[target] {
            Node::List(v) | Node::Obj { list: v, .. } => v.extend(&items),
            _ => return Err(err(format!("APPEND to a non-list at {}", self.r.pos))),
        }
        self.uses(&items);
        Ok(())
    }

    fn set_items(&mut self, target: usize, items: Vec<usize>) -> Result<()> {
        let pairs = Self::pairs(items.clone())?;
        match &mut self.nodes[target] {
            Node::Dict(kv) | Node::Obj { dict: kv, .. } => kv.extend(pairs),
            _ => return Err(err(format!("SETITEM on a non-dict at {}", self.r.pos))),
        }
        self.uses(&items);
        Ok(())
    }

    fn add_items(&mut self, target: usize, items: Vec<usize>) -> Result<()> {
        match &mut self.nodes[target] {
            Node::Set(v) => v.extend(&items),
            _ => return Err(err(format!("ADDITEMS on a non-set at {}", self.r.pos))),
        }
        self.uses(&items);
        Ok(())
    }

    /// Runs opcodes up to STOP; returns the node left on top.
    fn run(&mut self) -> Result<usize> {
        loop {
            let at = self.r.pos;
            let op = self.r.u8()?;
            match op {
                b'(' => self.marks.push(self.stack.len()),
                b'.' => break,
                b'0' => {
                    if self.marks.last() == Some(&self.stack.len()) {
                        self.marks.pop();
                    } else {
                        self.pop()?;
                    }
                }
                b'1' => drop(self.pop_mark()?),
                b'2' => {
                    let t = self.top()?;
                    self.stack.push(t);
                }
                b'F' => {
                    let s = self.r.line_str()?;
                    let f = s
                        .trim()
                        .parse()
                        .map_err(|_| err(format!("bad float {s:?}")))?;
                    self.leaf(Value::Float(f));
                }
                b'I' => {
                    let v = match self.r.line_str()?.trim() {
                        "00" => Value::Bool(false),
                        "01" => Value::Bool(true),
                        s => Value::Int(s.parse().map_err(|_| err(format!("bad int {s:?}")))?),
                    };
                    self.leaf(v);
                }
                b'L' => {
                    let s = self.r.line_str()?.trim().trim_end_matches('L');
                    let v = decimal(s).ok_or_else(|| err(format!("bad long {s:?}")))?;
                    self.leaf(v);
                }
                b'J' => {
                    let i = i32::from_le_bytes(self.r.arr()?);
                    self.leaf(Value::Int(i as i64));
                }
                b'K' => {
                    let i = self.r.u8()?;
                    self.leaf(Value::Int(i as i64));
                }
                b'M' => {
                    let i = u16::from_le_bytes(self.r.arr()?);
                    self.leaf(Value::Int(i as i64));
                }
                b'N' => self.leaf(Value::None),
                0x88 => self.leaf(Value::Bool(true)),
                0x89 => self.leaf(Value::Bool(false)),
                0x8a => {
                    let n = self.r.u8()? as usize;
                    let b = self.r.take(n)?;
                    self.leaf(long(b));
                }
                0x8b => {
                    let n = self.r.len4_signed()?;
                    let b = self.r.take(n)?;
                    self.leaf(long(b));
                }
                b'G' => {
                    let f = f64::from_be_bytes(self.r.arr()?);
                    self.leaf(Value::Float(f));
                }
                b'S' => {
                    let b = unrepr(self.r.line()?)?;
                    self.leaf(Value::Str(latin1(&b)));
                }
                b'T' => {
                    let n = self.r.len4_signed()?;
                    let s = latin1(self.r.take(n)?);
                    self.leaf(Value::Str(s));
                }
                b'U' => {
                    let n = self.r.u8()? as usize;
                    let s = latin1(self.r.take(n)?);
                    self.leaf(Value::Str(s));
                }
                b'V' => {
                    let s = raw_unicode_unescape(self.r.line()?)?;
                    self.leaf(Value::Str(s));
                }
                b'X' | 0x8c | 0x8d => {
                    let n = match op {
                        b'X' => self.r.u32()? as usize,
                        0x8c => self.r.u8()? as usize,
                        _ => self.r.len8()?,
                    };
                    let b = self.r.take(n)?;
                    let s = std::str::from_utf8(b).map_err(|_| err("bad UTF-8 in str"))?;
                    self.leaf(Value::Str(s.to_owned()));
                }
                b'B' | b'C' | 0x8e | 0x96 => {
                    let n = match op {
                        b'B' => self.r.u32()? as usize,
                        b'C' => self.r.u8()? as usize,
                        _ => self.r.len8()?,
                    };
                    let b = self.r.take(n)?.to_vec();
                    self.leaf(Value::Bytes(b));
                }
                b')' => self.push(Node::Tuple(vec![])),
                b']' => self.push(Node::List(vec![])),
                b'}' => self.push(Node::Dict(vec![])),
                0x8f => self.push(Node::Set(vec![])),
                b't' => {
                    let items = self.pop_mark()?;
                    self.push(Node::Tuple(items));
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    let mut items = (0..n).map(|_| self.pop()).collect::<Result<Vec<_>>>()?;
                    items.reverse();
                    self.push(Node::Tuple(items));
                }
                b'l' => {
                    let items = self.pop_mark()?;
                    self.push(Node::List(items));
                }
                b'd' => {
                    let items = Self::pairs(self.pop_mark()?)?;
                    self.push(Node::Dict(items));
                }
                0x91 => {
                    let items = self.pop_mark()?;
                    self.push(Node::Set(items));
                }
                b'a' => {
                    let v = self.pop()?;
                    let t = self.top()?;
                    self.append(t, vec![v])?;
                }
                b'e' => {
                    let items = self.pop_mark()?;
                    let t = self.top()?;
                    self.append(t, items)?;
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    let t = self.top()?;
                    self.set_items(t, vec![k, v])?;
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    let t = self.top()?;
                    self.set_items(t, items)?;
                }
                0x90 => {
                    let items = self.pop_mark()?;
                    let t = self.top()?;
                    self.add_items(t, items)?;
                }
                b'c' => {
                    let module = self.r.line_str()?;
                    let name = self.r.line_str()?;
                    self.global(module, name);
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    let (Some(m), Some(n)) = (self.str_at(module), self.str_at(name)) else {
                        return Err(err(format!("STACK_GLOBAL needs two str at {at}")));
                    };
                    let (m, n) = (m.to_owned(), n.to_owned());
                    self.global(&m, &n);
                }
                b'R' => {
                    let args = self.pop()?;
                    let callable = self.pop()?;
                    let n = self.reduce(callable, args);
                    self.push(n);
                }
                0x81 => {
                    let args = self.pop()?;
                    let cls = self.pop()?;
                    let n = Self::obj(cls, args, None);
                    self.push(n);
                }
                0x92 => {
                    let kwargs = self.pop()?;
                    let args = self.pop()?;
                    let cls = self.pop()?;
                    let n = Self::obj(cls, args, Some(kwargs));
                    self.push(n);
                }
                b'i' => {
                    let module = self.r.line_str()?;
                    let name = self.r.line_str()?;
                    let items = self.pop_mark()?;
                    self.global(module, name);
                    let cls = self.pop()?;
                    let args = self.node(Node::Tuple(items));
                    let n = Self::obj(cls, args, None);
                    self.push(n);
                }
                b'o' => {
                    let mut items = self.pop_mark()?;
                    if items.is_empty() {
                        return Err(err(format!("OBJ without a class at {at}")));
                    }
                    let cls = items.remove(0);
                    let args = self.node(Node::Tuple(items));
                    let n = Self::obj(cls, args, None);
                    self.push(n);
                }
                b'b' => {
                    let state = self.pop()?;
                    let t = self.top()?;
                    self.build(t, state)?;
                }
                b'P' => {
                    let id = self.r.line_str()?.to_owned();
                    let i = self.node(Node::Leaf(Value::Str(id)));
                    self.push(Node::Pers(i));
                }
                b'Q' => {
                    let i = self.pop()?;
                    self.push(Node::Pers(i));
                }
                b'g' | b'p' => {
                    let s = self.r.line_str()?;
                    let k = s
                        .trim()
                        .parse()
                        .map_err(|_| err(format!("bad memo key {s:?}")))?;
                    if op == b'g' {
                        self.memo_get(k)?
                    } else {
                        self.memo_put(k)?
                    }
                }
                b'h' | b'j' | b'q' | b'r' => {
                    let k = if op == b'h' || op == b'q' {
                        self.r.u8()? as u64
                    } else {
                        self.r.u32()? as u64
                    };
                    if op == b'h' || op == b'j' {
                        self.memo_get(k)?
                    } else {
                        self.memo_put(k)?
                    }
                }
                0x94 => self.memo_put(self.memo.len() as u64)?,
                0x80 => {
                    let p = self.r.u8()?;
                    if p > 5 {
                        return Err(err(format!("unsupported protocol {p}")));
                    }
                }
                0x95 => drop(self.r.len8()?),
                0x98 => drop(self.top()?),
                0x97 => return Err(err("out-of-band buffers (NEXT_BUFFER) are not supported")),
                0x82..=0x84 => return Err(err("extension registry opcodes are not supported")),
                _ => return Err(err(format!("unknown opcode 0x{op:02x} at {at}"))),
            }
        }
        let root = self.top().map_err(|_| err("STOP with an empty stack"))?;
        self.uses(&[root]);
        Ok(root)
    }
}

/// Converts the arena into a tree, moving values out on their last use and copying shared
/// ones within a budget; cycles hit the depth limit.
struct Materializer<'v, 'a> {
    vm: &'v mut Vm<'a>,
    nodes_left: usize,
    bytes_left: usize,
}

const MAX_DEPTH: usize = 200;

impl Materializer<'_, '_> {
    fn value(&mut self, id: usize, depth: usize, moving: bool) -> Result<Value> {
        if depth > MAX_DEPTH {
            return Err(err("nesting too deep (or a cyclic object)"));
        }
        self.nodes_left = self
            .nodes_left
            .checked_sub(1)
            .ok_or_else(|| err("object too large"))?;
        // A node is moved out on the last of its parents' visits, if that parent was moved too;
        // visits below a copied node copy as well and do not count.
        let last = moving && {
            let refs = &mut self.vm.refs[id];
            *refs = refs.saturating_sub(1);
            *refs == 0
        };
        let d = depth + 1;
        if let Node::Leaf(v) = &mut self.vm.nodes[id] {
            if last {
                return Ok(std::mem::replace(v, Value::None));
            }
            let size = match v {
                Value::Str(s) => s.len(),
                Value::Bytes(b) | Value::BigInt(b) => b.len(),
                _ => 0,
            };
            self.bytes_left = self
                .bytes_left
                .checked_sub(size)
                .ok_or_else(|| err("object too large"))?;
            return Ok(v.clone());
        }
        let seq = |m: &mut Self, ids: Vec<usize>| -> Result<Vec<Value>> {
            ids.into_iter().map(|i| m.value(i, d, last)).collect()
        };
        // Only indices are cloned here: leaves were handled above.
        Ok(match self.vm.nodes[id].clone() {
            Node::Leaf(_) => unreachable!("handled above"),
            Node::Tuple(ids) => Value::Tuple(seq(self, ids)?),
            Node::List(ids) => Value::List(seq(self, ids)?),
            Node::Set(ids) => Value::Set(seq(self, ids)?),
            Node::Dict(kv) => Value::Dict(self.pairs(kv, d, last)?),
            Node::Pers(i) => Value::PersistentId(Box::new(self.value(i, d, last)?)),
            Node::Obj {
                callable,
                args,
                kwargs,
                state,
                list,
                dict,
            } => Value::Object(Box::new(Object {
                callable: self.value(callable, d, last)?,
                args: self.value(args, d, last)?,
                kwargs: kwargs.map(|k| self.value(k, d, last)).transpose()?,
                state: state.map(|s| self.value(s, d, last)).transpose()?,
                list_items: seq(self, list)?,
                dict_items: self.pairs(dict, d, last)?,
            })),
        })
    }

    fn pairs(
        &mut self,
        kv: Vec<(usize, usize)>,
        d: usize,
        moving: bool,
    ) -> Result<Vec<(Value, Value)>> {
        kv.into_iter()
            .map(|(k, v)| Ok((self.value(k, d, moving)?, self.value(v, d, moving)?)))
            .collect()
    }
}

fn latin1(b: &[u8]) -> String {
    b.iter().map(|&c| c as char).collect()
}

/// `_codecs.encode(str, encoding)`, which protocol-2 pickles from Python 3 use for `bytes`.
fn encode(s: &str, enc: &str) -> Option<Vec<u8>> {
    match enc.to_ascii_lowercase().replace('_', "-").as_str() {
        "latin1" | "latin-1" | "iso-8859-1" => {
            s.chars().map(|c| u8::try_from(c as u32).ok()).collect()
        }
        "utf8" | "utf-8" => Some(s.as_bytes().to_vec()),
        _ => None,
    }
}

/// Protocol 0 LONG: decimal text, to the same value LONG1 would give.
fn decimal(s: &str) -> Option<Value> {
    if let Ok(i) = s.parse::<i64>() {
        return Some(Value::Int(i));
    }
    let (neg, digits) = s.strip_prefix('-').map_or((false, s), |d| (true, d));
    if digits.is_empty() || !digits.bytes().all(|c| c.is_ascii_digit()) {
        return None;
    }
    // Magnitude, little-endian bytes: repeated multiply-by-10-and-add.
    let mut mag: Vec<u8> = vec![];
    for d in digits.bytes() {
        let mut carry = (d - b'0') as u32;
        for b in mag.iter_mut() {
            let x = *b as u32 * 10 + carry;
            *b = x as u8;
            carry = x >> 8;
        }
        if carry > 0 {
            mag.push(carry as u8);
        }
    }
    mag.push(0); // room for the sign bit
    if neg {
        let mut carry = 1u16;
        for b in mag.iter_mut() {
            let x = (!*b) as u16 + carry;
            *b = x as u8;
            carry = x >> 8;
        }
    }
    // Minimal two's complement, as Python's encoder writes it.
    while mag.len() > 1 {
        let (top, next) = (mag[mag.len() - 1], mag[mag.len() - 2]);
        if (top == 0 && next & 0x80 == 0) || (top == 0xff && next & 0x80 != 0) {
            mag.pop();
        } else {
            break;
        }
    }
    Some(long(&mag))
}

/// LONG1/LONG4: little-endian two's complement.
fn long(b: &[u8]) -> Value {
    if b.len() <= 8 {
        let fill = if b.last().is_some_and(|&x| x & 0x80 != 0) {
            0xff
        } else {
            0
        };
        let mut a = [fill; 8];
        a[..b.len()].copy_from_slice(b);
        Value::Int(i64::from_le_bytes(a))
    } else {
        Value::BigInt(b.to_vec())
    }
}

/// Protocol 0 STRING: a Python `repr` of a byte string (quoted, with backslash escapes).
fn unrepr(line: &[u8]) -> Result<Vec<u8>> {
    let line = line.strip_suffix(b"\r").unwrap_or(line);
    let q = *line.first().ok_or_else(|| err("empty STRING"))?;
    let body = match line.strip_suffix(&[q]) {
        Some(b) if (q == b'\'' || q == b'"') && line.len() >= 2 => &b[1..],
        _ => return Err(err("STRING not quoted")),
    };
    let mut out = Vec::with_capacity(body.len());
    let mut i = 0;
    while i < body.len() {
        let c = body[i];
        i += 1;
        if c != b'\\' {
            out.push(c);
            continue;
        }
        let e = *body
            .get(i)
            .ok_or_else(|| err("dangling backslash in STRING"))?;
        i += 1;
        match e {
            b'n' => out.push(b'\n'),
            b't' => out.push(b'\t'),
            b'r' => out.push(b'\r'),
            b'a' => out.push(7),
            b'b' => out.push(8),
            b'f' => out.push(12),
            b'v' => out.push(11),
            b'\\' | b'\'' | b'"' => out.push(e),
            b'\n' => {}
            b'x' => {
                let h = body.get(i..i + 2).ok_or_else(|| err("bad \\x escape"))?;
                let h = std::str::from_utf8(h)
                    .ok()
                    .and_then(|h| u8::from_str_radix(h, 16).ok());
                out.push(h.ok_or_else(|| err("bad \\x escape"))?);
                i += 2;
            }
            b'0'..=b'7' => {
                let mut v = (e - b'0') as u32;
                for _ in 0..2 {
                    match body.get(i) {
                        Some(&d @ b'0'..=b'7') => {
                            v = v * 8 + (d - b'0') as u32;
                            i += 1;
                        }
                        _ => break,
                    }
                }
                out.push(v as u8);
            }
            _ => out.extend([b'\\', e]),
        }
    }
    Ok(out)
}

/// Protocol 0 UNICODE: `raw-unicode-escape` (`\uXXXX`, `\UXXXXXXXX`, other bytes latin1).
fn raw_unicode_unescape(line: &[u8]) -> Result<String> {
    let line = line.strip_suffix(b"\r").unwrap_or(line);
    let mut out = String::with_capacity(line.len());
    let mut i = 0;
    while i < line.len() {
        let n = match (line[i], line.get(i + 1)) {
            (b'\\', Some(b'u')) => 4,
            (b'\\', Some(b'U')) => 8,
            (c, _) => {
                out.push(c as char);
                i += 1;
                continue;
            }
        };
        let hex = line
            .get(i + 2..i + 2 + n)
            .ok_or_else(|| err("bad \\u escape"))?;
        let c = std::str::from_utf8(hex)
            .ok()
            .and_then(|h| u32::from_str_radix(h, 16).ok())
            .and_then(char::from_u32)
            .ok_or_else(|| err("bad \\u escape"))?;
        out.push(c);
        i += 2 + n;
    }
    Ok(out)
}

// ---------------------------------------------------------------------------------------------
// Arrays

fn bad(msg: impl Into<String>) -> SmirkError {
    SmirkError::format("array", msg)
}

fn np_module(module: &str, sub: &str) -> bool {
    module
        .strip_prefix("numpy.core.")
        .or_else(|| module.strip_prefix("numpy._core."))
        == Some(sub)
}

/// Largest dense array built from a smaller representation (sparse matrix, broadcast view):
/// 2^26 elements, so corrupt shapes fail instead of exhausting memory.
const MAX_DENSE: usize = 1 << 26;

/// Whether `v` is one of the objects [`to_ndarray`] understands.
pub fn is_array_like(v: &Value) -> bool {
    let Some((m, n)) = v.as_object().and_then(|o| o.callable.global()) else {
        return false;
    };
    (np_module(m, "multiarray") && matches!(n, "_reconstruct" | "scalar"))
        || (np_module(m, "numeric") && n == "_frombuffer")
        || m.starts_with("chumpy")
        || (m.starts_with("scipy.sparse") && matches!(n, "csc_matrix" | "csr_matrix"))
        || (m == "torch._utils" && n.starts_with("_rebuild_"))
}

/// Converts a pickled array-holding object to an array (C order): numpy `ndarray` (numpy 1
/// `numpy.core` and numpy 2 `numpy._core` names, protocol 5 `_frombuffer`), numpy scalars,
/// chumpy `Ch` (its `x`), scipy CSC/CSR matrices (densified, float64) and torch tensors.
pub fn to_ndarray(v: &Value) -> Result<NdArray> {
    to_ndarray_with(v, &mut storage)
}

/// [`to_ndarray`], with torch tensor storages resolved by `storages` — for a torch archive,
/// whose tensors name their storage by a persistent id that only the archive can resolve.
pub(crate) fn to_ndarray_with(
    v: &Value,
    storages: &mut dyn FnMut(&Value) -> Result<ArrayData>,
) -> Result<NdArray> {
    let o = v.as_object().ok_or_else(|| bad("not an array object"))?;
    let Some((m, n)) = o.callable.global() else {
        return Err(bad("not an array object"));
    };
    match n {
        "_reconstruct" if np_module(m, "multiarray") => reconstruct(o),
        "scalar" if np_module(m, "multiarray") => {
            let a = args(o, 2)?;
            let dt = dtype(&a[0])?;
            let data = match dt.kind {
                'O' => ArrayData::Object(vec![a[1].clone()]),
                _ => decode(dt, &raw_bytes(&a[1])?, 1)?,
            };
            NdArray::new(vec![], data)
        }
        "_frombuffer" if np_module(m, "numeric") => {
            let a = args(o, 4)?;
            let (dt, shape) = (dtype(&a[1])?, dims(&a[2])?);
            let data = decode(dt, &raw_bytes(&a[0])?, count(&shape)?)?;
            match a[3].as_str() {
                Some("F") => NdArray::fortran_to_c(shape, data),
                _ => NdArray::new(shape, data),
            }
        }
        _ if m.starts_with("chumpy") => {
            let x = v
                .get("x")
                .ok_or_else(|| bad(format!("{m}.{n} without 'x'")))?;
            to_ndarray_with(x, storages)
        }
        "csc_matrix" | "csr_matrix" if m.starts_with("scipy.sparse") => {
            sparse(v, n == "csc_matrix")
        }
        "_rebuild_parameter" if m == "torch._utils" => to_ndarray_with(&args(o, 1)?[0], storages),
        "_rebuild_tensor_v2" | "_rebuild_tensor" if m == "torch._utils" => tensor(o, storages),
        _ => Err(bad(format!("unsupported object {m}.{n}"))),
    }
}

/// Every array-like entry of a dict with string keys (other entries are skipped).
pub fn arrays_in_dict(v: &Value) -> Result<BTreeMap<String, NdArray>> {
    let Value::Dict(items) = v else {
        return Err(bad("expected a dict at the top level"));
    };
    let mut out = BTreeMap::new();
    for (k, v) in items {
        if let (Some(k), true) = (k.as_str(), is_array_like(v)) {
            out.insert(k.to_owned(), to_ndarray(v).map_err(in_key(k))?);
        }
    }
    Ok(out)
}

/// The first `n` positional arguments of a call.
fn args(o: &Object, n: usize) -> Result<&[Value]> {
    match o.args.as_seq() {
        Some(a) if a.len() >= n => Ok(a),
        _ => Err(bad(format!("expected {n} arguments"))),
    }
}

fn raw_bytes(v: &Value) -> Result<Cow<'_, [u8]>> {
    v.bytes().ok_or_else(|| bad("array data is not bytes"))
}

fn dims(v: &Value) -> Result<Vec<usize>> {
    let s = v.as_seq().ok_or_else(|| bad("shape is not a tuple"))?;
    s.iter()
        .map(|d| {
            d.as_int()
                .and_then(|d| usize::try_from(d).ok())
                .ok_or_else(|| bad("bad shape"))
        })
        .collect()
}

fn count(shape: &[usize]) -> Result<usize> {
    shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or_else(|| bad("shape overflows"))
}

/// A pickled `numpy.dtype(code, align, copy)` with state `(version, byteorder, ...)`.
fn dtype(v: &Value) -> Result<Dtype> {
    let o = v
        .as_object()
        .filter(|o| o.callable.global() == Some(("numpy", "dtype")));
    let o = o.ok_or_else(|| bad("expected a numpy.dtype"))?;
    let code = args(o, 1)?[0]
        .as_str()
        .ok_or_else(|| bad("dtype code is not a str"))?;
    let order = o.state.as_ref().and_then(|s| s.as_seq()?.get(1)?.as_str());
    Dtype::parse(&format!("{}{code}", order.unwrap_or("|")))
}

/// `_reconstruct(ndarray, (0,), b'b')` + BUILD `(version, shape, dtype, fortran, data)`.
fn reconstruct(o: &Object) -> Result<NdArray> {
    let st = o
        .state
        .as_ref()
        .and_then(Value::as_seq)
        .ok_or_else(|| bad("ndarray without state"))?;
    let st = match st.len() {
        5 => &st[1..],
        4 => st,
        n => return Err(bad(format!("ndarray state has {n} fields"))),
    };
    let (shape, dt) = (dims(&st[0])?, dtype(&st[1])?);
    let fortran = st[2].as_int().ok_or_else(|| bad("bad fortran flag"))? != 0;
    let n = count(&shape)?;
    let data = if dt.kind == 'O' {
        let items = st[3]
            .as_seq()
            .ok_or_else(|| bad("object array data is not a list"))?;
        if items.len() != n {
            return Err(bad(format!("{} objects for {n} elements", items.len())));
        }
        ArrayData::Object(items.to_vec())
    } else {
        decode(dt, &raw_bytes(&st[3])?, n)?
    };
    if fortran {
        NdArray::fortran_to_c(shape, data)
    } else {
        NdArray::new(shape, data)
    }
}

/// A scipy compressed sparse matrix (state: data, indices, indptr, _shape) as a dense f64.
fn sparse(v: &Value, csc: bool) -> Result<NdArray> {
    let field = |k: &str| {
        v.get(k)
            .ok_or_else(|| bad(format!("sparse matrix without '{k}'")))
    };
    let data = to_ndarray(field("data")?)?.to_f64()?;
    let index = |k: &str| -> Result<Vec<usize>> {
        let a = to_ndarray(field(k)?)?.to_i64()?;
        a.into_iter()
            .map(|i| usize::try_from(i).map_err(|_| bad(format!("negative {k}"))))
            .collect()
    };
    let (indices, indptr) = (index("indices")?, index("indptr")?);
    let shape = dims(
        v.get("_shape")
            .or_else(|| v.get("shape"))
            .ok_or_else(|| bad("no _shape"))?,
    )?;
    let [rows, cols] = shape[..] else {
        return Err(bad("sparse shape is not 2-d"));
    };
    let (major, minor) = if csc { (cols, rows) } else { (rows, cols) };
    let ok = indptr.len() == major + 1
        && indptr.windows(2).all(|w| w[0] <= w[1])
        && indptr
            .last()
            .is_some_and(|&e| e <= data.len() && e <= indices.len());
    if !ok {
        return Err(bad("inconsistent sparse indptr"));
    }
    let n = count(&shape)
        .ok()
        .filter(|&n| n <= MAX_DENSE)
        .ok_or_else(|| bad("sparse matrix too large to densify"))?;
    let mut dense = vec![0.0; n];
    for j in 0..major {
        for k in indptr[j]..indptr[j + 1] {
            let i = indices[k];
            if i >= minor {
                return Err(bad(format!("sparse index {i} out of range {minor}")));
            }
            let at = if csc { i * cols + j } else { j * cols + i };
            dense[at] += data[k];
        }
    }
    NdArray::new(shape, ArrayData::F64(dense))
}

/// `torch._utils._rebuild_tensor_v2(storage, offset, size, stride, ...)`.
fn tensor(o: &Object, storages: &mut dyn FnMut(&Value) -> Result<ArrayData>) -> Result<NdArray> {
    let a = args(o, 4)?;
    let storage = storages(&a[0])?;
    let offset = a[1]
        .as_int()
        .and_then(|i| usize::try_from(i).ok())
        .ok_or_else(|| bad("offset"))?;
    let (shape, stride) = (dims(&a[2])?, dims(&a[3])?);
    if shape.len() != stride.len() {
        return Err(bad("tensor size and stride differ in length"));
    }
    let n = count(&shape)?;
    if n > 0 {
        let last = shape.iter().zip(&stride).try_fold(offset, |acc, (&d, &s)| {
            (d - 1).checked_mul(s).and_then(|x| acc.checked_add(x))
        });
        if last.is_none_or(|l| l >= storage.len()) {
            return Err(bad("tensor view exceeds its storage"));
        }
    }
    if n > storage.len() && n > MAX_DENSE {
        return Err(bad("broadcast tensor too large"));
    }
    let idx = strided_indices(&shape, &stride, offset);
    NdArray::new(shape, storage.gather(&idx))
}

/// A storage pickled by plain pickle: `torch.storage._load_from_bytes(torch.save(storage))`.
fn storage(v: &Value) -> Result<ArrayData> {
    let o = v
        .as_object()
        .filter(|o| o.callable.global() == Some(("torch.storage", "_load_from_bytes")));
    let o = o.ok_or_else(|| bad("tensor storage outside a torch archive"))?;
    let b = raw_bytes(&args(o, 1)?[0])?;
    if b.starts_with(b"PK") {
        zip_storage(&b)
    } else {
        legacy_storage(&b)
    }
}

/// Element type of a storage class such as `torch.FloatStorage`.
fn storage_dtype(v: &Value) -> Result<Dtype> {
    let name = match v.global() {
        Some(("torch", n)) => n,
        _ => return Err(bad("bad storage type")),
    };
    let code = match name {
        "FloatStorage" => "<f4",
        "DoubleStorage" => "<f8",
        "LongStorage" => "<i8",
        "IntStorage" => "<i4",
        "ShortStorage" => "<i2",
        "CharStorage" => "|i1",
        "ByteStorage" | "UntypedStorage" => "|u1",
        "BoolStorage" => "|b1",
        _ => return Err(bad(format!("unsupported storage torch.{name}"))),
    };
    Dtype::parse(code)
}

/// `('storage', type, key, location, numel, ...)` of a persistent id.
pub(crate) fn storage_id(v: &Value) -> Result<(Dtype, String, usize)> {
    let Value::PersistentId(t) = v else {
        return Err(bad("expected a storage persistent id"));
    };
    match t.as_seq() {
        Some([tag, ty, key, _loc, n, ..]) if tag.as_str() == Some("storage") => {
            let key = key.as_str().ok_or_else(|| bad("storage key"))?.to_owned();
            let n = n
                .as_int()
                .and_then(|n| usize::try_from(n).ok())
                .ok_or_else(|| bad("numel"))?;
            Ok((storage_dtype(ty)?, key, n))
        }
        _ => Err(bad("bad storage persistent id")),
    }
}

/// The pre-1.6 `torch.save` format: magic, protocol, sys info, object, keys, raw storages.
fn legacy_storage(b: &[u8]) -> Result<ArrayData> {
    const MAGIC: [u8; 10] = [0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19];
    let mut pos = 0;
    let mut next = || -> Result<Value> {
        let (v, n) = loads_prefix(&b[pos..])?;
        pos += n;
        Ok(v)
    };
    if next()? != Value::BigInt(MAGIC.to_vec()) {
        return Err(bad("not a torch.save stream"));
    }
    let _protocol = next()?;
    if next()?.get("little_endian") != Some(&Value::Bool(true)) {
        return Err(bad("big-endian torch storage"));
    }
    let (dt, key, _) = storage_id(&next()?)?;
    let keys = next()?;
    let keys = keys.as_seq().ok_or_else(|| bad("storage key list"))?;
    let mut r = Reader { b, pos };
    for k in keys {
        let n = r.len8()?;
        let raw = r.take(n.checked_mul(dt.size).ok_or_else(|| bad("storage size"))?)?;
        if k.as_str() == Some(key.as_str()) {
            return decode(dt, raw, n);
        }
    }
    Err(bad(format!("storage {key} not in the stream")))
}

/// The zip `torch.save` format: `<name>/data.pkl` whose root is a storage persistent id,
/// with the raw little-endian elements in `<name>/data/<key>`.
fn zip_storage(b: &[u8]) -> Result<ArrayData> {
    let zerr = |e: zip::result::ZipError| bad(format!("torch archive: {e}"));
    let mut z = zip::ZipArchive::new(std::io::Cursor::new(b)).map_err(zerr)?;
    let pkl = z
        .file_names()
        .flatten()
        .find(|n| n.ends_with("data.pkl"))
        .map(|n| n.into_owned());
    let pkl = pkl.ok_or_else(|| bad("torch archive without data.pkl"))?;
    let prefix = &pkl[..pkl.len() - "data.pkl".len()];
    let mut read = |name: &str| -> Result<Vec<u8>> {
        let mut f = z.by_name(name).map_err(zerr)?;
        let mut out = Vec::new();
        f.read_to_end(&mut out)
            .map_err(|e| bad(format!("torch archive: {e}")))?;
        Ok(out)
    };
    let (dt, key, n) = storage_id(&loads(&read(&pkl)?)?)?;
    let raw = read(&format!("{prefix}data/{key}"))?;
    let need = n
        .checked_mul(dt.size)
        .filter(|&s| s <= raw.len())
        .ok_or_else(|| bad("short storage"))?;
    decode(dt, &raw[..need], n)
}

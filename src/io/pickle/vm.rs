//! The pickle virtual machine: opcodes read off the bytes into an arena of nodes.

use super::*;

#[derive(Default)]
pub(crate) struct Reader<'a> {
    pub(crate) b: &'a [u8],
    pub(crate) pos: usize,
}

impl<'a> Reader<'a> {
    pub(crate) fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.b.len());
        let end = end.ok_or_else(|| err(format!("truncated: {n} bytes wanted at {}", self.pos)))?;
        let s = &self.b[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    pub(crate) fn arr<const N: usize>(&mut self) -> Result<[u8; N]> {
        Ok(self.take(N)?.try_into().expect("take returns N bytes"))
    }
    pub(crate) fn u8(&mut self) -> Result<u8> {
        Ok(self.arr::<1>()?[0])
    }
    pub(crate) fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(self.arr()?))
    }
    pub(crate) fn len8(&mut self) -> Result<usize> {
        usize::try_from(u64::from_le_bytes(self.arr()?)).map_err(|_| err("length overflow"))
    }
    pub(crate) fn len4_signed(&mut self) -> Result<usize> {
        usize::try_from(i32::from_le_bytes(self.arr()?)).map_err(|_| err("negative length"))
    }
    /// A text argument up to (not including) the next newline.
    pub(crate) fn line(&mut self) -> Result<&'a [u8]> {
        let rest = &self.b[self.pos..];
        let n = rest
            .iter()
            .position(|&c| c == b'\n')
            .ok_or_else(|| err("truncated line"))?;
        self.pos += n + 1;
        Ok(&rest[..n])
    }
    pub(crate) fn line_str(&mut self) -> Result<&'a str> {
        let l = self.line()?;
        std::str::from_utf8(l)
            .map(|s| s.trim_end_matches('\r'))
            .map_err(|_| err("bad text"))
    }
}

/// Arena node: containers refer to other nodes by index so that BUILD/APPEND/SETITEM after a
/// memo PUT are seen by later GETs (Python's memo aliases objects).
#[derive(Clone)]
pub(crate) enum Node {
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
pub(crate) struct Vm<'a> {
    pub(crate) r: Reader<'a>,
    pub(crate) nodes: Vec<Node>,
    /// How many places refer to each node: the last one may move its value out.
    pub(crate) refs: Vec<u32>,
    pub(crate) stack: Vec<usize>,
    pub(crate) marks: Vec<usize>,
    pub(crate) memo: HashMap<u64, usize>,
    /// Bytes of container slots and copied data built so far, and the most allowed
    /// ([`budget`]): what stops a few bytes of opcodes from doubling a dict with BUILD or
    /// copying one `bytes` a thousand times.
    pub(crate) spent: usize,
    pub(crate) budget: usize,
}

/// What a pickle of `len` bytes may build: 32 bytes a byte and 16 MiB more. An honest pickle
/// spends about 8 a byte: each value it pushes (an opcode of a byte or more) lands in a
/// container slot of 8 bytes, perhaps twice (a list made a set), and its data is read once.
pub(crate) fn budget(len: usize) -> usize {
    len.saturating_mul(32).saturating_add(16 << 20)
}

impl Vm<'_> {
    pub(crate) fn node(&mut self, n: Node) -> usize {
        if let Node::Leaf(Value::Str(s)) = &n {
            self.spend(s.len());
        } else if let Node::Leaf(Value::Bytes(b) | Value::BigInt(b)) = &n {
            self.spend(b.len());
        }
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
    pub(crate) fn spend(&mut self, bytes: usize) {
        self.spent = self.spent.saturating_add(bytes);
    }
    pub(crate) fn uses(&mut self, ids: &[usize]) {
        self.spend(ids.len().saturating_mul(8));
        for &i in ids {
            self.refs[i] = self.refs[i].saturating_add(1);
        }
    }
    pub(crate) fn push(&mut self, n: Node) {
        let id = self.node(n);
        self.stack.push(id);
    }
    pub(crate) fn leaf(&mut self, v: Value) {
        self.push(Node::Leaf(v));
    }
    pub(crate) fn floor(&self) -> usize {
        self.marks.last().copied().unwrap_or(0)
    }
    pub(crate) fn pop(&mut self) -> Result<usize> {
        if self.stack.len() <= self.floor() {
            return Err(err(format!("stack underflow at {}", self.r.pos)));
        }
        Ok(self.stack.pop().expect("checked above"))
    }
    pub(crate) fn top(&self) -> Result<usize> {
        match self.stack.last() {
            Some(&t) if self.stack.len() > self.floor() => Ok(t),
            _ => Err(err(format!("stack underflow at {}", self.r.pos))),
        }
    }
    /// Everything pushed since the last MARK, which is removed.
    pub(crate) fn pop_mark(&mut self) -> Result<Vec<usize>> {
        let m = self
            .marks
            .pop()
            .ok_or_else(|| err(format!("no MARK at {}", self.r.pos)))?;
        Ok(self.stack.split_off(m))
    }
    pub(crate) fn pairs(items: Vec<usize>) -> Result<Vec<(usize, usize)>> {
        if !items.len().is_multiple_of(2) {
            return Err(err("odd number of dict items"));
        }
        Ok(items.chunks(2).map(|c| (c[0], c[1])).collect())
    }
    pub(crate) fn leaf_ref(&self, id: usize) -> Option<&Value> {
        match &self.nodes[id] {
            Node::Leaf(v) => Some(v),
            _ => None,
        }
    }
    pub(crate) fn str_at(&self, id: usize) -> Option<&str> {
        self.leaf_ref(id).and_then(Value::as_str)
    }
    pub(crate) fn memo_get(&mut self, k: u64) -> Result<()> {
        let id = *self
            .memo
            .get(&k)
            .ok_or_else(|| err(format!("memo key {k} missing")))?;
        self.stack.push(id);
        Ok(())
    }
    pub(crate) fn memo_put(&mut self, k: u64) -> Result<()> {
        let t = self.top()?;
        self.memo.insert(k, t);
        Ok(())
    }
    pub(crate) fn global(&mut self, module: &str, name: &str) {
        let g = Value::Global {
            module: module.into(),
            name: name.into(),
        };
        self.leaf(g);
    }
    pub(crate) fn obj(callable: usize, args: usize, kwargs: Option<usize>) -> Node {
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
    pub(crate) fn reduce(&mut self, callable: usize, args: usize) -> Node {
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

    pub(crate) fn build(&mut self, target: usize, state: usize) -> Result<()> {
        let dict_state = match &self.nodes[state] {
            Node::Dict(kv) => Some(kv.clone()),
            _ => None,
        };
        let added = dict_state.as_ref().map_or(0, Vec::len);
        match &mut self.nodes[target] {
            Node::Obj { state: s, .. } => *s = Some(state),
            Node::Dict(kv) => kv.extend(dict_state.ok_or_else(|| err("BUILD on dict"))?),
            _ => return Err(err(format!("BUILD on a non-object at {}", self.r.pos))),
        }
        self.spend(added.saturating_mul(16));
        self.uses(&[state]);
        Ok(())
    }

    pub(crate) fn append(&mut self, target: usize, items: Vec<usize>) -> Result<()> {
        match &mut self.nodes[target] {
            Node::List(v) | Node::Obj { list: v, .. } => v.extend(&items),
            _ => return Err(err(format!("APPEND to a non-list at {}", self.r.pos))),
        }
        self.uses(&items);
        Ok(())
    }

    pub(crate) fn set_items(&mut self, target: usize, items: Vec<usize>) -> Result<()> {
        let pairs = Self::pairs(items.clone())?;
        match &mut self.nodes[target] {
            Node::Dict(kv) | Node::Obj { dict: kv, .. } => kv.extend(pairs),
            _ => return Err(err(format!("SETITEM on a non-dict at {}", self.r.pos))),
        }
        self.uses(&items);
        Ok(())
    }

    pub(crate) fn add_items(&mut self, target: usize, items: Vec<usize>) -> Result<()> {
        match &mut self.nodes[target] {
            Node::Set(v) => v.extend(&items),
            _ => return Err(err(format!("ADDITEMS on a non-set at {}", self.r.pos))),
        }
        self.uses(&items);
        Ok(())
    }

    /// Runs opcodes up to STOP; returns the node left on top.
    pub(crate) fn run(&mut self) -> Result<usize> {
        loop {
            let at = self.r.pos;
            if self.spent > self.budget {
                return Err(err(format!(
                    "{} bytes of opcodes build over {} MiB (at {at}): refused as a pickle bomb",
                    self.r.b.len(),
                    self.budget >> 20
                )));
            }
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
                    if s.len() > MAX_DIGITS {
                        return Err(err(format!(
                            "LONG of {} digits at {at} (more than {MAX_DIGITS}, Python's own limit)",
                            s.len()
                        )));
                    }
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

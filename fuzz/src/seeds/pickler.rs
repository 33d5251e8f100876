//! Just enough of a pickle writer (protocol 2, as Python 2 and `torch.save` write it) to make
//! small seeds: numpy arrays, dicts of them, torch state dicts; and an opcode walker that
//! finds where the items of a pickled dict end, to cut a real pickle down to its first items.

use smirk::io::{ArrayData, NdArray};

pub struct Pickler(pub Vec<u8>);

/// A tensor of a state dict: key, storage class, storage elements, offset, size, stride.
pub type Tensor<'a> = (&'a str, &'a str, usize, usize, &'a [usize], &'a [usize]);

impl Pickler {
    pub fn new() -> Self {
        Pickler(vec![0x80, 2])
    }
    pub fn op(&mut self, b: &[u8]) -> &mut Self {
        self.0.extend_from_slice(b);
        self
    }
    pub fn global(&mut self, module: &str, name: &str) -> &mut Self {
        self.op(format!("c{module}\n{name}\n").as_bytes())
    }
    /// A `str` (BINUNICODE).
    pub fn str(&mut self, s: &str) -> &mut Self {
        self.op(b"X")
            .op(&(s.len() as u32).to_le_bytes())
            .op(s.as_bytes())
    }
    /// A Python 2 byte string (SHORT_BINSTRING or BINSTRING).
    pub fn bytes2(&mut self, b: &[u8]) -> &mut Self {
        match u8::try_from(b.len()) {
            Ok(n) => self.op(&[b'U', n]),
            Err(_) => self.op(b"T").op(&(b.len() as u32).to_le_bytes()),
        }
        .op(b)
    }
    pub fn int(&mut self, i: i64) -> &mut Self {
        match (u8::try_from(i), u16::try_from(i), i32::try_from(i)) {
            (Ok(b), _, _) => self.op(&[b'K', b]),
            (_, Ok(w), _) => self.op(b"M").op(&w.to_le_bytes()),
            (_, _, Ok(d)) => self.op(b"J").op(&d.to_le_bytes()),
            _ => self.op(format!("L{i}L\n").as_bytes()),
        }
    }
    pub fn ints(&mut self, v: &[usize]) -> &mut Self {
        self.op(b"(");
        for &d in v {
            self.int(d as i64);
        }
        self.op(b"t")
    }
    /// `numpy.core.multiarray._reconstruct(ndarray, (0,), 'b')` with its BUILD state.
    pub fn ndarray(&mut self, a: &NdArray) -> &mut Self {
        let (code, raw) = raw(&a.data);
        self.global("numpy.core.multiarray", "_reconstruct")
            .global("numpy", "ndarray")
            .op(b"K\x00\x85")
            .bytes2(b"b")
            .op(b"\x87R(K\x01")
            .ints(&a.shape)
            .global("numpy", "dtype")
            .bytes2(&code.as_bytes()[1..])
            .op(b"K\x00K\x01\x87R(K\x03")
            .bytes2(&code.as_bytes()[..1])
            .op(b"NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00tb\x89")
            .bytes2(&raw)
            .op(b"tb")
    }
    /// A dict of arrays, as `pickle.dump(dict, f, 2)` writes it.
    pub fn array_dict(arrays: &[(&str, &NdArray)]) -> Vec<u8> {
        let mut p = Pickler::new();
        p.op(b"}(");
        for (k, a) in arrays {
            p.bytes2(k.as_bytes()).ndarray(a);
        }
        p.op(b"u.");
        p.0
    }
    /// A state dict as `torch.save` pickles it: tensors naming their storage `archive/data/<i>`.
    pub fn state_dict(tensors: &[Tensor]) -> Vec<u8> {
        let mut p = Pickler::new();
        p.global("collections", "OrderedDict").op(b")R(");
        for (i, (key, storage, numel, offset, size, stride)) in tensors.iter().enumerate() {
            p.str(key)
                .global("torch._utils", "_rebuild_tensor_v2")
                .op(b"((")
                .str("storage")
                .global("torch", storage)
                .str(&i.to_string())
                .str("cpu")
                .int(*numel as i64)
                .op(b"tQ")
                .int(*offset as i64)
                .ints(size)
                .ints(stride)
                .op(b"\x89")
                .global("collections", "OrderedDict")
                .op(b")RtR");
        }
        p.op(b"u.");
        p.0
    }
}

/// The numpy type code and little-endian bytes of numeric data.
pub fn raw(d: &ArrayData) -> (&'static str, Vec<u8>) {
    macro_rules! le {
        ($v:expr, $code:literal) => {
            ($code, $v.iter().flat_map(|x| x.to_le_bytes()).collect())
        };
    }
    match d {
        ArrayData::F32(v) => le!(v, "<f4"),
        ArrayData::F64(v) => le!(v, "<f8"),
        ArrayData::I8(v) => le!(v, "|i1"),
        ArrayData::I16(v) => le!(v, "<i2"),
        ArrayData::I32(v) => le!(v, "<i4"),
        ArrayData::I64(v) => le!(v, "<i8"),
        ArrayData::U8(v) => ("|u1", v.clone()),
        ArrayData::U16(v) => le!(v, "<u2"),
        ArrayData::U32(v) => le!(v, "<u4"),
        ArrayData::U64(v) => le!(v, "<u8"),
        ArrayData::Bool(v) => ("|b1", v.iter().map(|&b| b as u8).collect()),
        ArrayData::Object(_) | ArrayData::Str(_) => ("|u1", vec![]),
    }
}

/// Opcode argument sizes of protocols 0–5: `Some(n)` fixed, `None` for a text line, with
/// the variable-length ones handled in [`item_ends`].
fn arg_len(op: u8, b: &[u8]) -> Option<usize> {
    let u32_at = |k: usize| {
        b.get(k..k + 4)
            .map(|s| u32::from_le_bytes(s.try_into().unwrap()))
    };
    Some(match op {
        b'J' | b'j' | b'r' => 4,
        b'K' | b'h' | b'q' | 0x80 => 1,
        b'M' => 2,
        b'G' | 0x95 => 8,
        b'U' | b'C' | 0x8c | 0x8a => 1 + *b.first()? as usize,
        b'T' | b'X' | b'B' | 0x8b => 4 + u32_at(0)? as usize,
        0x8d | 0x8e | 0x96 => 8 + u64::from_le_bytes(b.get(..8)?.try_into().ok()?) as usize,
        b'F' | b'I' | b'L' | b'S' | b'V' | b'P' | b'g' | b'p' => {
            b.iter().position(|&c| c == b'\n')? + 1
        }
        b'c' | b'i' => {
            let first = b.iter().position(|&c| c == b'\n')? + 1;
            first + b[first..].iter().position(|&c| c == b'\n')? + 1
        }
        _ => 0,
    })
}

/// Offsets just past each complete item of the top-level dict of a pickle whose items sit
/// under one MARK (`}(` ... `u`, or `OrderedDict()` then `(` ... `u`): where the value of
/// an item (a REDUCE or BUILD) ends at the dict's mark depth, after any memo PUT.
pub fn item_ends(b: &[u8]) -> Vec<usize> {
    let (mut pos, mut depth, mut out) = (0usize, 0i32, vec![]);
    while pos < b.len() {
        let op = b[pos];
        let Some(n) = arg_len(op, &b[pos + 1..]) else {
            break;
        };
        pos += 1 + n;
        match op {
            b'(' => depth += 1,
            b't' | b'l' | b'd' | b'u' | b'e' | 0x90 | 0x91 | b'1' | b'o' | b'i' => depth -= 1,
            b'.' => break,
            _ => {}
        }
        if depth == 1 && matches!(op, b'R' | b'b') {
            let mut end = pos;
            while let Some(&p @ (b'q' | b'r' | 0x94)) = b.get(end) {
                end += 1 + arg_len(p, &b[end + 1..]).unwrap_or(0);
            }
            // A complete item is followed by the next key or by SETITEMS.
            if matches!(
                b.get(end),
                Some(b'X' | b'U' | b'T' | b'S' | b'V' | b'u' | 0x8c)
            ) {
                out.push(end);
            }
        }
    }
    out
}

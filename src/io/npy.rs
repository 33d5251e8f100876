//! NumPy `.npy` (format 1.0/2.0/3.0) and `.npz` reading, and `.npy`/`.npz` writing.
//!
//! Hand-written rather than `npyz`: npyz 0.9 cannot read `dtype=object` arrays (it reports
//! them as pickled and stops), which SMIRK's `landmark_embedding.npy` and
//! `FLAME_masks_triangles.npy` are; it leaves Fortran-order data in storage order; and its
//! `npz` feature pulls a second, older `zip` (0.6). The format itself is a small header.

use std::collections::BTreeMap;
use std::io::{Cursor, Read, Write};

use super::dtype::{Dtype, decode};
use super::pickle::{loads, to_ndarray};
use super::{ArrayData, NdArray};
use crate::error::{Result, SmirkError};

fn bad(msg: impl Into<String>) -> SmirkError {
    SmirkError::format("npy", msg)
}

/// The Python literals a `.npy` header uses.
#[derive(Debug, PartialEq)]
enum Lit {
    Str(String),
    Int(i64),
    Bool(bool),
    None,
    Seq(Vec<Lit>),
    Dict(Vec<(Lit, Lit)>),
}

struct LitParser<'a> {
    s: &'a [u8],
    pos: usize,
}

impl LitParser<'_> {
    fn skip_ws(&mut self) {
        while self
            .s
            .get(self.pos)
            .is_some_and(|c| c.is_ascii_whitespace())
        {
            self.pos += 1;
        }
    }
    fn peek(&mut self) -> Option<u8> {
        self.skip_ws();
        self.s.get(self.pos).copied()
    }
    fn eat(&mut self, c: u8) -> bool {
        let ok = self.peek() == Some(c);
        self.pos += ok as usize;
        ok
    }
    /// Items up to `close`, each parsed by `item`, separated by commas (trailing allowed).
    fn items<T>(
        &mut self,
        close: u8,
        d: usize,
        item: impl Fn(&mut Self, usize) -> Result<T>,
    ) -> Result<Vec<T>> {
        let mut out = vec![];
        while !self.eat(close) {
            out.push(item(self, d)?);
            if !self.eat(b',') && self.peek() != Some(close) {
                return Err(bad("bad header"));
            }
        }
        Ok(out)
    }
    fn lit(&mut self, depth: usize) -> Result<Lit> {
        if depth > 16 {
            return Err(bad("header nested too deep"));
        }
        let d = depth + 1;
        match self.peek().ok_or_else(|| bad("truncated header"))? {
            b'{' => {
                self.pos += 1;
                let pairs = self.items(b'}', d, |p, d| {
                    let k = p.lit(d)?;
                    if !p.eat(b':') {
                        return Err(bad("bad header dict"));
                    }
                    Ok((k, p.lit(d)?))
                })?;
                Ok(Lit::Dict(pairs))
            }
            c @ (b'(' | b'[') => {
                self.pos += 1;
                let close = if c == b'(' { b')' } else { b']' };
                Ok(Lit::Seq(self.items(close, d, |p, d| p.lit(d))?))
            }
            q @ (b'\'' | b'"') => {
                let start = self.pos + 1;
                let len = self.s[start..]
                    .iter()
                    .position(|&c| c == q)
                    .ok_or_else(|| bad("bad header str"))?;
                self.pos = start + len + 1;
                let s = std::str::from_utf8(&self.s[start..start + len])
                    .map_err(|_| bad("bad header str"))?;
                Ok(Lit::Str(s.to_owned()))
            }
            _ => {
                let start = self.pos;
                while self
                    .s
                    .get(self.pos)
                    .is_some_and(|c| c.is_ascii_alphanumeric() || *c == b'-')
                {
                    self.pos += 1;
                }
                match std::str::from_utf8(&self.s[start..self.pos]).unwrap_or("") {
                    "True" => Ok(Lit::Bool(true)),
                    "False" => Ok(Lit::Bool(false)),
                    "None" => Ok(Lit::None),
                    t => t
                        .trim_end_matches('L')
                        .parse()
                        .map(Lit::Int)
                        .map_err(|_| bad(format!("bad header token {t:?}"))),
                }
            }
        }
    }
}

/// Reads one `.npy` file. Fortran-order data is returned in C order; object arrays are
/// rebuilt from their pickle payload (without running code).
pub fn read_npy(bytes: &[u8]) -> Result<NdArray> {
    let rest = bytes
        .strip_prefix(b"\x93NUMPY")
        .ok_or_else(|| bad("not a .npy file (bad magic)"))?;
    let (major, rest) = rest
        .split_first()
        .and_then(|(&m, r)| Some((m, r.get(1..)?)))
        .ok_or_else(|| bad("truncated"))?;
    let (hlen, rest) = match major {
        1 => (
            rest.get(..2)
                .map(|b| u16::from_le_bytes([b[0], b[1]]) as usize),
            rest.get(2..),
        ),
        2 | 3 => (
            rest.get(..4)
                .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize),
            rest.get(4..),
        ),
        v => return Err(bad(format!("unsupported .npy version {v}"))),
    };
    let (hlen, rest) = hlen.zip(rest).ok_or_else(|| bad("truncated header"))?;
    let header = rest.get(..hlen).ok_or_else(|| bad("truncated header"))?;
    let data = &rest[hlen..];
    let Lit::Dict(h) = (LitParser { s: header, pos: 0 }).lit(0)? else {
        return Err(bad("header is not a dict"));
    };
    let field = |k: &str| {
        h.iter()
            .find(|(key, _)| *key == Lit::Str(k.into()))
            .map(|(_, v)| v)
            .ok_or_else(|| bad(format!("header without '{k}'")))
    };
    let Lit::Str(descr) = field("descr")? else {
        return Err(bad("structured dtypes are not supported"));
    };
    let Lit::Bool(fortran) = *field("fortran_order")? else {
        return Err(bad("bad fortran_order"));
    };
    let Lit::Seq(dims) = field("shape")? else {
        return Err(bad("bad shape"));
    };
    let shape = dims
        .iter()
        .map(|d| match d {
            Lit::Int(i) => usize::try_from(*i).map_err(|_| bad("negative dimension")),
            _ => Err(bad("bad shape")),
        })
        .collect::<Result<Vec<_>>>()?;
    let dt = Dtype::parse(descr)?;
    let n = shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or_else(|| bad("shape overflows"))?;
    if dt.kind == 'O' {
        let a = to_ndarray(&loads(data)?)?;
        if a.shape != shape {
            return Err(SmirkError::shape(
                "npy object array",
                format!("{shape:?}"),
                format!("{:?}", a.shape),
            ));
        }
        return Ok(a);
    }
    let need = n.checked_mul(dt.size).filter(|&s| s <= data.len());
    let need = need.ok_or_else(|| {
        bad(format!(
            "truncated data: {} bytes for {n} elements of {descr}",
            data.len()
        ))
    })?;
    let data = decode(dt, &data[..need], n)?;
    if fortran {
        NdArray::fortran_to_c(shape, data)
    } else {
        NdArray::new(shape, data)
    }
}

/// Whether `bytes` is a zip archive (`.npz`, torch zip checkpoints).
pub fn is_zip(bytes: &[u8]) -> bool {
    bytes.starts_with(b"PK\x03\x04") || bytes.starts_with(b"PK\x05\x06")
}

/// Reads every `<name>.npy` of an `.npz` (stored or deflated), keyed by `<name>`.
pub fn read_npz(bytes: &[u8]) -> Result<BTreeMap<String, NdArray>> {
    let zerr = |e: zip::result::ZipError| SmirkError::format("npz", e.to_string());
    let mut z = zip::ZipArchive::new(Cursor::new(bytes)).map_err(zerr)?;
    let mut out = BTreeMap::new();
    for i in 0..z.len() {
        let mut f = z.by_index(i).map_err(zerr)?;
        let name = f.name().map_err(zerr)?.into_owned();
        let Some(key) = name.strip_suffix(".npy") else {
            continue;
        };
        // The size in the zip's directory is a claim: reserve no more than the archive holds.
        let mut buf = Vec::with_capacity(f.size().min(bytes.len() as u64) as usize);
        f.read_to_end(&mut buf)
            .map_err(|e| SmirkError::format("npz", format!("{name}: {e}")))?;
        let a = read_npy(&buf).map_err(super::in_key(key))?;
        out.insert(key.to_owned(), a);
    }
    Ok(out)
}

/// Writes one array as `.npy` (format 1.0, or 2.0 for huge headers), little-endian C order.
/// Strings are written as `<U…` of the longest string's length.
pub fn write_npy(a: &NdArray) -> Result<Vec<u8>> {
    let str_width = match &a.data {
        ArrayData::Str(v) => v
            .iter()
            .map(|s| s.chars().count())
            .max()
            .unwrap_or(0)
            .max(1),
        _ => 0,
    };
    let str_descr = format!("<U{str_width}");
    let descr = match &a.data {
        ArrayData::Str(_) => str_descr.as_str(),
        ArrayData::F32(_) => "<f4",
        ArrayData::F64(_) => "<f8",
        ArrayData::I8(_) => "|i1",
        ArrayData::I16(_) => "<i2",
        ArrayData::I32(_) => "<i4",
        ArrayData::I64(_) => "<i8",
        ArrayData::U8(_) => "|u1",
        ArrayData::U16(_) => "<u2",
        ArrayData::U32(_) => "<u4",
        ArrayData::U64(_) => "<u8",
        ArrayData::Bool(_) => "|b1",
        ArrayData::Object(_) => {
            return Err(SmirkError::Invalid("cannot write object arrays".into()));
        }
    };
    if a.shape.iter().product::<usize>() != a.len() {
        return Err(SmirkError::shape(
            "npy",
            format!("{:?}", a.shape),
            format!("{} elements", a.len()),
        ));
    }
    let dims: Vec<String> = a.shape.iter().map(|d| d.to_string()).collect();
    let shape = match dims.len() {
        1 => format!("({},)", dims[0]),
        _ => format!("({})", dims.join(", ")),
    };
    let mut header = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}");
    let v1 = header.len() + 11 <= 65535;
    let pre = if v1 { 10 } else { 12 };
    header.push_str(&" ".repeat((64 - (pre + header.len() + 1) % 64) % 64));
    header.push('\n');
    let mut out = b"\x93NUMPY".to_vec();
    if v1 {
        out.extend([1, 0]);
        out.extend((header.len() as u16).to_le_bytes());
    } else {
        out.extend([2, 0]);
        out.extend((header.len() as u32).to_le_bytes());
    }
    out.extend(header.as_bytes());
    macro_rules! le {
        ($($var:ident),*) => {
            match &a.data {
                $(ArrayData::$var(v) => out.extend(v.iter().flat_map(|x| x.to_le_bytes())),)*
                ArrayData::Bool(v) => out.extend(v.iter().map(|&b| b as u8)),
                ArrayData::Object(_) => unreachable!("rejected above"),
                ArrayData::Str(v) => {
                    for s in v {
                        let n = s.chars().count();
                        out.extend(s.chars().flat_map(|c| (c as u32).to_le_bytes()));
                        out.extend(std::iter::repeat_n(0u8, 4 * (str_width - n)));
                    }
                }
            }
        };
    }
    le!(F32, F64, I8, I16, I32, I64, U8, U16, U32, U64);
    Ok(out)
}

/// Writes arrays as an uncompressed `.npz` that `numpy.load` reads (`<name>.npy` entries).
pub fn write_npz(arrays: &[(&str, &NdArray)]) -> Result<Vec<u8>> {
    let zerr = |e: zip::result::ZipError| SmirkError::format("npz", e.to_string());
    let mut z = zip::ZipWriter::new(Cursor::new(Vec::new()));
    for (name, a) in arrays {
        let npy = write_npy(a)?;
        let opts = zip::write::SimpleFileOptions::default()
            .compression_method(zip::CompressionMethod::Stored)
            .last_modified_time(zip::DateTime::DEFAULT)
            .large_file(npy.len() as u64 >= u32::MAX as u64);
        z.start_file(format!("{name}.npy"), opts).map_err(zerr)?;
        z.write_all(&npy)
            .map_err(|e| SmirkError::format("npz", e.to_string()))?;
    }
    Ok(z.finish().map_err(zerr)?.into_inner())
}

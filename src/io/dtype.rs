//! NumPy element types (`<f8`, `|b1`, `|O`, …) and decoding raw bytes of one into an
//! [`ArrayData`]: shared by the `.npy` reader and the pickle VM's `numpy` reconstruction.

use super::ArrayData;
use crate::error::{Result, SmirkError};

fn bad(msg: impl Into<String>) -> SmirkError {
    SmirkError::format("npy", msg)
}

/// An element type: NumPy kind (`f`, `i`, `u`, `b`, `O`, `U`, `S`), size in bytes (4 per
/// character for `U`), byte order.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Dtype {
    pub kind: char,
    pub size: usize,
    pub big_endian: bool,
}

impl Dtype {
    /// Parses a type string such as `<f8`, `|b1`, `|O` (the last order mark wins).
    pub fn parse(s: &str) -> Result<Dtype> {
        let code = s.trim_start_matches(['<', '>', '|', '=']);
        let big_endian = s[..s.len() - code.len()].ends_with('>');
        let mut chars = code.chars();
        let kind = chars
            .next()
            .ok_or_else(|| bad(format!("empty dtype {s:?}")))?;
        let size: usize = match chars.as_str() {
            "" if kind == 'O' => 8,
            n => n
                .parse()
                .map_err(|_| bad(format!("unsupported dtype {s:?}")))?,
        };
        // `<U7` counts characters of 4 bytes (UTF-32).
        let size = if kind == 'U' {
            size.checked_mul(4)
                .ok_or_else(|| bad(format!("unsupported dtype {s:?}")))?
        } else {
            size
        };
        let ok = match kind {
            'f' => matches!(size, 4 | 8),
            'i' | 'u' => matches!(size, 1 | 2 | 4 | 8),
            'b' => size == 1,
            'O' => size == 8,
            'U' | 'S' => size >= 1,
            _ => false,
        };
        if !ok {
            return Err(bad(format!("unsupported dtype {s:?}")));
        }
        Ok(Dtype {
            kind,
            size,
            big_endian,
        })
    }
}

/// Decodes `n` elements of `dt` from exactly `n * size` raw bytes.
pub(crate) fn decode(dt: Dtype, raw: &[u8], n: usize) -> Result<ArrayData> {
    if n.checked_mul(dt.size) != Some(raw.len()) {
        return Err(bad(format!(
            "{} bytes of data for {n} elements of {} bytes",
            raw.len(),
            dt.size
        )));
    }
    macro_rules! num {
        ($var:ident, $t:ty) => {
            ArrayData::$var(
                raw.chunks_exact(dt.size)
                    .map(|c| {
                        let a = c.try_into().expect("chunk of the type's size");
                        if dt.big_endian {
                            <$t>::from_be_bytes(a)
                        } else {
                            <$t>::from_le_bytes(a)
                        }
                    })
                    .collect(),
            )
        };
    }
    Ok(match (dt.kind, dt.size) {
        ('f', 4) => num!(F32, f32),
        ('f', 8) => num!(F64, f64),
        ('i', 1) => num!(I8, i8),
        ('i', 2) => num!(I16, i16),
        ('i', 4) => num!(I32, i32),
        ('i', 8) => num!(I64, i64),
        ('u', 1) => ArrayData::U8(raw.to_vec()),
        ('u', 2) => num!(U16, u16),
        ('u', 4) => num!(U32, u32),
        ('u', 8) => num!(U64, u64),
        ('b', 1) => ArrayData::Bool(raw.iter().map(|&b| b != 0).collect()),
        ('U', _) => ArrayData::Str(
            raw.chunks_exact(dt.size)
                .map(|c| {
                    let units = c.chunks_exact(4).map(|u| {
                        let a = [u[0], u[1], u[2], u[3]];
                        if dt.big_endian {
                            u32::from_be_bytes(a)
                        } else {
                            u32::from_le_bytes(a)
                        }
                    });
                    let mut s = units
                        .map(|u| {
                            char::from_u32(u)
                                .ok_or_else(|| bad(format!("invalid code point {u:#x} in string")))
                        })
                        .collect::<Result<String>>()?;
                    s.truncate(s.trim_end_matches('\0').len());
                    Ok(s)
                })
                .collect::<Result<_>>()?,
        ),
        ('S', _) => ArrayData::Str(
            raw.chunks_exact(dt.size)
                .map(|c| {
                    let end = c.iter().rposition(|&b| b != 0).map_or(0, |k| k + 1);
                    String::from_utf8(c[..end].to_vec())
                        .map_err(|_| bad("byte string that is not UTF-8"))
                })
                .collect::<Result<_>>()?,
        ),
        _ => return Err(bad(format!("cannot decode dtype {dt:?} from bytes"))),
    })
}

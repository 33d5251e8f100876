//! Python's text and number encodings as pickles carry them (latin1, `repr` escapes, longs).

use super::*;

pub(crate) fn latin1(b: &[u8]) -> String {
    b.iter().map(|&c| c as char).collect()
}

/// `_codecs.encode(str, encoding)`, which protocol-2 pickles from Python 3 use for `bytes`.
pub(crate) fn encode(s: &str, enc: &str) -> Option<Vec<u8>> {
    match enc.to_ascii_lowercase().replace('_', "-").as_str() {
        "latin1" | "latin-1" | "iso-8859-1" => {
            s.chars().map(|c| u8::try_from(c as u32).ok()).collect()
        }
        "utf8" | "utf-8" => Some(s.as_bytes().to_vec()),
        _ => None,
    }
}

/// The most digits a protocol 0 LONG may have (Python's `sys.get_int_max_str_digits()`
/// default): conversion is quadratic in the digits.
pub(crate) const MAX_DIGITS: usize = 4300;

/// Protocol 0 LONG: decimal text, to the same value LONG1 would give.
pub(crate) fn decimal(s: &str) -> Option<Value> {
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
pub(crate) fn long(b: &[u8]) -> Value {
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
pub(crate) fn unrepr(line: &[u8]) -> Result<Vec<u8>> {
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
pub(crate) fn raw_unicode_unescape(line: &[u8]) -> Result<String> {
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

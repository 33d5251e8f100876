//! Format-aware mutations, for the containers whose checksums and length prefixes would
//! otherwise turn nearly every byte mutation into the same early error: zip members are
//! mutated inside the archive and repacked (fresh CRCs), a PNG's chunk CRCs are recomputed,
//! a safetensors header is mutated with its length prefix kept right.

use std::io::{Read, Write};

use crate::mutate::{Mutator, Rng};

/// How a target's inputs are laid out.
#[derive(Clone, Copy, PartialEq)]
pub enum Structure {
    Bytes,
    Zip,
    Png,
    Safetensors,
}

/// A mutation of `seed` (in `out`) that keeps the container valid, or `false` where `seed`
/// is not one (the caller mutates it as plain bytes). `m` mutates whole inputs, `inner` what
/// a container holds (zip members, a safetensors header).
pub fn mutate(
    s: Structure,
    m: &Mutator,
    inner: &Mutator,
    rng: &mut Rng,
    seed: &[u8],
    other: &[u8],
    out: &mut Vec<u8>,
) -> bool {
    match s {
        Structure::Bytes => false,
        Structure::Zip => zip(inner, rng, seed, other, out),
        Structure::Png => {
            if !seed.starts_with(b"\x89PNG") {
                return false;
            }
            m.mutate(rng, seed, other, out);
            fix_png_crcs(out);
            true
        }
        Structure::Safetensors => {
            let Some(n) = seed
                .get(..8)
                .map(|b| u64::from_le_bytes(b.try_into().unwrap()))
            else {
                return false;
            };
            let Some(header) = usize::try_from(n).ok().and_then(|n| seed.get(8..8 + n)) else {
                return false;
            };
            let mut h = Vec::new();
            inner.mutate(rng, header, header, &mut h);
            out.clear();
            out.extend((h.len() as u64).to_le_bytes());
            out.extend(&h);
            out.extend(&seed[8 + header.len()..]);
            true
        }
    }
}

fn members(bytes: &[u8]) -> Option<Vec<(String, Vec<u8>, bool)>> {
    let mut z = zip::ZipArchive::new(std::io::Cursor::new(bytes)).ok()?;
    let mut out = Vec::with_capacity(z.len());
    for i in 0..z.len().min(64) {
        let mut f = z.by_index(i).ok()?;
        let name = f.name().ok()?.into_owned();
        let deflated = f.compression() == zip::CompressionMethod::Deflated;
        let mut b = Vec::new();
        f.by_ref().take(1 << 20).read_to_end(&mut b).ok()?;
        out.push((name, b, deflated));
    }
    Some(out)
}

/// One member mutated (or dropped, duplicated, renamed), the archive written anew.
fn zip(m: &Mutator, rng: &mut Rng, seed: &[u8], other: &[u8], out: &mut Vec<u8>) -> bool {
    let Some(mut ms) = members(seed).filter(|ms| !ms.is_empty()) else {
        return false;
    };
    let i = rng.below(ms.len());
    match rng.below(8) {
        0 => drop(ms.remove(i)),
        1 => ms.push(ms[i].clone()),
        2 => {
            let names = [
                "data.pkl",
                "archive/data.pkl",
                "x.npy",
                "archive/byteorder",
                "",
            ];
            ms[i].0 = rng.pick(&names).to_string();
        }
        _ => {
            // Splice with a member of the other input where it is an archive too.
            let partner = members(other)
                .and_then(|o| o.into_iter().nth(i))
                .map(|o| o.1);
            let mut b = Vec::new();
            m.mutate(
                rng,
                &ms[i].1,
                partner.as_deref().unwrap_or(&ms[i].1),
                &mut b,
            );
            ms[i].1 = b;
        }
    }
    let mut w = zip::ZipWriter::new(std::io::Cursor::new(std::mem::take(out)));
    for (name, bytes, deflated) in &ms {
        let method = if *deflated {
            zip::CompressionMethod::Deflated
        } else {
            zip::CompressionMethod::Stored
        };
        let opts = zip::write::SimpleFileOptions::default().compression_method(method);
        if w.start_file(name.as_str(), opts).is_err() || w.write_all(bytes).is_err() {
            return false;
        }
    }
    match w.finish() {
        Ok(c) => {
            *out = c.into_inner();
            out.truncate(m.max_len);
            true
        }
        Err(_) => false,
    }
}

/// Recomputes the CRC of every whole chunk (the decoder checks them).
fn fix_png_crcs(b: &mut [u8]) {
    let mut at = 8;
    while at + 12 <= b.len() {
        let len = u32::from_be_bytes(b[at..at + 4].try_into().unwrap()) as usize;
        let Some(end) = (at + 8).checked_add(len).filter(|&e| e + 4 <= b.len()) else {
            return;
        };
        let crc = crc32fast::hash(&b[at + 4..end]);
        b[end..end + 4].copy_from_slice(&crc.to_be_bytes());
        at = end + 4;
    }
}

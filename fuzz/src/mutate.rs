//! Havoc-style byte mutations of seed files, in the manner of AFL's havoc stage: a stack of
//! 1–16 edits per input — bit flips, interesting integers written over lengths and counts
//! (either byte order), small arithmetic, block deletion, duplication and insertion,
//! truncation, splices with another corpus entry, format tokens and inserted lengths.

use rand_chacha::ChaCha8Rng;
use rand_core::{RngCore, SeedableRng};

/// A deterministic random source (one seed reproduces a whole run).
pub struct Rng(ChaCha8Rng);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(ChaCha8Rng::seed_from_u64(seed))
    }
    pub fn u64(&mut self) -> u64 {
        self.0.next_u64()
    }
    /// Uniform in `0..n` (`n > 0`).
    pub fn below(&mut self, n: usize) -> usize {
        (self.u64() % n as u64) as usize
    }
    pub fn chance(&mut self, one_in: usize) -> bool {
        self.below(one_in) == 0
    }
    pub fn pick<'a, T>(&mut self, items: &'a [T]) -> &'a T {
        &items[self.below(items.len())]
    }
    /// A length skewed towards small values (most useful edits are short).
    pub fn small_len(&mut self, max: usize) -> usize {
        let cap = match self.below(4) {
            0 => 4,
            1 => 32,
            2 => 256,
            _ => 4096,
        };
        1 + self.below(cap.min(max).max(1))
    }
}

/// Values that break length and count arithmetic: zeros, ones, sign boundaries, powers of two
/// around the allocation limit, all-ones.
const INTERESTING: &[u64] = &[
    0,
    1,
    2,
    3,
    7,
    8,
    16,
    31,
    32,
    63,
    64,
    100,
    127,
    128,
    255,
    256,
    511,
    512,
    1000,
    1023,
    1024,
    4096,
    32767,
    32768,
    65535,
    65536,
    1 << 20,
    (1 << 24) - 1,
    1 << 24,
    1 << 26,
    1 << 28,
    1 << 30,
    (1 << 31) - 1,
    1 << 31,
    (1 << 32) - 1,
    1 << 32,
    1 << 40,
    (1 << 62) - 1,
    (1 << 63) - 1,
    1 << 63,
    u64::MAX - 1,
    u64::MAX,
];

pub struct Mutator<'a> {
    /// Tokens of the target's format (magic numbers, keys, opcodes).
    pub dictionary: &'a [&'a [u8]],
    /// The longest input produced.
    pub max_len: usize,
}

impl Mutator<'_> {
    /// A mutation of `seed`; `other` is a second corpus entry to splice with.
    pub fn mutate(&self, rng: &mut Rng, seed: &[u8], other: &[u8], out: &mut Vec<u8>) {
        out.clear();
        out.extend_from_slice(seed);
        let edits = 1 << rng.below(5);
        for _ in 0..edits {
            self.edit(rng, other, out);
        }
        if out.len() > self.max_len {
            out.truncate(self.max_len);
        }
    }

    fn edit(&self, rng: &mut Rng, other: &[u8], b: &mut Vec<u8>) {
        let len = b.len();
        if len == 0 {
            let n = rng.small_len(64);
            b.extend((0..n).map(|_| rng.u64() as u8));
            return;
        }
        let at = rng.below(len);
        match rng.below(16) {
            0 => b[at] ^= 1 << rng.below(8),
            1 => b[at] = rng.u64() as u8,
            2 => b[at] = *rng.pick(&[0u8, 1, 0x7f, 0x80, 0xff, b'\n', b'0', b'9', b'-']),
            3 | 4 => {
                // An interesting integer over 1, 2, 4 or 8 bytes, either byte order.
                let width = 1 << rng.below(4);
                let mut v = *rng.pick(INTERESTING);
                if rng.chance(4) {
                    v = (len as u64)
                        .wrapping_add(rng.below(5) as u64)
                        .wrapping_sub(2);
                }
                if rng.chance(4) {
                    v = v.wrapping_neg();
                }
                let bytes = if rng.chance(2) {
                    v.to_le_bytes()
                } else {
                    (v << (64 - 8 * width)).to_be_bytes()
                };
                let end = (at + width).min(len);
                b[at..end].copy_from_slice(&bytes[..end - at]);
            }
            5 => {
                // Small arithmetic on a byte or a little-endian u16/u32.
                let width = (1usize << rng.below(3)).min(len - at);
                let delta = 1 + rng.below(35) as u64;
                let mut w = [0u8; 8];
                w[..width].copy_from_slice(&b[at..at + width]);
                let v = u64::from_le_bytes(w);
                let v = if rng.chance(2) {
                    v.wrapping_add(delta)
                } else {
                    v.wrapping_sub(delta)
                };
                b[at..at + width].copy_from_slice(&v.to_le_bytes()[..width]);
            }
            6 => {
                let n = rng.small_len(len - at);
                b.drain(at..at + n);
            }
            7 => {
                // Duplicate a block of the input at another place.
                let from = rng.below(len);
                let n = rng.small_len(len - from);
                let block = b[from..from + n].to_vec();
                b.splice(at..at, block);
            }
            8 => {
                // Overwrite with a block copied from elsewhere in the input.
                let from = rng.below(len);
                let n = rng.small_len((len - from).min(len - at));
                b.copy_within(from..from + n, at);
            }
            9 => {
                let n = rng.small_len(256);
                let byte = if rng.chance(2) {
                    rng.u64() as u8
                } else {
                    b[at]
                };
                b.splice(at..at, std::iter::repeat_n(byte, n));
            }
            10 => b.truncate(at),
            11 if !other.is_empty() => {
                // Splice: this input's head, the other's tail (or a block of it inserted).
                let from = rng.below(other.len());
                if rng.chance(2) {
                    b.truncate(at);
                    b.extend_from_slice(&other[from..]);
                } else {
                    let n = rng.small_len(other.len() - from);
                    b.splice(at..at, other[from..from + n].iter().copied());
                }
            }
            12 | 13 if !self.dictionary.is_empty() => {
                let token = *rng.pick(self.dictionary);
                if rng.chance(2) {
                    b.splice(at..at, token.iter().copied());
                } else {
                    let end = (at + token.len()).min(len);
                    b[at..end].copy_from_slice(&token[..end - at]);
                }
            }
            14 => {
                // An inserted length field: 4 or 8 bytes.
                let v = *rng.pick(INTERESTING);
                let bytes = v.to_le_bytes();
                let n = if rng.chance(2) { 4 } else { 8 };
                b.splice(at..at, bytes[..n].iter().copied());
            }
            _ => {
                // Swap two bytes (reorders opcodes and digits).
                let j = rng.below(len);
                b.swap(at, j);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mutations_stay_under_the_cap_and_change_the_input() {
        let m = Mutator {
            dictionary: &[b"PK\x03\x04"],
            max_len: 100,
        };
        let mut rng = Rng::new(1);
        let seed: Vec<u8> = (0..80).collect();
        let mut out = Vec::new();
        let mut changed = 0;
        for _ in 0..10_000 {
            m.mutate(&mut rng, &seed, b"other", &mut out);
            assert!(out.len() <= 100);
            changed += usize::from(out != seed);
        }
        assert!(changed > 9_000, "{changed}");
        m.mutate(&mut rng, b"", b"", &mut out);
        assert!(!out.is_empty());
    }
}

//! A global allocator for native binaries that gives every allocation of 1 KiB or more
//! 64-byte alignment — one cache line, one AVX-512 vector — and passes the rest to the
//! system's. glibc's malloc aligns to 16 bytes, so every 64-byte load and store of the CPU
//! kernels' maps and packed weights straddled two cache lines: with the maps aligned the
//! depthwise 3x3 runs 28-30% faster and the direct 1x1 8-10% (measured at the encoder's
//! shapes). A library cannot choose the allocator, so binaries opt in (the `smirk` CLI and
//! `smirk-trainer` do):
//!
//! ```ignore
//! #[global_allocator]
//! static ALLOC: smirk::kernels::alloc::CacheAligned = smirk::kernels::alloc::CacheAligned;
//! ```

use std::alloc::{GlobalAlloc, Layout, System};

/// Allocations of at least this many bytes get [`ALIGN`].
const MIN_SIZE: usize = 1024;
/// A cache line.
const ALIGN: usize = 64;

/// See the module docs.
pub struct CacheAligned;

/// The layout actually asked of the system for `l`.
fn widened(l: Layout) -> Layout {
    if l.size() >= MIN_SIZE && l.align() < ALIGN {
        // An alignment of 64 never fails for a size that fits a Layout already (the size is
        // not rounded up).
        l.align_to(ALIGN).unwrap_or(l)
    } else {
        l
    }
}

// SAFETY: every block is allocated and freed by `System` with the same widened layout (a
// function of the caller's layout alone), and a widened layout satisfies the caller's.
unsafe impl GlobalAlloc for CacheAligned {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        // SAFETY: as the caller's contract (non-zero size).
        unsafe { System.alloc(widened(l)) }
    }

    unsafe fn alloc_zeroed(&self, l: Layout) -> *mut u8 {
        // SAFETY: as above.
        unsafe { System.alloc_zeroed(widened(l)) }
    }

    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        // SAFETY: `p` came from `alloc` with `l`, so from System with `widened(l)`.
        unsafe { System.dealloc(p, widened(l)) }
    }

    unsafe fn realloc(&self, p: *mut u8, l: Layout, new_size: usize) -> *mut u8 {
        let old = widened(l);
        // SAFETY (both branches): `p` is System's block of `old`; the caller vouches that
        // `new_size` is non-zero and valid for `l.align()`.
        unsafe {
            let new = widened(Layout::from_size_align_unchecked(new_size, l.align()));
            if new.align() == old.align() {
                return System.realloc(p, old, new_size);
            }
            // Crossing MIN_SIZE changes the alignment: a fresh block and a copy.
            let q = System.alloc(new);
            if !q.is_null() {
                std::ptr::copy_nonoverlapping(p, q, l.size().min(new_size));
                System.dealloc(p, old);
            }
            q
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn large_blocks_are_cache_aligned_and_keep_their_contents_through_realloc() {
        let a = CacheAligned;
        // SAFETY: layouts with non-zero sizes; every block freed with its own layout.
        unsafe {
            for size in [1024usize, 4096, 100_000] {
                let l = Layout::from_size_align(size, 4).unwrap();
                let p = a.alloc(l);
                assert!(
                    !p.is_null() && (p as usize).is_multiple_of(ALIGN),
                    "{size} bytes at {p:p}"
                );
                a.dealloc(p, l);
                let z = a.alloc_zeroed(l);
                assert!((z as usize).is_multiple_of(ALIGN) && (0..size).all(|i| *z.add(i) == 0));
                a.dealloc(z, l);
            }
            // Growing across the threshold (16 → 64 alignment) and within it, then shrinking
            // back under it: the bytes stay.
            let l = Layout::from_size_align(100, 4).unwrap();
            let mut p = a.alloc(l);
            for i in 0..100 {
                *p.add(i) = i as u8;
            }
            let mut cur = l;
            for new_size in [5000usize, 20_000, 60] {
                p = a.realloc(p, cur, new_size);
                assert!(!p.is_null());
                if new_size >= MIN_SIZE {
                    assert_eq!(p as usize % ALIGN, 0, "{new_size} bytes at {p:p}");
                }
                for i in 0..60 {
                    assert_eq!(*p.add(i), i as u8, "byte {i} after growing to {new_size}");
                }
                cur = Layout::from_size_align(new_size, 4).unwrap();
            }
            a.dealloc(p, cur);
            // Small blocks are the system's own (16-byte aligned on glibc), any alignment asked
            // for is kept.
            let big = Layout::from_size_align(2048, 256).unwrap();
            let q = a.alloc(big);
            assert_eq!(q as usize % 256, 0);
            a.dealloc(q, big);
        }
    }
}

//! Feature maps and the one buffer pool they come from and go back to (shared by all threads:
//! a layer's output is the next layer's input, so buffers are reused across layers and calls).

/// One image's feature map, `[c, h, w]` row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct Fmap {
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub data: Vec<f32>,
}

impl Fmap {
    pub fn zeros(c: usize, h: usize, w: usize) -> Self {
        Fmap {
            c,
            h,
            w,
            data: vec![0.0; c * h * w],
        }
    }

    /// A map whose every value the caller writes (contents unspecified until then).
    pub(crate) fn scratch(c: usize, h: usize, w: usize) -> Self {
        Fmap {
            c,
            h,
            w,
            data: scratch(c * h * w),
        }
    }

    /// A copy of `src` (`c·h·w` floats) in a pooled buffer. A network's input made a fresh
    /// buffer each call, which joined the pool when dropped and was never asked for again:
    /// one more a call until the pool was full (the fixture translator's peak resident size
    /// 62 → 115 MB over 40 calls).
    pub(crate) fn copied(c: usize, h: usize, w: usize, src: &[f32]) -> Self {
        let mut m = Fmap::scratch(c, h, w);
        m.data.copy_from_slice(src);
        m
    }

    pub(crate) fn plane(&self, c: usize) -> &[f32] {
        let n = self.h * self.w;
        &self.data[c * n..(c + 1) * n]
    }
}

impl Drop for Fmap {
    fn drop(&mut self) {
        recycle(std::mem::take(&mut self.data));
    }
}

// Buffers handed back by finished layers for the next ones (at most `POOL_MAX` buffers and
// `POOL_MAX_FLOATS` floats): in steady state a forward pass neither allocates nor zero-fills
// its maps. One pool for all threads: with `threads`, maps made on one worker and dropped on
// the other left a per-thread pool short on one side and full on the other.
pub(crate) static POOL: std::sync::Mutex<Vec<Vec<f32>>> = std::sync::Mutex::new(Vec::new());

pub(crate) fn with_pool<R>(f: impl FnOnce(&mut Vec<Vec<f32>>) -> R) -> R {
    // A panic while the pool was held leaves it as consistent as ever (a list of buffers).
    f(&mut POOL.lock().unwrap_or_else(|e| e.into_inner()))
}
pub(crate) const POOL_MAX: usize = 48;
/// At most this many floats (64 MiB) held: beyond that, freed maps go back to the allocator.
pub(crate) const POOL_MAX_FLOATS: usize = 16 << 20;

/// The pool's smallest buffer of at least `n` floats' capacity, if any; one of exactly `n`
/// floats first (a layer of the last forward pass that asked for the same size), which
/// [`scratch`] hands out without zero-filling.
pub(crate) fn pooled(n: usize) -> Option<Vec<f32>> {
    with_pool(|p| {
        let best = (0..p.len())
            .filter(|&i| p[i].capacity() >= n)
            .min_by_key(|&i| (p[i].len() != n, p[i].capacity()));
        best.map(|i| p.swap_remove(i))
    })
}

/// `n` floats with unspecified (initialised) contents, for a caller that overwrites them all.
pub(crate) fn scratch(n: usize) -> Vec<f32> {
    match pooled(n) {
        Some(mut v) => {
            if v.len() >= n {
                v.truncate(n);
            } else {
                v.resize(n, 0.0);
            }
            v
        }
        None => vec![0.0; n],
    }
}

/// `n` floats that `write` fills through a raw pointer before anything reads them: unlike
/// [`scratch`], a reused buffer's part past its length is not zero-filled first (that fill was
/// a twentieth of the encoder's time).
///
/// # Safety
/// `write` writes every one of the `n` floats and reads none it has not written.
#[cfg(not(all(target_arch = "wasm32", target_feature = "simd128")))]
pub(crate) unsafe fn scratch_written(n: usize, write: impl FnOnce(*mut f32)) -> Vec<f32> {
    let mut v = pooled(n).unwrap_or_else(|| Vec::with_capacity(n));
    v.clear();
    write(v.as_mut_ptr());
    // SAFETY: capacity ≥ n, and the caller's `write` initialised all n floats.
    unsafe { v.set_len(n) };
    v
}

/// Floats the CPU kernels' buffer pool holds now (idle maps kept for the next layers and
/// calls): for tests and memory diagnostics.
pub fn pooled_floats() -> usize {
    with_pool(|p| p.iter().map(Vec::capacity).sum())
}

pub(crate) fn recycle(v: Vec<f32>) {
    if v.capacity() == 0 {
        return;
    }
    with_pool(|p| {
        let held: usize = p.iter().map(Vec::capacity).sum();
        if p.len() < POOL_MAX && held + v.capacity() <= POOL_MAX_FLOATS {
            p.push(v);
        }
    });
}

/// A scratch buffer handed back to the pool when dropped.
pub(crate) struct Buf(pub(crate) Vec<f32>);

impl Drop for Buf {
    fn drop(&mut self) {
        recycle(std::mem::take(&mut self.0));
    }
}

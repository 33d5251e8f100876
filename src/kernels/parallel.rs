//! Splitting a kernel's work over threads: rayon's pool with the `threads` feature (natively),
//! in order on the calling thread otherwise.

/// Runs `f(state, i)` for every `i < n` with a `state` from `init` per worker: on rayon's pool
/// with the `threads` feature (natively), in order with one state otherwise.
pub(crate) fn for_each_index_with<T>(
    n: usize,
    init: impl Fn() -> T + Send + Sync,
    f: impl Fn(&mut T, usize) + Send + Sync,
) {
    #[cfg(all(feature = "threads", not(target_arch = "wasm32")))]
    {
        use rayon::prelude::*;
        (0..n).into_par_iter().for_each_init(init, f);
    }
    #[cfg(not(all(feature = "threads", not(target_arch = "wasm32"))))]
    {
        let mut state = init();
        (0..n).for_each(|i| f(&mut state, i));
    }
}

/// `(a(), b())`, side by side on rayon's pool with the `threads` feature.
pub(crate) fn join<RA: Send, RB: Send>(
    a: impl FnOnce() -> RA + Send,
    b: impl FnOnce() -> RB + Send,
) -> (RA, RB) {
    #[cfg(all(feature = "threads", not(target_arch = "wasm32")))]
    return rayon::join(a, b);
    #[cfg(not(all(feature = "threads", not(target_arch = "wasm32"))))]
    (a(), b())
}

/// `f()` run on one of rayon's workers with the `threads` feature, so that the caller's thread
/// does not sit blocked beside the pool's: between parallel layers the serial work (padding,
/// pooling, concatenation) then runs where the next layer's tasks start, and on a machine with
/// as many cores as workers no third thread competes with the pool's spinning ones.
pub(crate) fn on_pool<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    #[cfg(all(feature = "threads", not(target_arch = "wasm32")))]
    return rayon::scope(|_| f());
    #[cfg(not(all(feature = "threads", not(target_arch = "wasm32"))))]
    f()
}

/// How many threads [`for_each_index`] spreads over.
pub(crate) fn workers() -> usize {
    #[cfg(all(feature = "threads", not(target_arch = "wasm32")))]
    return rayon::current_num_threads();
    #[cfg(not(all(feature = "threads", not(target_arch = "wasm32"))))]
    1
}

/// A buffer that parallel tasks write disjoint parts of (Winograd's blocks of tile rows own
/// disjoint output rows; channels own disjoint planes).
#[derive(Clone, Copy)]
pub(crate) struct Shared {
    pub(crate) ptr: *mut f32,
    pub(crate) len: usize,
}

// SAFETY: tasks only touch disjoint elements (each user says which).
unsafe impl Send for Shared {}
unsafe impl Sync for Shared {}

impl Shared {
    pub(crate) fn new(v: &mut [f32]) -> Self {
        Shared {
            ptr: v.as_mut_ptr(),
            len: v.len(),
        }
    }

    /// `len` floats from `at`.
    ///
    /// # Safety
    /// No other task touches them while the slice lives, and the buffer outlives it.
    #[allow(clippy::mut_from_ref)]
    pub(crate) unsafe fn slice(&self, at: usize, len: usize) -> &mut [f32] {
        assert!(at + len <= self.len, "shared buffer: out of bounds");
        // SAFETY: in bounds (asserted); exclusive by the caller's promise.
        unsafe { std::slice::from_raw_parts_mut(self.ptr.add(at), len) }
    }
}

/// `f(y0, y1)` for bands of rows `y0..y1` covering `0..h`: a few bands per worker (one band
/// with a single worker), so that a late worker does not hold the layer up.
pub(crate) fn for_each_row_band(h: usize, f: impl Fn(usize, usize) + Send + Sync) {
    let rows = match workers() {
        1 => h.max(1),
        n => h.div_ceil(4 * n).max(1),
    };
    for_each_index_with(
        h.div_ceil(rows),
        || (),
        |_, band| f(band * rows, ((band + 1) * rows).min(h)),
    );
}

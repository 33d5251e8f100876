//! CPU kernels for inference: the convolutions the encoder (depthwise 3x3, pointwise 1x1) and
//! the translator (dense 3x3 by Winograd F(2x2, 3x3), 2x2 transposed) spend their time in, on
//! one image at a time, with bias, activation and skip fused into each convolution's output
//! pass: the translator's in CHW here, the encoder's channels-last in [`hwc`] (natively with
//! AVX-512 or AVX2 its large inverted-residual blocks fused over bands of rows). Hand-written
//! because burn flex's convolutions are general purpose (an NHWC copy per call, separate bias
//! and activation passes, no Winograd); these are the specialised kernels issue 6 asks for.
//! Matrix products go to the `gemm` crate natively (AVX-512 / AVX2+FMA picked at run time) and
//! to `tiled` in wasm (compiled there only). The element-wise loops are written as slice zips so that they
//! vectorise. [`encoder`] and [`translator`] build the networks from their folded burn
//! modules; the pipeline runs them when the device is burn's CPU backend.

#[cfg(target_arch = "x86_64")]
pub mod direct;
pub mod encoder;
pub mod hwc;
#[cfg(any(test, all(target_arch = "wasm32", target_feature = "simd128")))]
pub mod tiled;
pub mod translator;

/// The x86-64 vector extension a hand-written kernel runs on: AVX-512 where the CPU has it,
/// else AVX2 with FMA (AMD before Zen 4, most Intel laptops); `None` from [`Isa::detect`]
/// leaves the work to the portable code and gemm.
#[cfg(target_arch = "x86_64")]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Isa {
    Avx512,
    Avx2,
}

#[cfg(target_arch = "x86_64")]
impl Isa {
    /// The widest extension this CPU has.
    pub(crate) fn detect() -> Option<Isa> {
        Isa::all_available().next()
    }

    /// Every extension this CPU has, widest first (the tests run each kernel form on it).
    pub(crate) fn all_available() -> impl Iterator<Item = Isa> {
        [Isa::Avx512, Isa::Avx2]
            .into_iter()
            .filter(|isa| isa.available())
    }

    pub(crate) fn available(self) -> bool {
        match self {
            Isa::Avx512 => std::is_x86_feature_detected!("avx512f"),
            Isa::Avx2 => {
                std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
            }
        }
    }

    /// Floats per vector.
    pub(crate) fn lanes(self) -> usize {
        match self {
            Isa::Avx512 => 16,
            Isa::Avx2 => 8,
        }
    }
}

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
    fn scratch(c: usize, h: usize, w: usize) -> Self {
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
    fn copied(c: usize, h: usize, w: usize, src: &[f32]) -> Self {
        let mut m = Fmap::scratch(c, h, w);
        m.data.copy_from_slice(src);
        m
    }

    fn plane(&self, c: usize) -> &[f32] {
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
static POOL: std::sync::Mutex<Vec<Vec<f32>>> = std::sync::Mutex::new(Vec::new());

fn with_pool<R>(f: impl FnOnce(&mut Vec<Vec<f32>>) -> R) -> R {
    // A panic while the pool was held leaves it as consistent as ever (a list of buffers).
    f(&mut POOL.lock().unwrap_or_else(|e| e.into_inner()))
}
const POOL_MAX: usize = 48;
/// At most this many floats (64 MiB) held: beyond that, freed maps go back to the allocator.
const POOL_MAX_FLOATS: usize = 16 << 20;

/// The pool's smallest buffer of at least `n` floats' capacity, if any; one of exactly `n`
/// floats first (a layer of the last forward pass that asked for the same size), which
/// [`scratch`] hands out without zero-filling.
fn pooled(n: usize) -> Option<Vec<f32>> {
    with_pool(|p| {
        let best = (0..p.len())
            .filter(|&i| p[i].capacity() >= n)
            .min_by_key(|&i| (p[i].len() != n, p[i].capacity()));
        best.map(|i| p.swap_remove(i))
    })
}

/// `n` floats with unspecified (initialised) contents, for a caller that overwrites them all.
fn scratch(n: usize) -> Vec<f32> {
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
unsafe fn scratch_written(n: usize, write: impl FnOnce(*mut f32)) -> Vec<f32> {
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

fn recycle(v: Vec<f32>) {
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

/// What follows a convolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Act {
    None,
    Relu,
    Sigmoid,
}

/// How a 3x3 convolution pads its input by one pixel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pad {
    Zero,
    /// `torch.nn.ReflectionPad2d(1)` (the edge pixel is not repeated).
    Reflect,
}

// gemm always runs on the calling thread: with the `threads` feature the kernels split their
// work coarser (Winograd's blocks of tile rows, the encoder's three branches), which gemm's own
// splitting of these small products only slowed down.
const PARALLELISM: gemm::Parallelism = gemm::Parallelism::None;

/// Runs `f(state, i)` for every `i < n` with a `state` from `init` per worker: on rayon's pool
/// with the `threads` feature (natively), in order with one state otherwise.
fn for_each_index_with<T>(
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

/// One Winograd worker's small buffers (transform rows, a zero bias for wasm's products).
struct Small {
    e: Vec<f32>,
    mm: Vec<f32>,
    y: Vec<f32>,
    mt: Vec<f32>,
    yt: Vec<f32>,
    zero_bias: Vec<f32>,
}

impl Small {
    fn new(tw: usize, cout: usize) -> Self {
        Small {
            e: vec![0.0; 16 * tw],
            mm: vec![0.0; 8 * tw],
            y: vec![0.0; 4 * tw],
            mt: vec![0.0; 8 * cout],
            yt: vec![0.0; 4 * cout],
            zero_bias: vec![0.0; cout.div_ceil(8) * 8],
        }
    }
}

/// A scratch buffer handed back to the pool when dropped.
struct Buf(Vec<f32>);

impl Drop for Buf {
    fn drop(&mut self) {
        recycle(std::mem::take(&mut self.0));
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
fn workers() -> usize {
    #[cfg(all(feature = "threads", not(target_arch = "wasm32")))]
    return rayon::current_num_threads();
    #[cfg(not(all(feature = "threads", not(target_arch = "wasm32"))))]
    1
}

/// A buffer that parallel tasks write disjoint parts of (Winograd's blocks of tile rows own
/// disjoint output rows; channels own disjoint planes).
#[derive(Clone, Copy)]
struct Shared {
    ptr: *mut f32,
    len: usize,
}

// SAFETY: tasks only touch disjoint elements (each user says which).
unsafe impl Send for Shared {}
unsafe impl Sync for Shared {}

impl Shared {
    fn new(v: &mut [f32]) -> Self {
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
    unsafe fn slice(&self, at: usize, len: usize) -> &mut [f32] {
        assert!(at + len <= self.len, "shared buffer: out of bounds");
        // SAFETY: in bounds (asserted); exclusive by the caller's promise.
        unsafe { std::slice::from_raw_parts_mut(self.ptr.add(at), len) }
    }
}

/// `a[m×k] · b[n×k]ᵀ` (both row-major): every row of `a` against every row of `b`, row-major
/// `m×n` (gemm, natively and in wasm).
pub(crate) fn rows_dot_rows(m: usize, n: usize, k: usize, a: &[f32], b: &[f32]) -> Vec<f32> {
    let mut dst = vec![0.0; m * n];
    if m == 0 || n == 0 {
        return dst;
    }
    assert!(
        a.len() >= m * k && b.len() >= n * k,
        "rows_dot_rows: operands too short"
    );
    // SAFETY: `dst` holds all m·n outputs (row-major); b(kk, j) = b[j·k + kk].
    unsafe {
        matmul_raw(m, n, k, dst.as_mut_ptr(), [n, 1], a, [k, 1], b, [1, k]);
    }
    dst
}

/// `dst[m×n] = a[m×k] · b[k×n]`, all row-major with the given row strides (leading dimensions).
#[allow(clippy::too_many_arguments)]
fn matmul(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    ldd: usize,
    a: &[f32],
    lda: usize,
    b: &[f32],
    ldb: usize,
) {
    if m == 0 || n == 0 {
        return;
    }
    assert!(dst.len() >= (m - 1) * ldd + n, "matmul: dst too short");
    // SAFETY: `dst` holds every element written (row-major, column stride 1, row stride ldd).
    unsafe {
        matmul_raw(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            [ldd, 1],
            a,
            [lda, 1],
            b,
            [ldb, 1],
        )
    }
}

/// Column-major `a` (`[k][lda]` in memory, its first `m` of each column) and `dst`
/// (`dst[j·m + i] = (a · b)[i][j]`): gemm's preferred layouts, no transposition when packing.
#[allow(clippy::too_many_arguments)]
fn matmul_cm(
    m: usize,
    n: usize,
    k: usize,
    dst: &mut [f32],
    a: &[f32],
    lda: usize,
    b: &[f32],
    ldb: usize,
) {
    if m == 0 || n == 0 {
        return;
    }
    assert!(dst.len() >= m * n, "matmul: dst too short");
    // SAFETY: `dst` holds every element written (row stride 1, column stride m).
    unsafe { matmul_raw(m, n, k, dst.as_mut_ptr(), [1, m], a, [1, lda], b, [ldb, 1]) }
}

/// [`matmul`] into a new `m×n` matrix.
#[cfg(not(all(target_arch = "wasm32", target_feature = "simd128")))]
fn matmul_new(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    lda: usize,
    b: &[f32],
    ldb: usize,
) -> Vec<f32> {
    let mut v = scratch(m * n);
    matmul(m, n, k, &mut v, n, a, lda, b, ldb);
    v
}

/// `dst(i, j) = Σ_k a(i, k) · b(k, j)` with every operand addressed by `[row, column]` strides.
///
/// # Safety
/// `dst` must be valid for writes of element (i, j) at `i·rs + j·cs` for `i < m`, `j < n`
/// (`[rs, cs] = strides`); `m, n > 0`.
#[allow(clippy::too_many_arguments)]
unsafe fn matmul_raw(
    m: usize,
    n: usize,
    k: usize,
    dst: *mut f32,
    strides: [usize; 2],
    a: &[f32],
    a_strides: [usize; 2],
    b: &[f32],
    b_strides: [usize; 2],
) {
    if k == 0 {
        for r in 0..m {
            for c in 0..n {
                // SAFETY: inside the rows and columns the caller vouches for.
                unsafe { dst.add(r * strides[0] + c * strides[1]).write(0.0) };
            }
        }
        return;
    }
    // The pointer arithmetic in gemm stays inside these slices.
    assert!(
        a.len() > (m - 1) * a_strides[0] + (k - 1) * a_strides[1],
        "matmul: lhs too short"
    );
    assert!(
        b.len() > (k - 1) * b_strides[0] + (n - 1) * b_strides[1],
        "matmul: rhs too short"
    );
    // SAFETY: the asserts bound every element gemm reads, the caller every element it writes;
    // with `read_dst = false` gemm never reads `dst`, which does not alias `a` or `b`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst,
            strides[1] as isize,
            strides[0] as isize,
            false,
            a.as_ptr(),
            a_strides[1] as isize,
            a_strides[0] as isize,
            b.as_ptr(),
            b_strides[1] as isize,
            b_strides[0] as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            PARALLELISM,
        )
    }
}

/// `max(v, 0)` as a compare and select: `f32::max`'s NaN rule costs a libm call (`fmaxf`) in
/// wasm and a fix-up natively.
#[inline(always)]
fn relu(v: f32) -> f32 {
    if v > 0.0 { v } else { 0.0 }
}

/// `1 / (1 + e^−v)` on [`exp_poly`]: libm's `expf` is a call per value that no loop
/// vectorises (in wasm the fixture translator's final 1x1 + sigmoid took 1.3 ms of its 41).
#[inline(always)]
fn sigmoid(v: f32) -> f32 {
    1.0 / (1.0 + exp_poly(-v))
}

/// `e^x` without a call or a branch, so that loops over planes vectorise: `x` clamped to
/// [−87, 88] (the normal range), `k = round(x / ln 2)` by the 1.5·2²³ rounding trick,
/// `r = x − k ln 2` in two parts (Cody & Waite), a degree-7 Taylor polynomial of `e^r` on
/// |r| ≤ ln 2 / 2 (truncation under 1e-8), times `2^k` built in the exponent bits. Relative
/// error within a few ulp of f32 (tested against f64's `exp`).
#[inline(always)]
fn exp_poly(x: f32) -> f32 {
    const ROUND: f32 = 12_582_912.0; // 1.5 · 2²³
    const LN2_HI: f32 = 0.693_359_4; // ln 2's leading bits (exact in f32, k·LN2_HI exact)
    const LN2_LO: f32 = -2.121_944_4e-4; // ln 2 − LN2_HI
    let x = x.clamp(-87.0, 88.0);
    let k = (x * std::f32::consts::LOG2_E + ROUND) - ROUND;
    let r = x - k * LN2_HI - k * LN2_LO;
    let p = 1.0
        + r * (1.0
            + r * (0.5
                + r * (1.0 / 6.0
                    + r * (1.0 / 24.0
                        + r * (1.0 / 120.0 + r * (1.0 / 720.0 + r * (1.0 / 5040.0)))))));
    p * f32::from_bits(((k as i32 + 127) << 23) as u32)
}

/// The larger of two values (either one when they compare equal), as a compare and select.
#[inline(always)]
fn max(a: f32, b: f32) -> f32 {
    if a >= b { a } else { b }
}

/// `(top, left, bottom, right)` of TensorFlow's 'SAME' padding (timm's `tf_` models): the odd
/// pixel goes to the bottom/right.
pub fn same_padding(h: usize, w: usize, k: usize, stride: usize) -> [usize; 4] {
    let total = |n: usize| {
        let out = n.div_ceil(stride);
        ((out - 1) * stride + k).saturating_sub(n)
    };
    let (th, tw) = (total(h), total(w));
    [th / 2, tw / 2, th - th / 2, tw - tw / 2]
}

/// Copy one `h×w` plane into `dst` (`(h+t+b) × (w+l+r)`) with zero or reflected borders.
/// Reflection needs `t, b < h` and `l, r < w`.
fn pad_plane(src: &[f32], h: usize, w: usize, pads: [usize; 4], mode: Pad, dst: &mut [f32]) {
    let hp = h + pads[0] + pads[2];
    pad_rows_strided(src, h, w, pads, mode, dst, w + pads[1] + pads[3], 0..hp);
}

/// Rows `rows` of [`pad_plane`]'s padded plane, in rows `stride` wide (at least `w + l + r`;
/// zeros past the padding), into `dst` (`rows.len()` rows): the whole plane, or a band of it
/// for a caller that never holds the whole padded map.
#[allow(clippy::too_many_arguments)]
fn pad_rows_strided(
    src: &[f32],
    h: usize,
    w: usize,
    pads: [usize; 4],
    mode: Pad,
    dst: &mut [f32],
    stride: usize,
    rows: std::ops::Range<usize>,
) {
    let [t, l, b, r] = pads;
    let (hp, wp) = (h + t + b, w + l + r);
    assert!(
        stride >= wp && rows.end <= hp && dst.len() == rows.len() * stride,
        "padded plane size"
    );
    let reflect = |i: isize, n: usize| -> usize {
        let n = n as isize;
        let i = if i < 0 { -i } else { i };
        (if i >= n { 2 * (n - 1) - i } else { i }) as usize
    };
    for (y, dst) in rows.zip(dst.chunks_exact_mut(stride)) {
        let (row, past) = dst.split_at_mut(wp);
        past.fill(0.0);
        let sy = y as isize - t as isize;
        let inside = sy >= 0 && (sy as usize) < h;
        if !inside && mode == Pad::Zero {
            row.fill(0.0);
            continue;
        }
        let sy = reflect(sy, h);
        let s = &src[sy * w..(sy + 1) * w];
        row[l..l + w].copy_from_slice(s);
        for x in 0..l {
            row[x] = match mode {
                Pad::Zero => 0.0,
                Pad::Reflect => s[reflect(x as isize - l as isize, w)],
            };
        }
        for x in l + w..wp {
            row[x] = match mode {
                Pad::Zero => 0.0,
                Pad::Reflect => s[reflect(x as isize - l as isize, w)],
            };
        }
    }
}

/// Defines each element-wise loop twice, for the baseline target and with AVX2+FMA enabled,
/// and a dispatcher that picks the latter where the CPU has it (run-time detection, cached by
/// std); each function's attributes (docs, `cfg`, lint levels) go on all three. The loops are
/// plain slice zips; what changes is how wide LLVM vectorises them. Numerics are identical: no
/// FMA contraction either way. (An AVX-512 third copy measured no faster: the encoder 2%
/// faster, the released-size translator 4% slower.)
macro_rules! multiversion {
    ($($(#[$m:meta])* fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block)*) => {
        mod baseline {
            #[allow(unused_imports)]
            use super::*;
            // Not inlined in wasm: as functions their slice arguments keep their no-alias
            // guarantee and the loops vectorise; inlined into Winograd's blocks, which reach
            // their buffers through shared pointers, they did not (a third slower).
            $($(#[$m])*
            #[cfg_attr(target_arch = "wasm32", inline(never))]
            #[cfg_attr(not(target_arch = "wasm32"), inline)]
            pub fn $name($($arg: $ty),*) $body)*
        }
        #[cfg(target_arch = "x86_64")]
        mod avx2 {
            #[allow(unused_imports)]
            use super::*;
            $($(#[$m])* #[target_feature(enable = "avx2,fma")] pub fn $name($($arg: $ty),*) $body)*
        }
        $($(#[$m])* fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                // SAFETY: the CPU has the features `avx2::$name` is compiled for.
                return unsafe { avx2::$name($($arg),*) };
            }
            baseline::$name($($arg),*)
        })*
    };
}
pub(crate) use multiversion;

#[inline(always)]
fn add_into(out: &mut [f32], a: &[f32], b: &[f32]) {
    out.iter_mut()
        .zip(a.iter().zip(b))
        .for_each(|(o, (a, b))| *o = a + b);
}

#[inline(always)]
fn sub_into(out: &mut [f32], a: &[f32], b: &[f32]) {
    out.iter_mut()
        .zip(a.iter().zip(b))
        .for_each(|(o, (a, b))| *o = a - b);
}

multiversion! {
    /// Winograd's input transform `V = Bᵀ d B` (Bᵀ = [[1,0,−1,0],[0,1,1,0],[0,−1,1,0],
    /// [0,1,0,−1]]) of one channel's tile rows `ty0..ty1` (`dims = [half, tw, ty0, ty1]`):
    /// `even`/`odd` are the channel's padded rows split by column parity, `e` scratch of
    /// 16·tw, `v[ξ·xi_stride + t]` the output (t counted from `ty0`). One call per channel so
    /// that the short per-row loops stay inlined.
    fn winograd_input(
        even: &[f32],
        odd: &[f32],
        dims: [usize; 4],
        e: &mut [f32],
        v: &mut [f32],
        xi_stride: usize,
    ) {
        let [half, tw, ty0, ty1] = dims;
        for ty in ty0..ty1 {
            for i in 0..4 {
                let o = (2 * ty + i) * half;
                let (ev, od) = (&even[o..o + half], &odd[o..o + half]);
                let (d0, d1, d2, d3) = (&ev[..tw], &od[..tw], &ev[1..], &od[1..]);
                let er = &mut e[4 * i * tw..(4 * i + 4) * tw];
                let (e0, rest) = er.split_at_mut(tw);
                let (e1, rest) = rest.split_at_mut(tw);
                let (e2, e3) = rest.split_at_mut(tw);
                sub_into(e0, d0, d2);
                add_into(e1, d1, d2);
                sub_into(e2, d2, d1);
                sub_into(e3, d1, d3);
            }
            let t0 = (ty - ty0) * tw;
            for j in 0..4 {
                let er = |i: usize| &e[(4 * i + j) * tw..(4 * i + j + 1) * tw];
                let d = j * xi_stride + t0;
                sub_into(&mut v[d..d + tw], er(0), er(2));
                let d = (4 + j) * xi_stride + t0;
                add_into(&mut v[d..d + tw], er(1), er(2));
                let d = (8 + j) * xi_stride + t0;
                sub_into(&mut v[d..d + tw], er(2), er(1));
                let d = (12 + j) * xi_stride + t0;
                sub_into(&mut v[d..d + tw], er(1), er(3));
            }
        }
    }

    /// `v += bias`, then the activation, over one output plane (and the skip, added last).
    fn epilogue(v: &mut [f32], bias: f32, act: Act, skip: Option<&[f32]>) {
        match act {
            Act::None => v.iter_mut().for_each(|x| *x += bias),
            Act::Relu => v.iter_mut().for_each(|x| *x = relu(*x + bias)),
            Act::Sigmoid => v.iter_mut().for_each(|x| *x = sigmoid(*x + bias)),
        }
        if let Some(s) = skip {
            v.iter_mut().zip(s).for_each(|(x, s)| *x += s);
        }
    }

    /// Even and odd columns of a row: `even[j] = row[2j]`, `odd[j] = row[2j+1]` (stride-2
    /// access turned into two contiguous ones); missing trailing entries are 0.
    fn deinterleave(row: &[f32], even: &mut [f32], odd: &mut [f32]) {
        let pairs = row.chunks_exact(2);
        let rest = pairs.remainder();
        let n = pairs.len();
        for ((e, o), p) in even.iter_mut().zip(odd.iter_mut()).zip(pairs) {
            *e = p[0];
            *o = p[1];
        }
        let (ne, no) = (n.min(even.len()), n.min(odd.len()));
        even[ne..].fill(0.0);
        odd[no..].fill(0.0);
        if let (Some(r), Some(e)) = (rest.first(), even.get_mut(n)) {
            *e = *r;
        }
    }

    /// `out = p + q + r`
    fn sum3(out: &mut [f32], p: &[f32], q: &[f32], r: &[f32]) {
        out.iter_mut()
            .zip(p.iter().zip(q.iter().zip(r)))
            .for_each(|(o, (p, (q, r)))| *o = p + q + r);
    }

    /// `out = p − q − r`
    fn diff3(out: &mut [f32], p: &[f32], q: &[f32], r: &[f32]) {
        out.iter_mut()
            .zip(p.iter().zip(q.iter().zip(r)))
            .for_each(|(o, (p, (q, r)))| *o = p - q - r);
    }

    /// `out[2j] = a[j] + bias`, `out[2j+1] = b[j] + bias`.
    fn interleave(out: &mut [f32], a: &[f32], b: &[f32], bias: f32) {
        out.chunks_exact_mut(2)
            .zip(a.iter().zip(b))
            .for_each(|(o, (a, b))| {
                o[0] = a + bias;
                o[1] = b + bias;
            });
    }

    /// `v[i] += bias[i mod n]`, then the activation (`n = bias.len()`).
    fn bias_act(v: &mut [f32], bias: &[f32], act: Act) {
        for chunk in v.chunks_exact_mut(bias.len()) {
            match act {
                Act::None => chunk.iter_mut().zip(bias).for_each(|(x, b)| *x += b),
                Act::Relu => chunk
                    .iter_mut()
                    .zip(bias)
                    .for_each(|(x, b)| *x = relu(*x + b)),
                Act::Sigmoid => chunk
                    .iter_mut()
                    .zip(bias)
                    .for_each(|(x, b)| *x = sigmoid(*x + b)),
            }
        }
    }

    /// `out += a`
    fn add_assign(out: &mut [f32], a: &[f32]) {
        out.iter_mut().zip(a).for_each(|(o, a)| *o += a);
    }

    /// `out += k · a`
    fn axpy(out: &mut [f32], k: f32, a: &[f32]) {
        out.iter_mut().zip(a).for_each(|(o, a)| *o += k * a);
    }
}

/// A fixed left operand `a[m×k]` of products `a · b[k×n]` over a map's planes (`b` CHW, n =
/// pixels): gemm natively; in wasm the tiled product (`tiled`, wasm only) with `a` packed once.
#[derive(Debug, Clone)]
struct Weights {
    m: usize,
    k: usize,
    /// Row-major `[m, k]` (gemm) or packed by `tiled::pack` (wasm).
    a: Vec<f32>,
}

impl Weights {
    fn new(m: usize, k: usize, a: Vec<f32>) -> Self {
        assert_eq!(a.len(), m * k, "weights");
        #[cfg(all(target_arch = "wasm32", target_feature = "simd128"))]
        let a = tiled::pack(m, k, |i, j| a[i * k + j]);
        Weights { m, k, a }
    }

    /// `a · b` for the first `n` columns of `b`, whose rows are `ldb` apart (a band of rows of
    /// CHW planes when `b` starts at the band), as a new row-major `[m, n]`.
    fn product_cols(&self, b: &[f32], ldb: usize, n: usize) -> Vec<f32> {
        #[cfg(all(target_arch = "wasm32", target_feature = "simd128"))]
        {
            let mut out = scratch(self.m * n);
            let zero = vec![0.0; self.m.div_ceil(tiled::COLS) * tiled::COLS];
            tiled::matmul_tiled::<tiled::Simd128>(tiled::Operands {
                out: &mut out,
                out_ld: Some(n),
                x: b,
                xs: [1, ldb],
                w: &self.a,
                bias: &zero,
                skip: None,
                px: n,
                cin: self.k,
                cout: self.m,
                relu: false,
            });
            out
        }
        #[cfg(not(all(target_arch = "wasm32", target_feature = "simd128")))]
        matmul_new(self.m, n, self.k, &self.a, self.k, b, ldb)
    }
}

/// `f(y0, y1)` for bands of rows `y0..y1` covering `0..h`: a few bands per worker (one band
/// with a single worker), so that a late worker does not hold the layer up.
fn for_each_row_band(h: usize, f: impl Fn(usize, usize) + Send + Sync) {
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

/// Pointwise convolution (+ bias, activation, skip): a matrix product over the plane.
#[derive(Debug, Clone)]
pub struct Conv1x1 {
    cout: usize,
    cin: usize,
    /// `[cout, cin]`
    w: Weights,
    b: Vec<f32>,
    act: Act,
}

impl Conv1x1 {
    pub fn new(w: Vec<f32>, b: Vec<f32>, act: Act) -> Self {
        let cout = b.len();
        assert!(cout > 0 && w.len().is_multiple_of(cout), "1x1 weights");
        let cin = w.len() / cout;
        Conv1x1 {
            cout,
            cin,
            w: Weights::new(cout, cin, w),
            b,
            act,
        }
    }

    pub fn forward(&self, x: &Fmap, skip: Option<&Fmap>) -> Fmap {
        assert_eq!(x.c, self.cin, "1x1 conv input channels");
        let (hw, w) = (x.h * x.w, x.w);
        let mut out = Fmap::scratch(self.cout, x.h, x.w);
        let o = Shared::new(&mut out.data);
        // Bands of rows side by side: the product of each band's columns, then its epilogue.
        for_each_row_band(x.h, |y0, y1| {
            let n = (y1 - y0) * w;
            let part = self.w.product_cols(&x.data[y0 * w..], hw, n);
            for (c, v) in part.chunks_exact(n).enumerate() {
                // SAFETY: rows y0..y1 of plane c are this band's alone.
                let dst = unsafe { o.slice(c * hw + y0 * w, n) };
                dst.copy_from_slice(v);
                let s = skip.map(|s| &s.plane(c)[y0 * w..y1 * w]);
                epilogue(dst, self.b[c], self.act, s);
            }
            recycle(part);
        });
        out
    }
}

/// Dense 3x3 convolution, stride 1, one pixel of zero or reflected padding, by Winograd's
/// F(2x2, 3x3): each 2x2 output tile costs 16 multiply-adds per channel pair instead of 36, as
/// 16 matrix products `U_ξ[cout×cin] · V_ξ[cin×tiles]` between the transforms (Lavin & Gray
/// 2016). Filters are transformed once, at construction.
#[derive(Debug, Clone)]
pub struct Winograd3x3 {
    cout: usize,
    cin: usize,
    /// `U = G g Gᵀ` as `[16, cout, cin]`, or `[16, cin, cout]` when cout is a multiple of 64
    /// (the tile-major products).
    u: Vec<f32>,
    b: Vec<f32>,
    act: Act,
    pad: Pad,
}

/// Tiles per block of work: V and M of a block fit in a few MB of cache.
const WINOGRAD_BLOCK_BYTES: usize = 3 << 20;

impl Winograd3x3 {
    /// `w`: `[cout, cin, 3, 3]` (PyTorch layout).
    pub fn new(w: &[f32], b: Vec<f32>, cin: usize, act: Act, pad: Pad) -> Self {
        let cout = b.len();
        assert_eq!(w.len(), cout * cin * 9, "3x3 weights");
        let mut u = vec![0.0; 16 * cout * cin];
        // Column-major per ξ where gemm's products are tile-major.
        let co_fastest = !hwc::TILED && cout.is_multiple_of(64);
        let mut put = |co: usize, ci: usize| {
            let g = &w[(co * cin + ci) * 9..][..9];
            // G g: 4x3; (G g) Gᵀ: 4x4. G = [[1,0,0],[½,½,½],[½,−½,½],[0,0,1]].
            let mut gg = [[0.0f32; 3]; 4];
            for j in 0..3 {
                let (g0, g1, g2) = (g[j], g[3 + j], g[6 + j]);
                gg[0][j] = g0;
                gg[1][j] = 0.5 * (g0 + g1 + g2);
                gg[2][j] = 0.5 * (g0 - g1 + g2);
                gg[3][j] = g2;
            }
            for (i, r) in gg.iter().enumerate() {
                let t = [
                    r[0],
                    0.5 * (r[0] + r[1] + r[2]),
                    0.5 * (r[0] - r[1] + r[2]),
                    r[2],
                ];
                for (j, v) in t.into_iter().enumerate() {
                    let at = if co_fastest {
                        ((4 * i + j) * cin + ci) * cout + co
                    } else {
                        ((4 * i + j) * cout + co) * cin + ci
                    };
                    u[at] = v;
                }
            }
        };
        // The innermost loop runs along the layout's contiguous index, so the 16 planes are
        // written in order (the other order missed the cache on every write: a quarter of
        // loading the released-size translator).
        if co_fastest {
            (0..cin).for_each(|ci| (0..cout).for_each(|co| put(co, ci)));
        } else {
            (0..cout).for_each(|co| (0..cin).for_each(|ci| put(co, ci)));
        }
        // wasm: each ξ's [cout, cin] packed for the tiled products.
        #[cfg(all(target_arch = "wasm32", target_feature = "simd128"))]
        let u: Vec<f32> = {
            // Whole packed planes appended (a flat_map collected element by element took
            // half of loading the released-size bundle in wasm).
            let mut packed =
                Vec::with_capacity(16 * cout.div_ceil(tiled::COLS) * tiled::COLS * cin);
            for ux in u.chunks_exact(cout * cin) {
                packed.extend_from_slice(&tiled::pack(cout, cin, |co, ci| ux[co * cin + ci]));
            }
            packed
        };
        Winograd3x3 {
            cout,
            cin,
            u,
            b,
            act,
            pad,
        }
    }

    pub fn forward(&self, x: &Fmap) -> Fmap {
        self.forward_for(x, workers())
    }

    /// [`Self::forward`] with its work split for `workers` threads (run on as many as the
    /// build has: the tests run the split of 2 on one).
    fn forward_for(&self, x: &Fmap, workers: usize) -> Fmap {
        assert_eq!(x.c, self.cin, "3x3 conv input channels");
        let (h, w) = (x.h, x.w);
        let (th, tw) = (h.div_ceil(2), w.div_ceil(2));
        // One pixel of padding all round, plus one zero row/column where a side is odd so that
        // tiles cover the output (hp x 2·half); the extra outputs are dropped.
        let (hp, half) = (2 * th + 2, tw + 1);
        let (cin, cout) = (self.cin, self.cout);
        let mut even = scratch(cin * hp * half);
        let mut odd = scratch(cin * hp * half);
        {
            let (se, so) = (Shared::new(&mut even), Shared::new(&mut odd));
            for_each_index_with(
                cin,
                || (),
                |_, c| {
                    // SAFETY: channel c's planes, touched by this task only.
                    let (even, odd) = unsafe {
                        (
                            se.slice(c * hp * half, hp * half),
                            so.slice(c * hp * half, hp * half),
                        )
                    };
                    let plane = x.plane(c);
                    let row = |r: usize| &plane[r * w..(r + 1) * w];
                    for y in 0..hp {
                        let (e, d) = (
                            &mut even[y * half..(y + 1) * half],
                            &mut odd[y * half..(y + 1) * half],
                        );
                        // Padded row y is source row y − 1, reflected or zero at the borders.
                        let src = match (y, self.pad) {
                            (1.., _) if y <= h => Some(row(y - 1)),
                            (0, Pad::Reflect) => Some(row(1)),
                            (_, Pad::Reflect) if y == h + 1 => Some(row(h - 2)),
                            _ => None,
                        };
                        let Some(s) = src else {
                            e.fill(0.0);
                            d.fill(0.0);
                            continue;
                        };
                        // padded[1 + i] = s[i], split by column parity straight from the
                        // source: odd[j] = s[2j], even[j + 1] = s[2j + 1]; then the two pads.
                        deinterleave(s, d, &mut e[1..]);
                        let (left, right) = match self.pad {
                            Pad::Zero => (0.0, 0.0),
                            Pad::Reflect => (s[1], s[w - 2]),
                        };
                        e[0] = left;
                        // padded[w + 1]
                        if w % 2 == 1 {
                            e[w.div_ceil(2)] = right;
                        } else {
                            d[w / 2] = right;
                        }
                    }
                },
            );
        }
        // Blocks of tile rows sized for the cache, and at least one per thread. Every block
        // streams all of U once, so a layer whose U outweighs its V and M takes blocks as
        // large as U (a 14x14 512-channel layer had cut a 7-tile block, 16 MB of U for 7
        // tiles, off a 42-tile one: a third of its time); a layer's blocks balanced in size.
        let budget = WINOGRAD_BLOCK_BYTES.max(4 * self.u.len());
        let rows_for = |cap: usize| {
            let rows = (budget / (4 * 16 * (cin + cout) * tw))
                .min(cap)
                .clamp(1, th);
            th.div_ceil(th.div_ceil(rows))
        };
        let mut rows_per_block = rows_for(th.div_ceil(workers));
        // Where U outgrows the cache (from 256x256 channels) and the tile rows do not share
        // out evenly (a 14x14 map's 7 on 2 threads went 4 + 3, each thread streaming all of
        // U), the threads split the output channels instead, each streaming its share of U
        // over all the tiles: 1.1–1.4x faster per 512-channel 14x14 layer on 2 threads. Where
        // the rows do share out (28x28's 14), splitting by channels measured slower.
        let blocks = th.div_ceil(rows_per_block);
        let even_rows = blocks.is_multiple_of(workers) && th.is_multiple_of(rows_per_block);
        let tile_major = !hwc::TILED && cout.is_multiple_of(64);
        let co_parts = if workers > 1 && 4 * self.u.len() > WINOGRAD_BLOCK_BYTES && !even_rows {
            workers
        } else {
            1
        };
        // Parts of whole 64-channel micro-tiles where the products are tile-major.
        let unit = if tile_major { 64 } else { 1 };
        let co_width = (cout.div_ceil(unit).div_ceil(co_parts) * unit).min(cout);
        let co_parts = cout.div_ceil(co_width);
        if co_parts > 1 {
            rows_per_block = rows_for(th);
        }
        let (oh2, ow2) = (2 * th, 2 * tw);
        let mut out_full = if (oh2, ow2) == (h, w) {
            Fmap::scratch(cout, h, w)
        } else {
            Fmap::scratch(cout, oh2, ow2)
        };
        let out = Shared::new(&mut out_full.data);
        let inputs = [&even[..], &odd[..]];
        let max_t = rows_per_block * tw;
        // Per worker: V and M for one block (allocated once, not per block: in wasm a fresh
        // zero-filled buffer per block cost a third of the layer).
        let bufs = || {
            (
                [
                    Buf(scratch(16 * cin * max_t)),
                    Buf(scratch(16 * co_width * max_t)),
                ],
                Small::new(tw, co_width),
            )
        };
        let tasks = th.div_ceil(rows_per_block) * co_parts;
        for_each_index_with(tasks, bufs, |([v, m], small), task| {
            let (b, part) = (task / co_parts, task % co_parts);
            let ty0 = b * rows_per_block;
            let ty1 = (ty0 + rows_per_block).min(th);
            let co0 = part * co_width;
            // SAFETY: this task writes output rows 2·ty0..2·ty1 of planes co0..co0 + width,
            // no other task does, and out_full outlives the tasks.
            unsafe {
                self.block(
                    inputs,
                    [&mut v.0, &mut m.0],
                    small,
                    [hp, half, th, tw],
                    [ty0, ty1],
                    [co0, (co0 + co_width).min(cout)],
                    out,
                    [oh2, ow2],
                )
            };
        });
        for b in [even, odd] {
            recycle(b);
        }
        if (out_full.h, out_full.w) == (h, w) {
            return out_full;
        }
        let mut out = Fmap::scratch(cout, h, w);
        for c in 0..cout {
            for r in 0..h {
                let src = &out_full.data[(c * out_full.h + r) * out_full.w..][..w];
                out.data[(c * h + r) * w..][..w].copy_from_slice(src);
            }
        }
        out
    }

    /// Tile rows `ty0..ty1` of [`Self::forward`] for output channels `co0..co1`: input
    /// transform, the 16 products, output transform into rows `2·ty0..2·ty1` of those planes
    /// of `out` (`[cout, oh2, ow2]`).
    ///
    /// # Safety
    /// No other task writes those rows of those planes of `out` meanwhile.
    #[allow(clippy::too_many_arguments)]
    unsafe fn block(
        &self,
        [even, odd]: [&[f32]; 2],
        [v, m]: [&mut [f32]; 2],
        small: &mut Small,
        [hp, half, _th, tw]: [usize; 4],
        [ty0, ty1]: [usize; 2],
        [co0, co1]: [usize; 2],
        out: Shared,
        [oh2, ow2]: [usize; 2],
    ) {
        // `cout` is the channels this call computes (M's row length); `ld` U's.
        let (cin, ld, cout) = (self.cin, self.cout, co1 - co0);
        let bias = &self.b[co0..co1];
        let nt = (ty1 - ty0) * tw;
        let (v, m) = (&mut v[..16 * cin * nt], &mut m[..16 * cout * nt]);
        let Small {
            e,
            mm,
            y,
            mt,
            yt,
            zero_bias,
        } = small;
        let _ = &zero_bias;
        // Input transform V = Bᵀ d B, Bᵀ = [[1,0,−1,0],[0,1,1,0],[0,−1,1,0],[0,1,0,−1]].
        for ci in 0..cin {
            let plane = ci * hp * half;
            winograd_input(
                &even[plane..plane + hp * half],
                &odd[plane..plane + hp * half],
                [half, tw, ty0, ty1],
                e,
                &mut v[ci * nt..],
                cin * nt,
            );
        }
        // Tile-major products (`M_ξ[t][co]`) where cout is a multiple of gemm's 64-row
        // micro-tile: few tiles per block (the deep levels) then waste no lanes. (wasm's
        // tiled products write channel-major.)
        let tile_major = !hwc::TILED && ld.is_multiple_of(64);
        for xi in 0..16 {
            let (dst, vv) = (
                &mut m[xi * cout * nt..(xi + 1) * cout * nt],
                &v[xi * cin * nt..(xi + 1) * cin * nt],
            );
            #[cfg(all(target_arch = "wasm32", target_feature = "simd128"))]
            {
                debug_assert_eq!((co0, co1), (0, ld), "wasm: no channel split");
                let plen = self.u.len() / 16;
                tiled::matmul_tiled::<tiled::Simd128>(tiled::Operands {
                    out: dst,
                    out_ld: Some(nt),
                    x: vv,
                    xs: [1, nt],
                    w: &self.u[xi * plen..(xi + 1) * plen],
                    bias: zero_bias,
                    skip: None,
                    px: nt,
                    cin,
                    cout,
                    relu: false,
                });
                continue;
            }
            #[allow(unreachable_code)]
            let u = &self.u[xi * ld * cin..(xi + 1) * ld * cin];
            if tile_major {
                // U_ξ is `[cin][ld]`: channels co0..co1 are its columns from co0.
                matmul_cm(cout, nt, cin, dst, &u[co0..], ld, vv, nt);
            } else {
                matmul(
                    cout,
                    nt,
                    cin,
                    dst,
                    nt,
                    &u[co0 * cin..co1 * cin],
                    cin,
                    vv,
                    nt,
                );
            }
        }
        // Output transform Y = Aᵀ M A, Aᵀ = [[1,1,1,0],[0,1,−1,−1]], then bias/activation.
        // SAFETY (every `out.slice`): rows 2·ty0..2·ty1 are this block's (the caller's promise).
        let plane = oh2 * ow2;
        if tile_major {
            for ty in ty0..ty1 {
                for tx in 0..tw {
                    let t = (ty - ty0) * tw + tx;
                    let ms = |xi: usize| &m[(xi * nt + t) * cout..(xi * nt + t + 1) * cout];
                    for j in 0..4 {
                        let (a, rest) = mt[j * 2 * cout..(j * 2 + 2) * cout].split_at_mut(cout);
                        sum3(a, ms(j), ms(4 + j), ms(8 + j));
                        diff3(rest, ms(4 + j), ms(8 + j), ms(12 + j));
                    }
                    for i in 0..2 {
                        let col = |j: usize| &mt[(j * 2 + i) * cout..(j * 2 + i + 1) * cout];
                        let (y0, y1) = yt[2 * i * cout..(2 * i + 2) * cout].split_at_mut(cout);
                        sum3(y0, col(0), col(1), col(2));
                        diff3(y1, col(1), col(2), col(3));
                    }
                    bias_act(&mut yt[..4 * cout], bias, self.act);
                    let o = (2 * ty) * ow2 + 2 * tx;
                    for co in 0..cout {
                        let at = (co0 + co) * plane + o;
                        let top = unsafe { out.slice(at, 2) };
                        top.copy_from_slice(&[yt[co], yt[cout + co]]);
                        let bottom = unsafe { out.slice(at + ow2, 2) };
                        bottom.copy_from_slice(&[yt[2 * cout + co], yt[3 * cout + co]]);
                    }
                }
            }
        } else {
            for (co, &bias) in bias.iter().enumerate() {
                for ty in ty0..ty1 {
                    let t0 = (ty - ty0) * tw;
                    let ms = |xi: usize| {
                        let o = (xi * cout + co) * nt + t0;
                        &m[o..o + tw]
                    };
                    for j in 0..4 {
                        let (a, rest) = mm[j * 2 * tw..(j * 2 + 2) * tw].split_at_mut(tw);
                        // rows: m'0 = M0 + M1 + M2, m'1 = M1 − M2 − M3 (column j).
                        sum3(a, ms(j), ms(4 + j), ms(8 + j));
                        diff3(rest, ms(4 + j), ms(8 + j), ms(12 + j));
                    }
                    for i in 0..2 {
                        let col = |j: usize| &mm[(j * 2 + i) * tw..(j * 2 + i + 1) * tw];
                        let (y0, y1) = y[2 * i * tw..(2 * i + 2) * tw].split_at_mut(tw);
                        sum3(y0, col(0), col(1), col(2));
                        diff3(y1, col(1), col(2), col(3));
                        epilogue(&mut y[2 * i * tw..(2 * i + 2) * tw], bias, self.act, None);
                        let row = (co0 + co) * plane + (2 * ty + i) * ow2;
                        let row = unsafe { out.slice(row, 2 * tw) };
                        let (y0, y1) = y[2 * i * tw..(2 * i + 2) * tw].split_at(tw);
                        interleave(row, y0, y1, 0.0);
                    }
                }
            }
        }
    }
}

/// `ConvTranspose2d(cin, cout, 2, stride=2)`: four matrix products, one per output phase.
#[derive(Debug, Clone)]
pub struct ConvTranspose2x2 {
    cout: usize,
    cin: usize,
    /// `[4 (dy·2+dx), cout, cin]`
    w: Weights,
    b: Vec<f32>,
}

impl ConvTranspose2x2 {
    /// `w`: `[cin, cout, 2, 2]` (PyTorch layout).
    pub fn new(w: &[f32], b: Vec<f32>, cin: usize) -> Self {
        let cout = b.len();
        assert_eq!(w.len(), cin * cout * 4, "transposed conv weights");
        let mut t = vec![0.0; 4 * cout * cin];
        for ci in 0..cin {
            for co in 0..cout {
                for p in 0..4 {
                    t[(p * cout + co) * cin + ci] = w[(ci * cout + co) * 4 + p];
                }
            }
        }
        ConvTranspose2x2 {
            cout,
            cin,
            w: Weights::new(4 * cout, cin, t),
            b,
        }
    }

    pub fn forward(&self, x: &Fmap) -> Fmap {
        let mut out = Fmap::scratch(self.cout, 2 * x.h, 2 * x.w);
        self.forward_into(x, &mut out.data, None);
        out
    }

    /// `torch.cat([self(x), skip], dim=1)` without a copy of the result: it is written
    /// straight into the concatenation (the U-Net's decoder inputs).
    pub fn forward_concat(&self, x: &Fmap, skip: &Fmap) -> Fmap {
        let (oh, ow) = (2 * x.h, 2 * x.w);
        assert_eq!((skip.h, skip.w), (oh, ow), "concat of unequal maps");
        let mut out = Fmap::scratch(self.cout + skip.c, oh, ow);
        self.forward_into(x, &mut out.data, Some(skip));
        out
    }

    /// Into the first `cout` planes of `out`, and `skip` (if any) into the planes after them.
    fn forward_into(&self, x: &Fmap, out: &mut [f32], skip: Option<&Fmap>) {
        assert_eq!(x.c, self.cin, "transposed conv input channels");
        let (hw, cout) = (x.h * x.w, self.cout);
        let (oh, ow) = (2 * x.h, 2 * x.w);
        let planes = cout + skip.map_or(0, |s| s.c);
        assert_eq!(out.len(), planes * oh * ow, "transposed conv output");
        let o = Shared::new(out);
        // Bands of input rows side by side, each its own output rows of every plane: the four
        // phases stacked as one [4·cout, cin] · [cin, band] product, interleaved, and the
        // band's rows of the skip copied after them.
        for_each_row_band(x.h, |y0, y1| {
            let n = (y1 - y0) * x.w;
            let phases = self.w.product_cols(&x.data[y0 * x.w..], hw, n);
            for co in 0..cout {
                let bias = self.b[co];
                // SAFETY: output rows 2·y0..2·y1 of each plane are this band's alone.
                let dst = unsafe { o.slice((co * oh + 2 * y0) * ow, 2 * (y1 - y0) * ow) };
                for y in 0..y1 - y0 {
                    for dy in 0..2 {
                        let a = &phases[((2 * dy) * cout + co) * n + y * x.w..][..x.w];
                        let b = &phases[((2 * dy + 1) * cout + co) * n + y * x.w..][..x.w];
                        interleave(&mut dst[(2 * y + dy) * ow..][..ow], a, b, bias);
                    }
                }
            }
            recycle(phases);
            for (c, plane) in skip
                .map_or(&[][..], |s| &s.data[..])
                .chunks_exact(oh * ow)
                .enumerate()
            {
                let span = 2 * y0 * ow..2 * y1 * ow;
                // SAFETY: as above.
                let dst = unsafe { o.slice((cout + c) * oh * ow + span.start, span.len()) };
                dst.copy_from_slice(&plane[span]);
            }
        });
    }
}

/// 2x2 max-pooling, stride 2 (odd trailing rows/columns dropped, as PyTorch does).
pub fn max_pool2(x: &Fmap) -> Fmap {
    let (oh, ow) = (x.h / 2, x.w / 2);
    let mut out = Fmap::scratch(x.c, oh, ow);
    let shared = Shared::new(&mut out.data);
    // Channels side by side, a few a task.
    let per = x.c.div_ceil(4 * workers()).max(1);
    for_each_index_with(
        x.c.div_ceil(per),
        || (vec![0.0; ow], vec![0.0; ow]),
        |(even, odd), t| {
            for c in t * per..((t + 1) * per).min(x.c) {
                let p = x.plane(c);
                // SAFETY: plane c of the output is this task's alone.
                let plane = unsafe { shared.slice(c * oh * ow, oh * ow) };
                for y in 0..oh {
                    let o = &mut plane[y * ow..][..ow];
                    for dy in 0..2 {
                        deinterleave(&p[(2 * y + dy) * x.w..][..2 * ow], even, odd);
                        if dy == 0 {
                            o.iter_mut()
                                .zip(even.iter().zip(odd.iter()))
                                .for_each(|(o, (a, b))| *o = max(*a, *b));
                        } else {
                            o.iter_mut()
                                .zip(even.iter().zip(odd.iter()))
                                .for_each(|(o, (a, b))| *o = max(*o, max(*a, *b)));
                        }
                    }
                }
            }
        },
    );
    out
}

/// `y = x · W + b` with burn's `[d_in, d_out]` weight layout.
#[derive(Debug, Clone)]
pub struct Dense {
    d_in: usize,
    d_out: usize,
    w: Vec<f32>,
    b: Vec<f32>,
}

impl Dense {
    pub fn new(w: Vec<f32>, b: Vec<f32>) -> Self {
        let d_out = b.len();
        assert!(d_out > 0 && w.len().is_multiple_of(d_out), "linear weights");
        Dense {
            d_in: w.len() / d_out,
            d_out,
            w,
            b,
        }
    }

    pub fn forward(&self, x: &[f32]) -> Vec<f32> {
        assert_eq!(x.len(), self.d_in, "linear input");
        let mut y = self.b.clone();
        for (xi, row) in x.iter().zip(self.w.chunks_exact(self.d_out)) {
            axpy(&mut y, *xi, row);
        }
        y
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Direct convolution, the definition: `x` zero- or reflect-padded by `pads`.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn reference_conv(
        x: &Fmap,
        w: &[f32],
        b: &[f32],
        k: usize,
        stride: usize,
        pads: [usize; 4],
        mode: Pad,
        groups: usize,
    ) -> Fmap {
        let cout = b.len();
        let cin_g = x.c / groups;
        let cout_g = cout / groups;
        let (hp, wp) = (x.h + pads[0] + pads[2], x.w + pads[1] + pads[3]);
        let (oh, ow) = ((hp - k) / stride + 1, (wp - k) / stride + 1);
        let mut planes = vec![0.0; x.c * hp * wp];
        for c in 0..x.c {
            pad_plane(
                x.plane(c),
                x.h,
                x.w,
                pads,
                mode,
                &mut planes[c * hp * wp..(c + 1) * hp * wp],
            );
        }
        let mut out = Fmap::zeros(cout, oh, ow);
        for co in 0..cout {
            let g = co / cout_g;
            for oy in 0..oh {
                for ox in 0..ow {
                    let mut acc = b[co] as f64;
                    for ci in 0..cin_g {
                        let c = g * cin_g + ci;
                        for ky in 0..k {
                            for kx in 0..k {
                                acc += (w[((co * cin_g + ci) * k + ky) * k + kx]
                                    * planes[(c * hp + oy * stride + ky) * wp + ox * stride + kx])
                                    as f64;
                            }
                        }
                    }
                    out.data[(co * oh + oy) * ow + ox] = acc as f32;
                }
            }
        }
        out
    }

    pub(crate) fn rand(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed;
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }

    pub(crate) fn fmap(c: usize, h: usize, w: usize, seed: u64) -> Fmap {
        Fmap {
            c,
            h,
            w,
            data: rand(c * h * w, seed),
        }
    }

    pub(crate) fn assert_close(a: &Fmap, b: &Fmap, tol: f32) {
        assert_eq!((a.c, a.h, a.w), (b.c, b.h, b.w));
        let worst = a
            .data
            .iter()
            .zip(&b.data)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, |m, d| if d.is_nan() || d > m { d } else { m });
        assert!(worst <= tol, "worst difference {worst}");
    }

    /// Fills the pooled buffers with NaN, so that a kernel leaving part of a reused map
    /// unwritten fails [`assert_close`] instead of passing on the last call's values.
    pub(crate) fn poison_pool() {
        with_pool(|p| p.iter_mut().for_each(|v| v.fill(f32::NAN)));
    }

    /// The definition of a stride-1 3x3 convolution with one pixel of padding, then `act`
    /// (None or ReLU).
    pub(crate) fn reference_3x3(x: &Fmap, k: &[f32], b: &[f32], act: Act, pad: Pad) -> Fmap {
        let want = reference_conv(x, k, b, 3, 1, [1; 4], pad, 1);
        if act == Act::Relu { relu(want) } else { want }
    }

    pub(crate) fn relu(mut f: Fmap) -> Fmap {
        f.data.iter_mut().for_each(|v| *v = v.max(0.0));
        f
    }

    #[test]
    fn same_padding_puts_the_odd_pixel_last() {
        assert_eq!(same_padding(224, 224, 3, 2), [0, 0, 1, 1]);
        assert_eq!(same_padding(7, 7, 3, 2), [1, 1, 1, 1]);
        assert_eq!(same_padding(14, 15, 3, 1), [1, 1, 1, 1]);
    }

    #[test]
    fn reflect_padding_matches_torch() {
        // ReflectionPad2d(1) of [[1,2,3]] over 2 rows [[1,2,3],[4,5,6]].
        let src = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let mut dst = vec![0.0; 4 * 5];
        pad_plane(&src, 2, 3, [1, 1, 1, 1], Pad::Reflect, &mut dst);
        #[rustfmt::skip]
        let want = [5.0, 4.0, 5.0, 6.0, 5.0,
                    2.0, 1.0, 2.0, 3.0, 2.0,
                    5.0, 4.0, 5.0, 6.0, 5.0,
                    2.0, 1.0, 2.0, 3.0, 2.0];
        assert_eq!(dst, want);
    }

    #[test]
    fn pointwise_with_skip_matches_the_definition() {
        let x = fmap(5, 6, 7, 1);
        let w = rand(4 * 5, 2);
        let b = rand(4, 3);
        let skip = fmap(4, 6, 7, 4);
        let got = Conv1x1::new(w.clone(), b.clone(), Act::None).forward(&x, Some(&skip));
        let mut want = reference_conv(&x, &w, &b, 1, 1, [0; 4], Pad::Zero, 1);
        want.data
            .iter_mut()
            .zip(&skip.data)
            .for_each(|(a, s)| *a += s);
        assert_close(&got, &want, 1e-5);
    }

    #[test]
    fn winograd_matches_the_definition_zero_and_reflect_even_and_odd() {
        for (h, w, pad) in [
            (8, 8, Pad::Zero),
            (6, 10, Pad::Reflect),
            (7, 5, Pad::Zero),
            (3, 3, Pad::Reflect),
        ] {
            let (cin, cout) = (6, 5);
            let x = fmap(cin, h, w, 11);
            let k = rand(cout * cin * 9, 12);
            let b = rand(cout, 13);
            let got = Winograd3x3::new(&k, b.clone(), cin, Act::None, pad).forward(&x);
            let want = reference_conv(&x, &k, &b, 3, 1, [1; 4], pad, 1);
            assert_close(&got, &want, 2e-5);
        }
    }

    #[test]
    fn winograd_blocks_of_tile_rows_agree_with_one_block() {
        // Enough channels that a block holds fewer tile rows than the map.
        let (cin, cout, h, w) = (96, 64, 40, 40);
        let x = fmap(cin, h, w, 14);
        let k = rand(cout * cin * 9, 15);
        let b = rand(cout, 16);
        let got = Winograd3x3::new(&k, b.clone(), cin, Act::Relu, Pad::Zero).forward(&x);
        let want = relu(reference_conv(&x, &k, &b, 3, 1, [1; 4], Pad::Zero, 1));
        assert_close(&got, &want, 1e-4);
        // U (16·cin·cout floats) past the cache budget: one block as large as U, with
        // channel-major products (232 outputs) and tile-major ones (256); split for several
        // threads, by output channels (3 parts of 78, 78, 76; 2 of 128 for 3 threads).
        for (cin, cout, h, w, act, pad) in [
            (224, 232, 13, 14, Act::None, Pad::Reflect),
            (256, 256, 9, 10, Act::Relu, Pad::Zero),
        ] {
            let x = fmap(cin, h, w, 17);
            let k = rand(cout * cin * 9, 18);
            let b = rand(cout, 19);
            let conv = Winograd3x3::new(&k, b.clone(), cin, act, pad);
            let want = reference_3x3(&x, &k, &b, act, pad);
            for workers in [1, 2, 3] {
                poison_pool();
                assert_close(&conv.forward_for(&x, workers), &want, 1e-4);
            }
        }
    }

    #[test]
    fn transposed_conv_matches_the_definition() {
        let (cin, cout, h, w) = (4, 3, 3, 5);
        let x = fmap(cin, h, w, 17);
        let k = rand(cin * cout * 4, 18);
        let b = rand(cout, 19);
        let conv = ConvTranspose2x2::new(&k, b.clone(), cin);
        let got = conv.forward(&x);
        // Written into a concatenation: the same values, then the skip's planes.
        let skip = fmap(2, 2 * h, 2 * w, 20);
        let cat = conv.forward_concat(&x, &skip);
        assert_eq!(cat.c, cout + 2);
        assert_eq!(cat.data, [&got.data[..], &skip.data[..]].concat());
        let mut want = Fmap::zeros(cout, 2 * h, 2 * w);
        for co in 0..cout {
            for y in 0..2 * h {
                for xx in 0..2 * w {
                    let mut acc = b[co];
                    for ci in 0..cin {
                        acc += k[(ci * cout + co) * 4 + (y % 2) * 2 + xx % 2]
                            * x.data[(ci * h + y / 2) * w + xx / 2];
                    }
                    want.data[(co * 2 * h + y) * 2 * w + xx] = acc;
                }
            }
        }
        assert_close(&got, &want, 1e-5);
    }

    #[test]
    fn exp_and_sigmoid_match_f64_to_a_few_ulp() {
        let mut worst = 0.0f64;
        for i in 0..=200_000 {
            let x = -87.0 + 175.0 * i as f64 / 200_000.0;
            let (got, want) = (exp_poly(x as f32) as f64, (x as f32 as f64).exp());
            worst = worst.max((got - want).abs() / want);
        }
        assert!(worst < 5e-7, "exp relative error {worst}");
        let mut worst = 0.0f64;
        for i in 0..=200_000 {
            let v = -120.0 + 240.0 * i as f64 / 200_000.0;
            let want = 1.0 / (1.0 + (-(v as f32 as f64)).exp());
            worst = worst.max((sigmoid(v as f32) as f64 - want).abs());
        }
        assert!(worst < 2e-7, "sigmoid error {worst}");
        assert_eq!(sigmoid(0.0), 0.5);
        assert_eq!((sigmoid(200.0), sigmoid(-200.0) < 1e-37), (1.0, true));
        assert!(sigmoid(f32::NAN).is_nan());
    }

    #[test]
    fn max_pool_matches_the_definition_on_every_channel() {
        // Several channels (tasks of a few with `threads`), odd sizes (the last row and column
        // dropped).
        let x = fmap(11, 7, 9, 21);
        let got = max_pool2(&x);
        assert_eq!((got.c, got.h, got.w), (11, 3, 4));
        for c in 0..11 {
            for y in 0..3 {
                for xx in 0..4 {
                    let at = |dy: usize, dx: usize| x.plane(c)[(2 * y + dy) * 9 + 2 * xx + dx];
                    let want = at(0, 0).max(at(0, 1)).max(at(1, 0)).max(at(1, 1));
                    assert_eq!(got.plane(c)[y * 4 + xx], want);
                }
            }
        }
    }

    #[test]
    fn max_pool_and_dense() {
        let x = Fmap {
            c: 1,
            h: 2,
            w: 4,
            data: vec![1.0, 5.0, 2.0, 0.0, 3.0, 4.0, -1.0, 7.0],
        };
        assert_eq!(max_pool2(&x).data, vec![5.0, 7.0]);
        let d = Dense::new(vec![1.0, 2.0, 3.0, 4.0], vec![0.5, -0.5]);
        assert_eq!(d.forward(&[1.0, 1.0]), vec![4.5, 5.5]);
    }
}

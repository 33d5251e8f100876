//! Matrix products: gemm natively (AVX-512 / AVX2+FMA picked at run time), the tiled SIMD128
//! product in wasm.

use super::*;

// gemm always runs on the calling thread: with the `threads` feature the kernels split their
// work coarser (Winograd's blocks of tile rows, the encoder's three branches), which gemm's own
// splitting of these small products only slowed down.
pub(crate) const PARALLELISM: gemm::Parallelism = gemm::Parallelism::None;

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
pub(crate) fn matmul(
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
pub(crate) fn matmul_cm(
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
pub(crate) fn matmul_new(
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
pub(crate) unsafe fn matmul_raw(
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

/// A fixed left operand `a[m×k]` of products `a · b[k×n]` over a map's planes (`b` CHW, n =
/// pixels): gemm natively; in wasm the tiled product (`tiled`, wasm only) with `a` packed once.
#[derive(Debug, Clone)]
pub(crate) struct Weights {
    pub(crate) m: usize,
    pub(crate) k: usize,
    /// Row-major `[m, k]` (gemm) or packed by `tiled::pack` (wasm).
    pub(crate) a: Vec<f32>,
}

impl Weights {
    pub(crate) fn new(m: usize, k: usize, a: Vec<f32>) -> Self {
        assert_eq!(a.len(), m * k, "weights");
        #[cfg(all(target_arch = "wasm32", target_feature = "simd128"))]
        let a = tiled::pack(m, k, |i, j| a[i * k + j]);
        Weights { m, k, a }
    }

    /// `a · b` for the first `n` columns of `b`, whose rows are `ldb` apart (a band of rows of
    /// CHW planes when `b` starts at the band), as a new row-major `[m, n]`.
    pub(crate) fn product_cols(&self, b: &[f32], ldb: usize, n: usize) -> Vec<f32> {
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

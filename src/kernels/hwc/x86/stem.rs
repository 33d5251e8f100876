//! The AVX-512 and AVX2 bodies of the stem's rows.

/// [`stem_row`] for 16 output channels with AVX-512: eight pixels at a time (eight
/// independent sums; with four the stem took 0.17 ms a branch, with eight 0.14), each tap's
/// weights loaded once for the eight; the row's last pixels four, then one, at a time.
///
/// # Safety
/// The CPU has AVX-512F; `b` has 16 values, `wt` 16 per tap, and every
/// `base + ox·s + offs[t]` of the row's pixels is inside `padded`.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn stem_row16_avx512(
    row: &mut [f32],
    padded: &[f32],
    base: usize,
    s: usize,
    offs: &[usize],
    wt: &[f32],
    b: &[f32],
    relu: bool,
) {
    let ow = row.len() / 16;
    let mut ox = 0;
    // SAFETY: as the function's contract bounds them (each call writes pixels ox..ox+N).
    unsafe {
        while ox + 8 <= ow {
            stem_pixels16::<8>(row, padded, base, s, offs, wt, b, relu, ox);
            ox += 8;
        }
        while ox + 4 <= ow {
            stem_pixels16::<4>(row, padded, base, s, offs, wt, b, relu, ox);
            ox += 4;
        }
        while ox < ow {
            stem_pixels16::<1>(row, padded, base, s, offs, wt, b, relu, ox);
            ox += 1;
        }
    }
}

/// `N` pixels of [`stem_row16_avx512`] from pixel `ox` on.
///
/// # Safety
/// As [`stem_row16_avx512`], for pixels `ox..ox + N` of the row.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
#[inline]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn stem_pixels16<const N: usize>(
    row: &mut [f32],
    padded: &[f32],
    base: usize,
    s: usize,
    offs: &[usize],
    wt: &[f32],
    b: &[f32],
    relu: bool,
    ox: usize,
) {
    use std::arch::x86_64::*;
    let (xp, wp, op) = (
        padded[base + ox * s..].as_ptr(),
        wt.as_ptr(),
        row.as_mut_ptr(),
    );
    // SAFETY: as the function's contract bounds them.
    unsafe {
        let mut acc = [_mm512_loadu_ps(b.as_ptr()); N];
        for (t, &o) in offs.iter().enumerate() {
            let w = _mm512_loadu_ps(wp.add(t * 16));
            for (j, a) in acc.iter_mut().enumerate() {
                let v = _mm512_set1_ps(*xp.add(j * s + o));
                *a = _mm512_fmadd_ps(v, w, *a);
            }
        }
        let zero = _mm512_setzero_ps();
        for (j, a) in acc.iter().enumerate() {
            let v = if relu { _mm512_max_ps(*a, zero) } else { *a };
            _mm512_storeu_ps(op.add((ox + j) * 16), v);
        }
    }
}

/// [`stem_row16_avx512`] with AVX2 and FMA (CPUs without AVX-512: AMD before Zen 4, most
/// Intel laptops): a pixel's 16 outputs in two 8-lane vectors, four pixels at a time (eight
/// independent sums, two weight vectors and a broadcast in the sixteen registers), then one.
/// The compiler's vectorised [`stem_row`] broadcast every tap of every pixel through memory:
/// 1.5 ms a branch on a Zen 3 core, a fifth of the encoder.
///
/// # Safety
/// The CPU has AVX2 and FMA; otherwise as [`stem_row16_avx512`].
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn stem_row16_avx2(
    row: &mut [f32],
    padded: &[f32],
    base: usize,
    s: usize,
    offs: &[usize],
    wt: &[f32],
    b: &[f32],
    relu: bool,
) {
    let ow = row.len() / 16;
    let mut ox = 0;
    // SAFETY: as the function's contract bounds them (each call writes pixels ox..ox+N).
    unsafe {
        while ox + 4 <= ow {
            stem_pixels16_avx2::<4>(row, padded, base, s, offs, wt, b, relu, ox);
            ox += 4;
        }
        while ox < ow {
            stem_pixels16_avx2::<1>(row, padded, base, s, offs, wt, b, relu, ox);
            ox += 1;
        }
    }
}

/// `N` pixels of [`stem_row16_avx2`] from pixel `ox` on.
///
/// # Safety
/// As [`stem_row16_avx2`], for pixels `ox..ox + N` of the row.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[inline]
#[allow(clippy::too_many_arguments)]
pub(crate) unsafe fn stem_pixels16_avx2<const N: usize>(
    row: &mut [f32],
    padded: &[f32],
    base: usize,
    s: usize,
    offs: &[usize],
    wt: &[f32],
    b: &[f32],
    relu: bool,
    ox: usize,
) {
    use std::arch::x86_64::*;
    let (xp, wp, op) = (
        padded[base + ox * s..].as_ptr(),
        wt.as_ptr(),
        row.as_mut_ptr(),
    );
    // SAFETY: as the function's contract bounds them.
    unsafe {
        let (b0, b1) = (
            _mm256_loadu_ps(b.as_ptr()),
            _mm256_loadu_ps(b.as_ptr().add(8)),
        );
        let mut acc = [(b0, b1); N];
        for (t, &o) in offs.iter().enumerate() {
            let w0 = _mm256_loadu_ps(wp.add(t * 16));
            let w1 = _mm256_loadu_ps(wp.add(t * 16 + 8));
            for (j, (a0, a1)) in acc.iter_mut().enumerate() {
                let v = _mm256_broadcast_ss(&*xp.add(j * s + o));
                *a0 = _mm256_fmadd_ps(v, w0, *a0);
                *a1 = _mm256_fmadd_ps(v, w1, *a1);
            }
        }
        let zero = _mm256_setzero_ps();
        for (j, (a0, a1)) in acc.iter().enumerate() {
            let (v0, v1) = if relu {
                (_mm256_max_ps(*a0, zero), _mm256_max_ps(*a1, zero))
            } else {
                (*a0, *a1)
            };
            _mm256_storeu_ps(op.add((ox + j) * 16), v0);
            _mm256_storeu_ps(op.add((ox + j) * 16 + 8), v1);
        }
    }
}

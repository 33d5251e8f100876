//! Element-wise loops (activations, padding, the Winograd transforms' row operations), each
//! compiled for the baseline target and for AVX2+FMA ([`multiversion`]).

use super::*;

/// `max(v, 0)` as a compare and select: `f32::max`'s NaN rule costs a libm call (`fmaxf`) in
/// wasm and a fix-up natively.
#[inline(always)]
pub(crate) fn relu(v: f32) -> f32 {
    if v > 0.0 { v } else { 0.0 }
}

/// `1 / (1 + e^−v)` on [`exp_poly`]: libm's `expf` is a call per value that no loop
/// vectorises (in wasm the fixture translator's final 1x1 + sigmoid took 1.3 ms of its 41).
#[inline(always)]
pub(crate) fn sigmoid(v: f32) -> f32 {
    1.0 / (1.0 + exp_poly(-v))
}

/// `e^x` without a call or a branch, so that loops over planes vectorise: `x` clamped to
/// [−87, 88] (the normal range), `k = round(x / ln 2)` by the 1.5·2²³ rounding trick,
/// `r = x − k ln 2` in two parts (Cody & Waite), a degree-7 Taylor polynomial of `e^r` on
/// |r| ≤ ln 2 / 2 (truncation under 1e-8), times `2^k` built in the exponent bits. Relative
/// error within a few ulp of f32 (tested against f64's `exp`).
#[inline(always)]
pub(crate) fn exp_poly(x: f32) -> f32 {
    pub(crate) const ROUND: f32 = 12_582_912.0; // 1.5 · 2²³
    pub(crate) const LN2_HI: f32 = 0.693_359_4; // ln 2's leading bits (exact in f32, k·LN2_HI exact)
    pub(crate) const LN2_LO: f32 = -2.121_944_4e-4; // ln 2 − LN2_HI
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
pub(crate) fn max(a: f32, b: f32) -> f32 {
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
pub(crate) fn pad_plane(
    src: &[f32],
    h: usize,
    w: usize,
    pads: [usize; 4],
    mode: Pad,
    dst: &mut [f32],
) {
    let hp = h + pads[0] + pads[2];
    pad_rows_strided(src, h, w, pads, mode, dst, w + pads[1] + pads[3], 0..hp);
}

/// Rows `rows` of [`pad_plane`]'s padded plane, in rows `stride` wide (at least `w + l + r`;
/// zeros past the padding), into `dst` (`rows.len()` rows): the whole plane, or a band of it
/// for a caller that never holds the whole padded map.
#[allow(clippy::too_many_arguments)]
pub(crate) fn pad_rows_strided(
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
    ($($(#[$m:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $body:block)*) => {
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
        $($(#[$m])* $vis fn $name($($arg: $ty),*) {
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
pub(crate) fn add_into(out: &mut [f32], a: &[f32], b: &[f32]) {
    out.iter_mut()
        .zip(a.iter().zip(b))
        .for_each(|(o, (a, b))| *o = a + b);
}

#[inline(always)]
pub(crate) fn sub_into(out: &mut [f32], a: &[f32], b: &[f32]) {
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
    pub(crate) fn winograd_input(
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
    pub(crate) fn epilogue(v: &mut [f32], bias: f32, act: Act, skip: Option<&[f32]>) {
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
    pub(crate) fn deinterleave(row: &[f32], even: &mut [f32], odd: &mut [f32]) {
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
    pub(crate) fn sum3(out: &mut [f32], p: &[f32], q: &[f32], r: &[f32]) {
        out.iter_mut()
            .zip(p.iter().zip(q.iter().zip(r)))
            .for_each(|(o, (p, (q, r)))| *o = p + q + r);
    }

    /// `out = p − q − r`
    pub(crate) fn diff3(out: &mut [f32], p: &[f32], q: &[f32], r: &[f32]) {
        out.iter_mut()
            .zip(p.iter().zip(q.iter().zip(r)))
            .for_each(|(o, (p, (q, r)))| *o = p - q - r);
    }

    /// `out[2j] = a[j] + bias`, `out[2j+1] = b[j] + bias`.
    pub(crate) fn interleave(out: &mut [f32], a: &[f32], b: &[f32], bias: f32) {
        out.chunks_exact_mut(2)
            .zip(a.iter().zip(b))
            .for_each(|(o, (a, b))| {
                o[0] = a + bias;
                o[1] = b + bias;
            });
    }

    /// `v[i] += bias[i mod n]`, then the activation (`n = bias.len()`).
    pub(crate) fn bias_act(v: &mut [f32], bias: &[f32], act: Act) {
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
    pub(crate) fn add_assign(out: &mut [f32], a: &[f32]) {
        out.iter_mut().zip(a).for_each(|(o, a)| *o += a);
    }

    /// `out += k · a`
    pub(crate) fn axpy(out: &mut [f32], k: f32, a: &[f32]) {
        out.iter_mut().zip(a).for_each(|(o, a)| *o += k * a);
    }
}

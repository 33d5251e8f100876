//! A register-tiled matrix product `out[pixels×cout] = x[pixels×cin] · w[cout×cin]ᵀ` for the
//! encoder's pointwise convolutions and the translator's Winograd products in WebAssembly: tiles of up to 4 pixels by 8 outputs
//! (8 accumulators, within the 16 vector registers a wasm engine maps SIMD128 onto), the input
//! read in place, the weights packed per 8-column tile, bias, ReLU and skip in the store. The
//! `gemm` crate packs both operands on every call, which in wasm costs as much as the products
//! for k = cin as small as 16. Generic over a 4-lane vector ([`Lanes`]) so that the same code
//! is tested natively on a portable one.

/// Output columns per register tile (two 4-lane vectors).
pub const COLS: usize = 8;

/// A 4-lane f32 vector.
pub trait Lanes: Copy {
    fn splat(v: f32) -> Self;
    /// # Safety
    /// Four floats readable at `p`.
    unsafe fn load(p: *const f32) -> Self;
    /// # Safety
    /// Four floats writable at `p`.
    unsafe fn store(self, p: *mut f32);
    fn add(self, o: Self) -> Self;
    fn mul(self, o: Self) -> Self;
    /// `v > 0 ? v : 0` per lane (0 for NaN and −0, as [`super::relu`]).
    fn relu(self) -> Self;
    /// The 4x4 transpose: lane j of result i is lane i of `rows[j]`.
    fn transpose4(rows: [Self; 4]) -> [Self; 4];
}

/// Plain arrays: what the native tests run the kernel on.
#[cfg(test)]
#[derive(Clone, Copy)]
pub struct Portable([f32; 4]);

#[cfg(test)]
impl Lanes for Portable {
    fn splat(v: f32) -> Self {
        Portable([v; 4])
    }
    unsafe fn load(p: *const f32) -> Self {
        // SAFETY: the caller vouches for four readable floats.
        Portable(unsafe { std::ptr::read_unaligned(p as *const [f32; 4]) })
    }
    unsafe fn store(self, p: *mut f32) {
        // SAFETY: the caller vouches for four writable floats.
        unsafe { std::ptr::write_unaligned(p as *mut [f32; 4], self.0) }
    }
    fn add(self, o: Self) -> Self {
        Portable(std::array::from_fn(|i| self.0[i] + o.0[i]))
    }
    fn mul(self, o: Self) -> Self {
        Portable(std::array::from_fn(|i| self.0[i] * o.0[i]))
    }
    fn relu(self) -> Self {
        Portable(self.0.map(super::relu))
    }
    fn transpose4(rows: [Self; 4]) -> [Self; 4] {
        std::array::from_fn(|i| Portable(std::array::from_fn(|j| rows[j].0[i])))
    }
}

/// WebAssembly SIMD128.
#[cfg(all(target_arch = "wasm32", target_feature = "simd128"))]
#[derive(Clone, Copy)]
pub struct Simd128(core::arch::wasm32::v128);

#[cfg(all(target_arch = "wasm32", target_feature = "simd128"))]
impl Lanes for Simd128 {
    #[inline(always)]
    fn splat(v: f32) -> Self {
        Simd128(core::arch::wasm32::f32x4_splat(v))
    }
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        use core::arch::wasm32::*;
        // SAFETY: the caller vouches for four readable floats (v128_load is unaligned).
        Simd128(unsafe { v128_load(p as *const v128) })
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32) {
        use core::arch::wasm32::*;
        // SAFETY: the caller vouches for four writable floats.
        unsafe { v128_store(p as *mut v128, self.0) }
    }
    #[inline(always)]
    fn add(self, o: Self) -> Self {
        Simd128(core::arch::wasm32::f32x4_add(self.0, o.0))
    }
    #[inline(always)]
    fn mul(self, o: Self) -> Self {
        Simd128(core::arch::wasm32::f32x4_mul(self.0, o.0))
    }
    #[inline(always)]
    fn relu(self) -> Self {
        use core::arch::wasm32::*;
        // pmax(0, v) = 0 < v ? v : 0.
        Simd128(f32x4_pmax(f32x4_splat(0.0), self.0))
    }
    #[inline(always)]
    fn transpose4(rows: [Self; 4]) -> [Self; 4] {
        use core::arch::wasm32::*;
        let [a, b, c, d] = rows.map(|r| r.0);
        let (ab_lo, cd_lo) = (
            i32x4_shuffle::<0, 4, 1, 5>(a, b),
            i32x4_shuffle::<0, 4, 1, 5>(c, d),
        );
        let (ab_hi, cd_hi) = (
            i32x4_shuffle::<2, 6, 3, 7>(a, b),
            i32x4_shuffle::<2, 6, 3, 7>(c, d),
        );
        [
            Simd128(i32x4_shuffle::<0, 1, 4, 5>(ab_lo, cd_lo)),
            Simd128(i32x4_shuffle::<2, 3, 6, 7>(ab_lo, cd_lo)),
            Simd128(i32x4_shuffle::<0, 1, 4, 5>(ab_hi, cd_hi)),
            Simd128(i32x4_shuffle::<2, 3, 6, 7>(ab_hi, cd_hi)),
        ]
    }
}

/// `w(co, ci)` packed for [`matmul_tiled`]: `[⌈cout/8⌉][cin][8]`, zero past `cout`.
pub fn pack(cout: usize, cin: usize, w: impl Fn(usize, usize) -> f32) -> Vec<f32> {
    let mut p = vec![0.0; cout.div_ceil(COLS) * cin * COLS];
    for co in 0..cout {
        let (t, j) = (co / COLS, co % COLS);
        for ci in 0..cin {
            p[(t * cin + ci) * COLS + j] = w(co, ci);
        }
    }
    p
}

/// `bias` zero-padded to a whole number of tiles.
pub fn pack_bias(bias: &[f32]) -> Vec<f32> {
    let mut b = bias.to_vec();
    b.resize(bias.len().div_ceil(COLS) * COLS, 0.0);
    b
}

/// What one product reads and writes (checked once by [`matmul_tiled`]).
pub struct Operands<'a> {
    /// `[px, cout]` row-major, or with `out_ld` = Some(ld) column-major, element (p, co) at
    /// `co·ld + p` (what Winograd's output transform reads).
    pub out: &'a mut [f32],
    pub out_ld: Option<usize>,
    /// Element (pixel p, channel ci) at `p·xs[0] + ci·xs[1]`.
    pub x: &'a [f32],
    pub xs: [usize; 2],
    /// From [`pack`].
    pub w: &'a [f32],
    /// From [`pack_bias`].
    pub bias: &'a [f32],
    /// Added after the activation, `[px, cout]`.
    pub skip: Option<&'a [f32]>,
    pub px: usize,
    pub cin: usize,
    pub cout: usize,
    pub relu: bool,
}

/// `out[p, co] = act(bias[co] + Σ_ci x[p, ci] · w[co, ci]) + skip[p, co]`. Panics when a slice
/// has the wrong length.
pub fn matmul_tiled<V: Lanes>(o: Operands) {
    let Operands {
        out,
        out_ld,
        x,
        xs,
        w,
        bias,
        skip,
        px,
        cin,
        cout,
        relu,
    } = o;
    let tiles = cout.div_ceil(COLS);
    match out_ld {
        None => assert_eq!(out.len(), px * cout, "pointwise output"),
        Some(ld) => {
            assert!(
                ld >= px && out.len() >= (cout - 1) * ld + px,
                "column-major output"
            );
            assert!(skip.is_none(), "no skip with a column-major output");
        }
    }
    if px == 0 {
        return;
    }
    assert!(
        cin == 0 || x.len() > (px - 1) * xs[0] + (cin - 1) * xs[1],
        "pointwise input"
    );
    assert_eq!(w.len(), tiles * cin * COLS, "packed pointwise weights");
    assert_eq!(bias.len(), tiles * COLS, "packed bias");
    assert!(skip.is_none_or(|s| s.len() == px * cout), "skip shape");
    for t in 0..tiles {
        let co = t * COLS;
        let tile = Tile {
            out_ld,
            x,
            xs,
            w: &w[t * cin * COLS..(t + 1) * cin * COLS],
            bias: &bias[co..co + COLS],
            skip,
            co,
            width: (cout - co).min(COLS),
            cin,
            cout,
            relu,
        };
        let mut p = 0;
        while p < px {
            p += match px - p {
                4.. => tile.run::<V, 4>(out, p),
                3 => tile.run::<V, 3>(out, p),
                2 => tile.run::<V, 2>(out, p),
                _ => tile.run::<V, 1>(out, p),
            };
        }
    }
}

/// One column tile of [`matmul_tiled`] (slices checked there).
struct Tile<'a> {
    out_ld: Option<usize>,
    x: &'a [f32],
    xs: [usize; 2],
    /// This tile's packed weights, `[cin][8]`.
    w: &'a [f32],
    /// This tile's 8 bias values.
    bias: &'a [f32],
    skip: Option<&'a [f32]>,
    co: usize,
    width: usize,
    cin: usize,
    cout: usize,
    relu: bool,
}

impl Tile<'_> {
    /// Pixels `p..p + R` (`p + R ≤ px`): returns R.
    #[inline(always)]
    fn run<V: Lanes, const R: usize>(&self, out: &mut [f32], p: usize) -> usize {
        let (cin, cout, co, [xs0, xs1]) = (self.cin, self.cout, self.co, self.xs);
        match self.out_ld {
            None => assert!((p + R) * cout <= out.len()),
            Some(ld) => assert!(p + R <= ld && (cout - 1) * ld + p + R <= out.len()),
        }
        // SAFETY: bias and each packed weight row hold 8 floats; pixels p..p+R ≤ px and
        // channels < cin lie inside x (checked by matmul_tiled) and out (asserted); full-width
        // stores write co..co+8 ≤ cout, narrower tiles go through `lanes`.
        unsafe {
            let b0 = V::load(self.bias.as_ptr());
            let b1 = V::load(self.bias.as_ptr().add(4));
            let mut a0 = [b0; R];
            let mut a1 = [b1; R];
            let xp = self.x.as_ptr().add(p * xs0);
            let wp = self.w.as_ptr();
            for ci in 0..cin {
                let w0 = V::load(wp.add(ci * COLS));
                let w1 = V::load(wp.add(ci * COLS + 4));
                for r in 0..R {
                    let xv = V::splat(*xp.add(r * xs0 + ci * xs1));
                    a0[r] = a0[r].add(xv.mul(w0));
                    a1[r] = a1[r].add(xv.mul(w1));
                }
            }
            if self.relu {
                a0 = a0.map(V::relu);
                a1 = a1.map(V::relu);
            }
            if let Some(ld) = self.out_ld {
                // Column-major: four pixels of one column per store where the tile is full.
                if R == 4 {
                    let rows = |a: &[V; R]| std::array::from_fn(|r| a[r]);
                    let cols = [V::transpose4(rows(&a0)), V::transpose4(rows(&a1))];
                    for j in 0..self.width {
                        cols[j / 4][j % 4].store(out.as_mut_ptr().add((co + j) * ld + p));
                    }
                } else {
                    for r in 0..R {
                        let mut lanes = [0.0f32; COLS];
                        a0[r].store(lanes.as_mut_ptr());
                        a1[r].store(lanes.as_mut_ptr().add(4));
                        for (j, v) in lanes[..self.width].iter().enumerate() {
                            out[(co + j) * ld + p + r] = *v;
                        }
                    }
                }
                return R;
            }
            for r in 0..R {
                let (mut v0, mut v1) = (a0[r], a1[r]);
                let o = (p + r) * cout + co;
                if self.width == COLS {
                    if let Some(s) = self.skip {
                        v0 = v0.add(V::load(s.as_ptr().add(o)));
                        v1 = v1.add(V::load(s.as_ptr().add(o + 4)));
                    }
                    v0.store(out.as_mut_ptr().add(o));
                    v1.store(out.as_mut_ptr().add(o + 4));
                } else {
                    let mut lanes = [0.0f32; COLS];
                    v0.store(lanes.as_mut_ptr());
                    v1.store(lanes.as_mut_ptr().add(4));
                    for (j, v) in lanes[..self.width].iter().enumerate() {
                        out[o + j] = v + self.skip.map_or(0.0, |s| s[o + j]);
                    }
                }
            }
        }
        R
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tiled_products_with_bias_relu_and_skip_match_the_definition() {
        let rand = super::super::tests::rand;
        // Row tails 1..3 and column tails (< 8) included.
        for (px, cin, cout, pixel_major) in [
            (13, 5, 7, true),
            (9, 16, 40, false),
            (27, 3, 64, true),
            (1, 33, 17, false),
            (6, 24, 72, true),
        ] {
            let x = rand(px * cin, 1);
            let xs = if pixel_major { [cin, 1] } else { [1, px] };
            let w = rand(cout * cin, 2);
            let b = rand(cout, 3);
            let skip = rand(px * cout, 4);
            let wp = pack(cout, cin, |co, ci| w[co * cin + ci]);
            let bp = pack_bias(&b);
            for (relu, with_skip, col_major) in [
                (true, true, false),
                (false, false, false),
                (true, false, false),
                (true, false, true),
                (false, false, true),
            ] {
                // Column-major with a leading dimension past px, as Winograd's blocks have.
                let ld = px + 3;
                let at = |p: usize, co: usize| {
                    if col_major {
                        co * ld + p
                    } else {
                        p * cout + co
                    }
                };
                let mut out = vec![f32::NAN; if col_major { cout * ld } else { px * cout }];
                matmul_tiled::<Portable>(Operands {
                    out: &mut out,
                    out_ld: col_major.then_some(ld),
                    x: &x,
                    xs,
                    w: &wp,
                    bias: &bp,
                    skip: with_skip.then_some(&skip[..]),
                    px,
                    cin,
                    cout,
                    relu,
                });
                for p in 0..px {
                    for co in 0..cout {
                        let mut acc = b[co] as f64;
                        for ci in 0..cin {
                            acc += (x[p * xs[0] + ci * xs[1]] * w[co * cin + ci]) as f64;
                        }
                        if relu {
                            acc = acc.max(0.0);
                        }
                        let want = acc as f32 + if with_skip { skip[p * cout + co] } else { 0.0 };
                        let got = out[at(p, co)];
                        assert!(
                            (got - want).abs() <= 1e-5,
                            "{px}x{cin}x{cout} ({p}, {co}): {got} vs {want}"
                        );
                    }
                }
            }
        }
    }
}

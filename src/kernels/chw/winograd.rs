//! Dense 3x3 convolution by Winograd F(2x2, 3x3) on CHW maps, split over threads by blocks of
//! tile rows or, where the transformed weights outgrow the cache, by output channels.

use crate::kernels::*;

/// One Winograd worker's small buffers (transform rows, a zero bias for wasm's products).
pub(crate) struct Small {
    pub(crate) e: Vec<f32>,
    pub(crate) mm: Vec<f32>,
    pub(crate) y: Vec<f32>,
    pub(crate) mt: Vec<f32>,
    pub(crate) yt: Vec<f32>,
    pub(crate) zero_bias: Vec<f32>,
}

impl Small {
    pub(crate) fn new(tw: usize, cout: usize) -> Self {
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

/// Dense 3x3 convolution, stride 1, one pixel of zero or reflected padding, by Winograd's
/// F(2x2, 3x3): each 2x2 output tile costs 16 multiply-adds per channel pair instead of 36, as
/// 16 matrix products `U_ξ[cout×cin] · V_ξ[cin×tiles]` between the transforms (Lavin & Gray
/// 2016). Filters are transformed once, at construction.
#[derive(Debug, Clone)]
pub struct Winograd3x3 {
    pub(crate) cout: usize,
    pub(crate) cin: usize,
    /// `U = G g Gᵀ` as `[16, cout, cin]`, or `[16, cin, cout]` when cout is a multiple of 64
    /// (the tile-major products).
    pub(crate) u: Vec<f32>,
    pub(crate) b: Vec<f32>,
    pub(crate) act: Act,
    pub(crate) pad: Pad,
}

/// Tiles per block of work: V and M of a block fit in a few MB of cache.
pub(crate) const WINOGRAD_BLOCK_BYTES: usize = 3 << 20;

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
    pub(crate) fn forward_for(&self, x: &Fmap, workers: usize) -> Fmap {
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
    pub(crate) unsafe fn block(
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

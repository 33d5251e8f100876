//! Natively with AVX-512 or AVX2: an inverted-residual block's three convolutions fused over
//! bands of rows, so the expanded map never leaves the cache.

use super::*;

/// An inverted-residual block — expansion 1x1 (optional), depthwise 3x3, projection 1x1, the
/// block's input added when `skip` — over bands of output rows, so that the expanded and
/// depthwise maps (3 MiB at 112x112x64) only ever exist a band at a time, in L2: at the
/// encoder's large maps each layer alone is bound by memory traffic. Consecutive bands share
/// the expanded rows their taps overlap on (kept, not recomputed). `None` where it does not
/// pay or cannot run (neither AVX-512 nor AVX2, maps under 28x28): the caller runs the layers
/// one by one.
#[cfg(target_arch = "x86_64")]
pub fn fused_block(
    expand: Option<&PointwiseHwc>,
    dw: &DepthwiseHwc,
    project: &PointwiseHwc,
    x: &Hwc,
    skip: bool,
) -> Option<Hwc> {
    // Bands of 128 KiB of expanded rows: 128 and 256 timed alike here (2 MiB of L2), and
    // smaller leaves room on CPUs with less.
    (x.h * x.w >= 784 && Isa::detect().is_some())
        .then(|| fused_bands(expand, dw, project, x, skip, 128 << 10))
}

/// [`fused_block`] with bands of about `band_bytes` of expanded rows (at least three rows).
#[cfg(target_arch = "x86_64")]
pub(crate) fn fused_bands(
    expand: Option<&PointwiseHwc>,
    dw: &DepthwiseHwc,
    project: &PointwiseHwc,
    x: &Hwc,
    skip: bool,
    band_bytes: usize,
) -> Hwc {
    let (h, w, cin) = (x.h, x.w, x.c);
    let ce = dw.b.len();
    let s = dw.stride;
    let (oh, ow) = (h.div_ceil(s), w.div_ceil(s));
    assert!(
        expand.map_or(cin, |e| {
            assert_eq!(e.cin, cin, "expansion input channels");
            e.cout
        }) == ce
            && project.cin == ce,
        "block channels"
    );
    if skip {
        assert!(s == 1 && project.cout == cin, "a skip needs equal shapes");
    }
    let [pt, _, _, _] = same_padding(h, w, 3, s);
    let row = w * ce;
    let rows_in = (band_bytes / (4 * row)).max(3);
    let band = (rows_in - 3) / s + 1;
    let mut out = Hwc::scratch(oh, ow, project.cout);
    let mut ebuf = match expand {
        Some(_) => scratch(((band - 1) * s + 3) * row),
        None => Vec::new(),
    };
    let mut dbuf = scratch(band * ow * ce);
    // Expanded rows [have.0, have.1) of the map, held at the start of `ebuf`.
    let mut have = (0, 0);
    let mut oy0 = 0;
    while oy0 < oh {
        let oy1 = (oy0 + band).min(oh);
        let need0 = (oy0 * s).saturating_sub(pt);
        let need1 = ((oy1 - 1) * s + 3).saturating_sub(pt).min(h);
        let rows: &[f32] = match expand {
            Some(e) => {
                let keep0 = need0.clamp(have.0, have.1);
                ebuf.copy_within((keep0 - have.0) * row..(have.1 - have.0) * row, 0);
                let from = have.1.max(need0);
                e.forward_band(
                    &x.data[from * w * cin..need1 * w * cin],
                    &mut ebuf[(from - need0) * row..(need1 - need0) * row],
                    None,
                );
                have = (need0, need1);
                &ebuf[..(need1 - need0) * row]
            }
            None => &x.data[need0 * row..need1 * row],
        };
        let d = &mut dbuf[..(oy1 - oy0) * ow * ce];
        dw.forward_rows(rows, need0, [h, w], oy0..oy1, d);
        let pc = project.cout;
        project.forward_band(
            d,
            &mut out.data[oy0 * ow * pc..oy1 * ow * pc],
            skip.then(|| &x.data[oy0 * w * cin..oy1 * w * cin]),
        );
        oy0 = oy1;
    }
    recycle(ebuf);
    recycle(dbuf);
    out
}

/// Output channels per block of the direct 1x1 kernels: as many vectors as six pixels' sums
/// keep in registers.
#[cfg(target_arch = "x86_64")]
pub(crate) fn pw_block(isa: Isa) -> usize {
    match isa {
        Isa::Avx512 => 64,
        Isa::Avx2 => 16,
    }
}

/// Prefetches, a share per tile, the next block's weights (`lines` cache lines from `next`)
/// towards L2 while this block runs: in the network the weights come from L3 (tens of MB a
/// forward pass), and the small deep maps have few tiles to hide that in.
#[cfg(target_arch = "x86_64")]
pub(crate) struct NextWeights {
    pub(crate) next: Option<(*const f32, usize)>,
    pub(crate) tiles: usize,
    pub(crate) fetched: usize,
}

#[cfg(target_arch = "x86_64")]
impl NextWeights {
    /// After tile `tile` of `tiles`.
    pub(crate) fn after(&mut self, tile: usize) {
        if let Some((ptr, lines)) = self.next {
            let upto = lines * (tile + 1) / self.tiles;
            while self.fetched < upto {
                // SAFETY: a prefetch has no effect on memory; the address is inside the
                // weights (`lines` lines from `ptr`).
                unsafe {
                    use std::arch::x86_64::{_MM_HINT_T1, _mm_prefetch};
                    _mm_prefetch::<_MM_HINT_T1>(ptr.add(self.fetched * 16) as *const i8);
                }
                self.fetched += 1;
            }
        }
    }
}

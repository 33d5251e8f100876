//! 2x2 stride-2 max-pooling of a CHW map.

use crate::kernels::*;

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

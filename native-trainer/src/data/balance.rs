//! Expression balance: draw weights that favour photos with rare expressions.

/// Detected expression of MediaPipe's 478 points, measured as `smirk evaluate` measures a
/// reconstruction: `[mean eye closure of both eyes, inner-lip gap / inter-ocular distance]`.
pub fn expression_measure(points: &[[f32; 2]]) -> Option<[f32; 2]> {
    use smirk::eval::{EYES, INNER_LIP_MIDPOINTS, OUTER_EYE_CORNERS, landmark_ratio};
    let all: Vec<u32> = (0..points.len() as u32).collect();
    let ratio = |g, n| landmark_ratio(points, &all, g, n).ok();
    let eyes = EYES
        .iter()
        .map(|&(gap, norm)| ratio(gap, norm).map(|r| 1.0 - r))
        .sum::<Option<f32>>()?
        / EYES.len() as f32;
    let mouth = ratio(INNER_LIP_MIDPOINTS, OUTER_EYE_CORNERS)?;
    (eyes.is_finite() && mouth.is_finite()).then_some([eyes, mouth])
}

/// Bins of each measure in [`expression_weights`].
pub const BALANCE_BINS: usize = 10;

/// Draw weights that favour rare expressions (closed eyes, wide-open mouths are a few percent
/// of face photos, so a uniform draw hardly teaches them): each measure is cut into
/// [`BALANCE_BINS`] equal-width bins over its range, an item's weight per measure is
/// `(mean bin count / its bin's count)^strength`, and the two multiply. `strength` 0 is
/// uniform; at 1 each occupied bin of one measure alone would be drawn equally often. Items
/// without a measure get weight 1. (Per-image datasets read every landmark file once for it.)
pub fn expression_weights(measures: &[Option<[f32; 2]>], strength: f64) -> Vec<f64> {
    let mut w = vec![1.0f64; measures.len()];
    if strength <= 0.0 {
        return w;
    }
    for m in 0..2 {
        let vals: Vec<(usize, f32)> = measures
            .iter()
            .enumerate()
            .filter_map(|(i, x)| x.map(|x| (i, x[m])))
            .collect();
        let (lo, hi) = vals
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &(_, v)| {
                (lo.min(v), hi.max(v))
            });
        if vals.is_empty() || hi <= lo {
            continue;
        }
        let bin =
            |v: f32| (((v - lo) / (hi - lo) * BALANCE_BINS as f32) as usize).min(BALANCE_BINS - 1);
        let mut count = [0usize; BALANCE_BINS];
        for &(_, v) in &vals {
            count[bin(v)] += 1;
        }
        let occupied = count.iter().filter(|&&c| c > 0).count();
        let mean = vals.len() as f64 / occupied as f64;
        for &(i, v) in &vals {
            w[i] *= (mean / count[bin(v)] as f64).powf(strength);
        }
    }
    w
}

//! How steady and how late a track is: jitter (landmark acceleration), variance on the
//! stillest second, and the lag of the smoothed jaw opening and expression behind the raw
//! reads on the fastest stretch. Both series of one run (raw and smoothed) are measured the
//! same way, so a run reports both.
//!
//! Rules, fixed before looking at any clip:
//! - face size: the square root of the area of the raw landmarks' box in that frame;
//! - jitter: the mean over frames (with both neighbours found) and the projected points of
//!   `|p[t+1] − 2p[t] + p[t−1]|`, over the face size;
//! - the still window: the 1 s of frames whose raw landmarks move least (mean first difference
//!   over the face size); variances are taken there;
//! - the fast window: the 2 s (or the whole clip when shorter) where the raw jaw opening moves
//!   most (sum of `|Δ jaw[0]|`); the lag is the shift of the smoothed series, −0.5 to 0.5 s, with
//!   the least mean squared difference to the raw, refined to a fraction of a frame by a
//!   parabola through the best shift and its neighbours.

use serde::Serialize;

use crate::params::FaceParams;

/// What stats read of one frame.
#[derive(Debug, Clone)]
pub struct Sample {
    pub time_s: f64,
    pub found: bool,
    /// The raw read's projected landmarks and the smoothed ones (photo pixels).
    pub raw_landmarks: Vec<[f32; 2]>,
    pub landmarks: Vec<[f32; 2]>,
    pub raw: FaceParams,
    pub params: FaceParams,
}

/// One series' steadiness.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Steadiness {
    /// Mean landmark acceleration per frame, as a fraction of the face size.
    pub jitter: f64,
    /// On the still window: the landmarks' standard deviation about their mean (fraction of the
    /// face size, mean over points), the expression coefficients' variance (mean over them) and
    /// the jaw opening's (rad²).
    pub still_landmark_std: Option<f64>,
    pub still_expression_var: Option<f64>,
    pub still_jaw_var: Option<f64>,
}

/// The lag of the smoothed series behind the raw one.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Lag {
    /// [start, end] seconds of the fast window.
    pub window_s: [f64; 2],
    pub jaw_ms: f64,
    pub expression_ms: f64,
}

#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct TrackStats {
    pub frames: usize,
    pub found: usize,
    /// [start, end] seconds of the still window.
    pub still_window_s: Option<[f64; 2]>,
    pub raw: Steadiness,
    pub smoothed: Steadiness,
    pub lag: Option<Lag>,
}

/// The mean frame period (seconds) of `times`, or 1/30 with fewer than two.
fn period(times: &[f64]) -> f64 {
    match times {
        [first, .., last] if last > first => (last - first) / (times.len() - 1) as f64,
        _ => 1.0 / 30.0,
    }
}

fn face_size(points: &[[f32; 2]]) -> f64 {
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in points {
        for d in 0..2 {
            lo[d] = lo[d].min(p[d] as f64);
            hi[d] = hi[d].max(p[d] as f64);
        }
    }
    ((hi[0] - lo[0]) * (hi[1] - lo[1]))
        .max(0.0)
        .sqrt()
        .max(1e-9)
}

/// Mean over points of `|Σ c_k p_k|` for point sets `sets` and weights `c`.
fn combined(sets: &[&[[f32; 2]]], c: &[f64]) -> f64 {
    let n = sets[0].len();
    let mut sum = 0.0;
    for i in 0..n {
        let (mut x, mut y) = (0.0, 0.0);
        for (s, w) in sets.iter().zip(c) {
            x += w * s[i][0] as f64;
            y += w * s[i][1] as f64;
        }
        sum += (x * x + y * y).sqrt();
    }
    sum / n.max(1) as f64
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len().max(1) as f64
}

fn variance(v: &[f64]) -> f64 {
    let m = mean(v);
    v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / v.len().max(1) as f64
}

/// The start of the `len`-frame window of found frames with the least (`most: false`) or most
/// cost, the cost of frame `t` being `step(t)` (`None` where undefined, which a window skips).
fn best_window(
    n: usize,
    len: usize,
    most: bool,
    step: impl Fn(usize) -> Option<f64>,
) -> Option<usize> {
    if len == 0 || n < len {
        return None;
    }
    let costs: Vec<Option<f64>> = (0..n).map(step).collect();
    let mut best: Option<(usize, f64)> = None;
    for start in 0..=n - len {
        let Some(c) = costs[start + 1..start + len]
            .iter()
            .copied()
            .sum::<Option<f64>>()
        else {
            continue;
        };
        let better = match best {
            None => true,
            Some((_, b)) => (most && c > b) || (!most && c < b),
        };
        if better {
            best = Some((start, c));
        }
    }
    best.map(|(s, _)| s)
}

/// The shift `k` (frames, fractional, positive: the smoothed series is late) minimising the
/// mean of `dist(raw[t], smooth[t + k])` over `t` in `range` (where `t + k` is a frame), for
/// `k` in `−max_shift..=max_shift`.
pub fn best_shift(
    range: std::ops::Range<usize>,
    max_shift: usize,
    n: usize,
    dist: impl Fn(usize, usize) -> f64,
) -> Option<f64> {
    let m = max_shift as i64;
    let cost = |k: i64| {
        let d: Vec<f64> = range
            .clone()
            .filter(|&t| (0..n as i64).contains(&(t as i64 + k)))
            .map(|t| dist(t, (t as i64 + k) as usize))
            .collect();
        if d.is_empty() {
            f64::INFINITY
        } else {
            mean(&d)
        }
    };
    let costs: Vec<f64> = (-m..=m).map(cost).collect();
    let (i, _) = costs
        .iter()
        .enumerate()
        .filter(|(_, c)| c.is_finite())
        .min_by(|a, b| a.1.total_cmp(b.1))?;
    let k = i as f64 - m as f64;
    if i == 0 || i + 1 >= costs.len() || !costs[i + 1].is_finite() || !costs[i - 1].is_finite() {
        return Some(k);
    }
    let (a, b, c) = (costs[i - 1], costs[i], costs[i + 1]);
    let curvature = a - 2.0 * b + c;
    Some(if curvature > 0.0 {
        k + 0.5 * (a - c) / curvature
    } else {
        k
    })
}

/// The stats of a track (frames in order).
pub fn track_stats(frames: &[Sample]) -> TrackStats {
    let n = frames.len();
    let found = frames.iter().filter(|f| f.found).count();
    let dt = period(&frames.iter().map(|f| f.time_s).collect::<Vec<_>>());
    let size: Vec<f64> = frames.iter().map(|f| face_size(&f.raw_landmarks)).collect();
    let ok = |t: usize| frames[t].found && !frames[t].raw_landmarks.is_empty();
    // Still window: least raw landmark motion, frame t's cost its step from t − 1.
    let still_len = ((1.0 / dt).round() as usize).max(3);
    let step = |t: usize| {
        (t > 0 && ok(t) && ok(t - 1)).then(|| {
            combined(
                &[&frames[t].raw_landmarks, &frames[t - 1].raw_landmarks],
                &[1.0, -1.0],
            ) / size[t]
        })
    };
    let still = best_window(n, still_len, false, step);
    let steadiness = |smoothed: bool| {
        let lm = |t: usize| {
            let f = &frames[t];
            if smoothed {
                f.landmarks.as_slice()
            } else {
                f.raw_landmarks.as_slice()
            }
        };
        let p = |t: usize| {
            if smoothed {
                &frames[t].params
            } else {
                &frames[t].raw
            }
        };
        let accel: Vec<f64> = (1..n.saturating_sub(1))
            .filter(|&t| ok(t - 1) && ok(t) && ok(t + 1))
            .map(|t| combined(&[lm(t + 1), lm(t), lm(t - 1)], &[1.0, -2.0, 1.0]) / size[t])
            .collect();
        let jitter = mean(&accel);
        let Some(s) = still else {
            return Steadiness {
                jitter,
                still_landmark_std: None,
                still_expression_var: None,
                still_jaw_var: None,
            };
        };
        let w: Vec<usize> = (s..s + still_len).collect();
        let points = lm(s).len();
        let face = mean(&w.iter().map(|&t| size[t]).collect::<Vec<_>>());
        let landmark_std = mean(
            &(0..points)
                .map(|i| {
                    let x: Vec<f64> = w.iter().map(|&t| lm(t)[i][0] as f64).collect();
                    let y: Vec<f64> = w.iter().map(|&t| lm(t)[i][1] as f64).collect();
                    (variance(&x) + variance(&y)).sqrt() / face
                })
                .collect::<Vec<_>>(),
        );
        let dims = p(s).expression.len();
        let expression_var = mean(
            &(0..dims)
                .map(|d| {
                    variance(
                        &w.iter()
                            .map(|&t| p(t).expression[d] as f64)
                            .collect::<Vec<_>>(),
                    )
                })
                .collect::<Vec<_>>(),
        );
        let jaw_var = variance(&w.iter().map(|&t| p(t).jaw[0] as f64).collect::<Vec<_>>());
        Steadiness {
            jitter,
            still_landmark_std: Some(landmark_std),
            still_expression_var: Some(expression_var),
            still_jaw_var: Some(jaw_var),
        }
    };
    let raw = steadiness(false);
    let smoothed = steadiness(true);
    // Fast window: most raw jaw motion.
    let fast_len = ((2.0 / dt).round() as usize).clamp(3, n.max(3));
    let jaw_step = |t: usize| {
        (t > 0 && ok(t) && ok(t - 1))
            .then(|| (frames[t].raw.jaw[0] - frames[t - 1].raw.jaw[0]).abs() as f64)
    };
    let lag = best_window(n, fast_len.min(n), true, jaw_step).and_then(|s| {
        let range = s..s + fast_len.min(n);
        let max_shift = (0.5 / dt).round() as usize;
        let jaw = best_shift(range.clone(), max_shift, n, |a, b| {
            (frames[a].raw.jaw[0] - frames[b].params.jaw[0]).powi(2) as f64
        })?;
        let expression = best_shift(range.clone(), max_shift, n, |a, b| {
            frames[a]
                .raw
                .expression
                .iter()
                .zip(&frames[b].params.expression)
                .map(|(x, y)| (x - y).powi(2) as f64)
                .sum()
        })?;
        Some(Lag {
            window_s: [frames[range.start].time_s, frames[range.end - 1].time_s],
            jaw_ms: jaw * dt * 1e3,
            expression_ms: expression * dt * 1e3,
        })
    });
    TrackStats {
        frames: n,
        found,
        still_window_s: still.map(|s| [frames[s].time_s, frames[s + still_len - 1].time_s]),
        raw,
        smoothed,
        lag,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params(jaw: f32, e: f32) -> FaceParams {
        FaceParams {
            shape: vec![0.0; 2],
            expression: vec![e, -e],
            pose: vec![0.0; 3],
            jaw: vec![jaw, 0.0, 0.0],
            eyelid: vec![0.0; 2],
            cam: vec![8.0, 0.0, 0.0],
        }
    }

    /// A square face of side 100 px at `x`, as four corner points.
    fn face(x: f32) -> Vec<[f32; 2]> {
        vec![[x, 0.0], [x + 100.0, 0.0], [x, 100.0], [x + 100.0, 100.0]]
    }

    #[test]
    fn uniform_motion_has_no_jitter_and_a_zigzag_has_its_own() {
        // Moving 3 px a frame: no acceleration. Zigzag of ±1 px: |1 − 2(−1) + 1| = 4 px, over a
        // face of 100 px.
        let mk = |x: &dyn Fn(usize) -> f32| -> Vec<Sample> {
            (0..40)
                .map(|t| Sample {
                    time_s: t as f64 / 30.0,
                    found: true,
                    raw_landmarks: face(x(t)),
                    landmarks: face(3.0 * t as f32),
                    raw: params(0.0, 0.0),
                    params: params(0.0, 0.0),
                })
                .collect()
        };
        let zig = track_stats(&mk(&|t| if t % 2 == 0 { 1.0 } else { -1.0 }));
        assert!((zig.raw.jitter - 0.04).abs() < 1e-9, "{zig:?}");
        assert!(zig.smoothed.jitter.abs() < 1e-9, "{zig:?}");
        // The zigzag's landmark spread: ±1 px about 0 on x, over 100 px.
        assert!((zig.raw.still_landmark_std.unwrap() - 0.01).abs() < 1e-9);
    }

    #[test]
    fn still_window_is_the_quietest_second() {
        // Moving except frames 50..=79 (one second at 30 fps) and a lost frame elsewhere.
        let frames: Vec<Sample> = (0..120)
            .map(|t| {
                let x = if (50..80).contains(&t) {
                    50.0
                } else {
                    t as f32
                };
                Sample {
                    time_s: t as f64 / 30.0,
                    found: t != 10,
                    raw_landmarks: face(x),
                    landmarks: face(x),
                    raw: params(0.0, 0.0),
                    params: params(0.0, 0.0),
                }
            })
            .collect();
        let s = track_stats(&frames);
        assert_eq!(s.found, 119);
        let w = s.still_window_s.unwrap();
        assert!(
            (w[0] - 50.0 / 30.0).abs() < 1e-9 && (w[1] - 79.0 / 30.0).abs() < 1e-9,
            "{w:?}"
        );
        assert_eq!(s.raw.still_landmark_std, Some(0.0));
    }

    #[test]
    fn a_delayed_copy_lags_by_its_delay() {
        // The smoothed series is the raw one 4 frames late (133 ms at 30 fps); a sine so the
        // cost has a clean minimum.
        let sig = |t: f64| (t * 0.35).sin() as f32;
        let frames: Vec<Sample> = (0..150)
            .map(|t| Sample {
                time_s: t as f64 / 30.0,
                found: true,
                raw_landmarks: face(0.0),
                landmarks: face(0.0),
                raw: params(sig(t as f64), sig(t as f64)),
                params: params(sig(t as f64 - 4.0), sig(t as f64 - 4.0)),
            })
            .collect();
        let lag = track_stats(&frames).lag.unwrap();
        assert!((lag.jaw_ms - 4000.0 / 30.0).abs() < 2.0, "{lag:?}");
        assert!((lag.expression_ms - 4000.0 / 30.0).abs() < 2.0, "{lag:?}");
        // Half a frame late: the parabola finds it between shifts.
        let k = best_shift(10..100, 10, 150, |a, b| {
            (sig(a as f64) - sig(b as f64 - 2.5)).powi(2) as f64
        })
        .unwrap();
        assert!((k - 2.5).abs() < 0.1, "{k}");
    }
}

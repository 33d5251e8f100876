//! The losses of both paths (the official `src/smirk_trainer.py`'s `step1` and `step2`) as
//! tensor functions, plus the weight-free perceptual substitute used when no VGG16 weights are
//! supplied: 1 − MS-SSIM (Wang et al. 2003) with a Gaussian window, over as many scales as the
//! image size allows.

use burn::tensor::module::{avg_pool2d, conv2d};
use burn::tensor::ops::{AvgPoolOptions, ConvOptions};
use burn::tensor::{Int, Tensor, TensorData};

mod pose;
pub use pose::pose_teacher_loss;

/// Mean squared error over all elements.
pub fn mse<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> Tensor<1> {
    (a - b).powi_scalar(2).mean()
}

/// Mean absolute error over all elements.
pub fn l1<const D: usize>(a: Tensor<D>, b: Tensor<D>) -> Tensor<1> {
    (a - b).abs().mean()
}

/// MediaPipe's upper/lower eyelid pairs (subject's right eye, then left): the eye-closure term.
pub const EYE_PAIRS: [[u32; 2]; 6] = [
    [159, 145],
    [158, 153],
    [160, 144],
    [386, 374],
    [385, 380],
    [387, 373],
];
/// MediaPipe's upper/lower inner-lip pairs: the lip-gap term.
pub const LIP_PAIRS: [[u32; 2]; 3] = [[13, 14], [82, 87], [312, 317]];

/// Where the MediaPipe point pairs `pairs` sit in a model's landmark list `indices` (pairs
/// with a point the model lacks are left out).
pub fn landmark_pairs(indices: &[u32], pairs: &[[u32; 2]]) -> Vec<[usize; 2]> {
    let at = |mp: u32| indices.iter().position(|&i| i == mp);
    pairs
        .iter()
        .filter_map(|&[a, b]| Some([at(a)?, at(b)?]))
        .collect()
}

/// DECA's eye-closure / lip-gap losses: mean |(p_a − p_b) − (g_a − g_b)| over the point pairs
/// (positions in `[N, K, 2]` landmarks), so that an eye's aperture or a lip gap counts as much
/// as it matters, not as the few pixels it moves a mean landmark loss; `None` without pairs.
pub fn gap_loss(pred: Tensor<3>, gt: Tensor<3>, pairs: &[[usize; 2]]) -> Option<Tensor<1>> {
    if pairs.is_empty() {
        return None;
    }
    let device = pred.device();
    let index = |k: usize| {
        let v: Vec<i64> = pairs.iter().map(|p| p[k] as i64).collect();
        Tensor::<1, Int>::from_data(TensorData::new(v, [pairs.len()]), &device)
    };
    let (a, b) = (index(0), index(1));
    let gap = |t: Tensor<3>| t.clone().select(1, a.clone()) - t.select(1, b.clone());
    Some(l1(gap(pred), gap(gt)))
}

/// The blendshape teacher's ratios as MediaPipe point quadruples `(gap a, gap b, norm c,
/// norm d)`, ratio `|p_a − p_b| / |p_c − p_d|`, in `data::teacher_measure`'s order: inner-lip
/// gap over the eye corners, the left and the right eye's lid gap over its width, and the jaw
/// opening (nose base to lower inner lip) over the eye corners (`smirk evaluate`'s points;
/// `data::teacher_measure` is `[mouth, 1 − left, 1 − right, jaw]`).
pub const TEACHER_RATIOS: [[usize; 4]; 4] = {
    use smirk::eval::{
        EYES, INNER_LIP_MIDPOINTS as LIP, JAW_POINTS as JAW, OUTER_EYE_CORNERS as IOD,
    };
    let ((lg, ln), (rg, rn)) = (EYES[1], EYES[0]);
    [
        [LIP[0], LIP[1], IOD[0], IOD[1]],
        [lg[0], lg[1], ln[0], ln[1]],
        [rg[0], rg[1], rn[0], rn[1]],
        [JAW[0], JAW[1], IOD[0], IOD[1]],
    ]
};

/// Which columns of [`TEACHER_RATIOS`] are eye closures (targets `1 − ratio`).
const TEACHER_CLOSURES: [bool; 4] = [false, true, true, false];

/// Where each of [`TEACHER_RATIOS`]' points sits in a model's landmark list, per ratio;
/// `None` for a ratio whose points the model lacks.
pub fn teacher_points(indices: &[u32]) -> [Option<[usize; 4]>; 4] {
    let at = |mp: usize| indices.iter().position(|&i| i as usize == mp);
    TEACHER_RATIOS.map(|q| {
        let mut o = [0usize; 4];
        for (x, mp) in o.iter_mut().zip(q) {
            *x = at(mp)?;
        }
        Some(o)
    })
}

/// `v` as an index tensor for `select`.
fn indices(v: Vec<i64>, device: &burn::tensor::Device) -> Tensor<1, Int> {
    let n = v.len();
    Tensor::<1, Int>::from_data(TensorData::new(v, [n]), device)
}

/// The blendshape teacher's loss: `Σ_c w_c · mean_rows |ratio_c − target_c| / n`, over the
/// columns `c` of [`TEACHER_RATIOS`] with `w_c > 0` (`n` of them, so that equal weights give
/// the plain mean), the rows in `rows` and the projected landmarks `pred` (`[N, K, 2]`, `points`
/// from [`teacher_points`]: each used column's must be there); `targets` are the batch's `N x 4`
/// `data::teacher_measure`s, host side (eyes as closures, `1 − ratio`). `None` without rows or
/// used columns. Distances are `sqrt(d² + 1e-8)`, so a shut eye has a finite gradient.
pub fn teacher_loss(
    pred: Tensor<3>,
    targets: &[f32],
    rows: &[usize],
    points: &[Option<[usize; 4]>; 4],
    weights: [f32; 4],
) -> Option<Tensor<1>> {
    let used: Vec<usize> = (0..4).filter(|&c| weights[c] > 0.0).collect();
    if rows.is_empty() || used.is_empty() {
        return None;
    }
    let device = pred.device();
    let ints = |v: Vec<i64>| indices(v, &device);
    let p = pred.select(0, ints(rows.iter().map(|&r| r as i64).collect()));
    let quads: Vec<[usize; 4]> = used
        .iter()
        .map(|&c| points[c].expect("the used teacher columns' points"))
        .collect();
    let col = |k: usize| ints(quads.iter().map(|q| q[k] as i64).collect());
    let dist = |a: usize, b: usize| {
        (p.clone().select(1, col(a)) - p.clone().select(1, col(b)))
            .powi_scalar(2)
            .sum_dim(2)
            .add_scalar(1e-8)
            .sqrt()
    };
    let (r, u) = (rows.len(), used.len());
    let ratio = (dist(0, 1) / dist(2, 3)).reshape([r, u]);
    let want: Vec<f32> = rows
        .iter()
        .flat_map(|&i| {
            used.iter().map(move |&c| {
                let t = targets[4 * i + c];
                if TEACHER_CLOSURES[c] { 1.0 - t } else { t }
            })
        })
        .collect();
    let want = Tensor::<2>::from_data(TensorData::new(want, [r, u]), &device);
    let w: Vec<f32> = used.iter().map(|&c| weights[c]).collect();
    let w = Tensor::<2>::from_data(TensorData::new(w, [1, u]), &device);
    Some(((ratio - want).abs() * w).mean())
}

/// The blendshape teacher's order on the model's own parameters: per column of `params`
/// (`[N, 3]`: jaw opening, left and right eyelid) `1 − r`, with `r` the Pearson correlation over
/// `rows` between the column and the scores' training ranks `ranks` (`len x 3`, `jawOpen`,
/// `eyeBlinkLeft`, `eyeBlinkRight`; `data::TeacherMap::ranks`), averaged over the columns whose
/// ranks vary. Scale- and shift-free, so it orders the photos like MediaPipe's blendshape model
/// without asking for other openings than the landmarks do, and the parameters carry no face's
/// proportions (the landmark ratios of [`teacher_loss`] do). A parameter spread under
/// [`RANK_SPREAD_FLOOR`] hardly counts (its square, times the rows, is added to the column's sum
/// of squares), so a batch of near-equal values gets a bounded push.
/// `None` under 3 rows or when no column's ranks vary.
pub fn teacher_rank_loss(params: Tensor<2>, ranks: &[f32], rows: &[usize]) -> Option<Tensor<1>> {
    let r = rows.len();
    if r < 3 {
        return None;
    }
    let device = params.device();
    // per column whose ranks vary, the ranks centred and scaled to unit norm
    let mut cols = vec![];
    let mut q: Vec<Vec<f32>> = vec![];
    for c in 0..3 {
        let mean = rows.iter().map(|&i| ranks[3 * i + c]).sum::<f32>() / r as f32;
        let d: Vec<f32> = rows.iter().map(|&i| ranks[3 * i + c] - mean).collect();
        let ss: f32 = d.iter().map(|x| x * x).sum();
        if ss > 1e-8 {
            cols.push(c as i64);
            q.push(d.iter().map(|x| x / ss.sqrt()).collect());
        }
    }
    if cols.is_empty() {
        return None;
    }
    let u = cols.len();
    let ints = |v: Vec<i64>| indices(v, &device);
    let q: Vec<f32> = (0..r)
        .flat_map(|k| q.iter().map(move |col| col[k]))
        .collect();
    let q = Tensor::<2>::from_data(TensorData::new(q, [r, u]), &device);
    let p = params
        .select(0, ints(rows.iter().map(|&i| i as i64).collect()))
        .select(1, ints(cols));
    let pc = p.clone() - p.mean_dim(0);
    let floor = r as f32 * RANK_SPREAD_FLOOR * RANK_SPREAD_FLOOR;
    let norm = pc
        .clone()
        .powi_scalar(2)
        .sum_dim(0)
        .add_scalar(floor)
        .sqrt();
    let corr = (pc * q).sum_dim(0) / norm;
    Some(corr.mean().neg().add_scalar(1.0))
}

/// The jaw parameter against each photo's `jawOpen`: mean over `rows` of `|jaw − gain · score|`
/// (`jaw`: `[N, 1]`, the opening after its floor; `scores`: the batch's `N x 3` blendshape
/// scores, `jawOpen` first). Per photo, unlike [`teacher_rank_loss`]'s batch correlation, so a
/// smile's parted lips with a closed jaw (`jawOpen` ≈ 0) ask for a closed jaw there. `None`
/// without rows.
pub fn jaw_score_loss(
    jaw: Tensor<2>,
    scores: &[f32],
    rows: &[usize],
    gain: f32,
) -> Option<Tensor<1>> {
    if rows.is_empty() {
        return None;
    }
    let device = jaw.device();
    let r = rows.len();
    let target: Vec<f32> = rows.iter().map(|&i| gain * scores[3 * i]).collect();
    let target = Tensor::<2>::from_data(TensorData::new(target, [r, 1]), &device);
    let j = jaw.select(
        0,
        indices(rows.iter().map(|&i| i as i64).collect(), &device),
    );
    Some((j - target).abs().mean())
}

/// A parameter spread (standard deviation over a batch) whose square [`teacher_rank_loss`] adds
/// to each column's variance: a hundredth of an eyelid's range.
pub const RANK_SPREAD_FLOOR: f32 = 0.01;

/// mean(x²): the expression / jaw / shape regularisers (towards zero, as the official
/// `use_base_model_for_regularization: False`).
pub fn regularizer(x: Tensor<2>) -> Tensor<1> {
    x.powi_scalar(2).mean()
}

/// MSE of the 17 FAN contour points over the samples that have FAN landmarks
/// (`pred`, `gt`: `[N, 68, 2]`); `None` when no sample has them.
pub fn fan_contour_loss(pred: Tensor<3>, gt: Tensor<3>, valid: &[bool]) -> Option<Tensor<1>> {
    let rows: Vec<i64> = valid
        .iter()
        .enumerate()
        .filter(|(_, v)| **v)
        .map(|(i, _)| i as i64)
        .collect();
    if rows.is_empty() {
        return None;
    }
    let device = pred.device();
    let idx = Tensor::<1, burn::tensor::Int>::from_data(
        TensorData::new(rows.clone(), [rows.len()]),
        &device,
    );
    let [_, _, c] = pred.dims();
    let p = pred
        .select(0, idx.clone())
        .slice([0..rows.len(), 0..17, 0..c]);
    let g = gt.select(0, idx).slice([0..rows.len(), 0..17, 0..c]);
    Some(mse(p, g))
}

/// A normalised 1-D Gaussian, as the separable SSIM window.
fn gaussian(size: usize, sigma: f32) -> Vec<f32> {
    let c = (size as f32 - 1.0) / 2.0;
    let g: Vec<f32> = (0..size)
        .map(|i| (-((i as f32 - c).powi(2)) / (2.0 * sigma * sigma)).exp())
        .collect();
    let s: f32 = g.iter().sum();
    g.into_iter().map(|v| v / s).collect()
}

/// Per-channel blur with a `win x win` Gaussian (valid padding).
fn blur(x: Tensor<4>, win: usize) -> Tensor<4> {
    let [_, c, _, _] = x.dims();
    let g = gaussian(win, 1.5);
    let k: Vec<f32> = (0..c)
        .flat_map(|_| g.iter().flat_map(|a| g.iter().map(move |b| a * b)))
        .collect();
    let w = Tensor::<4>::from_data(TensorData::new(k, [c, 1, win, win]), &x.device());
    conv2d(x, w, None, ConvOptions::new([1, 1], [0, 0], [1, 1], c))
}

/// (mean SSIM, mean contrast-structure term) at one scale.
fn ssim_terms(a: Tensor<4>, b: Tensor<4>, win: usize) -> (Tensor<1>, Tensor<1>) {
    let (c1, c2) = (0.01f32.powi(2), 0.03f32.powi(2));
    let mu_a = blur(a.clone(), win);
    let mu_b = blur(b.clone(), win);
    let (aa, bb, ab) = (
        mu_a.clone().powi_scalar(2),
        mu_b.clone().powi_scalar(2),
        mu_a * mu_b,
    );
    let s_a = blur(a.clone().powi_scalar(2), win) - aa.clone();
    let s_b = blur(b.clone().powi_scalar(2), win) - bb.clone();
    let s_ab = blur(a * b, win) - ab.clone();
    let cs = (s_ab * 2.0 + c2) / (s_a + s_b + c2);
    let l = (ab * 2.0 + c1) / (aa + bb + c1);
    ((l * cs.clone()).mean(), cs.mean())
}

/// 1 − MS-SSIM of images in [0, 1] (`[N, C, H, W]`). Scales halve the image while the coarsest
/// stays at least twice the 11-px window (4 scales at 224, 2 at 64), with the standard weights
/// renormalised over the scales used.
pub fn ms_ssim_loss(a: Tensor<4>, b: Tensor<4>) -> Tensor<1> {
    const WEIGHTS: [f32; 5] = [0.0448, 0.2856, 0.3001, 0.2363, 0.1333];
    let win = 11;
    let [_, _, h, w] = a.dims();
    let mut scales = 1;
    while scales < 5 && (h.min(w) >> scales) >= 2 * win {
        scales += 1;
    }
    let total: f32 = WEIGHTS[..scales].iter().sum();
    let (mut a, mut b) = (a, b);
    let mut loss = None::<Tensor<1>>;
    for (s, wgt) in WEIGHTS[..scales].iter().enumerate() {
        let (ssim, cs) = ssim_terms(a.clone(), b.clone(), win);
        let term = if s + 1 == scales { ssim } else { cs };
        // Weighted arithmetic combination (a stable stand-in for the product of powers).
        let t = term * (wgt / total);
        loss = Some(match loss {
            Some(l) => l + t,
            None => t,
        });
        if s + 1 < scales {
            let half = || AvgPoolOptions::new([2, 2]).with_stride([2, 2]);
            a = avg_pool2d(a, half());
            b = avg_pool2d(b, half());
        }
    }
    -loss.expect("at least one scale") + 1.0
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Device;

    fn scalar(t: Tensor<1>) -> f32 {
        t.into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .unwrap()[0]
    }

    #[test]
    fn teacher_loss_is_zero_on_the_points_own_measures_and_l1_off_them() {
        let device = Device::default();
        let idx = [13u32, 14, 33, 263, 386, 374, 362, 159, 145, 133, 2];
        let pts: [[f32; 2]; 11] = [
            [0.0, 0.5],
            [0.0, 0.6],
            [-0.4, -0.2],
            [0.4, -0.2],
            [0.25, -0.22],
            [0.25, -0.17],
            [0.1, -0.2],
            [-0.25, -0.21],
            [-0.25, -0.19],
            [-0.1, -0.2],
            [0.0, 0.0],
        ];
        // the host measure on the 478-point layout, as the data loader computes targets
        let mut all = vec![[0.0f32; 2]; 478];
        for (&i, p) in idx.iter().zip(&pts) {
            all[i as usize] = *p;
        }
        let m = crate::data::teacher_measure(&all).unwrap();
        // by hand: mouth 0.1 / 0.8; left eye 1 − 0.05 / 0.3; right eye 1 − 0.02 / 0.3; jaw
        // 0.6 / 0.8
        for (a, b) in m
            .iter()
            .zip([0.125, 1.0 - 0.05 / 0.3, 1.0 - 0.02 / 0.3, 0.75])
        {
            assert!((a - b).abs() < 1e-5, "{m:?}");
        }
        let points = teacher_points(&idx);
        assert!(points.iter().all(|p| p.is_some()));
        // without point 2 only the jaw's ratio is missing; without 13 only the lip gap's
        let no_jaw = teacher_points(&idx[..10]);
        assert_eq!(no_jaw.map(|p| p.is_some()), [true, true, true, false]);
        assert_eq!(
            teacher_points(&idx[1..]).map(|p| p.is_some()),
            [false, true, true, true]
        );
        // two samples; row 1 is left out by `rows`
        let flat: Vec<f32> = pts.iter().chain(&pts).flatten().copied().collect();
        let pred = Tensor::<3>::from_data(TensorData::new(flat, [2, 11, 2]), &device);
        let loss = |t: &[f32], w: [f32; 4]| {
            scalar(teacher_loss(pred.clone(), t, &[0], &points, w).unwrap())
        };
        let three = [1.0, 1.0, 1.0, 0.0];
        let mut targets = [m, [9.0; 4]].concat();
        assert!(loss(&targets, three).abs() < 1e-5);
        assert!(loss(&targets, [1.0; 4]).abs() < 1e-5);
        targets[0] += 0.3; // mouth target 0.3 wider, right eye 0.06 more closed
        targets[2] += 0.06;
        let l = loss(&targets, three);
        assert!((l - 0.12).abs() < 1e-5, "{l}");
        // the eyes' columns weighted 5x: (0.3 + 5 * 0.06) / 3
        let l = loss(&targets, [1.0, 5.0, 5.0, 0.0]);
        assert!((l - 0.2).abs() < 1e-5, "{l}");
        targets[3] += 0.4; // jaw target 0.4 longer
        let l = loss(&targets, [0.0, 0.0, 0.0, 2.0]);
        assert!((l - 0.8).abs() < 1e-5, "{l}");
        let l = loss(&targets, [1.0; 4]);
        assert!((l - 0.19).abs() < 1e-5, "{l}");
        // the jaw's column runs on a model without point 2 only when unused
        let l = scalar(teacher_loss(pred.clone(), &targets, &[0], &no_jaw, three).unwrap());
        assert!((l - 0.12).abs() < 1e-5, "{l}");
        assert!(teacher_loss(pred.clone(), &targets, &[], &points, three).is_none());
        assert!(teacher_loss(pred, &targets, &[0], &points, [0.0; 4]).is_none());
    }

    #[test]
    fn teacher_rank_loss_by_hand_and_rows_and_flat_columns() {
        let d = Device::default();
        // 4 items; ranks: column 0 rising, column 1 falling, column 2 constant (skipped).
        let ranks = [
            0.1f32, 0.9, 0.5, 0.2, 0.7, 0.5, 0.6, 0.3, 0.5, 0.9, 0.1, 0.5,
        ];
        let params = |v: Vec<f32>| Tensor::<2>::from_data(TensorData::new(v, [4, 3]), &d);
        // column 0 = 20 rank − 1 (r = 1), column 1 = −20 rank + 19 of column 1's ranks, so
        // rising with column 0 (r = −1 against its own): loss (0 + 2) / 2.
        let p = params(vec![
            1.0, 1.0, 7.0, 3.0, 5.0, 7.0, 11.0, 13.0, 7.0, 17.0, 17.0, 7.0,
        ]);
        let all = [0, 1, 2, 3];
        let l = scalar(teacher_rank_loss(p.clone(), &ranks, &all).unwrap());
        assert!((l - 1.0).abs() < 1e-5, "{l}");
        // rows 0, 2, 3 alone, by hand: column 0 ranks 0.1, 0.6, 0.9 vs params 1, 11, 17.
        let rows = [0, 2, 3];
        let (x, y) = ([0.1f64, 0.6, 0.9], [1.0f64, 11.0, 17.0]);
        let (mx, my) = (x.iter().sum::<f64>() / 3.0, y.iter().sum::<f64>() / 3.0);
        let sxy: f64 = x.iter().zip(&y).map(|(a, b)| (a - mx) * (b - my)).sum();
        let sxx: f64 = x.iter().map(|a| (a - mx).powi(2)).sum();
        let syy: f64 = y.iter().map(|b| (b - my).powi(2)).sum();
        let r0 = sxy / (sxx * syy).sqrt();
        // column 1 on those rows: ranks 0.9, 0.3, 0.1 vs params 1, 13, 17 (an affine map: −1)
        let r1 = -1.0;
        let want = ((1.0 - r0) + (1.0 - r1)) / 2.0;
        let l = scalar(teacher_rank_loss(p.clone(), &ranks, &rows).unwrap()) as f64;
        assert!((l - want).abs() < 1e-4, "{l} vs {want}");
        // under 3 rows, or no varying column: nothing to correlate
        assert!(teacher_rank_loss(p.clone(), &ranks, &[0, 1]).is_none());
        let flat = [0.5f32; 12];
        assert!(teacher_rank_loss(p, &flat, &all).is_none());
        // near-equal parameters: the floor keeps the loss near 1, not ±1
        let tiny = params(vec![
            0.0, 0.0, 0.0, 1e-6, 0.0, 0.0, 2e-6, 0.0, 0.0, 3e-6, 0.0, 0.0,
        ]);
        let l = scalar(teacher_rank_loss(tiny, &ranks, &all).unwrap());
        assert!((l - 1.0).abs() < 1e-3, "{l}");
    }

    #[test]
    fn teacher_rank_loss_gradient_matches_finite_differences() {
        let d = Device::default().autodiff();
        let ranks: Vec<f32> = (0..8 * 3).map(|i| ((i * 37) % 11) as f32 / 10.0).collect();
        let v: Vec<f32> = (0..8 * 3)
            .map(|i| ((i * 13) % 7) as f32 * 0.05 + 0.01)
            .collect();
        let rows = [0, 1, 3, 4, 5, 7];
        let x = Tensor::<2>::from_data(TensorData::new(v.clone(), [8, 3]), &d).require_grad();
        let grads = teacher_rank_loss(x.clone(), &ranks, &rows)
            .unwrap()
            .backward();
        let g = x.grad(&grads).expect("a gradient").into_data();
        let g = g.convert::<f32>().try_into_vec::<f32>().unwrap();
        let at = |k: usize, h: f32| {
            let mut w = v.clone();
            w[k] += h;
            let t = Tensor::<2>::from_data(TensorData::new(w, [8, 3]), &d);
            scalar(teacher_rank_loss(t, &ranks, &rows).unwrap()) as f64
        };
        let mut checked = 0;
        for (k, &gk) in g.iter().enumerate() {
            let numeric = (at(k, 1e-3) - at(k, -1e-3)) / 2e-3;
            assert!(
                (gk as f64 - numeric).abs() <= 2e-3 + 0.02 * numeric.abs(),
                "element {k}: analytic {gk} numeric {numeric}"
            );
            // rows 2 and 6 are not used: no gradient
            if [2, 6].contains(&(k / 3)) {
                assert_eq!(gk, 0.0);
            } else if numeric.abs() > 1e-2 {
                checked += 1;
            }
        }
        assert!(checked >= 6, "{checked}");
    }

    #[test]
    fn jaw_score_loss_by_hand_over_the_rows() {
        let d = Device::default();
        let jaw = Tensor::<2>::from_data(TensorData::new(vec![0.1f32, 0.3, 0.0, 0.2], [4, 1]), &d);
        // jawOpen 0.05, 0.4, (row 2 unscored), 0.0; the blinks must not count
        let scores = [
            0.05f32, 9.0, 9.0, 0.4, 9.0, 9.0, 7.0, 9.0, 9.0, 0.0, 9.0, 9.0,
        ];
        let l = scalar(jaw_score_loss(jaw.clone(), &scores, &[0, 1, 3], 0.5).unwrap());
        // |0.1 − 0.025| + |0.3 − 0.2| + |0.2 − 0| over 3
        let want = (0.075 + 0.1 + 0.2) / 3.0;
        assert!((l - want).abs() < 1e-6, "{l} vs {want}");
        assert!(jaw_score_loss(jaw, &scores, &[], 1.0).is_none());
    }

    #[test]
    fn gap_loss_by_hand_and_pairs_the_model_lacks_are_dropped() {
        let device = Device::default();
        // One sample, three points: pred gap (0, 2) for pair (0, 1), detected gap (0, 3).
        let t =
            |v: [f32; 6]| Tensor::<3>::from_data(TensorData::new(v.to_vec(), [1, 3, 2]), &device);
        let pred = t([0.0, 1.0, 0.0, 3.0, 5.0, 5.0]);
        let gt = t([0.0, 0.0, 0.0, 3.0, 9.0, 9.0]);
        // |(0, −2) − (0, −3)| averaged over 2 coordinates: 0.5.
        let l = scalar(gap_loss(pred.clone(), gt.clone(), &[[0, 1]]).unwrap());
        assert!((l - 0.5).abs() < 1e-6, "{l}");
        assert_eq!(
            scalar(gap_loss(gt.clone(), gt, &[[0, 1], [1, 2]]).unwrap()),
            0.0
        );
        assert!(gap_loss(pred.clone(), pred, &[]).is_none());
        // 145 is missing: only the 13/14 pair is kept, at its positions.
        let pairs = landmark_pairs(&[14, 159, 13], &[[159, 145], [13, 14]]);
        assert_eq!(pairs, vec![[2, 0]]);
    }

    #[test]
    fn hand_computed_values() {
        let d = Device::default();
        let a = Tensor::<2>::from_data(TensorData::new(vec![1.0f32, 2.0, 3.0, 4.0], [2, 2]), &d);
        let b = Tensor::<2>::zeros([2, 2], &d);
        assert!((scalar(mse(a.clone(), b.clone())) - 7.5).abs() < 1e-6);
        assert!((scalar(l1(a.clone(), b)) - 2.5).abs() < 1e-6);
        assert!((scalar(regularizer(a)) - 7.5).abs() < 1e-6);
    }

    #[test]
    fn fan_loss_uses_valid_rows_and_the_contour_only() {
        let d = Device::default();
        let pred = Tensor::<3>::zeros([2, 68, 2], &d);
        // Row 0 is off by 1 on the contour and by 100 elsewhere; row 1 is invalid and way off.
        let mut g = vec![0f32; 2 * 68 * 2];
        for k in 0..68 * 2 {
            g[k] = if k < 17 * 2 { 1.0 } else { 100.0 };
            g[68 * 2 + k] = 1e6;
        }
        let gt = Tensor::<3>::from_data(TensorData::new(g, [2, 68, 2]), &d);
        assert!(
            (scalar(fan_contour_loss(pred.clone(), gt.clone(), &[true, false]).unwrap()) - 1.0)
                .abs()
                < 1e-6
        );
        assert!(fan_contour_loss(pred, gt, &[false, false]).is_none());
    }

    #[test]
    fn ms_ssim_is_zero_for_equal_images_and_grows_with_noise() {
        let d = Device::default();
        let x = Tensor::<4>::random(
            [1, 3, 64, 64],
            burn::tensor::Distribution::Uniform(0.0, 1.0),
            &d,
        );
        assert!(scalar(ms_ssim_loss(x.clone(), x.clone())).abs() < 1e-4);
        let small = x.clone()
            + Tensor::<4>::random(
                [1, 3, 64, 64],
                burn::tensor::Distribution::Normal(0.0, 0.02),
                &d,
            );
        let big = x.clone()
            + Tensor::<4>::random(
                [1, 3, 64, 64],
                burn::tensor::Distribution::Normal(0.0, 0.3),
                &d,
            );
        let (ls, lb) = (
            scalar(ms_ssim_loss(small, x.clone())),
            scalar(ms_ssim_loss(big, x)),
        );
        assert!(0.0 < ls && ls < lb, "{ls} {lb}");
    }
}

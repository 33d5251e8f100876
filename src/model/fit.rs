//! Test-time landmark fitting: from the encoder's parameters, a few Levenberg-Marquardt steps
//! on the landmark loss over the model's MediaPipe points, for pose, camera, jaw, eyelids,
//! expression and (lightly) shape, each held near the network's answer by a prior.
//!
//! The Jacobian is exact where the layer is linear (shape, expression, eyelids, camera: one
//! skinning per column, [`HostLandmarks::component_column`]) and central differences for the
//! six rotation parameters; the normal equations are solved by Cholesky (nalgebra).

use nalgebra::{DMatrix, DVector};

use crate::camera::{self, SCREEN_SIGNS};
use crate::error::{Result, SmirkError};
use crate::model::flame::landmarks::{HostLandmarks, Rest, Skinning};
use crate::params::FaceParams;

/// How many of the first identity components a fit moves (the rest keep the network's values).
pub const FIT_SHAPE: usize = 20;
/// Fewer fitted points than this and a fit is refused.
pub const MIN_FIT_POINTS: usize = 12;

/// Prior weights, per squared unit of each parameter's change from the network's answer,
/// against landmark residuals in the crop's normalised coordinates ([−1, 1] over the crop).
/// Chosen on training photos (UTKFace and the expressive training set), never on the sets
/// the fit is evaluated on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Priors {
    pub expression: f64,
    pub shape: f64,
    pub jaw: f64,
    pub eyelid: f64,
}

impl Default for Priors {
    fn default() -> Self {
        Priors {
            expression: 2e-4,
            shape: 2e-3,
            jaw: 2e-2,
            eyelid: 2e-3,
        }
    }
}

/// What a fit did.
#[derive(Debug, Clone, PartialEq)]
pub struct Fit {
    /// The fitted parameters, or the network's when the fit was dropped.
    pub params: FaceParams,
    /// Mean distance of the fitted points to their targets, in crop pixels, before and after.
    pub error_before_px: f32,
    pub error_after_px: f32,
    /// Linearisations made (at most the steps asked for; fewer once nothing improves).
    pub steps: usize,
    /// Whether the fit stands (false: it ended with a larger landmark error, and the network's
    /// answer was kept).
    pub kept: bool,
}

/// The parameter vector's layout: pose, jaw, camera, eyelids, expression, the first shape
/// components.
struct Layout {
    n_exp: usize,
    n_shape: usize,
}

const POSE: usize = 0;
const JAW: usize = 3;
const CAM: usize = 6;
const LIDS: usize = 9;
const EXP: usize = 11;

impl Layout {
    fn len(&self) -> usize {
        EXP + self.n_exp + self.n_shape
    }

    fn pack(&self, p: &FaceParams) -> Vec<f64> {
        let mut x = Vec::with_capacity(self.len());
        for v in [&p.pose, &p.jaw, &p.cam, &p.eyelid] {
            x.extend(v.iter().map(|&a| a as f64));
        }
        x.extend(p.expression.iter().map(|&a| a as f64));
        x.extend(p.shape[..self.n_shape].iter().map(|&a| a as f64));
        x
    }

    fn unpack(&self, x: &[f64], start: &FaceParams) -> FaceParams {
        let f = |r: std::ops::Range<usize>| x[r].iter().map(|&a| a as f32).collect::<Vec<_>>();
        let mut p = start.clone();
        p.pose = f(POSE..POSE + 3);
        p.jaw = f(JAW..JAW + 3);
        p.cam = f(CAM..CAM + 3);
        p.eyelid = f(LIDS..LIDS + 2);
        p.expression = f(EXP..EXP + self.n_exp);
        p.shape[..self.n_shape].copy_from_slice(&f(EXP + self.n_exp..self.len()));
        p
    }

    /// Each parameter's prior weight.
    fn weights(&self, priors: &Priors) -> Vec<f64> {
        let mut w = vec![0.0; self.len()];
        w[JAW..JAW + 3].fill(priors.jaw);
        w[LIDS..LIDS + 2].fill(priors.eyelid);
        w[EXP..EXP + self.n_exp].fill(priors.expression);
        w[EXP + self.n_exp..].fill(priors.shape);
        w
    }

    /// Keep `x` where SMIRK's encoder keeps its outputs: the jaw opening non-negative and its
    /// sides within ±0.2, the eyelids in [0, 1], the camera's scale positive.
    fn clamp(&self, x: &mut [f64]) {
        x[JAW] = x[JAW].max(0.0);
        for s in &mut x[JAW + 1..JAW + 3] {
            *s = s.clamp(-0.2, 0.2);
        }
        for e in &mut x[LIDS..LIDS + 2] {
            *e = e.clamp(0.0, 1.0);
        }
        x[CAM] = x[CAM].max(1e-3);
    }
}

/// The pieces of one evaluation at `x`.
struct Eval {
    rest: Rest,
    skin: Skinning,
    /// Model-space landmarks.
    points: Vec<[f64; 3]>,
}

struct Problem<'a> {
    model: &'a HostLandmarks,
    layout: Layout,
    start: &'a FaceParams,
    x0: Vec<f64>,
    prior: Vec<f64>,
    /// (landmark, target in normalised crop coordinates) of the fitted points.
    targets: Vec<(usize, [f64; 2])>,
}

fn v3(x: &[f64]) -> [f64; 3] {
    [x[0], x[1], x[2]]
}

impl Problem<'_> {
    fn shape_of(&self, x: &[f64]) -> Vec<f32> {
        let mut s = self.start.shape.clone();
        for (o, &v) in s.iter_mut().zip(&x[EXP + self.layout.n_exp..]) {
            *o = v as f32;
        }
        s
    }

    fn eval(&self, x: &[f64]) -> Result<Eval> {
        let exp: Vec<f32> = x[EXP..EXP + self.layout.n_exp]
            .iter()
            .map(|&a| a as f32)
            .collect();
        let rest = self.model.rest(&self.shape_of(x), &exp)?;
        let skin = self.model.skinning(&rest, v3(&x[POSE..]), v3(&x[JAW..]));
        let points = self.model.landmarks(&rest, &skin, [x[LIDS], x[LIDS + 1]]);
        Ok(Eval { rest, skin, points })
    }

    /// Landmark residuals (x, y per fitted point).
    fn residuals(&self, x: &[f64], e: &Eval) -> Vec<f64> {
        let cam = &x[CAM..CAM + 3];
        let mut r = Vec::with_capacity(self.targets.len() * 2);
        for &(l, t) in &self.targets {
            let q = camera::project_point_xy_f64(e.points[l], v3(cam));
            r.extend([q[0] - t[0], q[1] - t[1]]);
        }
        r
    }

    fn prior_cost(&self, x: &[f64]) -> f64 {
        (0..x.len())
            .map(|k| self.prior[k] * (x[k] - self.x0[k]).powi(2))
            .sum()
    }

    fn cost(&self, x: &[f64], e: &Eval) -> f64 {
        self.residuals(x, e).iter().map(|r| r * r).sum::<f64>() + self.prior_cost(x)
    }

    /// Mean point distance in normalised units.
    fn error(&self, x: &[f64], e: &Eval) -> f64 {
        let r = self.residuals(x, e);
        r.chunks_exact(2).map(|d| d[0].hypot(d[1])).sum::<f64>() / self.targets.len() as f64
    }

    /// The residuals' Jacobian at `x` (rows: residuals, columns: parameters).
    fn jacobian(&self, x: &[f64], e: &Eval) -> Result<DMatrix<f64>> {
        let cam = &x[CAM..CAM + 3];
        let (rows, cols) = (self.targets.len() * 2, self.layout.len());
        let mut jac = DMatrix::zeros(rows, cols);
        // A column from how the model-space landmarks move: the camera scales x and flips y.
        let put = |jac: &mut DMatrix<f64>, col: usize, d: &[[f64; 3]]| {
            for (i, &(l, _)) in self.targets.iter().enumerate() {
                for c in 0..2 {
                    jac[(2 * i + c, col)] = SCREEN_SIGNS[c] as f64 * cam[0] * d[l][c];
                }
            }
        };
        // Rotations: central differences.
        const H: f64 = 1e-6;
        let lids = [x[LIDS], x[LIDS + 1]];
        for col in (POSE..POSE + 3).chain(JAW..JAW + 3) {
            let at = |h: f64| {
                let mut y = x.to_vec();
                y[col] += h;
                let skin = self.model.skinning(&e.rest, v3(&y[POSE..]), v3(&y[JAW..]));
                self.model.landmarks(&e.rest, &skin, lids)
            };
            let (a, b) = (at(H), at(-H));
            let d: Vec<[f64; 3]> = a
                .iter()
                .zip(&b)
                .map(|(p, q)| std::array::from_fn(|c| (p[c] - q[c]) / (2.0 * H)))
                .collect();
            put(&mut jac, col, &d);
        }
        // The camera, in closed form.
        for (i, &(l, _)) in self.targets.iter().enumerate() {
            let p = e.points[l];
            for c in 0..2 {
                let sign = SCREEN_SIGNS[c] as f64;
                jac[(2 * i + c, CAM)] = sign * (p[c] + cam[1 + c]);
                jac[(2 * i + c, CAM + 1 + c)] = sign * cam[0];
            }
        }
        for side in 0..2 {
            put(&mut jac, LIDS + side, &self.model.eyelid_column(side));
        }
        let n_shape_all = self.model.config().n_shape;
        let components = (0..self.layout.n_exp)
            .map(|i| (EXP + i, n_shape_all + i))
            .chain((0..self.layout.n_shape).map(|i| (EXP + self.layout.n_exp + i, i)));
        for (col, k) in components {
            let d = self
                .model
                .component_column(&e.rest, &e.skin, lids, k, &e.points);
            put(&mut jac, col, &d);
        }
        Ok(jac)
    }
}

/// Fit `start` to `targets` (one per model landmark, crop pixels of a `size` crop; `None`
/// for a point left out of the fit) in at most `steps` Levenberg-Marquardt steps.
///
/// A fit that ends with a larger mean landmark error than it started with is dropped:
/// [`Fit::kept`] is false and [`Fit::params`] is `start`.
pub fn fit_landmarks(
    model: &HostLandmarks,
    start: &FaceParams,
    targets: &[Option<[f32; 2]>],
    size: usize,
    steps: usize,
    priors: &Priors,
) -> Result<Fit> {
    start.validate()?;
    if targets.len() != model.len() {
        return Err(SmirkError::shape(
            "fit targets",
            format!("{} points (the model's landmarks)", model.len()),
            format!("{}", targets.len()),
        ));
    }
    let (cfg, lens) = (
        model.config(),
        [
            start.pose.len(),
            start.jaw.len(),
            start.cam.len(),
            start.eyelid.len(),
        ],
    );
    if lens != [3, 3, 3, 2] || start.expression.len() > cfg.n_exp || start.shape.len() > cfg.n_shape
    {
        return Err(SmirkError::Invalid(format!(
            "fit: parameters of the wrong sizes for this model (pose/jaw/cam/eyelid {lens:?}, {} shape, {} expression)",
            start.shape.len(),
            start.expression.len()
        )));
    }
    let fitted: Vec<(usize, [f64; 2])> = targets
        .iter()
        .enumerate()
        .filter_map(|(l, t)| t.map(|p| (l, p)))
        .filter(|(_, p)| p[0].is_finite() && p[1].is_finite())
        .map(|(l, p)| (l, p.map(|v| camera::pixel_to_ndc(v, size) as f64)))
        .collect();
    if fitted.len() < MIN_FIT_POINTS {
        return Err(SmirkError::Invalid(format!(
            "fit: {} usable landmarks, at least {MIN_FIT_POINTS} are needed",
            fitted.len()
        )));
    }
    let layout = Layout {
        n_exp: start.expression.len(),
        n_shape: start.shape.len().min(FIT_SHAPE),
    };
    let x0 = layout.pack(start);
    let problem = Problem {
        model,
        prior: layout.weights(priors),
        layout,
        start,
        x0: x0.clone(),
        targets: fitted,
    };
    let to_px = |e: f64| (e * size as f64 / 2.0) as f32;
    let mut x = x0.clone();
    let mut e = problem.eval(&x)?;
    let before = problem.error(&x, &e);
    let mut cost = problem.cost(&x, &e);
    let mut mu = 1e-3;
    let mut done = 0;
    'steps: for _ in 0..steps {
        done += 1;
        let jac = problem.jacobian(&x, &e)?;
        let r = DVector::from_vec(problem.residuals(&x, &e));
        let mut a = jac.tr_mul(&jac);
        let mut g = jac.tr_mul(&r);
        for k in 0..x.len() {
            a[(k, k)] += problem.prior[k];
            g[k] += problem.prior[k] * (x[k] - problem.x0[k]);
        }
        // Damp until a step lowers the cost (a few tries), else stop.
        for _ in 0..6 {
            let mut m = a.clone();
            for k in 0..x.len() {
                m[(k, k)] += mu * a[(k, k)].max(1e-9);
            }
            let Some(chol) = m.cholesky() else {
                mu *= 10.0;
                continue;
            };
            let delta = chol.solve(&g);
            let mut y: Vec<f64> = x.iter().zip(delta.iter()).map(|(a, d)| a - d).collect();
            problem.layout.clamp(&mut y);
            let ey = problem.eval(&y)?;
            let cy = problem.cost(&y, &ey);
            if cy.is_finite() && cy < cost {
                let gain = (cost - cy) / cost.max(1e-30);
                (x, e, cost) = (y, ey, cy);
                mu = (mu / 3.0).max(1e-9);
                if gain < 1e-6 {
                    break 'steps;
                }
                continue 'steps;
            }
            mu *= 8.0;
        }
        break;
    }
    let after = problem.error(&x, &e);
    let kept = after <= before;
    Ok(Fit {
        params: if kept {
            problem.layout.unpack(&x, start)
        } else {
            start.clone()
        },
        error_before_px: to_px(before),
        error_after_px: to_px(after),
        steps: done,
        kept,
    })
}

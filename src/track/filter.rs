//! The one-euro filter (Casiez, Roussel and Vogel, CHI 2012, "1€ Filter: A Simple Speed-based
//! Low-pass Filter for Noisy Input in Interactive Systems") on a face's parameters: per scalar
//! for shape, expression, eyelids and camera, and on SO(3) for the two rotations (head pose and
//! jaw), so that a rotation is never averaged as an axis-angle vector across the ±π wrap.
//!
//! A low-pass whose cutoff rises with the signal's speed: still stretches are smoothed hard
//! (cutoff `min_cutoff`), fast moves follow with little lag (cutoff `min_cutoff + beta·speed`).
//! The paper's reference code (`OneEuroFilter.py`, `filter`) is followed step for step; the
//! SO(3) form filters the angular velocity and moves along the geodesic (slerp).

use glam::{Quat, Vec3};
use serde::{Deserialize, Serialize};

use crate::error::{Result, SmirkError};
use crate::params::FaceParams;

/// The filter's knobs. `min_cutoff` (Hz) sets the smoothing at rest, `beta` (Hz per unit of
/// speed: per parameter unit a second, per radian a second for rotations) how fast it lets
/// motion through; `d_cutoff` (Hz) smooths the speed estimate itself.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "camelCase")]
pub struct OneEuroParams {
    pub min_cutoff: f32,
    pub beta: f32,
    #[serde(default = "default_d_cutoff")]
    pub d_cutoff: f32,
}

fn default_d_cutoff() -> f32 {
    1.0
}

impl Default for OneEuroParams {
    /// 1.5 Hz at rest and 0.5 Hz per unit a second: chosen from the parameters' ranges
    /// (expressions move a few units a second in a fast expression), not tuned on any clip.
    fn default() -> Self {
        OneEuroParams {
            min_cutoff: 1.5,
            beta: 0.5,
            d_cutoff: 1.0,
        }
    }
}

impl OneEuroParams {
    /// Refuses cutoffs that are not positive and finite, and a negative or non-finite beta.
    pub fn validate(&self) -> Result<()> {
        let ok = |v: f32| v.is_finite() && v > 0.0;
        if !ok(self.min_cutoff) || !ok(self.d_cutoff) || !self.beta.is_finite() || self.beta < 0.0 {
            return Err(SmirkError::Invalid(format!(
                "one-euro filter: need min_cutoff > 0, d_cutoff > 0 and beta ≥ 0 (finite), got \
                 min_cutoff {}, beta {}, d_cutoff {}",
                self.min_cutoff, self.beta, self.d_cutoff
            )));
        }
        Ok(())
    }
}

/// The smoothing factor of an exponential filter with this cutoff at this sample period.
fn alpha(cutoff: f32, dt: f32) -> f32 {
    let tau = 1.0 / (2.0 * std::f32::consts::PI * cutoff);
    1.0 / (1.0 + tau / dt)
}

/// One scalar signal.
#[derive(Debug, Clone, Default)]
pub struct OneEuro {
    /// (filtered value, filtered speed) after the last sample.
    state: Option<(f32, f32)>,
}

impl OneEuro {
    /// The filtered value of `x`, sampled `dt` seconds after the previous sample (> 0).
    pub fn filter(&mut self, p: &OneEuroParams, x: f32, dt: f32) -> f32 {
        let Some((prev, dprev)) = self.state else {
            self.state = Some((x, 0.0));
            return x;
        };
        let dx = (x - prev) / dt;
        let a_d = alpha(p.d_cutoff, dt);
        let d = dprev + a_d * (dx - dprev);
        let cutoff = p.min_cutoff + p.beta * d.abs();
        let y = prev + alpha(cutoff, dt) * (x - prev);
        self.state = Some((y, d));
        y
    }
}

/// One rotation, as an axis-angle vector in and out (angle in [0, π] out).
#[derive(Debug, Clone, Default)]
pub struct So3OneEuro {
    /// (filtered rotation, filtered angular velocity in rad/s, in the rotation's own frame)
    /// after the last sample.
    state: Option<(Quat, Vec3)>,
}

impl So3OneEuro {
    /// The filtered rotation of axis-angle `r`, `dt` seconds after the previous sample.
    pub fn filter(&mut self, p: &OneEuroParams, r: [f32; 3], dt: f32) -> [f32; 3] {
        let q = Quat::from_scaled_axis(Vec3::from(r)).normalize();
        let Some((prev, dprev)) = self.state else {
            self.state = Some((q, Vec3::ZERO));
            return axis_angle(q);
        };
        // The step from the last filtered rotation, along the geodesic (either sign of `q`
        // gives the same: `log` takes the short way round).
        let step = log(prev.conjugate() * q);
        let d = dprev + alpha(p.d_cutoff, dt) * (step / dt - dprev);
        let cutoff = p.min_cutoff + p.beta * d.length();
        let y = (prev * Quat::from_scaled_axis(alpha(cutoff, dt) * step)).normalize();
        self.state = Some((y, d));
        axis_angle(y)
    }
}

/// The rotation vector (axis times angle, angle in [0, π]) of a unit quaternion, from atan2.
/// Slerp is then `a · exp(t · log(a⁻¹ b))`, exact at every angle: glam's `slerp` turns into a
/// normalised lerp below about 3.6°, which is not the same interpolation.
fn log(q: Quat) -> Vec3 {
    let q = if q.w < 0.0 { -q } else { q };
    let v = Vec3::new(q.x, q.y, q.z);
    let s = v.length();
    if s < 1e-12 {
        return 2.0 * v;
    }
    v * (2.0 * s.atan2(q.w) / s)
}

/// A unit quaternion as an axis-angle vector with its angle in [0, π].
fn axis_angle(q: Quat) -> [f32; 3] {
    log(q).to_array()
}

/// A face's parameters over time: every scalar on its own filter, the head pose and jaw on
/// SO(3). The first frame passes unchanged; the layout (lengths) is fixed by it.
#[derive(Debug, Clone)]
pub struct ParamSmoother {
    params: OneEuroParams,
    /// shape, expression, eyelid, cam, in that order.
    scalars: Vec<OneEuro>,
    pose: So3OneEuro,
    jaw: So3OneEuro,
    layout: Option<[usize; 4]>,
    last_time: Option<f64>,
}

impl ParamSmoother {
    pub fn new(params: OneEuroParams) -> Result<Self> {
        params.validate()?;
        Ok(ParamSmoother {
            params,
            scalars: Vec::new(),
            pose: So3OneEuro::default(),
            jaw: So3OneEuro::default(),
            layout: None,
            last_time: None,
        })
    }

    pub fn params(&self) -> OneEuroParams {
        self.params
    }

    /// Forget the past: the next frame passes unchanged (a cut, a new face).
    pub fn reset(&mut self) {
        *self = ParamSmoother::new(self.params).expect("validated at construction");
    }

    /// The smoothed parameters of the frame at `time_s` (seconds, increasing from frame to
    /// frame). Refuses non-finite parameters, a time that does not move forward, and a layout
    /// other than the first frame's; the filter's state is unchanged by a refused frame.
    pub fn filter(&mut self, time_s: f64, p: &FaceParams) -> Result<FaceParams> {
        // Lengths of pose, jaw (3), eyelid (2), cam (3) and finiteness.
        p.validate()?;
        let layout = [
            p.shape.len(),
            p.expression.len(),
            p.eyelid.len(),
            p.cam.len(),
        ];
        if let Some(l) = self.layout
            && l != layout
        {
            return Err(SmirkError::shape(
                "parameters to smooth (shape, expression, eyelid, cam)",
                format!("{l:?} values, as the first frame"),
                format!("{layout:?}"),
            ));
        }
        if !time_s.is_finite() {
            return Err(SmirkError::Invalid(format!(
                "frame time {time_s} is not finite"
            )));
        }
        let dt = match self.last_time {
            Some(t) if time_s <= t => {
                return Err(SmirkError::Invalid(format!(
                    "frame time {time_s:.6} s does not follow the previous frame's {t:.6} s"
                )));
            }
            Some(t) => (time_s - t) as f32,
            None => 1.0,
        };
        if self.layout.is_none() {
            self.layout = Some(layout);
            self.scalars = vec![OneEuro::default(); layout.iter().sum()];
        }
        self.last_time = Some(time_s);
        let cfg = self.params;
        let mut filters = self.scalars.iter_mut();
        let mut run = |values: &[f32]| -> Vec<f32> {
            values
                .iter()
                .map(|&x| {
                    filters
                        .next()
                        .expect("one filter per scalar")
                        .filter(&cfg, x, dt)
                })
                .collect()
        };
        let shape = run(&p.shape);
        let expression = run(&p.expression);
        let eyelid = run(&p.eyelid);
        let cam = run(&p.cam);
        let rot = |v: &[f32]| [v[0], v[1], v[2]];
        Ok(FaceParams {
            shape,
            expression,
            pose: self.pose.filter(&cfg, rot(&p.pose), dt).to_vec(),
            jaw: self.jaw.filter(&cfg, rot(&p.jaw), dt).to_vec(),
            eyelid,
            cam,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const P: OneEuroParams = OneEuroParams {
        min_cutoff: 1.0,
        beta: 0.0,
        d_cutoff: 1.0,
    };

    #[test]
    fn constant_passes_and_beta_zero_is_an_exponential_filter() {
        let mut f = OneEuro::default();
        for _ in 0..10 {
            assert_eq!(f.filter(&P, 2.5, 1.0 / 30.0), 2.5);
        }
        // With beta 0 the filter is y += a (x - y), a from the cutoff alone: check a step
        // against that closed form, y_n = 1 - (1 - a)^n.
        let mut f = OneEuro::default();
        f.filter(&P, 0.0, 0.1);
        let a = alpha(1.0, 0.1);
        let tau = 1.0 / (2.0 * std::f32::consts::PI);
        assert!((a - 0.1 / (0.1 + tau)).abs() < 1e-7);
        for n in 1..20 {
            let y = f.filter(&P, 1.0, 0.1);
            assert!(
                (y - (1.0 - (1.0 - a).powi(n))).abs() < 1e-5,
                "step {n}: {y}"
            );
        }
    }

    #[test]
    fn beta_lets_fast_motion_through() {
        // A ramp: with beta the lag behind the ramp is much smaller than without.
        let lag = |beta: f32| {
            let p = OneEuroParams { beta, ..P };
            let mut f = OneEuro::default();
            let mut y = 0.0;
            for i in 0..60 {
                y = f.filter(&p, i as f32 * 0.1, 1.0 / 30.0);
            }
            59.0 * 0.1 - y
        };
        assert!(lag(0.0) > 0.3, "no beta: {}", lag(0.0));
        assert!(lag(5.0) < 0.3 * lag(0.0), "{} vs {}", lag(5.0), lag(0.0));
    }

    #[test]
    fn rotations_are_filtered_across_the_wrap() {
        // About the z axis at ±(π - 0.05): as axis-angle vectors these are far apart
        // ([0, 0, 3.09] and [0, 0, -3.09]), as rotations 0.1 rad. Alternating between them
        // must stay near the angle π about z, never swing through the identity.
        let mut f = So3OneEuro::default();
        let a = std::f32::consts::PI - 0.05;
        for i in 0..20 {
            let z = if i % 2 == 0 { a } else { -a };
            let out = f.filter(&P, [0.0, 0.0, z], 1.0 / 30.0);
            let angle = Vec3::from(out).length();
            assert!(angle > a - 1e-3, "frame {i}: {out:?}");
            assert!(out[0].abs() < 1e-4 && out[1].abs() < 1e-4, "{out:?}");
        }
    }

    #[test]
    fn so3_matches_the_scalar_filter_about_one_axis() {
        // Rotations about one fixed axis, away from the wrap, filter as their angles do.
        let mut r = So3OneEuro::default();
        let mut s = OneEuro::default();
        let p = OneEuroParams { beta: 2.0, ..P };
        for i in 0..40 {
            let x = 0.3 * (i as f32 * 0.2).sin() + 0.5;
            let out = r.filter(&p, [0.0, x, 0.0], 1.0 / 30.0);
            let want = s.filter(&p, x, 1.0 / 30.0);
            assert!(
                (out[1] - want).abs() < 1e-4,
                "frame {i}: {} vs {want}",
                out[1]
            );
        }
    }

    fn face(v: f32) -> FaceParams {
        FaceParams {
            shape: vec![v; 2],
            expression: vec![v; 3],
            pose: vec![0.0, v * 0.1, 0.0],
            jaw: vec![v * 0.1, 0.0, 0.0],
            eyelid: vec![0.0; 2],
            cam: vec![8.0, 0.0, 0.0],
        }
    }

    fn close(a: &FaceParams, b: &FaceParams) -> bool {
        let flat = |p: &FaceParams| {
            [&p.shape, &p.expression, &p.pose, &p.jaw, &p.eyelid, &p.cam]
                .into_iter()
                .flatten()
                .copied()
                .collect::<Vec<f32>>()
        };
        flat(a)
            .iter()
            .zip(flat(b))
            .all(|(x, y)| (x - y).abs() < 1e-6)
    }

    #[test]
    fn smoother_checks_its_input_and_keeps_state_on_refusal() {
        let mut s = ParamSmoother::new(OneEuroParams::default()).unwrap();
        assert!(close(&s.filter(0.0, &face(1.0)).unwrap(), &face(1.0)));
        let e = s.filter(0.0, &face(1.0)).unwrap_err().to_string();
        assert!(e.contains("does not follow"), "{e}");
        let mut short = face(1.0);
        short.expression.pop();
        let e = s.filter(0.1, &short).unwrap_err().to_string();
        assert!(e.contains("as the first frame"), "{e}");
        let mut nan = face(1.0);
        nan.expression[0] = f32::NAN;
        assert!(s.filter(0.1, &nan).is_err());
        // Still smoothing from the first frame.
        let y = s.filter(0.1, &face(2.0)).unwrap();
        assert!(y.expression[0] > 1.0 && y.expression[0] < 2.0, "{y:?}");
        s.reset();
        assert!(close(&s.filter(0.0, &face(5.0)).unwrap(), &face(5.0)));
        assert!(
            ParamSmoother::new(OneEuroParams {
                min_cutoff: 0.0,
                ..OneEuroParams::default()
            })
            .is_err()
        );
    }
}

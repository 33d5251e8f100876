//! Apple ARKit's 52 blendshape scores from a face's parameters: a linear map from the
//! expression, jaw and eyelid values (and a bias) to the 52 names, clamped to [0, 1], fitted
//! by ridge least squares on photos that MediaPipe's `face_landmarker.task` scored (it gives
//! the same names, less `tongueOut`, plus `_neutral`).
//!
//! The fit solves the ridge normal equations on standardised features with nalgebra's
//! Cholesky (already the landmark fit's solver): one factorisation serves all 52 names, which
//! share the features; a regression crate would add a dependency for a 60 x 60 solve.

use std::fmt;

use serde::de::{MapAccess, Visitor};
use serde::ser::SerializeMap;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::error::{Result, SmirkError};
use crate::params::FaceParams;

/// ARKit's 52 blendshape names in MediaPipe's order (`face_landmarker.task`'s categories
/// without `_neutral`), then `tongueOut`, which ARKit has and MediaPipe does not score.
pub const ARKIT_NAMES: [&str; 52] = [
    "browDownLeft",
    "browDownRight",
    "browInnerUp",
    "browOuterUpLeft",
    "browOuterUpRight",
    "cheekPuff",
    "cheekSquintLeft",
    "cheekSquintRight",
    "eyeBlinkLeft",
    "eyeBlinkRight",
    "eyeLookDownLeft",
    "eyeLookDownRight",
    "eyeLookInLeft",
    "eyeLookInRight",
    "eyeLookOutLeft",
    "eyeLookOutRight",
    "eyeLookUpLeft",
    "eyeLookUpRight",
    "eyeSquintLeft",
    "eyeSquintRight",
    "eyeWideLeft",
    "eyeWideRight",
    "jawForward",
    "jawLeft",
    "jawOpen",
    "jawRight",
    "mouthClose",
    "mouthDimpleLeft",
    "mouthDimpleRight",
    "mouthFrownLeft",
    "mouthFrownRight",
    "mouthFunnel",
    "mouthLeft",
    "mouthLowerDownLeft",
    "mouthLowerDownRight",
    "mouthPressLeft",
    "mouthPressRight",
    "mouthPucker",
    "mouthRight",
    "mouthRollLower",
    "mouthRollUpper",
    "mouthShrugLower",
    "mouthShrugUpper",
    "mouthSmileLeft",
    "mouthSmileRight",
    "mouthStretchLeft",
    "mouthStretchRight",
    "mouthUpperUpLeft",
    "mouthUpperUpRight",
    "noseSneerLeft",
    "noseSneerRight",
    "tongueOut",
];

/// Jaw (axis-angle) and eyelid values the map reads.
const JAW: usize = 3;
const EYELID: usize = 2;

/// Which features the map reads from the parameters.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Features {
    /// Expression, jaw, eyelid values and a bias.
    Linear,
    /// The positive and the negative part of each expression and jaw value, the eyelids and a
    /// bias: a blendshape may answer one direction of a component and not the other.
    Parts,
}

impl Features {
    /// Length of the feature vector for `n_exp` expression values (the bias last).
    pub fn len(self, n_exp: usize) -> usize {
        match self {
            Features::Linear => n_exp + JAW + EYELID + 1,
            Features::Parts => 2 * (n_exp + JAW) + EYELID + 1,
        }
    }

    /// The feature vector of `p`, whose expression must have `n_exp` values, jaw 3 and
    /// eyelid 2 (an error naming the field otherwise, or where a value is not finite).
    pub fn of(self, n_exp: usize, p: &FaceParams) -> Result<Vec<f64>> {
        for (what, got, want) in [
            ("expression", p.expression.len(), n_exp),
            ("jaw", p.jaw.len(), JAW),
            ("eyelid", p.eyelid.len(), EYELID),
        ] {
            if got != want {
                return Err(SmirkError::shape(
                    format!("blendshape map input {what}"),
                    format!("{want} values"),
                    format!("{got} values"),
                ));
            }
        }
        let moving = p.expression.iter().chain(&p.jaw).map(|&v| v as f64);
        let mut f: Vec<f64> = match self {
            Features::Linear => moving.collect(),
            Features::Parts => moving.flat_map(|v| [v.max(0.0), v.min(0.0)]).collect(),
        };
        f.extend(p.eyelid.iter().map(|&v| v as f64));
        f.push(1.0);
        if f.iter().any(|v| !v.is_finite()) {
            return Err(SmirkError::Invalid(
                "blendshape map input: expression, jaw or eyelid is not finite".into(),
            ));
        }
        Ok(f)
    }
}

/// A linear map from a face's parameters to named blendshape scores in [0, 1].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ArkitMap {
    names: Vec<String>,
    /// Expression values the map reads (the face model's `n_exp`).
    n_exp: usize,
    features: Features,
    /// Names x features, row-major; the last column is the bias.
    weights: Vec<f32>,
    /// The ridge it was fitted with (relative to the standardised features' variance).
    ridge: f64,
    /// How it was fitted (data, reconstruction settings), for people reading the manifest.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    notes: String,
}

impl ArkitMap {
    /// Fit the map by ridge least squares, one name (column of `scores`) at a time: the
    /// features of `params` (all with the same expression length) standardised, the bias
    /// unpenalised, `ridge` times the identity added to their covariance (0: plain least
    /// squares). `scores[i]` holds photo `i`'s score for each of `names`.
    ///
    /// Errors: no photos, rows of other lengths, scores not finite, a negative ridge, or
    /// features that are collinear without a ridge.
    pub fn fit(
        params: &[FaceParams],
        scores: &[Vec<f32>],
        names: &[String],
        features: Features,
        ridge: f64,
    ) -> Result<Self> {
        let first = params
            .first()
            .ok_or_else(|| SmirkError::Invalid("blendshape fit: no photos".into()))?;
        if params.len() != scores.len() {
            return Err(SmirkError::shape(
                "blendshape fit scores",
                format!("{} rows (one per photo)", params.len()),
                format!("{} rows", scores.len()),
            ));
        }
        if !(ridge.is_finite() && ridge >= 0.0) {
            return Err(SmirkError::Invalid(format!(
                "blendshape fit: ridge {ridge} must be finite and ≥ 0"
            )));
        }
        let n_exp = first.expression.len();
        let x: Vec<Vec<f64>> = params
            .iter()
            .map(|p| features.of(n_exp, p))
            .collect::<Result<_>>()?;
        for (i, s) in scores.iter().enumerate() {
            if s.len() != names.len() || s.iter().any(|v| !v.is_finite()) {
                return Err(SmirkError::Invalid(format!(
                    "blendshape fit: photo {i} has {} scores (want {} finite ones)",
                    s.len(),
                    names.len()
                )));
            }
        }
        let weights = solve(&x, scores, names.len(), ridge)?;
        Ok(ArkitMap {
            names: names.to_vec(),
            n_exp,
            features,
            weights,
            ridge,
            notes: String::new(),
        })
    }

    /// The scores' names, in the order [`Self::scores`] gives them.
    pub fn names(&self) -> &[String] {
        &self.names
    }

    pub fn features(&self) -> Features {
        self.features
    }

    /// Expression values the map expects.
    pub fn n_exp(&self) -> usize {
        self.n_exp
    }

    pub fn ridge(&self) -> f64 {
        self.ridge
    }

    /// How it was fitted.
    pub fn notes(&self) -> &str {
        &self.notes
    }

    /// The map with these notes.
    pub fn with_notes(mut self, notes: impl Into<String>) -> Self {
        self.notes = notes.into();
        self
    }

    /// Name `k`'s weights, one per feature (the bias last).
    pub fn row(&self, k: usize) -> &[f32] {
        let d = self.features.len(self.n_exp);
        &self.weights[k * d..(k + 1) * d]
    }

    /// The scores of `p`, one per name, each clamped to [0, 1]; an error where `p`'s
    /// expression, jaw or eyelid lengths are not the map's inputs.
    pub fn scores(&self, p: &FaceParams) -> Result<Vec<f32>> {
        let f = self.features.of(self.n_exp, p)?;
        Ok(self
            .weights
            .chunks_exact(f.len())
            .map(|w| {
                let s: f64 = w.iter().zip(&f).map(|(&w, x)| w as f64 * x).sum();
                s.clamp(0.0, 1.0) as f32
            })
            .collect())
    }

    /// [`Self::scores`] with their names.
    pub fn named_scores(&self, p: &FaceParams) -> Result<Blendshapes> {
        let s = self.scores(p)?;
        Ok(Blendshapes(self.names.iter().cloned().zip(s).collect()))
    }

    /// Whether the map read from a file is whole: as many weights as names x features,
    /// all finite, and distinct names.
    pub fn check(&self) -> Result<()> {
        let d = self.features.len(self.n_exp);
        let want = self.names.len().checked_mul(d);
        if want != Some(self.weights.len()) {
            return Err(SmirkError::shape(
                "blendshape map weights",
                format!("{} names x {d} features", self.names.len()),
                format!("{} values", self.weights.len()),
            ));
        }
        if self.weights.iter().any(|w| !w.is_finite()) {
            return Err(SmirkError::Invalid(
                "blendshape map: weights not finite".into(),
            ));
        }
        let mut sorted: Vec<&String> = self.names.iter().collect();
        sorted.sort();
        if sorted.windows(2).any(|w| w[0] == w[1]) {
            return Err(SmirkError::Invalid(
                "blendshape map: a name appears twice".into(),
            ));
        }
        Ok(())
    }
}

/// Ridge least squares of each column of `y` on the rows `x` (whose last column is the
/// bias): the weights, names x features row-major, in the raw features' units.
fn solve(x: &[Vec<f64>], y: &[Vec<f32>], k: usize, ridge: f64) -> Result<Vec<f32>> {
    let (n, d) = (x.len() as f64, x[0].len());
    let m = d - 1;
    let mean: Vec<f64> = (0..m)
        .map(|j| x.iter().map(|r| r[j]).sum::<f64>() / n)
        .collect();
    let sd: Vec<f64> = (0..m)
        .map(|j| (x.iter().map(|r| (r[j] - mean[j]).powi(2)).sum::<f64>() / n).sqrt())
        .collect();
    // Constant columns (a part that never occurs) carry nothing: their weight stays 0.
    let live: Vec<usize> = (0..m)
        .filter(|&j| sd[j] > 1e-9 * (1.0 + mean[j].abs()))
        .collect();
    let z = |r: &Vec<f64>, j: usize| (r[j] - mean[j]) / sd[j];
    let a = nalgebra::DMatrix::from_fn(live.len(), live.len(), |p, q| {
        let c: f64 = x.iter().map(|r| z(r, live[p]) * z(r, live[q])).sum::<f64>() / n;
        c + if p == q { ridge } else { 0.0 }
    });
    let y_mean: Vec<f64> = (0..k)
        .map(|c| y.iter().map(|r| r[c] as f64).sum::<f64>() / n)
        .collect();
    let b = nalgebra::DMatrix::from_fn(live.len(), k, |p, c| {
        x.iter()
            .zip(y)
            .map(|(r, s)| z(r, live[p]) * (s[c] as f64 - y_mean[c]))
            .sum::<f64>()
            / n
    });
    let chol = a.cholesky().ok_or_else(|| {
        SmirkError::Invalid(
            "blendshape fit: the features are collinear (too few or repeated photos); use a ridge > 0"
                .into(),
        )
    })?;
    let beta = chol.solve(&b);
    let mut w = vec![0f32; k * d];
    for c in 0..k {
        let mut bias = y_mean[c];
        for (p, &j) in live.iter().enumerate() {
            let wj = beta[(p, c)] / sd[j];
            w[c * d + j] = wj as f32;
            bias -= wj * mean[j];
        }
        w[c * d + m] = bias as f32;
    }
    Ok(w)
}

/// Named scores in the map's order, written as a JSON object (`{"browDownLeft": 0.02, …}`)
/// and read back in the object's order.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Blendshapes(pub Vec<(String, f32)>);

impl Blendshapes {
    /// The score called `name`.
    pub fn get(&self, name: &str) -> Option<f32> {
        self.0.iter().find(|(n, _)| n == name).map(|(_, s)| *s)
    }
}

impl Serialize for Blendshapes {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(self.0.len()))?;
        for (name, score) in &self.0 {
            m.serialize_entry(name, score)?;
        }
        m.end()
    }
}

impl<'de> Deserialize<'de> for Blendshapes {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct Ordered;
        impl<'de> Visitor<'de> for Ordered {
            type Value = Blendshapes;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("an object of blendshape names to scores")
            }
            fn visit_map<A: MapAccess<'de>>(
                self,
                mut a: A,
            ) -> std::result::Result<Blendshapes, A::Error> {
                let mut v = Vec::new();
                while let Some(entry) = a.next_entry::<String, f32>()? {
                    v.push(entry);
                }
                Ok(Blendshapes(v))
            }
        }
        d.deserialize_map(Ordered)
    }
}

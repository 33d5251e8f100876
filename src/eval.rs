//! How good a bundle is on photos with MediaPipe landmarks (`smirk evaluate`): landmark NME,
//! rank correlation of mouth opening and eyelid closure with MediaPipe's blendshape scores,
//! and the unedited re-render's L1 error inside the face.

use std::collections::BTreeMap;

use crate::error::{Result, SmirkError};
use crate::pipeline::Reconstruction;

/// The MediaPipe blendshape scores the expression measures are ranked against, in the order
/// [`read_blendshapes`] returns them.
pub const BLENDSHAPE_COLUMNS: [&str; 3] = ["jawOpen", "eyeBlinkLeft", "eyeBlinkRight"];

/// A blendshape table (`open-model/blendshapes.py`'s .npz: `names` N, `categories` K,
/// `scores` N x K): the categories, and each photo name's K scores.
#[derive(Debug, Clone, PartialEq)]
pub struct BlendshapeTable {
    pub categories: Vec<String>,
    pub rows: BTreeMap<String, Vec<f32>>,
}

impl BlendshapeTable {
    /// Read one; `what` names the file in errors (missing arrays, a `scores` shape that is not
    /// names x categories).
    pub fn read(bytes: &[u8], what: &str) -> Result<Self> {
        let a = crate::io::read_npz(bytes).map_err(|e| SmirkError::format(what, e.to_string()))?;
        let get = |k: &str| {
            a.get(k)
                .ok_or_else(|| SmirkError::missing(what, vec![k.into()]))
        };
        let names = get("names")?.to_strings()?;
        let categories = get("categories")?.to_strings()?;
        let table = get("scores")?;
        let k = categories.len();
        if table.shape != [names.len(), k] {
            return Err(SmirkError::shape(
                format!("{what} scores"),
                format!("[{}, {k}] (names x categories)", names.len()),
                format!("{:?}", table.shape),
            ));
        }
        let scores = table.to_f32()?;
        let rows = names
            .into_iter()
            .enumerate()
            .map(|(i, n)| (n, scores[i * k..(i + 1) * k].to_vec()))
            .collect();
        Ok(BlendshapeTable { categories, rows })
    }

    /// The column of category `name`; `what` names the file in the error.
    pub fn column(&self, name: &str, what: &str) -> Result<usize> {
        self.categories
            .iter()
            .position(|x| x == name)
            .ok_or_else(|| SmirkError::missing(format!("{what} categories"), vec![name.into()]))
    }
}

/// Per photo name, the [`BLENDSHAPE_COLUMNS`] scores of a [`BlendshapeTable`]; `what`
/// names the file in errors (missing arrays or categories, a row count that is not the names').
pub fn read_blendshapes(bytes: &[u8], what: &str) -> Result<BTreeMap<String, [f32; 3]>> {
    let t = BlendshapeTable::read(bytes, what)?;
    let mut cols = [0usize; 3];
    for (c, name) in cols.iter_mut().zip(BLENDSHAPE_COLUMNS) {
        *c = t.column(name, what)?;
    }
    Ok(t.rows
        .into_iter()
        .map(|(n, r)| (n, cols.map(|c| r[c])))
        .collect())
}

/// `head_pose_deg` (names x 3: yaw, pitch, roll in degrees) of a blendshapes or
/// `landmarks3d.npz` file, by name; `None` when the file has no such table. Rows of NaN (no
/// face found) are left out.
pub fn read_head_poses(bytes: &[u8], what: &str) -> Result<Option<BTreeMap<String, [f32; 3]>>> {
    let a = crate::io::read_npz(bytes).map_err(|e| SmirkError::format(what, e.to_string()))?;
    let (Some(names), Some(table)) = (a.get("names"), a.get("head_pose_deg")) else {
        return Ok(None);
    };
    let names = names.to_strings()?;
    if table.shape != [names.len(), 3] {
        return Err(SmirkError::shape(
            format!("{what} head_pose_deg"),
            format!("[{}, 3] (names x yaw, pitch, roll)", names.len()),
            format!("{:?}", table.shape),
        ));
    }
    let v = table.to_f32()?;
    Ok(Some(
        names
            .into_iter()
            .enumerate()
            .map(|(i, n)| (n, [v[3 * i], v[3 * i + 1], v[3 * i + 2]]))
            .filter(|(_, p)| p.iter().all(|x| x.is_finite()))
            .collect(),
    ))
}

/// A global rotation (axis-angle, FLAME's model space) as head yaw, pitch and roll in degrees,
/// decomposed as MediaPipe's facial transformation matrix is for `head_pose_deg` in the data
/// folders (`R = Ry·Rx·Rz`). The signs agree: on UTKFace the model's yaw and MediaPipe's
/// correlate at 0.97.
pub fn head_pose_deg(pose: &[f32]) -> [f32; 3] {
    let r = crate::model::flame::landmarks::rodrigues(std::array::from_fn(|i| {
        pose.get(i).copied().unwrap_or(0.0) as f64
    }));
    let yaw = r[0][2].atan2(r[2][2]);
    let pitch = (-r[1][2]).clamp(-1.0, 1.0).asin();
    let roll = r[1][0].atan2(r[1][1]);
    [yaw, pitch, roll].map(|a| a.to_degrees() as f32)
}

/// MediaPipe's outer eye corners (subject's right, left): the inter-ocular normaliser.
pub const OUTER_EYE_CORNERS: [usize; 2] = [33, 263];
/// MediaPipe's inner-lip midpoints (upper, lower): the mouth opening.
pub const INNER_LIP_MIDPOINTS: [usize; 2] = [13, 14];
/// MediaPipe's nose base (under the tip, above the philtrum) and lower inner-lip midpoint: the
/// jaw's opening. The lower lip rides on the jaw and the nose base does not, so this follows
/// how far the jaw drops (what `jawOpen` scores) and not a smile's lifted upper lip, which
/// parts the lips with the jaw shut.
pub const JAW_POINTS: [usize; 2] = [2, 14];
/// MediaPipe's eyelid midpoints (upper, lower) and eye corners of the subject's right eye
/// (`FACEMESH_RIGHT_EYE`) and left eye (`FACEMESH_LEFT_EYE`): the eyes' closure.
pub const EYES: [([usize; 2], [usize; 2]); 2] = [([159, 145], [33, 133]), ([386, 374], [362, 263])];

/// MediaPipe's face oval, inner lips and eyelids, each in order around its loop
/// (`FACEMESH_FACE_OVAL`, `FACEMESH_LIPS`' inner ring, `FACEMESH_RIGHT_EYE`, `FACEMESH_LEFT_EYE`).
const LOOPS: [&[u32]; 4] = [
    &crate::image::profile::FACE_OVAL,
    &[
        78, 191, 80, 81, 82, 13, 312, 311, 310, 415, 308, 324, 318, 402, 317, 14, 87, 178, 88, 95,
    ],
    &[
        33, 246, 161, 160, 159, 158, 157, 173, 133, 155, 154, 153, 145, 144, 163, 7,
    ],
    &[
        263, 466, 388, 387, 386, 385, 384, 398, 362, 382, 381, 380, 374, 373, 390, 249,
    ],
];

/// The points a test-time fit is measured on and never sees: every other point around the
/// face oval, the inner lips and each eyelid (the second, fourth, ...: the eye corners stay in
/// the fit). Interleaved, so the held-out points sample the same contours as the fitted ones.
pub fn held_out_points() -> Vec<u32> {
    LOOPS
        .iter()
        .flat_map(|l| l.iter().skip(1).step_by(2).copied())
        .collect()
}

/// The NME over the points of `indices` that are in `subset` (`pred` as in [`nme`]); `None`
/// when none of them is.
pub fn nme_on(
    pred: &[[f32; 2]],
    detected_478: &[[f32; 2]],
    indices: &[u32],
    subset: &[u32],
) -> Result<Option<f32>> {
    let (p, i): (Vec<[f32; 2]>, Vec<u32>) = pred
        .iter()
        .zip(indices)
        .filter(|(_, i)| subset.contains(i))
        .map(|(p, &i)| (*p, i))
        .unzip();
    if p.is_empty() {
        return Ok(None);
    }
    nme(&p, detected_478, &i).map(Some)
}

fn dist(a: [f32; 2], b: [f32; 2]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// Mean distance between predicted and detected landmarks over the inter-ocular distance of
/// the detection (`detected_478`: MediaPipe's 478 points; `indices`: which of them `pred` are).
pub fn nme(pred: &[[f32; 2]], detected_478: &[[f32; 2]], indices: &[u32]) -> Result<f32> {
    if pred.len() != indices.len() || pred.is_empty() {
        return Err(SmirkError::shape(
            "predicted landmarks",
            format!("{} points", indices.len()),
            pred.len().to_string(),
        ));
    }
    let at = |i: usize| {
        detected_478.get(i).copied().ok_or_else(|| {
            SmirkError::Invalid(format!(
                "detected landmarks: point {i} missing ({} given)",
                detected_478.len()
            ))
        })
    };
    let iod = dist(at(OUTER_EYE_CORNERS[0])?, at(OUTER_EYE_CORNERS[1])?);
    if iod.is_nan() || iod <= 0.0 {
        return Err(SmirkError::Invalid(
            "detected landmarks: the outer eye corners coincide".into(),
        ));
    }
    let mut sum = 0.0;
    for (p, &i) in pred.iter().zip(indices) {
        sum += dist(*p, at(i as usize)?);
    }
    Ok(sum / pred.len() as f32 / iod)
}

/// `|p[a] − p[b]| / |p[c] − p[d]|` of projected landmarks `points` (MediaPipe numbering through
/// `indices`), or an error naming a point the model lacks.
pub fn landmark_ratio(
    points: &[[f32; 2]],
    indices: &[u32],
    gap: [usize; 2],
    norm: [usize; 2],
) -> Result<f32> {
    let find = |mp: usize| {
        indices
            .iter()
            .position(|&i| i as usize == mp)
            .and_then(|k| points.get(k).copied())
            .ok_or_else(|| {
                SmirkError::missing(
                    "the model's MediaPipe landmarks",
                    vec![format!("point {mp}")],
                )
            })
    };
    let g = dist(find(gap[0])?, find(gap[1])?);
    let n = dist(find(norm[0])?, find(norm[1])?);
    Ok(g / n.max(1e-6))
}

/// The reconstruction's mouth opening: the projected inner-lip gap over the projected
/// outer-eye-corner distance (both in the crop, so scale-free). Needs MediaPipe points 13, 14,
/// 33 and 263 among the model's landmarks (SMIRK's 105 and the open model's have them).
pub fn mouth_opening(rec: &Reconstruction, indices: &[u32]) -> Result<f32> {
    landmark_ratio(
        &rec.posed.landmarks_mp_crop,
        indices,
        INNER_LIP_MIDPOINTS,
        OUTER_EYE_CORNERS,
    )
}

/// The reconstruction's jaw opening: the projected nose-base to lower-lip distance
/// ([`JAW_POINTS`]) over the projected outer-eye-corner distance. Needs MediaPipe points 2, 14,
/// 33 and 263 among the model's landmarks (SMIRK's 105 and the open model's have them).
pub fn jaw_opening(rec: &Reconstruction, indices: &[u32]) -> Result<f32> {
    landmark_ratio(
        &rec.posed.landmarks_mp_crop,
        indices,
        JAW_POINTS,
        OUTER_EYE_CORNERS,
    )
}

/// The reconstructed mesh's eye closure, subject's right then left eye: `1 − lid gap / eye
/// width` of the projected eyelid midpoints and corners ([`EYES`]). It sees whatever closes the
/// eye (the eyelid blendshapes and the expression basis), unlike the eyelid parameters alone.
pub fn eye_closure(rec: &Reconstruction, indices: &[u32]) -> Result<[f32; 2]> {
    let c = |(gap, norm): ([usize; 2], [usize; 2])| {
        landmark_ratio(&rec.posed.landmarks_mp_crop, indices, gap, norm).map(|r| 1.0 - r)
    };
    Ok([c(EYES[0])?, c(EYES[1])?])
}

/// Mean absolute difference of two CHW images over the pixels where `mask` (H x W) is > 0.5;
/// `None` when the mask is empty.
pub fn masked_l1(a: &[f32], b: &[f32], mask: &[f32]) -> Option<f32> {
    let hw = mask.len();
    if a.len() != 3 * hw || b.len() != 3 * hw {
        return None;
    }
    let (mut sum, mut n) = (0.0f64, 0usize);
    for (p, &m) in mask.iter().enumerate() {
        if m > 0.5 {
            for c in 0..3 {
                sum += (a[c * hw + p] - b[c * hw + p]).abs() as f64;
            }
            n += 3;
        }
    }
    (n > 0).then(|| (sum / n as f64) as f32)
}

/// Ranks (1-based, ties get their average rank).
fn ranks(x: &[f64]) -> Vec<f64> {
    let mut order: Vec<usize> = (0..x.len()).collect();
    order.sort_by(|&a, &b| x[a].total_cmp(&x[b]));
    let mut r = vec![0.0; x.len()];
    let mut i = 0;
    while i < order.len() {
        let mut j = i;
        while j + 1 < order.len() && x[order[j + 1]] == x[order[i]] {
            j += 1;
        }
        let avg = (i + j) as f64 / 2.0 + 1.0;
        for &k in &order[i..=j] {
            r[k] = avg;
        }
        i = j + 1;
    }
    r
}

/// Pearson correlation; `None` with fewer than 3 pairs or a constant side.
pub fn pearson(a: &[f64], b: &[f64]) -> Option<f64> {
    if a.len() != b.len() || a.len() < 3 {
        return None;
    }
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma).powi(2);
        sbb += (y - mb).powi(2);
    }
    (saa > 0.0 && sbb > 0.0).then(|| sab / (saa * sbb).sqrt())
}

/// Spearman's rank correlation (Pearson on average ranks).
pub fn spearman(a: &[f64], b: &[f64]) -> Option<f64> {
    if a.len() != b.len() {
        return None;
    }
    pearson(&ranks(a), &ranks(b))
}

/// A 95% percentile-bootstrap interval of [`spearman`]: `resamples` draws of the pairs with
/// replacement (ChaCha8 from `seed`, so the same pairs give the same interval), the 2.5th and
/// 97.5th percentiles of the draws' correlations, so that two models' numbers on a few hundred
/// photos can be told apart from sampling noise. Draws where a side is constant are skipped;
/// `None` under 3 pairs or when fewer than half the draws give a correlation.
pub fn spearman_interval(a: &[f64], b: &[f64], resamples: usize, seed: u64) -> Option<[f64; 2]> {
    use rand_chacha::ChaCha8Rng;
    use rand_core::{RngCore, SeedableRng};
    let n = a.len();
    if n != b.len() || n < 3 || resamples == 0 {
        return None;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (mut x, mut y) = (vec![0.0; n], vec![0.0; n]);
    let mut rhos: Vec<f64> = (0..resamples)
        .filter_map(|_| {
            for k in 0..n {
                let i = (rng.next_u64() % n as u64) as usize;
                (x[k], y[k]) = (a[i], b[i]);
            }
            spearman(&x, &y)
        })
        .collect();
    if rhos.len() * 2 < resamples {
        return None;
    }
    rhos.sort_by(f64::total_cmp);
    let at = |q: f64| rhos[((q * (rhos.len() - 1) as f64).round() as usize).min(rhos.len() - 1)];
    Some([at(0.025), at(0.975)])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spearman_intervals_hold_the_estimate_shrink_with_data_and_repeat() {
        // a monotone relation: every draw ranks perfectly
        let a: Vec<f64> = (0..40).map(f64::from).collect();
        let sq: Vec<f64> = a.iter().map(|v| v * v).collect();
        assert_eq!(spearman_interval(&a, &sq, 200, 1), Some([1.0, 1.0]));
        // a noisy one (x plus a fixed pseudo-random term): the interval brackets the estimate,
        // is the same for the same seed, and narrows with ten times the pairs
        let noisy = |n: usize| -> (Vec<f64>, Vec<f64>) {
            let x: Vec<f64> = (0..n).map(|i| i as f64 / n as f64).collect();
            let y = x
                .iter()
                .enumerate()
                .map(|(i, v)| v + ((i * 7919 % 1000) as f64 / 1000.0 - 0.5))
                .collect();
            (x, y)
        };
        let (x, y) = noisy(60);
        let rho = spearman(&x, &y).unwrap();
        let [lo, hi] = spearman_interval(&x, &y, 500, 3).unwrap();
        assert!(lo < rho && rho < hi && hi - lo > 0.05, "{lo} {rho} {hi}");
        assert_eq!(spearman_interval(&x, &y, 500, 3), Some([lo, hi]));
        let (x10, y10) = noisy(600);
        let [lo10, hi10] = spearman_interval(&x10, &y10, 500, 3).unwrap();
        assert!(hi10 - lo10 < 0.6 * (hi - lo), "{lo10} {hi10} vs {lo} {hi}");
        // too few pairs, or a constant side in every draw
        assert!(spearman_interval(&x[..2], &y[..2], 100, 1).is_none());
        assert!(spearman_interval(&x, &vec![1.0; 60], 100, 1).is_none());
    }

    #[test]
    fn landmark_ratio_by_hand_and_missing_points_named() {
        // Points 159 (0, 1) and 145 (0, 3): gap 2; corners 33 (0, 0) and 133 (4, 0): width 4.
        let pts = [[0.0, 1.0], [0.0, 3.0], [0.0, 0.0], [4.0, 0.0]];
        let idx = [159, 145, 33, 133];
        let r = landmark_ratio(&pts, &idx, EYES[0].0, EYES[0].1).unwrap();
        assert!((r - 0.5).abs() < 1e-6, "{r}");
        let e = landmark_ratio(&pts, &idx, [386, 374], EYES[0].1).unwrap_err();
        assert!(e.to_string().contains("386"), "{e}");
    }

    #[test]
    fn blendshapes_round_trip_and_bad_tables_are_named() {
        use crate::io::{ArrayData, NdArray, write_npz};
        let strs = |v: &[&str]| {
            NdArray::new(
                vec![v.len()],
                ArrayData::Str(v.iter().map(|s| s.to_string()).collect()),
            )
            .unwrap()
        };
        let names = strs(&["a.jpg", "b.jpg"]);
        let cats = strs(&["eyeBlinkRight", "x", "jawOpen", "eyeBlinkLeft"]);
        let scores = NdArray::new(
            vec![2, 4],
            ArrayData::F32(vec![0.1, 9.0, 0.2, 0.3, 0.4, 9.0, 0.5, 0.6]),
        )
        .unwrap();
        let file = |arrays: &[(&str, &NdArray)]| write_npz(arrays).unwrap();
        let ok = file(&[
            ("names", &names),
            ("categories", &cats),
            ("scores", &scores),
        ]);
        let m = read_blendshapes(&ok, "bs.npz").unwrap();
        assert_eq!(m["a.jpg"], [0.2, 0.3, 0.1]);
        assert_eq!(m["b.jpg"], [0.5, 0.6, 0.4]);
        let e = read_blendshapes(&file(&[("names", &names), ("scores", &scores)]), "bs.npz");
        assert!(e.unwrap_err().to_string().contains("categories"));
        let no_jaw = strs(&["eyeBlinkRight", "x", "y", "eyeBlinkLeft"]);
        let e = read_blendshapes(
            &file(&[
                ("names", &names),
                ("categories", &no_jaw),
                ("scores", &scores),
            ]),
            "bs.npz",
        );
        assert!(e.unwrap_err().to_string().contains("jawOpen"));
        let e = read_blendshapes(
            &file(&[
                ("names", &strs(&["a"])),
                ("categories", &cats),
                ("scores", &scores),
            ]),
            "bs.npz",
        );
        assert!(e.unwrap_err().to_string().contains("names x categories"));
        assert!(read_blendshapes(&ok[..ok.len() / 2], "bs.npz").is_err());
    }

    #[test]
    fn spearman_on_hand_worked_cases() {
        let a = [1.0, 2.0, 3.0, 4.0, 5.0];
        // any increasing map ranks the same
        assert!((spearman(&a, &[1.0, 4.0, 9.0, 16.0, 100.0]).unwrap() - 1.0).abs() < 1e-12);
        assert!((spearman(&a, &[5.0, 4.0, 3.0, 2.0, 1.0]).unwrap() + 1.0).abs() < 1e-12);
        // one swap of neighbours in 5: rho = 1 - 6·2 / (5·24) = 0.9
        assert!((spearman(&a, &[1.0, 2.0, 4.0, 3.0, 5.0]).unwrap() - 0.9).abs() < 1e-12);
        // ties take their average rank: [1, 2.5, 2.5, 4]
        assert_eq!(ranks(&[0.0, 7.0, 7.0, 9.0]), vec![1.0, 2.5, 2.5, 4.0]);
        assert!(spearman(&a, &[2.0; 5]).is_none());
        assert!(spearman(&a[..2], &a[..2]).is_none());
    }

    #[test]
    fn nme_is_mean_distance_over_the_eye_corners() {
        let mut det = vec![[0.0f32, 0.0]; 478];
        det[33] = [0.0, 0.0];
        det[263] = [10.0, 0.0];
        det[1] = [5.0, 5.0];
        det[2] = [5.0, 8.0];
        // errors 3 and 4 px, iod 10 px → 0.35
        let v = nme(&[[5.0, 8.0], [5.0, 4.0]], &det, &[1, 2]).unwrap();
        assert!((v - 0.35).abs() < 1e-6, "{v}");
        assert!(nme(&[[0.0, 0.0]], &det, &[1, 2]).is_err());
        assert!(nme(&[[0.0, 0.0]], &det[..10], &[1]).is_err());
    }

    #[test]
    fn masked_l1_ignores_pixels_outside() {
        let mask = [1.0, 0.0];
        let a = [0.5, 9.0, 0.5, 9.0, 0.5, 9.0];
        let b = [0.25, 0.0, 0.75, 0.0, 0.5, 0.0];
        assert!((masked_l1(&a, &b, &mask).unwrap() - 0.5 / 3.0).abs() < 1e-6);
        assert!(masked_l1(&a, &b, &[0.0, 0.0]).is_none());
    }
}

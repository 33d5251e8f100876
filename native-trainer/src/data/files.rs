//! Landmark files: `landmarks.npz`-style tables and per-image `.npy` points, in every
//! layout the official preprocessing scripts write.

use std::path::Path;

use smirk::error::{Result, SmirkError};
use smirk::io::{ArrayData, NdArray, fs, read_npy, read_npz, to_ndarray};

/// `names` and `landmarks` (`N x P x 2|3`) of a `landmarks.npz`-style file, first two columns.
/// With `points`, `P` must be that number.
pub(super) fn read_table(
    file: &Path,
    points: Option<usize>,
) -> Result<Vec<(String, Vec<[f32; 2]>)>> {
    let arrays = read_npz(&fs::read(file)?).map_err(|e| in_file(file, e))?;
    let get = |k: &str| {
        arrays
            .get(k)
            .ok_or_else(|| SmirkError::missing(file.display().to_string(), vec![k.into()]))
    };
    let names = get("names")?.to_strings().map_err(|e| in_file(file, e))?;
    let lm = get("landmarks")?;
    let ok = lm.shape.len() == 3
        && lm.shape[0] == names.len()
        && (lm.shape[2] == 2 || lm.shape[2] == 3)
        && points.is_none_or(|p| lm.shape[1] == p);
    if !ok {
        return Err(SmirkError::shape(
            format!("{} landmarks", file.display()),
            format!(
                "[{}, {}, 2 or 3]",
                names.len(),
                points.map_or("P".into(), |p| p.to_string())
            ),
            format!("{:?}", lm.shape),
        ));
    }
    let (p, d) = (lm.shape[1], lm.shape[2]);
    let v = lm.to_f32().map_err(|e| in_file(file, e))?;
    Ok(names
        .into_iter()
        .enumerate()
        .map(|(i, name)| {
            let pts = (0..p)
                .map(|k| [v[(i * p + k) * d], v[(i * p + k) * d + 1]])
                .collect();
            (name, pts)
        })
        .collect())
}

/// `names` and `landmarks` (N x 478 x 3: MediaPipe's points with their depth) of a
/// `landmarks3d.npz`, row by row; rows with a non-finite value are left out.
pub(super) fn read_table3(file: &Path) -> Result<Vec<(String, Vec<[f32; 3]>)>> {
    let arrays = read_npz(&fs::read(file)?).map_err(|e| in_file(file, e))?;
    let get = |k: &str| {
        arrays
            .get(k)
            .ok_or_else(|| SmirkError::missing(file.display().to_string(), vec![k.into()]))
    };
    let names = get("names")?.to_strings().map_err(|e| in_file(file, e))?;
    let lm = get("landmarks")?;
    if lm.shape != [names.len(), 478, 3] {
        return Err(SmirkError::shape(
            format!("{} landmarks", file.display()),
            format!("[{}, 478, 3]", names.len()),
            format!("{:?}", lm.shape),
        ));
    }
    let v = lm.to_f32().map_err(|e| in_file(file, e))?;
    Ok(names
        .into_iter()
        .enumerate()
        .map(|(i, name)| {
            let pts: Vec<[f32; 3]> = (0..478)
                .map(|k| std::array::from_fn(|c| v[(i * 478 + k) * 3 + c]))
                .collect();
            (name, pts)
        })
        .filter(|(_, p)| p.iter().flatten().all(|x| x.is_finite()))
        .collect())
}

pub(super) fn in_file(file: &Path, e: SmirkError) -> SmirkError {
    SmirkError::Invalid(format!("{}: {e}", file.display()))
}

/// Points of one `.npy`: `P x 2|3`, or `F x P x 2|3` (first of `F` faces; the official FAN
/// output), or an object array holding such arrays (first one). With `points`, `P` must be
/// that number; values must be finite.
pub(super) fn read_points_npy(file: &Path, points: Option<usize>) -> Result<Vec<[f32; 2]>> {
    let a = read_npy(&fs::read(file)?).map_err(|e| in_file(file, e))?;
    points_of(&a, points).map_err(|e| in_file(file, e))
}

fn points_of(a: &NdArray, points: Option<usize>) -> Result<Vec<[f32; 2]>> {
    if let ArrayData::Object(items) = &a.data {
        let first = items
            .first()
            .ok_or_else(|| SmirkError::Invalid("empty object array (no face)".into()))?;
        return points_of(&to_ndarray(first)?, points);
    }
    let s = &a.shape;
    let ok = match s.len() {
        2 => true,
        3 => s[0] >= 1,
        _ => false,
    } && matches!(s[s.len() - 1], 2 | 3)
        && points.is_none_or(|p| s[s.len() - 2] == p);
    if !ok {
        return Err(SmirkError::shape(
            "landmarks",
            format!(
                "[{}, 2 or 3] or [faces, {0}, 2 or 3]",
                points.map_or("P".into(), |p| p.to_string())
            ),
            format!("{s:?}"),
        ));
    }
    let (p, d) = (s[s.len() - 2], s[s.len() - 1]);
    let v = a.to_f32()?;
    let pts: Vec<[f32; 2]> = (0..p).map(|k| [v[k * d], v[k * d + 1]]).collect();
    if let Some(k) = pts
        .iter()
        .position(|q| !(q[0].is_finite() && q[1].is_finite()))
    {
        return Err(SmirkError::Invalid(format!("landmark {k} is {:?}", pts[k])));
    }
    Ok(pts)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_from_all_official_shapes() {
        let arr = |shape: Vec<usize>, v: Vec<f32>| NdArray::new(shape, ArrayData::F32(v)).unwrap();
        let three = arr(vec![2, 3], vec![1.0, 2.0, 9.0, 3.0, 4.0, 9.0]);
        assert_eq!(points_of(&three, None).unwrap(), [[1.0, 2.0], [3.0, 4.0]]);
        let faces = arr(vec![2, 2, 2], vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0]);
        assert_eq!(
            points_of(&faces, Some(2)).unwrap(),
            [[1.0, 2.0], [3.0, 4.0]]
        );
        assert!(points_of(&faces, Some(68)).is_err());
        let nan = arr(vec![1, 2], vec![f32::NAN, 0.0]);
        assert!(points_of(&nan, None).is_err());
        let flat = arr(vec![4], vec![0.0; 4]);
        assert!(points_of(&flat, None).is_err());
    }
}

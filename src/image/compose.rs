//! An edit as a photo: the translator's re-render, its colours matched to the photo's, under
//! a feathered face mask — what [`crate::image::crop::paste_to_rgba8`] then puts back into the
//! photo, leaving every pixel outside the mask as it was.

use crate::error::{Result, SmirkError};
use crate::image::mask::{dilate_hole, hull_mask};
use crate::render::Render;

/// The feather's width as a fraction of the crop's side (4 px at 128, 7 px at 224).
pub const FEATHER: f32 = 0.03;
/// How far around what the edit changed the re-render is used, as a fraction of the side.
pub const REACH: f32 = 0.06;
/// A render pixel counts as changed when a channel moved by more than this.
const CHANGED: f32 = 0.02;

/// Where an edit replaces the photo, in the crop (`size x size`, in [0, 1]): where the edited
/// face's render (`edited`) differs from the unedited one's (`before`), grown by [`REACH`] of
/// the side, within the hull of the points the translator's mask was built from
/// (`hull_points`, crop pixels) together with both renders; faded towards 0 over [`FEATHER`]
/// of the side inside its border, and exactly 0 outside it. What the edit leaves as it was
/// keeps the photo's own pixels (the translator's are softer).
pub fn edit_alpha(
    hull_points: &[[f32; 2]],
    before: &Render,
    edited: &Render,
    size: usize,
) -> Result<Vec<f32>> {
    let n = size * size;
    for (what, r) in [("unedited render", before), ("edited render", edited)] {
        if r.size != size || r.mask.len() != n || r.image.len() != 3 * n {
            return Err(SmirkError::shape(
                what,
                format!("{size}x{size}"),
                format!("{}x{}", r.size, r.size),
            ));
        }
    }
    // hull_mask is 1 outside the hull.
    let hull = hull_mask(hull_points, size)?;
    // The change, as a hole (0) in a mask of 1s, grown by max-pooling.
    let unchanged: Vec<f32> = (0..n)
        .map(|k| {
            let moved = before.mask[k] != edited.mask[k]
                || (0..3)
                    .any(|c| (before.image[c * n + k] - edited.image[c * n + k]).abs() > CHANGED);
            if moved { 0.0 } else { 1.0 }
        })
        .collect();
    let reach = ((REACH * size as f32).round() as usize).max(1);
    let unchanged = dilate_hole(&unchanged, size, reach)?;
    let inside: Vec<u32> = (0..n)
        .map(|k| {
            let face = hull[k] == 0.0 || before.mask[k] > 0.5 || edited.mask[k] > 0.5;
            u32::from(face && unchanged[k] == 0.0)
        })
        .collect();
    let radius = ((FEATHER * size as f32) / 2.0).round().max(1.0) as usize;
    // Two box blurs (close to a Gaussian), in whole counts so that a full window is exactly 1,
    // reach 1/2 near the border; 2·b − 1 then fades out there, and is 1 deeper inside.
    let counts = box_sum(&box_sum(&inside, size, radius), size, radius);
    let full = ((2 * radius + 1) as f32).powi(4);
    Ok(counts
        .iter()
        .zip(&inside)
        .map(|(&c, &m)| match m {
            0 => 0.0,
            _ => (2.0 * c as f32 / full - 1.0).clamp(0.0, 1.0),
        })
        .collect())
}

/// Sums over `(2r + 1)²` windows (one pass per axis), the border counted as zero.
fn box_sum(img: &[u32], size: usize, r: usize) -> Vec<u32> {
    let pass = |src: &[u32], step: usize, line: usize| -> Vec<u32> {
        let mut out = vec![0u32; size * size];
        for l in 0..size {
            let at = |i: usize| src[l * line + i * step];
            // Running sum over the window [i − r, i + r].
            let mut sum: u32 = (0..=r.min(size - 1)).map(at).sum();
            for i in 0..size {
                out[l * line + i * step] = sum;
                if i + r + 1 < size {
                    sum += at(i + r + 1);
                }
                if i >= r {
                    sum -= at(i - r);
                }
            }
        }
        out
    };
    let rows = pass(img, 1, size);
    pass(&rows, size, 1)
}

/// `synth` (CHW `3 x size x size`) with each channel's mean and spread inside `alpha` moved
/// to `photo_crop`'s there (the spread's gain kept within [0.7, 1.4]), so that the re-render
/// meets the photo without a colour step; unchanged where `alpha` is empty.
pub fn match_colours(
    synth: &[f32],
    photo_crop: &[f32],
    alpha: &[f32],
    size: usize,
) -> Result<Vec<f32>> {
    let n = size * size;
    if synth.len() != 3 * n || photo_crop.len() != 3 * n || alpha.len() != n {
        return Err(SmirkError::shape(
            "colour matching",
            format!("3x{size}x{size} twice and {size}x{size}"),
            format!(
                "{}, {} and {} values",
                synth.len(),
                photo_crop.len(),
                alpha.len()
            ),
        ));
    }
    let weight: f64 = alpha.iter().map(|&a| a as f64).sum();
    let mut out = synth.to_vec();
    if weight < 1.0 {
        return Ok(out);
    }
    let stats = |x: &[f32]| {
        let m = x
            .iter()
            .zip(alpha)
            .map(|(&v, &a)| (v * a) as f64)
            .sum::<f64>()
            / weight;
        let var = x
            .iter()
            .zip(alpha)
            .map(|(&v, &a)| a as f64 * (v as f64 - m).powi(2))
            .sum::<f64>()
            / weight;
        (m, var.sqrt())
    };
    for c in 0..3 {
        let ch = c * n..(c + 1) * n;
        let (ms, ss) = stats(&synth[ch.clone()]);
        let (mp, sp) = stats(&photo_crop[ch.clone()]);
        let gain = if ss > 1e-6 {
            (sp / ss).clamp(0.7, 1.4)
        } else {
            1.0
        };
        for v in &mut out[ch] {
            *v = (((*v as f64 - ms) * gain + mp) as f32).clamp(0.0, 1.0);
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A render of `size` whose mask and image are 1 on the rows `rows`, columns 16..48.
    fn band(size: usize, rows: std::ops::Range<usize>) -> Render {
        let n = size * size;
        let mut mask = vec![0.0; n];
        for r in rows {
            mask[r * size + 16..r * size + 48].fill(1.0);
        }
        let image = [mask.clone(), mask.clone(), mask.clone()].concat();
        Render {
            size,
            image,
            mask,
            pix_to_face: vec![-1; n],
            bary: vec![[-1.0; 3]; n],
        }
    }

    #[test]
    fn the_alpha_covers_what_changed_inside_the_face_and_fades_out() {
        let size = 64;
        let square = [[8.0, 8.0], [56.0, 8.0], [56.0, 56.0], [8.0, 56.0]];
        let (before, after) = (band(size, 30..34), band(size, 30..40));
        let a = edit_alpha(&square, &before, &after, size).unwrap();
        // Rows 34..40 changed: covered there, within the square, and faded out past the reach.
        assert_eq!(a[37 * size + 32], 1.0);
        assert_eq!(a[37 * size + 4], 0.0, "outside the hull and the renders");
        assert_eq!(a[10 * size + 32], 0.0, "far from the change");
        assert!(a[31 * size + 32] > 0.0, "within the reach of the change");
        assert_eq!(a[28 * size + 32], 0.0, "past the reach of the change");
        assert!(a.iter().all(|v| (0.0..=1.0).contains(v)));
        // No change, no edit.
        let same = edit_alpha(&square, &before, &before, size).unwrap();
        assert!(same.iter().all(|&v| v == 0.0));
        let small = band(32, 0..1);
        assert!(edit_alpha(&square, &before, &small, size).is_err());
    }

    #[test]
    fn colours_move_to_the_photos_inside_the_mask() {
        let size = 8;
        let n = size * size;
        let synth: Vec<f32> = (0..3 * n)
            .map(|i| 0.2 + 0.1 * ((i % 7) as f32 / 7.0))
            .collect();
        let photo: Vec<f32> = (0..3 * n)
            .map(|i| 0.6 + 0.1 * ((i % 5) as f32 / 5.0))
            .collect();
        let alpha = vec![1.0; n];
        let m = match_colours(&synth, &photo, &alpha, size).unwrap();
        let mean = |x: &[f32]| x.iter().sum::<f32>() / x.len() as f32;
        for c in 0..3 {
            let r = c * n..(c + 1) * n;
            assert!((mean(&m[r.clone()]) - mean(&photo[r])).abs() < 1e-3);
        }
        // An empty mask changes nothing.
        assert_eq!(
            match_colours(&synth, &photo, &vec![0.0; n], size).unwrap(),
            synth
        );
        assert!(match_colours(&synth[1..], &photo, &alpha, size).is_err());
    }
}

//! Test-time views: the encoder reads the face in a few crops moved or zoomed by a few per
//! cent, each read is brought into the main crop's frame, and the reads are averaged.
//!
//! Each read carries its own error (the networks' bias for where the face sits in the crop);
//! the mean of reads of slightly different crops cancels part of it. Shape, expression, jaw,
//! eyelids and the head's rotation do not depend on the crop (the camera is orthographic and
//! SMIRK's crops do not rotate), so they are averaged as they are; the camera is re-expressed
//! in the main crop ([`camera::reframe_cam`]) first.

use crate::camera;
use crate::error::{Result, SmirkError};
use crate::image::crop::CropTransform;
use crate::params::FaceParams;

/// One view of a crop: the same square zoomed out `zoom` times about its centre (a side
/// `zoom` times as long; < 1 zooms in) and moved by `(dx, dy)` of its side (right, down).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    pub zoom: f64,
    pub dx: f64,
    pub dy: f64,
}

/// How far a preset moves its views: 2% of the crop's side (the trainer's augmentation moves
/// crops by up to 5%).
const SHIFT: f64 = 0.02;
/// How much a preset zooms its views: ±7% (the trainer's box scale spans 1.2–1.8 around 1.4's
/// inference crop).
const ZOOM: f64 = 0.07;
/// The most views one reconstruction may read.
pub const MAX_VIEWS: usize = 64;
/// The counts [`View::preset`] knows.
pub const PRESETS: [usize; 5] = [1, 3, 5, 7, 9];

impl View {
    /// The crop itself.
    pub const CENTRE: View = View {
        zoom: 1.0,
        dx: 0.0,
        dy: 0.0,
    };

    /// The preset of `n` views, the crop itself first: 1 — the crop alone (SMIRK's read); 3 —
    /// zoomed in and out by 7%; 5 — moved by 2% of the side left, right, up and down; 7 — both;
    /// 9 — a 3 x 3 grid of 2% moves.
    ///
    /// Errors: a count other than those ([`PRESETS`]).
    pub fn preset(n: usize) -> Result<Vec<View>> {
        let at = |zoom, dx, dy| View { zoom, dx, dy };
        let zooms = [at(1.0 - ZOOM, 0.0, 0.0), at(1.0 + ZOOM, 0.0, 0.0)];
        let cross = [
            at(1.0, SHIFT, 0.0),
            at(1.0, -SHIFT, 0.0),
            at(1.0, 0.0, SHIFT),
            at(1.0, 0.0, -SHIFT),
        ];
        let diagonals = [
            at(1.0, SHIFT, SHIFT),
            at(1.0, -SHIFT, -SHIFT),
            at(1.0, SHIFT, -SHIFT),
            at(1.0, -SHIFT, SHIFT),
        ];
        let mut views = vec![View::CENTRE];
        match n {
            1 => {}
            3 => views.extend(zooms),
            5 => views.extend(cross),
            7 => views.extend(cross.into_iter().chain(zooms)),
            9 => views.extend(cross.into_iter().chain(diagonals)),
            _ => {
                return Err(SmirkError::Invalid(format!(
                    "{n} views: the presets are {PRESETS:?}"
                )));
            }
        }
        Ok(views)
    }

    /// Errors: a zoom outside [0.5, 2] or a move beyond half the side (or not finite).
    pub fn check(&self) -> Result<()> {
        let ok = (0.5..=2.0).contains(&self.zoom)
            && (-0.5..=0.5).contains(&self.dx)
            && (-0.5..=0.5).contains(&self.dy);
        if ok {
            Ok(())
        } else {
            Err(SmirkError::Invalid(format!(
                "view {self:?}: zoom must be in [0.5, 2] and each move in [-0.5, 0.5] of the side"
            )))
        }
    }

    /// Whether this is the crop itself.
    pub fn is_centre(&self) -> bool {
        *self == View::CENTRE
    }

    /// The crop transform of this view of `crop` (crops of `size x size`): in `crop`'s pixels
    /// the view's pixel is `(x − c − d·e)/zoom + c` with `e = size − 1` (the span SMIRK maps
    /// the box onto) and `c = e/2`.
    pub fn of(&self, crop: &CropTransform, size: usize) -> CropTransform {
        let e = (size - 1) as f64;
        let c = e / 2.0;
        let z = self.zoom;
        let a = [
            [1.0 / z, 0.0, c - (c + self.dx * e) / z],
            [0.0, 1.0 / z, c - (c + self.dy * e) / z],
            [0.0, 0.0, 1.0],
        ];
        let m = &crop.matrix;
        CropTransform {
            matrix: std::array::from_fn(|i| {
                std::array::from_fn(|j| (0..3).map(|k| a[i][k] * m[k][j]).sum())
            }),
        }
    }
}

/// Checks a list of views: 1 to [`MAX_VIEWS`], each by [`View::check`].
pub fn check_views(views: &[View]) -> Result<()> {
    if views.is_empty() || views.len() > MAX_VIEWS {
        return Err(SmirkError::Invalid(format!(
            "{} views: give 1 to {MAX_VIEWS}",
            views.len()
        )));
    }
    views.iter().try_for_each(View::check)
}

/// `params` read in crop `from`, with the camera re-expressed for crop `to` (both of
/// `size x size`, neither rotated): the same mesh lands on the same photo pixels.
pub fn reframe(
    params: &FaceParams,
    from: &CropTransform,
    to: &CropTransform,
    size: usize,
) -> Result<FaceParams> {
    let from_image = from.inverse();
    let cam = camera::reframe_cam(params.cam3(), |p| to.to_crop(from_image.to_crop(p)), size)?;
    Ok(FaceParams {
        cam: cam.to_vec(),
        ..params.clone()
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn crop() -> CropTransform {
        let lm = [[40.0, 52.0], [190.0, 61.0], [120.0, 230.0]];
        CropTransform::from_landmarks(&lm, 1.4, 224).unwrap()
    }

    #[test]
    fn the_centre_view_is_the_crop() {
        let t = crop();
        let v = View::CENTRE.of(&t, 224);
        for (a, b) in v.matrix.iter().flatten().zip(t.matrix.iter().flatten()) {
            assert!((a - b).abs() < 1e-12, "{a} vs {b}");
        }
    }

    #[test]
    fn a_view_zooms_about_the_centre_and_moves_by_its_side() {
        let t = crop();
        let size = 224;
        let e = (size - 1) as f64;
        let v = View {
            zoom: 1.25,
            dx: 0.1,
            dy: -0.05,
        };
        let tv = v.of(&t, size);
        // The view's centre is the crop's centre moved by (dx, dy)·e crop pixels...
        let centre = t.to_crop(tv.to_image([e / 2.0, e / 2.0]));
        assert!((centre[0] - (e / 2.0 + 0.1 * e)).abs() < 1e-9, "{centre:?}");
        assert!(
            (centre[1] - (e / 2.0 - 0.05 * e)).abs() < 1e-9,
            "{centre:?}"
        );
        // ...and its corners span 1.25 times the crop's.
        let a = t.to_crop(tv.to_image([0.0, 0.0]));
        let b = t.to_crop(tv.to_image([e, e]));
        assert!(((b[0] - a[0]) - 1.25 * e).abs() < 1e-9);
        assert!(((b[1] - a[1]) - 1.25 * e).abs() < 1e-9);
        assert!((tv.scale() * 1.25 - t.scale()).abs() < 1e-12);
    }

    #[test]
    fn a_reframed_camera_puts_points_on_the_same_photo_pixels() {
        let t = crop();
        let size = 224;
        let v = View {
            zoom: 0.9,
            dx: -0.03,
            dy: 0.04,
        }
        .of(&t, size);
        let params = FaceParams {
            shape: vec![0.5],
            expression: vec![-0.2],
            pose: vec![0.1, 0.2, 0.3],
            jaw: vec![0.1, 0.0, 0.0],
            eyelid: vec![0.2, 0.3],
            cam: vec![7.5, 0.012, -0.031],
        };
        let r = reframe(&params, &v, &t, size).unwrap();
        assert_eq!(
            (&r.shape, &r.expression, &r.pose, &r.jaw, &r.eyelid),
            (
                &params.shape,
                &params.expression,
                &params.pose,
                &params.jaw,
                &params.eyelid
            )
        );
        // Model points through each camera, to crop pixels, to photo pixels.
        let pts = [0.05f32, 0.02, 0.01, -0.07, 0.09, 0.0, 0.0, -0.1, 0.03];
        let to_photo = |cam: [f32; 3], tf: &CropTransform| -> Vec<[f64; 2]> {
            camera::project_vertices(&pts, cam)
                .unwrap()
                .chunks_exact(3)
                .map(|q| {
                    tf.to_image([
                        camera::ndc_to_pixel(q[0], size) as f64,
                        camera::ndc_to_pixel(q[1], size) as f64,
                    ])
                })
                .collect()
        };
        let want = to_photo(params.cam3(), &v);
        let got = to_photo(r.cam3(), &t);
        for (w, g) in want.iter().zip(&got) {
            assert!(
                (w[0] - g[0]).abs() < 1e-3 && (w[1] - g[1]).abs() < 1e-3,
                "{w:?} vs {g:?}"
            );
        }
        // And not trivially: the camera did change.
        assert!((r.cam[0] - params.cam[0]).abs() > 0.5);
    }

    #[test]
    fn presets_start_at_the_crop_and_bad_views_are_named() {
        for n in PRESETS {
            let v = View::preset(n).unwrap();
            assert_eq!(v.len(), n);
            assert!(v[0].is_centre());
            check_views(&v).unwrap();
        }
        let e = View::preset(4).unwrap_err().to_string();
        assert!(e.contains("presets are [1, 3, 5, 7, 9]"), "{e}");
        assert!(check_views(&[]).is_err());
        let bad = View {
            zoom: f64::NAN,
            ..View::CENTRE
        };
        assert!(
            check_views(&[bad])
                .unwrap_err()
                .to_string()
                .contains("zoom")
        );
        let far = View {
            dx: 0.8,
            ..View::CENTRE
        };
        assert!(check_views(&[View::CENTRE, far]).is_err());
    }
}

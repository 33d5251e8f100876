//! Camera and image-coordinate conventions of SMIRK (the official `src/renderer/renderer.py` and
//! `demo.py`), in one place.
//!
//! Three frames are involved:
//! - *model space*: FLAME vertices in metres, y up, z towards the viewer;
//! - *screen space* ("transformed vertices"): after the orthographic camera `cam = (s, tx, ty)`,
//!   `(X, −Y, −Z)` with `X = s·(x + tx)`, `Y = s·(y + ty)`, `Z = s·z`; x right and y down in
//!   `[−1, 1]` over the crop, smaller third coordinate = nearer;
//! - *pixels* of the `size x size` crop (224 in SMIRK): column `j`, row `i`.
//!
//! Every other module converts between these frames only through the functions here.

use burn::tensor::{Tensor, TensorData};

use crate::error::{Result, SmirkError};

/// Side of the square crop that SMIRK's networks read and its renderer draws, in pixels.
pub const CROP_SIZE: usize = 224;

/// What SMIRK adds to the screen-space depth before rasterising (PyTorch3D's near plane is 0).
pub const RASTER_DEPTH_OFFSET: f32 = 10.0;

/// Signs taking the camera frame `(X, Y, Z)` to screen space `(X, −Y, −Z)`.
///
/// Both [`project_point`] and [`project_tensor`] are written as
/// `SCREEN_SIGNS[d] · (s · (p[d] + t[d]))` with `t = (tx, ty, 0)`, so the host and tensor
/// projections are the same float operations in the same order.
pub const SCREEN_SIGNS: [f32; 3] = [1.0, -1.0, -1.0];

/// The camera's translation `(tx, ty)` as a 3-vector (no translation in depth).
#[inline]
fn camera_translation(cam: [f32; 3]) -> [f32; 3] {
    [cam[1], cam[2], 0.0]
}

/// Projects one model-space point with `cam = (s, tx, ty)` into screen space `(X, −Y, −Z)`.
///
/// Same operation order as the official `batch_orth_proj`: translate, then scale.
#[inline]
pub fn project_point(p: [f32; 3], cam: [f32; 3]) -> [f32; 3] {
    let s = cam[0];
    let t = camera_translation(cam);
    std::array::from_fn(|d| SCREEN_SIGNS[d] * (s * (p[d] + t[d])))
}

/// [`project_point`]'s screen `(X, −Y)` in f64, for the host landmark fit (the depth left out).
#[inline]
pub fn project_point_xy_f64(p: [f64; 3], cam: [f64; 3]) -> [f64; 2] {
    let t = [cam[1], cam[2]];
    std::array::from_fn(|d| SCREEN_SIGNS[d] as f64 * (cam[0] * (p[d] + t[d])))
}

/// Tensor version of [`project_vertices`]: model-space vertices `[N, V, 3]` and cameras
/// `[N, 3]` (`s, tx, ty` per row) to screen space `[N, V, 3]`, differentiable in both.
///
/// The same operations as [`project_point`] (translate, scale, then the [`SCREEN_SIGNS`]), so
/// the two agree bit for bit.
pub fn project_tensor(vertices: Tensor<3>, cam: Tensor<2>) -> Tensor<3> {
    let [n, _, _] = vertices.dims();
    let device = vertices.device();
    let scale = cam.clone().slice([0..n, 0..1]).reshape([n, 1, 1]);
    // t = (tx, ty, 0), as `camera_translation`.
    let translation = Tensor::cat(
        vec![cam.slice([0..n, 1..3]), Tensor::zeros([n, 1], &device)],
        1,
    )
    .reshape([n, 1, 3]);
    let signs = Tensor::<3>::from_data(TensorData::new(SCREEN_SIGNS.to_vec(), [1, 1, 3]), &device);
    (vertices + translation) * scale * signs
}

/// Projects model-space vertices (`V x 3`, row-major) into screen space (`V x 3`).
///
/// Errors: a length that is not a multiple of 3, or a non-finite camera or vertex.
pub fn project_vertices(vertices: &[f32], cam: [f32; 3]) -> Result<Vec<f32>> {
    check_points3("vertices", vertices)?;
    if cam.iter().any(|c| !c.is_finite()) {
        return Err(SmirkError::Invalid(format!("camera {cam:?} is not finite")));
    }
    let mut out = Vec::with_capacity(vertices.len());
    for p in vertices.chunks_exact(3) {
        out.extend_from_slice(&project_point([p[0], p[1], p[2]], cam));
    }
    Ok(out)
}

/// Rasteriser depth of a screen-space point: its third coordinate plus [`RASTER_DEPTH_OFFSET`].
#[inline]
pub fn raster_depth(screen_z: f32) -> f32 {
    screen_z + RASTER_DEPTH_OFFSET
}

/// Screen-space coordinate of the centre of pixel `index` (column for x, row for y).
///
/// This is PyTorch3D's centre `(2·index + 1)/size − 1`, computed exactly as PyTorch3D does in
/// its own flipped frame (+X left, +Y up, where SMIRK's rasteriser hands it `(−X, +Y)`), so that
/// inside/outside tests on silhouette pixels agree bit for bit.
#[inline]
pub fn pixel_center_ndc(index: usize, size: usize) -> f32 {
    let flipped = (size - 1 - index) as f32;
    -(-1.0 + (2.0 * flipped + 1.0) / size as f32)
}

/// Inclusive range of pixel indices whose centres may lie in `[lo, hi]` (screen space), clamped to
/// the image; `None` when the interval misses the image. Padded by one pixel: callers test exactly.
#[inline]
pub fn pixel_span(lo: f32, hi: f32, size: usize) -> Option<(usize, usize)> {
    let s = size as f32;
    let first = (((lo + 1.0) * s - 1.0) * 0.5).floor() - 1.0;
    let last = (((hi + 1.0) * s - 1.0) * 0.5).ceil() + 1.0;
    if last < 0.0 || first > s - 1.0 {
        return None;
    }
    Some((first.max(0.0) as usize, last.min(s - 1.0) as usize))
}

/// The screen `X` about which a crop mirrored left to right (column `j → size − 1 − j`)
/// mirrors SMIRK's landmark frame, for a crop taken at `scale` crop pixels per photo pixel.
///
/// The crop samples photo pixel `i` at coordinate `i` (SMIRK's warp), while MediaPipe puts the
/// landmark of that pixel at `i + ½` (pixel `i` spans `[i, i + 1)`); so the landmarks the
/// networks learn sit `½·scale` crop pixels right of their content, at
/// `X = (2j + scale)/size − 1`. Flipping the columns moves content at `j` to `size − 1 − j`,
/// whose landmark is at `2·axis − X` with `axis = (scale − 1)/size` (not 0: half a crop pixel
/// at SMIRK's usual scale).
pub fn crop_mirror_axis(scale: f64, size: usize) -> f32 {
    ((scale - 1.0) / size as f64) as f32
}

/// The camera that puts a mesh where `cam` puts it, in another crop: `map` takes a pixel of
/// `cam`'s crop to the same photo point's pixel in the other (both `size x size`; a uniform
/// scale and a move, as between SMIRK's unrotated crops).
///
/// Screen coordinates then map as `u' = r·u + d` per axis, so `s' = r·s` and
/// `t' = t + sign·d/s'` (`X = s·(x + tx)`, `Y = −s·(y + ty)`).
///
/// Errors: a `map` that rotates, flips or scales the axes differently, or a non-finite result.
pub fn reframe_cam(
    cam: [f32; 3],
    map: impl Fn([f64; 2]) -> [f64; 2],
    size: usize,
) -> Result<[f32; 3]> {
    let to_ndc = |p: [f64; 2]| p.map(|c| pixel_to_ndc(c as f32, size) as f64);
    let from_ndc = |u: f64| ndc_to_pixel(u as f32, size) as f64;
    let lo = to_ndc(map([from_ndc(-1.0), from_ndc(-1.0)]));
    let hi = to_ndc(map([from_ndc(1.0), from_ndc(1.0)]));
    let mixed = to_ndc(map([from_ndc(1.0), from_ndc(-1.0)]));
    let r = [(hi[0] - lo[0]) / 2.0, (hi[1] - lo[1]) / 2.0];
    let d = [(hi[0] + lo[0]) / 2.0, (hi[1] + lo[1]) / 2.0];
    // The x of (1, −1) must follow x alone and its y y alone: no rotation or shear.
    let axis_aligned =
        (mixed[0] - hi[0]).abs() + (mixed[1] - lo[1]).abs() < 1e-4 * r[0].abs().max(1e-12);
    if !(r[0] > 0.0 && (r[0] - r[1]).abs() <= 1e-5 * r[0] && axis_aligned) {
        return Err(SmirkError::Invalid(format!(
            "crops related by scales {r:?} (or rotated): only a uniform scale and a move re-frame a camera"
        )));
    }
    let s = r[0] * cam[0] as f64;
    let t = |i: usize| cam[1 + i] as f64 + SCREEN_SIGNS[i] as f64 * d[i] / s;
    let out = [s as f32, t(0) as f32, t(1) as f32];
    if out.iter().all(|v| v.is_finite()) {
        Ok(out)
    } else {
        Err(SmirkError::Invalid(format!(
            "camera {cam:?} re-framed is not finite"
        )))
    }
}

/// Continuous pixel coordinate of a normalised coordinate: `(u + 1)/2 · size`.
///
/// Evaluated as the official mask-point code does (`0.5 · (1 + u) · size`); for 224 this is
/// `(u + 1)·112`.
#[inline]
pub fn ndc_to_pixel(u: f32, size: usize) -> f32 {
    0.5 * (1.0 + u) * size as f32
}

/// Tensor version of [`ndc_to_pixel`] (e.g. projected landmarks to pixels), the same operations.
pub fn ndc_to_pixel_tensor<const D: usize>(u: Tensor<D>, size: usize) -> Tensor<D> {
    (u + 1.0) * 0.5 * size as f32
}

/// Tensor version of [`pixel_to_ndc`] (e.g. ground-truth landmarks to `[−1, 1]`).
pub fn pixel_to_ndc_tensor<const D: usize>(p: Tensor<D>, size: usize) -> Tensor<D> {
    p / size as f32 * 2.0 - 1.0
}

/// Integer pixel of a normalised coordinate, truncated towards zero like torch's `.long()` and
/// not clamped (callers clamp x and y; the depth column stays as is).
#[inline]
pub fn ndc_to_pixel_index(u: f32, size: usize) -> i64 {
    ndc_to_pixel(u, size) as i64
}

/// Clamps an integer pixel coordinate into `0..size`.
#[inline]
pub fn clamp_pixel(p: i64, size: usize) -> usize {
    p.clamp(0, size as i64 - 1) as usize
}

/// Normalised coordinate of a pixel coordinate, as ground-truth landmarks are normalised:
/// `p / size · 2 − 1`.
#[inline]
pub fn pixel_to_ndc(p: f32, size: usize) -> f32 {
    p / size as f32 * 2.0 - 1.0
}

/// Checks a row-major `N x 3` point array: the length is a multiple of 3 and all values finite.
pub(crate) fn check_points3(what: &str, points: &[f32]) -> Result<usize> {
    if !points.len().is_multiple_of(3) {
        return Err(SmirkError::shape(
            what,
            "N x 3",
            format!("{} values", points.len()),
        ));
    }
    if let Some(i) = points.iter().position(|v| !v.is_finite()) {
        return Err(SmirkError::Invalid(format!(
            "{what}: non-finite value at point {} (component {})",
            i / 3,
            i % 3
        )));
    }
    Ok(points.len() / 3)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_camera_reframes_only_between_unrotated_crops() {
        // A map that halves and moves by 10 px: the new camera puts a point at its image.
        let cam = [4.0, 0.01, -0.02];
        let r = reframe_cam(cam, |p| [p[0] * 0.5 + 10.0, p[1] * 0.5 + 10.0], 224).unwrap();
        let p = [0.03f32, -0.05, 0.0];
        let (a, b) = (project_point(p, cam), project_point(p, r));
        for d in 0..2 {
            let want = ndc_to_pixel(a[d], 224) * 0.5 + 10.0;
            assert!((ndc_to_pixel(b[d], 224) - want).abs() < 1e-3, "{a:?} {b:?}");
        }
        let rotated = |p: [f64; 2]| [p[1], p[0]];
        assert!(reframe_cam(cam, rotated, 224).is_err());
        let stretched = |p: [f64; 2]| [p[0], 2.0 * p[1]];
        let e = reframe_cam(cam, stretched, 224).unwrap_err().to_string();
        assert!(e.contains("uniform scale"), "{e}");
    }

    #[test]
    fn projection_negates_y_and_z() {
        let p = project_point([0.1, 0.2, 0.3], [2.0, 0.5, -0.5]);
        assert!((p[0] - 1.2).abs() < 1e-6);
        assert!((p[1] - 0.6).abs() < 1e-6);
        assert!((p[2] + 0.6).abs() < 1e-6);
    }

    #[test]
    fn tensor_projection_equals_host_projection() {
        let device = burn::tensor::Device::default();
        let verts: Vec<f32> = (0..2 * 4 * 3)
            .map(|k| ((k * 37 % 23) as f32 - 11.0) * 0.0137)
            .collect();
        let cams = [[8.3f32, 0.011, -0.027], [5.1, -0.04, 0.002]];
        let vt = Tensor::<3>::from_data(TensorData::new(verts.clone(), [2, 4, 3]), &device);
        let ct = Tensor::<2>::from_data(TensorData::new(cams.concat(), [2, 3]), &device);
        let got: Vec<f32> = project_tensor(vt.clone(), ct)
            .into_data()
            .try_into_vec::<f32>()
            .unwrap();
        for (b, cam) in cams.iter().enumerate() {
            let want = project_vertices(&verts[b * 12..(b + 1) * 12], *cam).unwrap();
            assert_eq!(&got[b * 12..(b + 1) * 12], &want[..]);
        }
        let px: Vec<f32> = ndc_to_pixel_tensor(vt.clone(), CROP_SIZE)
            .into_data()
            .try_into_vec::<f32>()
            .unwrap();
        let back: Vec<f32> = pixel_to_ndc_tensor(ndc_to_pixel_tensor(vt, CROP_SIZE), CROP_SIZE)
            .into_data()
            .try_into_vec::<f32>()
            .unwrap();
        for (k, &u) in verts.iter().enumerate() {
            assert_eq!(px[k], ndc_to_pixel(u, CROP_SIZE));
            assert_eq!(back[k], pixel_to_ndc(ndc_to_pixel(u, CROP_SIZE), CROP_SIZE));
        }
    }

    #[test]
    fn pixel_centres_match_pytorch3d() {
        for j in 0..CROP_SIZE {
            let expected = (2 * j + 1) as f32 / CROP_SIZE as f32 - 1.0;
            assert!((pixel_center_ndc(j, CROP_SIZE) - expected).abs() < 1e-6);
        }
        assert!(pixel_center_ndc(0, CROP_SIZE) < pixel_center_ndc(1, CROP_SIZE));
    }

    #[test]
    fn pixel_ndc_round_trip() {
        for p in [0.0f32, 17.5, 111.0, 223.9] {
            let u = pixel_to_ndc(p, CROP_SIZE);
            assert!((ndc_to_pixel(u, CROP_SIZE) - p).abs() < 1e-4);
        }
        assert_eq!(ndc_to_pixel(0.0, CROP_SIZE), 112.0);
        assert_eq!(ndc_to_pixel_index(-1.001, CROP_SIZE), 0);
        assert_eq!(ndc_to_pixel_index(-1.01, CROP_SIZE), -1);
    }

    #[test]
    fn pixel_span_covers_centres() {
        let (a, b) = pixel_span(-0.1, 0.1, CROP_SIZE).unwrap();
        for j in 0..CROP_SIZE {
            let x = pixel_center_ndc(j, CROP_SIZE);
            if (-0.1..=0.1).contains(&x) {
                assert!(a <= j && j <= b);
            }
        }
        assert!(pixel_span(1.5, 2.0, CROP_SIZE).is_none());
        assert!(pixel_span(-3.0, -1.5, CROP_SIZE).is_none());
    }

    #[test]
    fn bad_input() {
        assert!(matches!(
            project_vertices(&[1.0, 2.0], [1.0; 3]),
            Err(SmirkError::Shape { .. })
        ));
        assert!(matches!(
            project_vertices(&[1.0, f32::NAN, 0.0], [1.0; 3]),
            Err(SmirkError::Invalid(_))
        ));
    }
}

//! Face profiling (Zhu et al., CVPR 2016, "Face Alignment Across Large Poses: A 3D Solution",
//! the method behind 300W-LP): a photo's face turned in yaw and pitch and re-rendered into
//! the photo, with its landmarks moved exactly.
//!
//! The face is MediaPipe's own 468-point mesh with its depth (`landmarks3d.npz`), textured with
//! the photo and triangulated as the open model's mesh is (MediaPipe's tessellation). The
//! background around it is a ring of anchors triangulated with `delaunator`: anchors on the face
//! oval move with the face, a ring at 1.5x its radius half as far, and a ring at 2.2x and the
//! photo's border stay, so the background warps along and the face leaves no halo.

use crate::error::{Result, SmirkError};
use crate::io::image::RgbImage;

/// MediaPipe's face oval (`FACEMESH_FACE_OVAL`), in order around the face.
pub const FACE_OVAL: [u32; 36] = [
    10, 338, 297, 332, 284, 251, 389, 356, 454, 323, 361, 288, 397, 365, 379, 378, 400, 377, 152,
    148, 176, 149, 150, 136, 172, 58, 132, 93, 234, 127, 162, 21, 54, 103, 67, 109,
];
/// Points of MediaPipe's mesh (the 10 iris points after them are not mesh vertices).
pub const MESH_POINTS: usize = 468;

/// A profiled photo and its 478 landmarks (pixels, and MediaPipe's depth in pixels).
#[derive(Debug, Clone)]
pub struct Profiled {
    pub image: RgbImage,
    pub landmarks: Vec<[f32; 3]>,
}

type P3 = [f64; 3];

/// The rotation turning a head by `yaw` (about the photo's vertical axis) then `pitch` (about
/// its horizontal axis), in degrees, in the frame of MediaPipe's landmarks (x right, y down,
/// z away from the camera).
pub fn rotation(yaw: f64, pitch: f64) -> [[f64; 3]; 3] {
    let (sy, cy) = yaw.to_radians().sin_cos();
    let (sp, cp) = pitch.to_radians().sin_cos();
    let ry = [[cy, 0.0, sy], [0.0, 1.0, 0.0], [-sy, 0.0, cy]];
    let rx = [[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]];
    crate::model::flame::landmarks::matmul(rx, ry)
}

/// `photo` with its face (478 `landmarks`: pixels x, y and MediaPipe's depth z in pixels) turned
/// by `yaw` and `pitch` degrees; `faces` triangulate the first 468 points.
pub fn profile(
    photo: &RgbImage,
    landmarks: &[[f32; 3]],
    faces: &[[u32; 3]],
    yaw: f32,
    pitch: f32,
) -> Result<Profiled> {
    if landmarks.len() != 478 {
        return Err(SmirkError::shape(
            "profile landmarks",
            "478 x 3",
            format!("{} points", landmarks.len()),
        ));
    }
    if let Some(i) = landmarks
        .iter()
        .position(|p| p.iter().any(|v| !v.is_finite()))
    {
        return Err(SmirkError::Invalid(format!(
            "landmark {i} is {:?}",
            landmarks[i]
        )));
    }
    if let Some(f) = faces.iter().flatten().find(|&&v| v as usize >= MESH_POINTS) {
        return Err(SmirkError::Invalid(format!(
            "profile faces: vertex {f} is not one of MediaPipe's {MESH_POINTS} mesh points"
        )));
    }
    let src: Vec<P3> = landmarks.iter().map(|p| p.map(|v| v as f64)).collect();
    let n = MESH_POINTS as f64;
    let c: P3 = std::array::from_fn(|d| src[..MESH_POINTS].iter().map(|p| p[d]).sum::<f64>() / n);
    let r = rotation(yaw as f64, pitch as f64);
    let turn = |p: &P3| -> P3 {
        let q: P3 = std::array::from_fn(|d| p[d] - c[d]);
        std::array::from_fn(|i| c[i] + r[i][0] * q[0] + r[i][1] * q[1] + r[i][2] * q[2])
    };
    let dst: Vec<P3> = src.iter().map(turn).collect();

    // Background anchors: source and destination positions.
    let (w, h) = (photo.width as f64, photo.height as f64);
    let mut bg_src: Vec<[f64; 2]> = Vec::new();
    let mut bg_dst: Vec<[f64; 2]> = Vec::new();
    for &i in &FACE_OVAL {
        let (s, d) = (src[i as usize], dst[i as usize]);
        let out = [s[0] - c[0], s[1] - c[1]];
        let moved = [d[0] - s[0], d[1] - s[1]];
        bg_src.push([s[0], s[1]]);
        bg_dst.push([d[0], d[1]]);
        for (scale, follow) in [(1.5, 0.5), (2.2, 0.0)] {
            let p = [c[0] + scale * out[0], c[1] + scale * out[1]];
            bg_src.push(p);
            bg_dst.push([p[0] + follow * moved[0], p[1] + follow * moved[1]]);
        }
    }
    for k in 0..4 {
        let t = k as f64 / 4.0;
        for p in [[t * w, 0.0], [w, t * h], [w - t * w, h], [0.0, h - t * h]] {
            bg_src.push(p);
            bg_dst.push(p);
        }
    }
    let points: Vec<delaunator::Point> = bg_src
        .iter()
        .map(|p| delaunator::Point { x: p[0], y: p[1] })
        .collect();
    let tri = delaunator::triangulate(&points);
    let oval: Vec<[f64; 2]> = FACE_OVAL
        .iter()
        .map(|&i| [src[i as usize][0], src[i as usize][1]])
        .collect();

    let mut out = photo.clone();
    // The background: triangles outside the face oval, warped.
    for t in tri.triangles.chunks_exact(3) {
        let centroid = [0, 1].map(|d| t.iter().map(|&v| bg_src[v][d]).sum::<f64>() / 3.0);
        if inside(&oval, centroid) {
            continue;
        }
        let s = [bg_src[t[0]], bg_src[t[1]], bg_src[t[2]]];
        let d = [bg_dst[t[0]], bg_dst[t[1]], bg_dst[t[2]]];
        fill(&mut out, photo, d, s, None);
    }
    // The face over it, the nearest surface winning by a depth buffer (a triangle turned away
    // is drawn too, where nothing nearer covers it: the far cheek, squeezed, not a hole).
    let mut depth = vec![f64::INFINITY; photo.width * photo.height];
    for f in faces {
        let v = f.map(|i| i as usize);
        let s2 = v.map(|i| [src[i][0], src[i][1]]);
        let d2 = v.map(|i| [dst[i][0], dst[i][1]]);
        let z = v.map(|i| dst[i][2]);
        fill(&mut out, photo, d2, s2, Some((&mut depth, z)));
    }
    Ok(Profiled {
        image: out,
        landmarks: dst.iter().map(|p| p.map(|v| v as f32)).collect(),
    })
}

/// Twice the signed area of a triangle.
fn area(t: [[f64; 2]; 3]) -> f64 {
    (t[1][0] - t[0][0]) * (t[2][1] - t[0][1]) - (t[2][0] - t[0][0]) * (t[1][1] - t[0][1])
}

/// Whether `p` is inside the polygon `poly` (even-odd rule).
fn inside(poly: &[[f64; 2]], p: [f64; 2]) -> bool {
    let mut odd = false;
    for i in 0..poly.len() {
        let (a, b) = (poly[i], poly[(i + 1) % poly.len()]);
        if (a[1] > p[1]) != (b[1] > p[1])
            && p[0] < a[0] + (p[1] - a[1]) / (b[1] - a[1]) * (b[0] - a[0])
        {
            odd = !odd;
        }
    }
    odd
}

/// Draws destination triangle `d` of `out` with the pixels of source triangle `s` of `photo`
/// (bilinear), at pixel centres; with a depth buffer, only where nearer than what is there.
fn fill(
    out: &mut RgbImage,
    photo: &RgbImage,
    d: [[f64; 2]; 3],
    s: [[f64; 2]; 3],
    mut depth: Option<(&mut Vec<f64>, [f64; 3])>,
) {
    let a = area(d);
    if a.abs() < 1e-9 {
        return;
    }
    let (w, h) = (out.width, out.height);
    let lo = [0, 1].map(|k| d.iter().map(|p| p[k]).fold(f64::INFINITY, f64::min));
    let hi = [0, 1].map(|k| d.iter().map(|p| p[k]).fold(f64::NEG_INFINITY, f64::max));
    let x0 = (lo[0] - 0.5).ceil().max(0.0) as usize;
    let y0 = (lo[1] - 0.5).ceil().max(0.0) as usize;
    let x1 = ((hi[0] - 0.5).floor().min(w as f64 - 1.0)).max(-1.0) as i64;
    let y1 = ((hi[1] - 0.5).floor().min(h as f64 - 1.0)).max(-1.0) as i64;
    for y in y0 as i64..=y1 {
        for x in x0 as i64..=x1 {
            let p = [x as f64 + 0.5, y as f64 + 0.5];
            let b = [
                area([p, d[1], d[2]]) / a,
                area([d[0], p, d[2]]) / a,
                area([d[0], d[1], p]) / a,
            ];
            if b.iter().any(|&v| v < -1e-9) {
                continue;
            }
            let k = y as usize * w + x as usize;
            if let Some((buf, z)) = depth.as_mut() {
                let zp = b[0] * z[0] + b[1] * z[1] + b[2] * z[2];
                if zp >= buf[k] {
                    continue;
                }
                buf[k] = zp;
            }
            let q = [0, 1].map(|j| b[0] * s[0][j] + b[1] * s[1][j] + b[2] * s[2][j] - 0.5);
            let px = bilinear(photo, q);
            out.data[3 * k..3 * k + 3].copy_from_slice(&px);
        }
    }
}

/// The photo at continuous pixel position `q` (pixel centres at integers), edges clamped.
fn bilinear(photo: &RgbImage, q: [f64; 2]) -> [f32; 3] {
    let (w, h) = (photo.width as i64, photo.height as i64);
    let (fx, fy) = (q[0].floor(), q[1].floor());
    let (tx, ty) = ((q[0] - fx) as f32, (q[1] - fy) as f32);
    let at = |x: i64, y: i64| {
        let (x, y) = (x.clamp(0, w - 1) as usize, y.clamp(0, h - 1) as usize);
        let k = 3 * (y * photo.width + x);
        [photo.data[k], photo.data[k + 1], photo.data[k + 2]]
    };
    let (x, y) = (fx as i64, fy as i64);
    let (a, b, c, e) = (at(x, y), at(x + 1, y), at(x, y + 1), at(x + 1, y + 1));
    std::array::from_fn(|i| {
        (a[i] * (1.0 - tx) + b[i] * tx) * (1.0 - ty) + (c[i] * (1.0 - tx) + e[i] * tx) * ty
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn no_turn_changes_nothing_and_landmarks_rotate_exactly() {
        // A flat grid "face": 468 points on a disc with depth, the rest (irises) near the centre.
        let mut lm = Vec::new();
        for i in 0..478 {
            let a = i as f32 * 0.7;
            let rr = 10.0 + (i % 30) as f32;
            lm.push([50.0 + rr * a.cos(), 50.0 + rr * a.sin(), -((i % 7) as f32)]);
        }
        let img = RgbImage {
            width: 100,
            height: 100,
            data: (0..30000).map(|i| (i % 255) as f32 / 255.0).collect(),
        };
        let p = profile(&img, &lm, &[], 0.0, 0.0).unwrap();
        for (a, b) in p.landmarks.iter().zip(&lm) {
            assert!((0..3).all(|d| (a[d] - b[d]).abs() < 1e-3), "{a:?} {b:?}");
        }
        let diff = p
            .image
            .data
            .iter()
            .zip(&img.data)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(diff < 1e-5, "an unturned face changes the photo by {diff}");
        // Turned by 90°: a point's depth offset becomes its horizontal offset.
        let q = profile(&img, &lm, &[], 90.0, 0.0).unwrap();
        let n = MESH_POINTS as f32;
        let cz = lm[..MESH_POINTS].iter().map(|p| p[2]).sum::<f32>() / n;
        let cx = lm[..MESH_POINTS].iter().map(|p| p[0]).sum::<f32>() / n;
        for (a, b) in q.landmarks.iter().zip(&lm) {
            assert!((a[0] - (cx + (b[2] - cz))).abs() < 1e-3);
            assert!((a[1] - b[1]).abs() < 1e-3);
        }
        assert!(profile(&img, &lm[..10], &[], 30.0, 0.0).is_err());
        assert!(profile(&img, &lm, &[[0, 1, 470]], 30.0, 0.0).is_err());
    }
}

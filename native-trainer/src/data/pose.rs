//! The head-pose teacher's target: the direction the face looks, the third column of its
//! rotation (it holds the yaw and pitch, not the roll), from MediaPipe's head pose, turned with
//! face profiling and mirrored with the crop. The pose encoder's rotation is compared with it
//! in the same frame: the model's yaw and MediaPipe's agree in sign (`smirk::eval::head_pose_deg`).

use smirk::model::flame::landmarks::matmul;

/// `R = Ry(yaw)·Rx(pitch)·Rz(roll)` (degrees), as MediaPipe's facial transformation matrix
/// decomposes into `head_pose_deg`.
pub fn head_rotation(pose_deg: [f32; 3]) -> [[f64; 3]; 3] {
    let [y, p, r] = pose_deg.map(|a| (a as f64).to_radians());
    let ry = [
        [y.cos(), 0.0, y.sin()],
        [0.0, 1.0, 0.0],
        [-y.sin(), 0.0, y.cos()],
    ];
    let rx = [
        [1.0, 0.0, 0.0],
        [0.0, p.cos(), -p.sin()],
        [0.0, p.sin(), p.cos()],
    ];
    let rz = [
        [r.cos(), -r.sin(), 0.0],
        [r.sin(), r.cos(), 0.0],
        [0.0, 0.0, 1.0],
    ];
    matmul(matmul(ry, rx), rz)
}

/// The face's forward direction for the teacher: of MediaPipe's pose `pose_deg`, after a
/// profiling `turn` (yaw, pitch in degrees, in the landmarks' image frame: x right, y down,
/// z away, which is MediaPipe's camera frame with y and z flipped), mirrored left to right
/// when `mirrored`. The augmentation's small in-plane rotation is not followed.
pub fn forward_target(pose_deg: [f32; 3], turn: Option<(f32, f32)>, mirrored: bool) -> [f32; 3] {
    let mut r = head_rotation(pose_deg);
    if let Some((yaw, pitch)) = turn {
        // S·t·S with S = diag(1, −1, −1): the image-frame turn in MediaPipe's camera frame.
        let t = smirk::image::profile::rotation(yaw as f64, pitch as f64);
        let s = [1.0, -1.0, -1.0];
        let turn: [[f64; 3]; 3] =
            std::array::from_fn(|i| std::array::from_fn(|j| s[i] * t[i][j] * s[j]));
        r = matmul(turn, r);
    }
    let f = [r[0][2], r[1][2], r[2][2]];
    [if mirrored { -f[0] } else { f[0] }, f[1], f[2]].map(|v| v as f32)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_forward_direction_follows_yaw_turns_and_mirrors() {
        let f = forward_target([0.0; 3], None, false);
        assert!((f[2] - 1.0).abs() < 1e-6 && f[0].abs() < 1e-6);
        // A yaw of 30 degrees looks sideways by sin(30°); a turn of 30 undoes it.
        let g = forward_target([30.0, 0.0, 0.0], None, false);
        assert!((g[0] - 0.5).abs() < 1e-6, "{g:?}");
        let h = forward_target([30.0, 0.0, 0.0], Some((30.0, 0.0)), false);
        assert!(h[0].abs() < 1e-6 && (h[2] - 1.0).abs() < 1e-6, "{h:?}");
        assert!((forward_target([30.0, 0.0, 0.0], None, true)[0] + 0.5).abs() < 1e-6);
        // Roll does not move it.
        let r = forward_target([30.0, 10.0, 25.0], None, false);
        let q = forward_target([30.0, 10.0, 0.0], None, false);
        assert!((0..3).all(|i| (r[i] - q[i]).abs() < 1e-6));
    }
}

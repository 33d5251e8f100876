//! The head-pose teacher: the pose encoder's rotation held to MediaPipe's head pose.

use burn::tensor::{Tensor, TensorData};

use super::indices;

/// Mean over `rows` of `|R(pose)·e_z − target|²`: the squared distance between the face's
/// forward direction under the predicted global rotation (`pose` `[N, 3]` axis-angle, through
/// smplx's Rodrigues as the FLAME layer has it) and the target's
/// (`crate::data::forward_target`, `targets` `N x 3`). The forward direction holds the yaw and
/// pitch and not the roll, which the crop's in-plane augmentation changes. `None` without rows.
pub fn pose_teacher_loss(pose: Tensor<2>, targets: &[f32], rows: &[usize]) -> Option<Tensor<1>> {
    if rows.is_empty() {
        return None;
    }
    let device = pose.device();
    let k = rows.len();
    let p = pose.select(
        0,
        indices(rows.iter().map(|&r| r as i64).collect(), &device),
    );
    let r = smirk::model::flame::rodrigues(p);
    let forward = r.slice([0..k, 0..3, 2..3]).reshape([k, 3]);
    let want: Vec<f32> = rows
        .iter()
        .flat_map(|&i| targets[3 * i..3 * i + 3].to_vec())
        .collect();
    let want = Tensor::<2>::from_data(TensorData::new(want, [k, 3]), &device);
    Some((forward - want).powi_scalar(2).sum_dim(1).mean())
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Device;

    fn scalar(t: Tensor<1>) -> f32 {
        t.into_data()
            .convert::<f32>()
            .try_into_vec::<f32>()
            .unwrap()[0]
    }

    #[test]
    fn a_pose_that_looks_where_mediapipe_says_costs_nothing() {
        let d = Device::default();
        // FLAME's rotation of 0.5 rad about y is MediaPipe's yaw of 0.5 rad.
        let t = crate::data::forward_target([0.5f32.to_degrees(), 0.0, 0.0], None, false);
        let pose = Tensor::<2>::from_data(
            TensorData::new(vec![0.0f32, 0.5, 0.0, 0.0, 0.0, 0.0], [2, 3]),
            &d,
        );
        let targets = [t.to_vec(), vec![0.0, 0.0, 1.0]].concat();
        assert!(scalar(pose_teacher_loss(pose.clone(), &targets, &[0, 1]).unwrap()) < 1e-6);
        // Looking the other way costs |2 sin 0.5|² on that row.
        let flipped = [vec![-t[0], t[1], t[2]], vec![0.0, 0.0, 1.0]].concat();
        let l = scalar(pose_teacher_loss(pose.clone(), &flipped, &[0]).unwrap());
        assert!((l - (2.0 * 0.5f32.sin()).powi(2)).abs() < 1e-4, "{l}");
        assert!(pose_teacher_loss(pose, &targets, &[]).is_none());
    }

    #[test]
    fn its_gradient_matches_finite_differences() {
        let d = Device::default().autodiff();
        let v = vec![0.1f32, 0.4, -0.05, -0.2, 0.1, 0.3, 0.02, -0.6, 0.1];
        let targets = [0.3f32, -0.1, 0.95, 0.0, 0.0, 1.0, -0.5, 0.1, 0.86];
        let rows = [0, 2];
        let x = Tensor::<2>::from_data(TensorData::new(v.clone(), [3, 3]), &d).require_grad();
        let grads = pose_teacher_loss(x.clone(), &targets, &rows)
            .unwrap()
            .backward();
        let g = x.grad(&grads).expect("a gradient").into_data();
        let g = g.convert::<f32>().try_into_vec::<f32>().unwrap();
        let at = |k: usize, h: f32| {
            let mut w = v.clone();
            w[k] += h;
            let t = Tensor::<2>::from_data(TensorData::new(w, [3, 3]), &d);
            scalar(pose_teacher_loss(t, &targets, &rows).unwrap()) as f64
        };
        for (k, &gk) in g.iter().enumerate() {
            let numeric = (at(k, 1e-3) - at(k, -1e-3)) / 2e-3;
            assert!(
                (gk as f64 - numeric).abs() <= 2e-3 + 0.02 * numeric.abs(),
                "element {k}: analytic {gk} numeric {numeric}"
            );
            if k / 3 == 1 {
                assert_eq!(gk, 0.0, "row 1 is not used");
            }
        }
    }
}

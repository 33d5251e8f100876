//! The blendshape teacher: the landmark measures it supervises, and the map from MediaPipe's
//! blendshape scores to target measures.

/// The expression measures the blendshape teacher supervises, of MediaPipe's 478 points:
/// `[inner-lip gap / inter-ocular distance, left eye's closure, right eye's closure, nose base
/// to lower inner lip / inter-ocular distance]` (`smirk evaluate`'s mouth opening, mesh eye
/// closures and jaw opening), each taught from the score [`TEACHER_SCORE`] names.
pub fn teacher_measure(points: &[[f32; 2]]) -> Option<[f32; 4]> {
    use smirk::eval::{EYES, INNER_LIP_MIDPOINTS, JAW_POINTS, OUTER_EYE_CORNERS, landmark_ratio};
    let all: Vec<u32> = (0..points.len() as u32).collect();
    let ratio = |g, n| landmark_ratio(points, &all, g, n).ok();
    let m = [
        ratio(INNER_LIP_MIDPOINTS, OUTER_EYE_CORNERS)?,
        1.0 - ratio(EYES[1].0, EYES[1].1)?,
        1.0 - ratio(EYES[0].0, EYES[0].1)?,
        ratio(JAW_POINTS, OUTER_EYE_CORNERS)?,
    ];
    m.iter().all(|v| v.is_finite()).then_some(m)
}

/// The blendshape teacher: each score mapped to the detected measure at the same quantile over
/// the training items (`target = Q_measure(F_score(s))`, per column). The targets keep the
/// detected measures' distribution (so they ask for no larger or smaller mouths and eyes than
/// the landmarks do) but order the photos as MediaPipe's blendshape model does, which sees the
/// whole face rather than four landmarks.
#[derive(Debug, Clone, PartialEq)]
pub struct TeacherMap {
    /// Per measure column, the training items' scores (of its [`TEACHER_SCORE`] column) and
    /// measures, each sorted.
    scores: [Vec<f32>; 4],
    measures: [Vec<f32>; 4],
}

/// For each [`teacher_measure`] column, the [`smirk::eval::BLENDSHAPE_COLUMNS`] score
/// that orders it: `jawOpen` for the lip gap and the jaw opening, `eyeBlinkLeft/Right` for
/// the eyes.
pub const TEACHER_SCORE: [usize; 4] = [0, 1, 2, 0];

impl TeacherMap {
    /// From (scores, detected measures) pairs; `None` with fewer than 2.
    pub fn new(pairs: &[([f32; 3], [f32; 4])]) -> Option<Self> {
        if pairs.len() < 2 {
            return None;
        }
        let sorted = |mut v: Vec<f32>| {
            v.sort_by(f32::total_cmp);
            v
        };
        Some(TeacherMap {
            scores: [0, 1, 2, 3]
                .map(|c| sorted(pairs.iter().map(|(s, _)| s[TEACHER_SCORE[c]]).collect())),
            measures: [0, 1, 2, 3].map(|c| sorted(pairs.iter().map(|(_, m)| m[c]).collect())),
        })
    }

    /// How many training items it was built from.
    pub fn len(&self) -> usize {
        self.scores[0].len()
    }

    pub fn is_empty(&self) -> bool {
        self.scores[0].is_empty()
    }

    /// The target measures of an item with these scores: a score's rank among the training
    /// scores as a fraction (ties share their mean rank; between two scores, halfway), then the
    /// measures' quantile there (linear between order statistics).
    pub fn target(&self, scores: [f32; 3]) -> [f32; 4] {
        [0, 1, 2, 3].map(|c| {
            let m = &self.measures[c];
            let frac = self.rank(c, scores[TEACHER_SCORE[c]]);
            let pos = frac * (m.len() - 1) as f64;
            let (lo, t) = (pos.floor() as usize, pos.fract() as f32);
            let hi = (lo + 1).min(m.len() - 1);
            m[lo] + (m[hi] - m[lo]) * t
        })
    }

    /// A score's rank among column `c`'s training scores as a fraction in [0, 1] (ties share
    /// their mean rank; between two scores, halfway).
    fn rank(&self, c: usize, score: f32) -> f64 {
        let s = &self.scores[c];
        let below = s.partition_point(|&x| x < score);
        let upto = s.partition_point(|&x| x <= score);
        // a training score's own order statistic; between two, halfway
        let rank = (below + upto) as f64 / 2.0 - 0.5;
        (rank / (s.len() - 1) as f64).clamp(0.0, 1.0)
    }

    /// The scores' ranks among the training scores (`jawOpen`, `eyeBlinkLeft`,
    /// `eyeBlinkRight`), as fractions: what `losses::teacher_rank_loss` orders the parameters by.
    pub fn ranks(&self, scores: [f32; 3]) -> [f32; 3] {
        // columns 0, 1, 2 hold the jawOpen, eyeBlinkLeft and eyeBlinkRight scores, sorted
        [0, 1, 2].map(|c| self.rank(c, scores[TEACHER_SCORE[c]]) as f32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn teacher_targets_are_the_measures_at_the_scores_quantile() {
        // scores and measures are sorted separately: only their ranks pair up
        let pairs: Vec<([f32; 3], [f32; 4])> = (0..5)
            .map(|i| {
                let s = (i + 1) as f32;
                (
                    [s, 10.0 - s, s],
                    [(5 - i) as f32, i as f32, 10.0 * i as f32, 100.0 - i as f32],
                )
            })
            .collect();
        let t = TeacherMap::new(&pairs).unwrap();
        assert_eq!(t.len(), 5);
        // 3 is the middle score of columns 0 and 2 → their middle measures 3 and 20; column 1's
        // scores are 5..9, and 8 its fourth → its fourth measure, 3; the jaw (column 3) is
        // ordered by column 0's score → its middle measure, 98
        assert_eq!(t.target([3.0, 8.0, 3.0]), [3.0, 3.0, 20.0, 98.0]);
        // beyond the range: the extremes; between two scores: halfway between their measures
        assert_eq!(t.target([-1.0, 99.0, 99.0]), [1.0, 4.0, 40.0, 96.0]);
        assert_eq!(t.target([2.5, 5.5, 4.5]), [2.5, 0.5, 35.0, 97.5]);
        // the ranks: jawOpen's, eyeBlinkLeft's, eyeBlinkRight's, as fractions of the 4 steps
        assert_eq!(t.ranks([3.0, 8.0, 3.0]), [0.5, 0.75, 0.5]);
        assert_eq!(t.ranks([-1.0, 99.0, 2.5]), [0.0, 1.0, 0.375]);
        // ties share their mean rank
        let tied = TeacherMap::new(&[([0.0; 3], [0.0; 4]), ([0.0; 3], [1.0; 4])]).unwrap();
        assert_eq!(tied.target([0.0; 3]), [0.5; 4]);
        assert_eq!(tied.ranks([0.0; 3]), [0.5; 3]);
        assert!(TeacherMap::new(&pairs[..1]).is_none());
    }
}

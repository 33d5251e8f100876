//! The augmented cycle path's new expressions (the official `src/smirk_trainer.py`'s
//! `step2`): from detached predictions, four equal random groups get a random,
//! permuted, template-injected or zero expression, each plus noise; the jaw and eyelids are
//! perturbed for everyone. Host-side arithmetic on plain rows, driven by a seeded RNG.

use std::collections::BTreeMap;
use std::path::Path;

use rand_chacha::ChaCha8Rng;
use rand_core::RngCore;

/// The parameters the cycle path changes, one row per sample.
#[derive(Debug, Clone, PartialEq)]
pub struct CycleParams {
    /// B x n_exp
    pub expression: Vec<Vec<f32>>,
    /// B x 3
    pub jaw: Vec<[f32; 3]>,
    /// B x 2
    pub eyelid: Vec<[f32; 2]>,
}

/// Which augmentation each sample got.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Group {
    Random,
    Permutation,
    Template,
    Zero,
}

/// A library of expression vectors for template injection.
#[derive(Debug, Clone, Default)]
pub struct TemplateBank {
    pub vectors: Vec<Vec<f32>>,
    /// How many strongest expressions a mined bank keeps.
    pub capacity: usize,
}

pub fn uniform(rng: &mut ChaCha8Rng) -> f32 {
    (rng.next_u32() >> 8) as f32 / (1u32 << 24) as f32
}

/// Standard normal (Box–Muller).
pub fn normal(rng: &mut ChaCha8Rng) -> f32 {
    let u1 = uniform(rng).max(1e-7);
    let u2 = uniform(rng);
    (-2.0 * u1.ln()).sqrt() * (std::f32::consts::TAU * u2).cos()
}

fn bernoulli(rng: &mut ChaCha8Rng) -> bool {
    rng.next_u32() & 1 == 1
}

/// Fisher–Yates permutation of 0..n.
pub fn permutation(n: usize, rng: &mut ChaCha8Rng) -> Vec<usize> {
    let mut p: Vec<usize> = (0..n).collect();
    for i in (1..n).rev() {
        let j = (rng.next_u64() % (i as u64 + 1)) as usize;
        p.swap(i, j);
    }
    p
}

impl TemplateBank {
    /// Templates in the official FaMoS-fit layout: `<dir>/<subject>/<class>/*.npy`, each a
    /// pickled dict with an `expression` array. Only the classes the official code loads.
    pub fn from_famos_dir(dir: &Path, n_exp: usize) -> Result<Self, String> {
        const CLASSES: [&str; 12] = [
            "lips_back",
            "rolling_lips",
            "mouth_side",
            "kissing",
            "high_smile",
            "mouth_up",
            "mouth_middle",
            "mouth_down",
            "blow_cheeks",
            "cheeks_in",
            "jaw",
            "lips_up",
        ];
        let read_dir = |p: &Path| std::fs::read_dir(p).map_err(|e| format!("{}: {e}", p.display()));
        let mut vectors = Vec::new();
        let mut files: BTreeMap<String, ()> = BTreeMap::new();
        for subject in read_dir(dir)? {
            let subject = subject.map_err(|e| e.to_string())?.path();
            if !subject.is_dir() {
                continue;
            }
            for class in CLASSES {
                let cdir = subject.join(class);
                if !cdir.is_dir() {
                    continue;
                }
                for f in read_dir(&cdir)? {
                    let f = f.map_err(|e| e.to_string())?.path();
                    if f.extension().is_some_and(|e| e == "npy") {
                        files.insert(f.display().to_string(), ());
                    }
                }
            }
        }
        for f in files.keys() {
            let bytes = std::fs::read(f).map_err(|e| format!("{f}: {e}"))?;
            let arr = smirk::io::read_npy(&bytes).map_err(|e| format!("{f}: {e}"))?;
            let dict = match &arr.data {
                smirk::io::ArrayData::Object(v) if !v.is_empty() => {
                    smirk::io::arrays_in_dict(&v[0])
                }
                _ => {
                    return Err(format!(
                        "{f}: expected a pickled dict with an `expression` array"
                    ));
                }
            }
            .map_err(|e| format!("{f}: {e}"))?;
            let e = dict
                .get("expression")
                .ok_or_else(|| format!("{f}: no `expression` entry"))?;
            let mut v = e.to_f32().map_err(|e| format!("{f}: {e}"))?;
            v.resize(n_exp, 0.0);
            vectors.push(v);
        }
        if vectors.is_empty() {
            return Err(format!(
                "{}: no FaMoS expression templates found",
                dir.display()
            ));
        }
        Ok(TemplateBank {
            capacity: vectors.len(),
            vectors,
        })
    }

    /// An empty bank filled from the model's own predictions ([`TemplateBank::offer`]).
    pub fn mined(capacity: usize) -> Self {
        TemplateBank {
            vectors: Vec::new(),
            capacity,
        }
    }

    /// Keep the strongest expressions seen (largest L2 norm), up to `capacity`.
    pub fn offer(&mut self, expressions: &[Vec<f32>]) {
        let norm = |v: &Vec<f32>| v.iter().map(|x| x * x).sum::<f32>();
        self.vectors.extend(
            expressions
                .iter()
                .filter(|v| v.iter().all(|x| x.is_finite()))
                .cloned(),
        );
        self.vectors.sort_by(|a, b| norm(b).total_cmp(&norm(a)));
        self.vectors.truncate(self.capacity);
    }
}

/// Make the cycle path's targets from `p` (detached predictions). Returns the new parameters and
/// each sample's group. With an empty template bank the template group falls back to random.
pub fn augment(
    p: &CycleParams,
    bank: &TemplateBank,
    use_eyelids: bool,
    rng: &mut ChaCha8Rng,
) -> (CycleParams, Vec<Group>) {
    let mut out = p.clone();
    let groups = assign_groups(p.expression.len(), bank, rng);
    new_expressions(p, &groups, bank, &mut out, rng);
    perturb_jaw_and_eyelids(&mut out, use_eyelids, rng);
    // The zero group: noise only, closed jaw, eyelids anywhere.
    for (i, group) in groups.iter().enumerate() {
        if *group == Group::Zero {
            let row = &mut out.expression[i];
            row.iter_mut().for_each(|x| *x = 0.0);
            add_noise(row, rng);
            out.jaw[i] = [0.0; 3];
            out.eyelid[i] = [uniform(rng), uniform(rng)];
        }
    }
    (out, groups)
}

/// Four equal groups of `b` samples in a random order (the template group is random when the
/// bank is empty).
fn assign_groups(b: usize, bank: &TemplateBank, rng: &mut ChaCha8Rng) -> Vec<Group> {
    let order = permutation(b, rng);
    let mut groups = vec![Group::Random; b];
    for (k, &i) in order.iter().enumerate() {
        groups[i] = match 4 * k / b.max(1) {
            0 => Group::Random,
            1 => Group::Permutation,
            2 if !bank.vectors.is_empty() => Group::Template,
            2 => Group::Random,
            _ => Group::Zero,
        };
    }
    groups
}

/// Noise of a random scale, `0.2 · U(0, 1) · N(0, 1)` per coefficient.
fn add_noise(row: &mut [f32], rng: &mut ChaCha8Rng) {
    let s = 0.2 * uniform(rng);
    row.iter_mut().for_each(|x| *x += s * normal(rng));
}

/// The random, permutation and template groups' expressions, each plus noise (the zero group's
/// come last, after the jaw and eyelids).
fn new_expressions(
    p: &CycleParams,
    groups: &[Group],
    bank: &TemplateBank,
    out: &mut CycleParams,
    rng: &mut ChaCha8Rng,
) {
    // Permutation within its group, as the official code indexes `[gids[1]][randperm]`.
    let perm_members: Vec<usize> = (0..groups.len())
        .filter(|&i| groups[i] == Group::Permutation)
        .collect();
    let shuffled = permutation(perm_members.len(), rng);
    for (i, group) in groups.iter().enumerate() {
        let row = &mut out.expression[i];
        match group {
            Group::Random => {
                let scale = 1.0 + 2.0 * uniform(rng);
                for x in row.iter_mut() {
                    let delta = if bernoulli(rng) {
                        normal(rng) * scale
                    } else {
                        0.0
                    };
                    *x = (*x + delta).clamp(-4.0, 4.0);
                }
                add_noise(row, rng);
            }
            Group::Permutation => {
                let k = perm_members.iter().position(|&m| m == i).expect("member");
                let src = &p.expression[perm_members[shuffled[k]]];
                let scale = 0.25 + 1.25 * uniform(rng);
                *row = src.iter().map(|x| x * scale).collect();
                add_noise(row, rng);
            }
            Group::Template => {
                let t = &bank.vectors[(rng.next_u64() % bank.vectors.len() as u64) as usize];
                let scale = 0.25 + 1.25 * uniform(rng);
                for (x, t) in row.iter_mut().zip(t.iter().chain(std::iter::repeat(&0.0))) {
                    *x = t * scale;
                }
                add_noise(row, rng);
            }
            Group::Zero => {}
        }
    }
}

/// Jaw for everyone: half the samples get N(0, 0.2)·[1, .1, .1]; the opening stays in
/// [0, 0.5]. With eyelids, each moves by U(±0.25) within [0, 1].
fn perturb_jaw_and_eyelids(out: &mut CycleParams, use_eyelids: bool, rng: &mut ChaCha8Rng) {
    for j in out.jaw.iter_mut() {
        if bernoulli(rng) {
            for (c, s) in [1.0, 0.1, 0.1].into_iter().enumerate() {
                j[c] += normal(rng) * 0.2 * s;
            }
        }
        j[0] = j[0].clamp(0.0, 0.5);
    }
    if use_eyelids {
        for e in out.eyelid.iter_mut() {
            for v in e.iter_mut() {
                *v = (*v + (2.0 * uniform(rng) - 1.0) * 0.25).clamp(0.0, 1.0);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_core::SeedableRng;

    fn params(b: usize, n: usize) -> CycleParams {
        CycleParams {
            expression: (0..b)
                .map(|i| (0..n).map(|k| (i * n + k) as f32 * 0.01).collect())
                .collect(),
            jaw: vec![[0.3, 0.05, -0.05]; b],
            eyelid: vec![[0.2, 0.9]; b],
        }
    }

    #[test]
    fn four_equal_groups() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let bank = TemplateBank {
            vectors: vec![vec![1.0; 10]],
            capacity: 1,
        };
        let (_, g) = augment(&params(32, 10), &bank, true, &mut rng);
        for kind in [
            Group::Random,
            Group::Permutation,
            Group::Template,
            Group::Zero,
        ] {
            assert_eq!(g.iter().filter(|&&x| x == kind).count(), 8, "{kind:?}");
        }
    }

    #[test]
    fn every_group_obeys_its_rule() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let template = vec![2.0; 10];
        let bank = TemplateBank {
            vectors: vec![template.clone()],
            capacity: 1,
        };
        let p = params(64, 10);
        let (q, g) = augment(&p, &bank, true, &mut rng);
        for (i, e) in q.expression.iter().enumerate() {
            assert!(e.iter().all(|x| x.is_finite()));
            // Noise is at most 0.2·|N(0,1)|: ≤ 0.2·6 for any draw that matters here.
            match g[i] {
                Group::Zero => {
                    assert!(e.iter().all(|x| x.abs() < 1.2), "{e:?}");
                    assert_eq!(q.jaw[i], [0.0; 3]);
                }
                Group::Template => {
                    // 2·(0.25..1.5) + noise: every coefficient between 0.5 − 1.2 and 3 + 1.2,
                    // and all share one scale (their spread is the noise alone).
                    let (lo, hi) = e
                        .iter()
                        .fold((f32::MAX, f32::MIN), |(a, b), &x| (a.min(x), b.max(x)));
                    assert!(lo > -0.7 && hi < 4.2 && hi - lo < 2.4, "{e:?}");
                }
                Group::Random => assert!(e.iter().all(|x| x.abs() <= 4.0 + 1.2)),
                Group::Permutation => {}
            }
            assert!((0.0..=0.5).contains(&q.jaw[i][0]));
            assert!(q.eyelid[i].iter().all(|v| (0.0..=1.0).contains(v)));
        }
        // Eyelids of the non-zero groups moved by at most 0.25.
        for i in (0..64).filter(|&i| g[i] != Group::Zero) {
            assert!(
                (q.eyelid[i][0] - 0.2).abs() <= 0.25 + 1e-6
                    && (q.eyelid[i][1] - 0.9).abs() <= 0.25 + 1e-6
            );
        }
    }

    #[test]
    fn permutation_takes_rows_of_its_own_group() {
        // No noise to hide behind: compare directions. Rows are distinct ramps, so a permuted
        // row is a positive multiple (plus small noise) of exactly one source row of the group.
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let mut p = params(16, 50);
        for (i, row) in p.expression.iter_mut().enumerate() {
            row.iter_mut()
                .enumerate()
                .for_each(|(k, x)| *x = if k == i { 10.0 } else { 0.0 });
        }
        let (q, g) = augment(&p, &TemplateBank::default(), false, &mut rng);
        let members: Vec<usize> = (0..16).filter(|&i| g[i] == Group::Permutation).collect();
        for &i in &members {
            let argmax = (0..50)
                .max_by(|&a, &b| q.expression[i][a].total_cmp(&q.expression[i][b]))
                .unwrap();
            assert!(
                members.contains(&argmax),
                "row {i} took row {argmax}, not from {members:?}"
            );
        }
    }

    #[test]
    fn same_seed_same_targets() {
        let bank = TemplateBank::default();
        let a = augment(
            &params(8, 5),
            &bank,
            true,
            &mut ChaCha8Rng::seed_from_u64(9),
        );
        let b = augment(
            &params(8, 5),
            &bank,
            true,
            &mut ChaCha8Rng::seed_from_u64(9),
        );
        assert_eq!(a, b);
    }

    #[test]
    fn mined_bank_keeps_the_strongest() {
        let mut bank = TemplateBank::mined(2);
        bank.offer(&[
            vec![1.0, 0.0],
            vec![3.0, 0.0],
            vec![f32::NAN, 0.0],
            vec![2.0, 0.0],
        ]);
        assert_eq!(bank.vectors, vec![vec![3.0, 0.0], vec![2.0, 0.0]]);
    }
}

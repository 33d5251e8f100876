//! Seed corpora: the project's own small files (`tests/data`) and ones made here
//! ([`made`]), plus the real files of `../shared` and `assets/` read at run time and cut
//! down ([`real`]). Nothing of `../shared` is copied into the repository.

mod made;
mod pickler;
mod real;

use std::path::Path;

pub use real::Real;

/// One corpus entry.
#[derive(Clone)]
pub struct Seed {
    pub name: String,
    pub bytes: Vec<u8>,
}

impl Seed {
    pub fn new(name: impl Into<String>, bytes: Vec<u8>) -> Self {
        Seed {
            name: name.into(),
            bytes,
        }
    }
}

/// At most the first `cap` bytes.
pub fn cap_prefix(b: &[u8], cap: usize) -> Vec<u8> {
    b[..b.len().min(cap)].to_vec()
}

/// The small pickles of `tests/data` (written by `tests/data/make.py`).
fn test_pickles(repo: &Path) -> Vec<Seed> {
    let mut v: Vec<_> = std::fs::read_dir(repo.join("tests/data"))
        .into_iter()
        .flatten()
        .flatten()
        .map(|e| e.path())
        .filter(|p| p.extension().is_some_and(|e| e == "pkl"))
        .collect();
    v.sort();
    v.iter()
        .filter_map(|p| {
            let name = format!("tests/data/{}", p.file_name()?.to_string_lossy());
            Some(Seed::new(name, std::fs::read(p).ok()?))
        })
        .collect()
}

/// Every seed of `target`; the real ones only where `shared` (or the bundle) exists.
pub fn for_target(target: &str, real: &Real) -> Vec<Seed> {
    let mut out = match target {
        "pickle" => [made::pickle(), test_pickles(real.repo), real.pickle()].concat(),
        "npy" => [made::npy(), real.npy()].concat(),
        "npz" => [made::npz(), real.npz()].concat(),
        "torch" => [made::torch(), real.torch()].concat(),
        "flame" => {
            let tiny: Vec<Seed> = test_pickles(real.repo)
                .into_iter()
                .filter(|s| s.name.contains("flame"))
                .collect();
            [made::flame(), tiny, real.flame()].concat()
        }
        "bundle" => [made::bundle(), real.bundle()].concat(),
        "image" => [made::image(), real.image()].concat(),
        "params" => [made::params(), real.params()].concat(),
        _ => vec![],
    };
    for s in &mut out {
        s.bytes.truncate(real.cap);
    }
    out.retain(|s| !s.bytes.is_empty());
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_target_has_made_seeds() {
        let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let real = Real {
            shared: None,
            repo: &repo,
            cap: 64 << 10,
        };
        for t in crate::targets::TARGETS {
            let seeds = for_target(t.name, &real);
            assert!(seeds.len() >= 2, "{}: {} seeds", t.name, seeds.len());
            // Made seeds are valid files: most load.
            let ok = seeds
                .iter()
                .filter(|s| matches!((t.run)(&s.bytes), crate::targets::Outcome::Ok(_)))
                .count();
            assert!(
                ok * 2 >= seeds.len(),
                "{}: {ok} of {} load",
                t.name,
                seeds.len()
            );
        }
    }
}

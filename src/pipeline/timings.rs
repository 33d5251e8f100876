//! Wall-clock time per stage of a run.

use web_time::Instant;

/// Wall-clock milliseconds per stage of a run: `crop`, `encoder`, `flame+render` (FLAME,
/// projection and rasterizer), `mask` (mesh points, pixel transfer, masked photo),
/// `translator`; a stage run twice (the self-crop) adds up. `web_time` because `std::time`
/// has no clock on `wasm32-unknown-unknown`; it is `std::time` natively.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Timings {
    pub stages: Vec<(&'static str, f64)>,
}

impl Timings {
    /// Add the time since `since` to `stage`, and restart `since`.
    pub(crate) fn lap(&mut self, stage: &'static str, since: &mut Instant) {
        let now = Instant::now();
        let ms = now.duration_since(*since).as_secs_f64() * 1e3;
        *since = now;
        match self.stages.iter_mut().find(|(s, _)| *s == stage) {
            Some((_, t)) => *t += ms,
            None => self.stages.push((stage, ms)),
        }
    }

    /// All stages together.
    pub fn total(&self) -> f64 {
        self.stages.iter().map(|(_, t)| t).sum()
    }
}

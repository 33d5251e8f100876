//! Data parallelism: the batch's shards, the networks' copies on the other devices, and the
//! sum of the shards' gradients on the main one.

use std::ops::Range;

use burn::module::Module;
use burn::optim::{GradientsAccumulator, GradientsParams};
use burn::tensor::{Device, Gradients};

use super::Replica;
use super::optim::Scale;

/// Split `n` samples over at most `k` devices: contiguous shards whose sizes differ by at most
/// one, none empty.
pub fn shard_ranges(n: usize, k: usize) -> Vec<Range<usize>> {
    let k = k.clamp(1, n.max(1));
    let (q, r) = (n / k, n % k);
    let mut start = 0;
    (0..k)
        .map(|i| {
            let len = q + usize::from(i < r);
            start += len;
            start - len..start
        })
        .collect()
}

/// The module for each of the first `count` replicas: the main one itself, then copies forked
/// onto the other devices (same parameter ids, so their gradients map back).
pub(super) fn replicate<M: Module + Clone>(m: &M, replicas: &[Replica], count: usize) -> Vec<M> {
    replicas[..count]
        .iter()
        .enumerate()
        .map(|(i, r)| {
            if i == 0 {
                m.clone()
            } else {
                m.clone().fork(&r.device)
            }
        })
        .collect()
}

/// A network forward of replica `i`: on the calling thread for the main replica, on a thread
/// of its own for the others. Batch norm's running statistics (burn's `RunningState`) keep one
/// update per thread and average them when next read, so this gives one update per step with
/// the shards' statistics averaged — burn's multi-device semantics — instead of one
/// sequential update per shard.
pub(super) fn replica_call<T: Send>(i: usize, f: impl FnOnce() -> T + Send) -> T {
    if i == 0 {
        f()
    } else {
        std::thread::scope(|s| s.spawn(f).join().expect("replica forward panicked"))
    }
}

/// One shard's gradients of `module`, moved to the main device and scaled by the shard's share
/// of the batch (`None`: a single shard, taken as is).
pub(super) fn shard_grads<M: Module>(
    grads: &mut Gradients,
    module: &M,
    main: &Device,
    weight: Option<f32>,
) -> GradientsParams {
    let mut gp = GradientsParams::from_module(grads, module);
    if let Some(factor) = weight {
        gp = gp.to_device(main, module);
        module.visit(&mut Scale {
            grads: &mut gp,
            factor,
        });
    }
    gp
}

/// The sum of the shards' gradients (all on the main device).
pub(super) fn merge<M: Module>(module: &M, parts: Vec<GradientsParams>) -> GradientsParams {
    if parts.len() == 1 {
        return parts.into_iter().next().expect("one part");
    }
    let mut acc = GradientsAccumulator::<M>::new();
    for p in parts {
        acc.accumulate(module, p);
    }
    acc.grads()
}

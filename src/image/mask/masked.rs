//! The masked photo: the photo with the hole, plus the sampled face pixels (with the training
//! noise when asked).

use super::*;

/// The masked image: `image · mask`, then every element of `extra_points` that is > 0 (after the
/// optional noise) replaces the masked value (the official `masking` after its dilation):
/// [`perturb_extra_points`] then [`combine_masked`].
///
/// `image` and `extra_points` are 3 x size x size, `mask` size x size. `rng` is only drawn from
/// when `noise` is not [`MaskingNoise::NONE`].
pub fn masked_image(
    image: &[f32],
    mask: &[f32],
    extra_points: &[f32],
    size: usize,
    noise: MaskingNoise,
    rng: &mut ChaCha8Rng,
) -> Result<Vec<f32>> {
    check_image("image", image, 3, size)?;
    check_image("mask", mask, 1, size)?;
    let extra = perturb_extra_points(extra_points, size, noise, rng)?;
    combine_masked(image, mask, &extra, size)
}

/// The training-time perturbations of the extra points (3 x size x size): the multiplicative
/// N(1, σ) noise, then the random 11 x 11 patches removed. `rng` is only drawn from when
/// `noise` is not [`MaskingNoise::NONE`].
///
/// All but the few thousand sampled points are 0, which the noise leaves 0: the stream is
/// skipped past the normals those would have drawn (Box–Muller's log and cosine on all
/// 3·size² values, and the ChaCha blocks behind them, were an eighth of a native `reconstruct`),
/// and the patches are drawn round the few centres instead of max-pooling an image of them —
/// the same stream, the same values as noising and pooling everything.
pub fn perturb_extra_points(
    extra_points: &[f32],
    size: usize,
    noise: MaskingNoise,
    rng: &mut ChaCha8Rng,
) -> Result<Vec<f32>> {
    check_image("extra points", extra_points, 3, size)?;
    let n = size * size;
    let mut extra = extra_points.to_vec();
    if noise.extra_noise_std > 0.0 {
        // 0 · (1 + σ·z) is 0 (its sign aside, for σ past 0.11; nothing reads it).
        let mut zeros = 0u128;
        for e in extra.iter_mut() {
            if *e == 0.0 {
                zeros += 1;
                continue;
            }
            if zeros > 0 {
                rng.set_word_pos(rng.get_word_pos() + NORMAL_WORDS * zeros);
                zeros = 0;
            }
            *e *= normal(rng) * noise.extra_noise_std + 1.0;
        }
        rng.set_word_pos(rng.get_word_pos() + NORMAL_WORDS * zeros);
    }
    if noise.random_mask > 0.0 {
        const R: usize = 5;
        let mut removed = vec![false; n];
        for y in 0..size {
            for x in 0..size {
                if uniform_f32(rng) < noise.random_mask {
                    for yy in y.saturating_sub(R)..(y + R + 1).min(size) {
                        removed[yy * size + x.saturating_sub(R)..yy * size + (x + R + 1).min(size)]
                            .fill(true);
                    }
                }
            }
        }
        for plane in extra.chunks_exact_mut(n) {
            for (e, _) in plane.iter_mut().zip(&removed).filter(|(_, r)| **r) {
                *e *= 0.0;
            }
        }
    }
    Ok(extra)
}

/// `extra` where it is > 0, else `image · mask` (3 x size x size images, a size x size mask).
pub fn combine_masked(image: &[f32], mask: &[f32], extra: &[f32], size: usize) -> Result<Vec<f32>> {
    check_image("image", image, 3, size)?;
    check_image("mask", mask, 1, size)?;
    check_image("extra points", extra, 3, size)?;
    let n = size * size;
    let mut out = vec![0.0f32; 3 * n];
    for ((o, img), e) in out
        .chunks_exact_mut(n)
        .zip(image.chunks_exact(n))
        .zip(extra.chunks_exact(n))
    {
        for (((o, &i), &m), &e) in o.iter_mut().zip(img).zip(mask).zip(e) {
            *o = if e > 0.0 { e } else { i * m };
        }
    }
    Ok(out)
}

/// Checks a `channels x size x size` buffer.
pub(crate) fn check_image(what: &str, data: &[f32], channels: usize, size: usize) -> Result<()> {
    if data.len() != channels * size * size {
        return Err(SmirkError::shape(
            what,
            format!("{channels}x{size}x{size}"),
            format!("{} values", data.len()),
        ));
    }
    Ok(())
}

/// Uniform in [0, 1) with 24 random bits.
pub(crate) fn uniform_f32<R: RngCore>(rng: &mut R) -> f32 {
    (rng.next_u32() >> 8) as f32 * (1.0 / (1u32 << 24) as f32)
}

/// Uniform in [0, 1) with 53 random bits.
pub(crate) fn uniform_f64<R: RngCore>(rng: &mut R) -> f64 {
    (rng.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// Standard normal by Box–Muller.
pub(crate) fn normal<R: RngCore>(rng: &mut R) -> f32 {
    let u1 = 1.0 - uniform_f64(rng);
    let u2 = uniform_f64(rng);
    ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
}

/// The 32-bit words of ChaCha's stream one [`normal`] takes (two `next_u64`).
pub(crate) const NORMAL_WORDS: u128 = 4;

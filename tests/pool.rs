//! The CPU kernels' buffer pool holds what the networks' forward passes need and no more:
//! repeated calls leave it the same size. It once gained each call's input buffer (made
//! outside the pool, never asked for again) until it was full: the fixture translator's peak
//! resident size went 62 → 115 MB over 40 calls. Its own test binary, as the pool is one per
//! process. On one thread: with several, which worker hands back which map between calls
//! varies, so the pool's size does too (bounded by its cap, but not the same call to call).

use burn::tensor::{Device, Tensor, TensorData};
use smirk::model::encoder::{EncoderConfig, SmirkEncoder};
use smirk::model::translator::{Translator, TranslatorConfig};

fn uniform(n: usize, seed: u32) -> Vec<f32> {
    (0..n as u32)
        .map(|i| ((i.wrapping_mul(2654435761) ^ seed) % 1000) as f32 / 1000.0)
        .collect()
}

#[test]
fn repeated_calls_leave_the_pool_as_it_was() {
    smirk::device::set_threads(1).unwrap();
    // The CPU kernels run on burn's CPU backend.
    let device = Device::flex();
    let config = TranslatorConfig {
        in_channels: 6,
        out_channels: 3,
        init_features: 4,
        res_blocks: 1,
    };
    let translator = Translator::new(config, &device).into_inference().unwrap();
    assert_eq!(translator.kernels(), "cpu kernels");
    let encoder = SmirkEncoder::new(EncoderConfig::default(), &device)
        .for_inference()
        .unwrap();
    let image = |c: usize, seed: u32| {
        Tensor::<4>::from_data(
            TensorData::new(uniform(c * 224 * 224, seed), [1, c, 224, 224]),
            &device,
        )
    };
    let call = |seed: u32| {
        translator.forward(image(6, seed)).unwrap();
        encoder.forward(image(3, seed)).unwrap();
    };
    // The first calls fill the pool with what a call needs.
    call(1);
    call(2);
    let held = smirk::kernels::pooled_floats();
    assert!(held > 0, "the kernels keep their maps for the next call");
    for seed in 3..9 {
        call(seed);
        assert_eq!(
            smirk::kernels::pooled_floats(),
            held,
            "call {seed}: the pool grew or shrank"
        );
    }
}

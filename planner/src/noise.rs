//! Noise that does not depend on what else is batched: every draw reseeds the global CPU
//! generator from (request seed, stream) and draws on the CPU (docs/sampler.md).

use tch::{Device, Kind, Tensor};

pub fn splitmix64(z: u64) -> u64 {
    let mut z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// `splitmix64(seed ^ splitmix64(stream))` masked to 63 bits (a valid seed in torch and tch).
pub fn noise_seed(seed: u64, stream: u64) -> i64 {
    (splitmix64(seed ^ splitmix64(stream)) & (u64::MAX >> 1)) as i64
}

/// Stream 0 is the initial noise, stream `k + 1` the noise of DDIM step `k`.
pub const INITIAL_STREAM: u64 = 0;
pub fn step_stream(step: usize) -> u64 {
    step as u64 + 1
}

/// The noise of a warm start's frozen frames after step `step` (disjoint from the step streams).
pub fn frozen_stream(step: usize) -> u64 {
    (1 << 40) + step as u64
}

/// `torch.manual_seed(noise_seed(seed, stream)); torch.randn(shape)` on the CPU, then to `device`.
/// The reseed and the draw happen under one process-wide lock: the generator is global, and a
/// process may run several engines (the integration tests do).
pub fn draw(seed: u64, stream: u64, shape: &[i64], device: Device) -> Tensor {
    static GLOBAL_GENERATOR: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let cpu = {
        let _held = GLOBAL_GENERATOR.lock().unwrap_or_else(|e| e.into_inner());
        tch::manual_seed(noise_seed(seed, stream));
        Tensor::randn(shape, (Kind::Float, Device::Cpu))
    };
    cpu.to_device(device)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splitmix64_matches_the_reference_sequence() {
        // First outputs of the reference SplitMix64 generator seeded with 0.
        assert_eq!(splitmix64(0), 0xE220_A839_7B1D_CDAF);
        assert_eq!(splitmix64(0x9E37_79B9_7F4A_7C15), 0x6E78_9E6A_A1B9_65F4);
    }

    #[test]
    fn same_seed_and_stream_give_the_same_noise() {
        let a = draw(7, 3, &[2, 5], Device::Cpu);
        let _unrelated = draw(8, 1, &[100], Device::Cpu);
        let b = draw(7, 3, &[2, 5], Device::Cpu);
        assert!(a.equal(&b));
        assert!(!a.equal(&draw(7, 4, &[2, 5], Device::Cpu)));
        assert!(noise_seed(u64::MAX, u64::MAX) >= 0);
    }
}

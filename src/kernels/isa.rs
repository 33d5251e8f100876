//! Which x86-64 vector extension the hand-written kernels run on.

/// The x86-64 vector extension a hand-written kernel runs on: AVX-512 where the CPU has it,
/// else AVX2 with FMA (AMD before Zen 4, most Intel laptops); `None` from [`Isa::detect`]
/// leaves the work to the portable code and gemm.
#[cfg(target_arch = "x86_64")]
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Isa {
    Avx512,
    Avx2,
}

#[cfg(target_arch = "x86_64")]
impl Isa {
    /// The widest extension this CPU has.
    pub(crate) fn detect() -> Option<Isa> {
        Isa::all_available().next()
    }

    /// Every extension this CPU has, widest first (the tests run each kernel form on it).
    pub(crate) fn all_available() -> impl Iterator<Item = Isa> {
        [Isa::Avx512, Isa::Avx2]
            .into_iter()
            .filter(|isa| isa.available())
    }

    pub(crate) fn available(self) -> bool {
        match self {
            Isa::Avx512 => std::is_x86_feature_detected!("avx512f"),
            Isa::Avx2 => {
                std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
            }
        }
    }

    /// Floats per vector.
    pub(crate) fn lanes(self) -> usize {
        match self {
            Isa::Avx512 => 16,
            Isa::Avx2 => 8,
        }
    }
}

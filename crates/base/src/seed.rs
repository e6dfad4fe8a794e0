//! Seeds derived from seeds: every stream marvin draws (an episode, a training slot, a solver
//! restart, a dataset attempt) gets its seed by mixing its indices into the master seed with the
//! SplitMix64 finaliser, so that neighbouring indices give unrelated streams.

/// The golden-ratio increment of SplitMix64, also used to spread an index before mixing.
pub const GOLDEN: u64 = 0x9e37_79b9_7f4a_7c15;

/// The SplitMix64 finaliser (Steele, Lea and Flood 2014): a bijection of 64-bit words whose
/// every output bit depends on every input bit.
pub fn splitmix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The reference values of SplitMix64's first outputs from state 0 (the finaliser applied to
    /// multiples of the increment), as in the published generator.
    #[test]
    fn matches_the_reference_generator() {
        assert_eq!(splitmix64(GOLDEN), 0xe220_a839_7b1d_cdaf);
        assert_eq!(splitmix64(GOLDEN.wrapping_mul(2)), 0x6e78_9e6a_a1b9_65f4);
    }
}

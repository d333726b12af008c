//! Seeded random streams: the only source of randomness in the core.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The random generator used everywhere in the core: portable and stable across platforms.
pub type CoreRng = ChaCha8Rng;

/// A generator for `seed`.
pub fn seeded(seed: u64) -> CoreRng {
    CoreRng::seed_from_u64(seed)
}

/// Derives the seed of sub-stream `index` of `seed` (e.g. episode `index` of an evaluation), so that
/// episode i is the same whether or not the episodes before it were run.
pub fn derive_seed(seed: u64, index: u64) -> u64 {
    // SplitMix64 finaliser over a combination of both inputs: cheap and well mixed.
    let mut z = seed ^ index.wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

#[cfg(test)]
mod tests {
    use rand::Rng;

    use super::*;

    #[test]
    fn equal_seeds_give_equal_streams_and_derived_seeds_differ() {
        let a: Vec<u32> = (0..8).map(|_| seeded(7).random()).collect();
        let mut r1 = seeded(7);
        let mut r2 = seeded(7);
        assert_eq!(
            (0..8).map(|_| r1.random::<u64>()).collect::<Vec<_>>(),
            (0..8).map(|_| r2.random::<u64>()).collect::<Vec<_>>()
        );
        assert_eq!(a.len(), 8);
        assert_ne!(derive_seed(1, 0), derive_seed(1, 1));
        assert_ne!(derive_seed(1, 0), derive_seed(2, 0));
        assert_eq!(derive_seed(3, 4), derive_seed(3, 4));
    }
}

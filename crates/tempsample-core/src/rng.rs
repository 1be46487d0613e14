//! Counter-based random numbers: every value is a pure function of (seed, stream, counter).
//!
//! The generator is SplitMix64 used as a counter-based RNG: value = mix64(base(seed, stream) +
//! (counter + 1) * golden-gamma), with `mix64` Stafford's "Mix13" finaliser (the output function
//! of java.util.SplittableRandom, Steele, Lea & Flood, OOPSLA 2014). The stream base is itself
//! a mix of (seed, stream), so different seeds and purposes start far apart on the Weyl sequence.
//!
//! Why this and not Philox4x32-10: both make sample g computable without samples 0..g (the
//! property we need for resumable, splittable streams), but Philox costs ~20 multiplies per 128
//! bits (measured ~20 ns a block on this 2-core VM) while mix64 costs 2 (~2 ns per 64 bits), and
//! the task draw sits on the hot path of every sample. SplitMix64 passes BigCrush; it is not a
//! cryptographic generator, which sampling does not need. Outputs are pinned by value-stability
//! tests below and in the sampler tests.

pub(crate) const GOLDEN_GAMMA: u64 = 0x9E37_79B9_7F4A_7C15;

/// Stafford's Mix13, the SplitMix64 output function: a bijection on u64 with full avalanche.
#[inline(always)]
pub fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Purposes of random numbers; each is its own stream.
pub mod stream {
    /// Task draw of sample g (counter g).
    pub const TASK: u64 = 0;
    /// Frame draw with replacement of sample g (counter g).
    pub const FRAME: u64 = 1;
    /// Permutation keys: stream `PERMUTATION + 2 * task (+ 1)`, counter = task epoch.
    pub const PERMUTATION: u64 = 1 << 40;
    /// Shard-local order: block permutation keys, stream `LOCALITY_BLOCKS + task`, counter =
    /// task epoch.
    pub const LOCALITY_BLOCKS: u64 = 1 << 41;
    /// Shard-local order: window permutation keys, stream `LOCALITY_WINDOWS + task`, counter =
    /// task epoch (the window number is mixed in after).
    pub const LOCALITY_WINDOWS: u64 = 1 << 42;
    /// Free for users of the engine (data generators in experiments, etc.).
    pub const USER: u64 = 1 << 48;
}

/// A keyed counter-based generator: no state besides the seed.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CounterRng {
    seed: u64,
}

impl CounterRng {
    pub fn new(seed: u64) -> Self {
        Self { seed }
    }

    /// Start of `stream`'s Weyl sequence; compute once per stream in hot loops.
    #[inline(always)]
    pub fn base(&self, stream: u64) -> u64 {
        mix64(
            mix64(self.seed ^ 0x5EED_5EED_5EED_5EED)
                .wrapping_add(mix64(stream.wrapping_add(GOLDEN_GAMMA))),
        )
    }

    /// The value at `counter` of a stream whose base is `base`.
    #[inline(always)]
    pub fn at(base: u64, counter: u64) -> u64 {
        mix64(base.wrapping_add(counter.wrapping_add(1).wrapping_mul(GOLDEN_GAMMA)))
    }

    /// A 64-bit value for (`stream`, `counter`).
    #[inline(always)]
    pub fn value(&self, stream: u64, counter: u64) -> u64 {
        Self::at(self.base(stream), counter)
    }

    /// 128 bits for (`stream`, `counter`): the values of two sibling streams.
    #[inline(always)]
    pub fn block(&self, stream: u64, counter: u64) -> [u64; 2] {
        [
            self.value(stream, counter),
            self.value(stream ^ (1 << 63), counter),
        ]
    }
}

/// Maps a uniform u64 onto `0..n` by a 64x64->128 multiply (Lemire). The bias is at most
/// n / 2^64 per outcome (below 1e-10 relative for any n < 2^30), which we accept to keep one
/// draw a single multiply with no rejection loop (so the stream stays a pure function of g).
#[inline(always)]
pub fn below(x: u64, n: u64) -> u64 {
    (((x as u128) * (n as u128)) >> 64) as u64
}

/// A uniform double in [0, 1) from the top 53 bits.
#[inline(always)]
pub fn unit_f64(x: u64) -> f64 {
    (x >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Pinned values: changing the generator changes every user's data order.
    #[test]
    fn value_stability() {
        assert_eq!(mix64(0), 0);
        assert_eq!(mix64(1), 0x5692_161d_100b_05e5);
        let rng = CounterRng::new(0);
        assert_eq!(
            [rng.value(0, 0), rng.value(0, 1), rng.value(5, 0)],
            [
                15776925278513978412,
                1581367539282304566,
                1045802768216853250
            ]
        );
    }

    #[test]
    fn streams_and_seeds_differ() {
        let a = CounterRng::new(1);
        let b = CounterRng::new(2);
        assert_ne!(a.block(0, 0), b.block(0, 0));
        assert_ne!(a.block(0, 0), a.block(1, 0));
        assert_ne!(a.block(0, 0), a.block(0, 1));
        assert_eq!(a.block(7, 9), CounterRng::new(1).block(7, 9));
    }

    #[test]
    fn below_is_in_range_and_roughly_uniform() {
        let rng = CounterRng::new(42);
        let mut counts = [0u32; 7];
        for g in 0..70_000 {
            let v = below(rng.value(stream::USER, g), 7);
            counts[v as usize] += 1;
        }
        for &c in &counts {
            assert!((9_400..10_600).contains(&c), "{counts:?}");
        }
    }
}

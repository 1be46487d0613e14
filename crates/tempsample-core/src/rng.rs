//! Counter-based random numbers: Philox4x32-10 (Salmon et al., SC'11, "Parallel random numbers:
//! as easy as 1, 2, 3").
//!
//! Why Philox: every output is a pure function of (key, counter), so sample `g` of a stream can be
//! computed without computing samples `0..g`, by any process, in any order. It passes BigCrush, is
//! the generator behind JAX/cuRAND/numpy's `Philox`, and its published known-answer vectors let
//! us pin our implementation. One call yields 128 bits: enough for a task draw (64 bits) and a
//! frame draw (64 bits) of one sample.
//!
//! Layout of the 128-bit counter: words 0-1 = the position (e.g. sample index g), words 2-3 = the
//! stream (the purpose of the number, e.g. task draw vs permutation key), so streams never overlap.

const M0: u32 = 0xD251_1F53;
const M1: u32 = 0xCD9E_8D57;
const W0: u32 = 0x9E37_79B9;
const W1: u32 = 0xBB67_AE85;

/// The raw Philox4x32-10 bijection.
#[inline(always)]
pub fn philox4x32_10(counter: [u32; 4], key: [u32; 2]) -> [u32; 4] {
    let mut c = counter;
    let mut k = key;
    for round in 0..10 {
        if round > 0 {
            k[0] = k[0].wrapping_add(W0);
            k[1] = k[1].wrapping_add(W1);
        }
        let p0 = (M0 as u64) * (c[0] as u64);
        let p1 = (M1 as u64) * (c[2] as u64);
        c = [
            ((p1 >> 32) as u32) ^ c[1] ^ k[0],
            p1 as u32,
            ((p0 >> 32) as u32) ^ c[3] ^ k[1],
            p0 as u32,
        ];
    }
    c
}

/// Purposes of random numbers; each is its own Philox stream.
pub mod stream {
    /// Per-sample block: task draw (first 64 bits), frame draw with replacement (last 64 bits).
    pub const SAMPLE: u64 = 0;
    /// Permutation keys: stream `PERMUTATION + task`, counter = task epoch.
    pub const PERMUTATION: u64 = 1 << 40;
    /// Free for users of the engine (data generators in experiments, etc.).
    pub const USER: u64 = 1 << 48;
}

/// A keyed counter-based generator: no state besides the key.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CounterRng {
    key: [u32; 2],
}

impl CounterRng {
    pub fn new(seed: u64) -> Self {
        Self {
            key: [seed as u32, (seed >> 32) as u32],
        }
    }

    /// 128 random bits for (`stream`, `counter`), as two u64.
    #[inline(always)]
    pub fn block(&self, stream: u64, counter: u64) -> [u64; 2] {
        let w = philox4x32_10(
            [
                counter as u32,
                (counter >> 32) as u32,
                stream as u32,
                (stream >> 32) as u32,
            ],
            self.key,
        );
        [
            (w[0] as u64) | ((w[1] as u64) << 32),
            (w[2] as u64) | ((w[3] as u64) << 32),
        ]
    }

    /// A 64-bit value for (`stream`, `counter`).
    #[inline(always)]
    pub fn value(&self, stream: u64, counter: u64) -> u64 {
        self.block(stream, counter)[0]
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

    // Known-answer vectors from Random123's kat_vectors (philox4x32 10 rounds).
    #[test]
    fn philox_known_answers() {
        assert_eq!(
            philox4x32_10([0, 0, 0, 0], [0, 0]),
            [0x6627e8d5, 0xe169c58d, 0xbc57ac4c, 0x9b00dbd8]
        );
        assert_eq!(
            philox4x32_10([u32::MAX; 4], [u32::MAX; 2]),
            [0x408f276d, 0x41c83b0e, 0xa20bc7c6, 0x6d5451fd]
        );
        assert_eq!(
            philox4x32_10(
                [0x243f6a88, 0x85a308d3, 0x13198a2e, 0x03707344],
                [0xa4093822, 0x299f31d0]
            ),
            [0xd16cfe09, 0x94fdcceb, 0x5001e420, 0x24126ea1]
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

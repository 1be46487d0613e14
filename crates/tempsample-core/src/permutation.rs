//! Keyed pseudo-random permutations of `0..n` in O(1) memory: a 4-round Feistel network over the
//! mixed-radix domain Z_a x Z_b (Black & Rogaway's "FE2"; NIST FF1 uses the same form), with
//! cycle-walking back into range.
//!
//! a = 2^k with k = floor(bits(n) / 2) and b = ceil(n / a), so a * b - n < a ~ sqrt(n): a lookup
//! leaves the range with probability below sqrt(2 / n) and the walk's branch is almost always
//! predicted. A balanced Feistel on an even number of bits (the earlier design, and grain's
//! index_shuffle) has a domain of up to 4n: about 2 encryptions per lookup on average, each exit
//! a branch the CPU cannot predict, which cost more than the permutation itself.

const ROUNDS: usize = 4;
/// The round function's odd multiplier.
const MULTIPLIER: u64 = 0x9E37_79B9_7F4A_7C15;

/// Laid out as u64 words (`repr(C)`) so the vector kernel can gather fields by offset.
#[derive(Clone, Debug)]
#[repr(C)]
pub struct FeistelPermutation {
    n: u64,
    /// k: the low half of an input is `x mod 2^k`, the high half `x >> k`.
    shift: u64,
    /// Moduli of the two halves: a = 2^k, b = ceil(n / a).
    b: u64,
    keys: [u64; ROUNDS],
    a: u64,
    /// (64 - k) mod 64: the top k bits of a hash are `h >> top_shift` (for k = 0 the shift is 0
    /// and the mask by a - 1 = 0 discards the value anyway).
    top_shift: u64,
    /// `keys[i] >> 32`, precomputed off the rounds' dependency chain.
    key_hi: [u64; ROUNDS],
}

/// Word offsets of the fields the vector kernel reads, and the struct's size in words.
pub(crate) mod layout {
    use super::FeistelPermutation;
    use std::mem::{offset_of, size_of};
    pub const WORDS: usize = size_of::<FeistelPermutation>() / 8;
    pub const N: usize = offset_of!(FeistelPermutation, n) / 8;
    pub const SHIFT: usize = offset_of!(FeistelPermutation, shift) / 8;
    pub const B: usize = offset_of!(FeistelPermutation, b) / 8;
    pub const KEYS: usize = offset_of!(FeistelPermutation, keys) / 8;
    pub const ROUNDS: usize = super::ROUNDS;
    pub const MULTIPLIER: u64 = super::MULTIPLIER;
}

/// `h * m / 2^64`: maps a well-mixed 64-bit hash onto `0..m`.
#[inline(always)]
fn scale(h: u64, m: u64) -> u64 {
    ((h as u128 * m as u128) >> 64) as u64
}

/// The round function; `key_hi` is `key >> 32`.
#[inline(always)]
fn round_function(x: u64, key: u64, key_hi: u64) -> u64 {
    // The top bits of a product with an odd constant depend on every bit of the (keyed) input;
    // `scale` reads the top bits. One multiply per round, a bijection by construction anyway.
    ((x ^ key).wrapping_add(key_hi)).wrapping_mul(MULTIPLIER)
}

impl FeistelPermutation {
    /// A permutation of `0..n` chosen by `key` (128 bits).
    pub fn new(n: u64, key: [u64; 2]) -> Self {
        let bits = if n <= 1 {
            0
        } else {
            64 - (n - 1).leading_zeros()
        };
        let shift = bits / 2;
        let a = 1u64 << shift;
        let b = n.max(1).div_ceil(a);
        let mut keys = [0u64; ROUNDS];
        let mut state = key[0] ^ key[1].rotate_left(32);
        for (i, k) in keys.iter_mut().enumerate() {
            // splitmix64 steps expand the key into independent-looking round keys.
            state = state.wrapping_add(0x9E37_79B9_7F4A_7C15 ^ key[1].wrapping_mul(i as u64 + 1));
            let mut z = state;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            *k = z ^ (z >> 31);
        }
        Self {
            n,
            shift: shift as u64,
            a,
            b,
            top_shift: ((64 - shift) % 64) as u64,
            keys,
            key_hi: keys.map(|k| k >> 32),
        }
    }

    /// One bijection of `0..a*b`. Rounds alternate the modulus: the half updated in round i
    /// lives in Z_a for even i and in Z_b for odd i, so after 4 rounds `left < a`, `right < b`.
    #[inline(always)]
    fn encrypt(&self, x: u64) -> u64 {
        let mut left = x & (self.a - 1);
        let mut right = x >> self.shift;
        for i in 0..ROUNDS {
            let h = round_function(right, self.keys[i], self.key_hi[i]);
            let next = if i % 2 == 0 {
                // Z_a with a = 2^shift: scale(h, a) is h's top `shift` bits and the reduction is
                // a mask. Same values as the general round, shorter chain.
                (left + (h >> self.top_shift)) & (self.a - 1)
            } else {
                // left < b and the scaled hash < b: one conditional subtraction reduces.
                let next = left + scale(h, self.b);
                if next >= self.b {
                    next - self.b
                } else {
                    next
                }
            };
            left = right;
            right = next;
        }
        left | (right << self.shift)
    }

    /// (n, k, b, round keys): the fields the vector kernel reads.
    pub(crate) fn fields(&self) -> (u64, u64, u64, [u64; ROUNDS]) {
        (self.n, self.shift, self.b, self.keys)
    }

    /// The image of `position` (< n).
    #[inline(always)]
    pub fn apply(&self, position: u64) -> u64 {
        debug_assert!(position < self.n);
        let mut x = self.encrypt(position);
        // Rare (probability < sqrt(2 / n)): walk the cycle until it re-enters 0..n.
        while x >= self.n {
            x = self.encrypt(x);
        }
        x
    }

    pub fn len(&self) -> u64 {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }

    /// Size of the domain the network permutes (a * b >= n; 2^64 at most).
    pub fn domain(&self) -> u128 {
        self.a as u128 * self.b as u128
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn is_a_permutation_for_many_sizes() {
        let sizes = (1u64..300).chain([1000, 1023, 1024, 1025, 4097, 65_535, 65_537, 1 << 18]);
        for n in sizes {
            let p = FeistelPermutation::new(n, [n * 31 + 7, 99]);
            let mut seen = vec![false; n as usize];
            for i in 0..n {
                let v = p.apply(i) as usize;
                assert!(!seen[v], "n={n}: {v} twice");
                seen[v] = true;
            }
        }
    }

    #[test]
    fn domain_is_tight() {
        for n in [
            1u64,
            2,
            3,
            10,
            100,
            12_345,
            1 << 20,
            (1 << 20) + 1,
            987_654_321,
            u64::MAX,
        ] {
            let p = FeistelPermutation::new(n, [1, 2]);
            assert!(p.domain() >= n as u128);
            let waste = (p.domain() - n as u128) as u64;
            assert!(waste < p.a, "n={n}: domain {}", p.domain());
            assert!((waste as f64) <= (2.0 * n as f64).sqrt(), "n={n}");
        }
        // Positions near the top of a 64-bit task still map into range.
        let p = FeistelPermutation::new(u64::MAX, [3, 4]);
        for x in [0, 1, u64::MAX - 1, u64::MAX / 3] {
            assert!(p.apply(x) < u64::MAX);
        }
    }

    /// The image of a fixed position is uniform over keys (chi-square, 10 cells).
    #[test]
    fn images_are_uniform_over_keys() {
        let n = 1000u64;
        let keys = 100_000u64;
        for position in [0u64, 1, 999] {
            let mut cells = [0f64; 10];
            for key in 0..keys {
                let p = FeistelPermutation::new(n, [key, key.wrapping_mul(0x9E37_79B9)]);
                cells[(p.apply(position) / 100) as usize] += 1.0;
            }
            let expected = keys as f64 / 10.0;
            let chi2: f64 = cells
                .iter()
                .map(|c| (c - expected).powi(2) / expected)
                .sum();
            // 9 degrees of freedom: P(chi2 > 27.9) = 0.001.
            assert!(
                chi2 < 27.9,
                "position {position}: chi2 {chi2}, cells {cells:?}"
            );
        }
    }

    #[test]
    fn keys_give_different_orders() {
        let a: Vec<u64> = (0..50)
            .map(|i| FeistelPermutation::new(50, [1, 2]).apply(i))
            .collect();
        let b: Vec<u64> = (0..50)
            .map(|i| FeistelPermutation::new(50, [1, 3]).apply(i))
            .collect();
        assert_ne!(a, b);
        // Not the identity, and no long runs of consecutive outputs.
        let runs = a.windows(2).filter(|w| w[1] == w[0] + 1).count();
        assert!(runs < 10, "{a:?}");
    }
}

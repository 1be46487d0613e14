//! Keyed pseudo-random permutations of `0..n` in O(1) memory: a balanced Feistel network on the
//! smallest even number of bits covering n, with cycle-walking back into range (the construction
//! behind grain's index_shuffle). The domain is < 4n, so a lookup walks fewer than 4 times on
//! average.

const ROUNDS: usize = 4;

#[derive(Clone, Debug)]
pub struct FeistelPermutation {
    n: u64,
    half_bits: u32,
    mask: u64,
    keys: [u64; ROUNDS],
}

#[inline(always)]
fn round_function(x: u64, key: u64, half_bits: u32) -> u64 {
    // The top bits of a product with an odd constant depend on every bit of the (keyed) input:
    // one multiply per round keeps a lookup near 20 ns while staying a bijection by construction.
    ((x ^ key)
        .wrapping_add(key >> 32)
        .wrapping_mul(0x9E37_79B9_7F4A_7C15))
        >> (64 - half_bits)
}

impl FeistelPermutation {
    /// A permutation of `0..n` chosen by `key` (128 bits).
    pub fn new(n: u64, key: [u64; 2]) -> Self {
        let bits = if n <= 1 {
            2
        } else {
            (64 - (n - 1).leading_zeros()).max(2)
        };
        let half_bits = bits.div_ceil(2);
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
            half_bits,
            mask: (1u64 << half_bits) - 1,
            keys,
        }
    }

    #[inline(always)]
    fn encrypt(&self, x: u64) -> u64 {
        let mut left = x >> self.half_bits;
        let mut right = x & self.mask;
        for &k in &self.keys {
            let next = left ^ round_function(right, k, self.half_bits);
            left = right;
            right = next;
        }
        (left << self.half_bits) | right
    }

    /// The image of `position` (< n).
    #[inline]
    pub fn apply(&self, position: u64) -> u64 {
        debug_assert!(position < self.n);
        let mut x = position;
        loop {
            x = self.encrypt(x);
            if x < self.n {
                return x;
            }
        }
    }

    pub fn len(&self) -> u64 {
        self.n
    }

    pub fn is_empty(&self) -> bool {
        self.n == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn is_a_permutation_for_many_sizes() {
        for n in [1u64, 2, 3, 4, 5, 7, 16, 17, 100, 1000, 4097, 65_537] {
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

//! Vose's alias method with an exact integer build.
//!
//! Each of the m columns holds 2^64 units of probability mass. Weights are turned into integer
//! masses q_i that sum to exactly m * 2^64 (compensated sum, proportional correction of the
//! rounding deficit), and the Vose pairing then runs in exact u128 arithmetic, so the table's
//! implied probabilities equal q_i / (m 2^64): within a few ulp of the input, at any m.
//!
//! A draw takes one u64: its 64x64->128 product with m gives the column (high half) and an
//! independent-looking fraction (low half) that is compared against the column's threshold.

use crate::error::{validate_weights, Result};

const ONE: u128 = 1u128 << 64;

/// Largest supported number of outcomes (column indices are u32).
pub const MAX_OUTCOMES: usize = u32::MAX as usize;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(C)]
struct Column {
    /// Keep the column's own outcome when the fraction is below this.
    threshold: u64,
    own: u32,
    alias: u32,
}

/// A borrowed alias table; see [`AliasTable::view`].
#[derive(Clone, Copy, Debug)]
pub struct AliasView<'a> {
    columns: &'a [Column],
}

impl AliasView<'_> {
    /// The columns as (pointer to pairs of u64: threshold, own | alias << 32; column count),
    /// for vector kernels.
    #[inline(always)]
    pub(crate) fn raw(&self) -> (*const u64, u64) {
        (
            self.columns.as_ptr() as *const u64,
            self.columns.len() as u64,
        )
    }

    /// The outcome for one uniform u64 (see [`AliasTable::draw`]).
    #[inline(always)]
    pub fn draw(&self, x: u64) -> u32 {
        let product = (x as u128) * (self.columns.len() as u128);
        // SAFETY: product >> 64 = floor(x * len / 2^64) < len.
        let column = unsafe { self.columns.get_unchecked((product >> 64) as usize) };
        if (product as u64) < column.threshold {
            column.own
        } else {
            column.alias
        }
    }
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct AliasTable {
    columns: Vec<Column>,
}

/// Neumaier's compensated sum.
pub fn compensated_sum(values: &[f64]) -> f64 {
    let mut sum = 0.0f64;
    let mut compensation = 0.0f64;
    for &v in values {
        let t = sum + v;
        if sum.abs() >= v.abs() {
            compensation += (sum - t) + v;
        } else {
            compensation += (v - t) + sum;
        }
        sum = t;
    }
    sum + compensation
}

impl AliasTable {
    /// Builds a table from non-negative weights (need not be normalised).
    pub fn new(weights: &[f64]) -> Result<Self> {
        Self::new_named("weights", weights)
    }

    /// As [`AliasTable::new`], naming the argument in error messages.
    pub fn new_named(field: &str, weights: &[f64]) -> Result<Self> {
        validate_weights(field, weights, MAX_OUTCOMES)?;
        let masses = integer_masses(weights);
        Ok(Self {
            columns: vose(&masses),
        })
    }

    pub fn len(&self) -> usize {
        self.columns.len()
    }

    pub fn is_empty(&self) -> bool {
        self.columns.is_empty()
    }

    /// The outcome for one uniform u64.
    #[inline(always)]
    pub fn draw(&self, x: u64) -> u32 {
        self.view().draw(x)
    }

    /// The columns as a plain slice, for hot loops that keep it in registers.
    #[inline(always)]
    pub fn view(&self) -> AliasView<'_> {
        AliasView {
            columns: &self.columns,
        }
    }

    /// The exact probabilities the table realises (for tests and reports).
    pub fn probabilities(&self) -> Vec<f64> {
        let m = self.columns.len();
        let mut mass = vec![0u128; m];
        for c in &self.columns {
            mass[c.own as usize] += c.threshold as u128;
            mass[c.alias as usize] += ONE - c.threshold as u128;
        }
        let total = (m as f64) * (ONE as f64);
        mass.iter().map(|&q| q as f64 / total).collect()
    }

    /// Bytes held by the table.
    pub fn memory_bytes(&self) -> usize {
        self.columns.len() * std::mem::size_of::<Column>()
    }
}

/// Integer masses summing to exactly m * 2^64, proportional to `weights`.
fn integer_masses(weights: &[f64]) -> Vec<u128> {
    let m = weights.len();
    let total = compensated_sum(weights);
    let scale = (m as f64) * (ONE as f64) / total;
    let mut masses: Vec<u128> = weights
        .iter()
        .map(|&w| {
            // w / total * m in columns, then 2^64 units per column; f64 -> u128 saturates.
            let q = w * scale;
            if q.is_finite() {
                q as u128
            } else {
                0
            }
        })
        .collect();
    let target = (m as u128) * ONE;
    let sum: u128 = masses.iter().sum();
    // The float rounding leaves a deficit (or surplus) of at most a few ulp per entry. Spread it
    // in proportion to the masses so no single entry absorbs everyone's error.
    if sum != target && sum > 0 {
        let (deficit, add) = if sum < target {
            (target - sum, true)
        } else {
            (sum - target, false)
        };
        let mut moved: u128 = 0;
        for q in masses.iter_mut() {
            let share = mul_div(deficit, *q, sum);
            if add {
                *q += share;
            } else {
                *q -= share.min(*q);
            }
            moved += share;
        }
        // What integer division left over (< m units) goes to the largest entry.
        let rest = deficit - moved.min(deficit);
        let largest = (0..m).max_by_key(|&i| masses[i]).unwrap_or(0);
        if add {
            masses[largest] += rest;
        } else {
            masses[largest] -= rest.min(masses[largest]);
        }
    }
    masses
}

/// floor(a * b / c) without overflow for a < 2^64 * m and b <= 2^96 (split the product).
fn mul_div(a: u128, b: u128, c: u128) -> u128 {
    match a.checked_mul(b) {
        Some(p) => p / c,
        None => {
            // a is a small deficit in practice; fall back to float for the pathological case.
            ((a as f64) * (b as f64) / (c as f64)) as u128
        }
    }
}

fn vose(masses: &[u128]) -> Vec<Column> {
    let m = masses.len();
    let mut columns: Vec<Column> = (0..m)
        .map(|i| Column {
            threshold: u64::MAX,
            own: i as u32,
            alias: i as u32,
        })
        .collect();
    let mut remaining = masses.to_vec();
    let mut small: Vec<u32> = Vec::with_capacity(m);
    let mut large: Vec<u32> = Vec::with_capacity(m);
    for (i, &q) in masses.iter().enumerate() {
        if q < ONE {
            small.push(i as u32);
        } else {
            large.push(i as u32);
        }
    }
    while let (Some(&s), Some(&l)) = (small.last(), large.last()) {
        small.pop();
        let qs = remaining[s as usize];
        columns[s as usize] = Column {
            threshold: qs as u64,
            own: s,
            alias: l,
        };
        let ql = &mut remaining[l as usize];
        *ql -= ONE - qs;
        if *ql < ONE {
            large.pop();
            small.push(l);
        }
    }
    // With exact masses every leftover column holds exactly 2^64 units: it keeps its own outcome.
    // (A leftover small column can only appear if the masses did not sum to m * 2^64.)
    for &i in large.iter().chain(small.iter()) {
        columns[i as usize] = Column {
            threshold: u64::MAX,
            own: i,
            alias: i,
        };
    }
    columns
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::SampleError;
    use crate::rng::{stream, CounterRng};

    fn max_relative_error(weights: &[f64]) -> f64 {
        let table = AliasTable::new(weights).unwrap();
        let total = compensated_sum(weights);
        table
            .probabilities()
            .iter()
            .zip(weights)
            .filter(|(_, &w)| w > 0.0)
            .map(|(&p, &w)| ((p - w / total) / (w / total)).abs())
            .fold(0.0, f64::max)
    }

    #[test]
    fn exact_for_a_million_weights() {
        let rng = CounterRng::new(3);
        let weights: Vec<f64> = (0..1_000_000u64)
            .map(|i| {
                let u = crate::rng::unit_f64(rng.value(stream::USER, i));
                // Spread over 4 orders of magnitude.
                10f64.powf(4.0 * u)
            })
            .collect();
        let err = max_relative_error(&weights);
        assert!(err < 1e-12, "max relative error {err}");
    }

    /// The resolution is one unit of the m * 2^64 total (the draw resolves no finer): an
    /// outcome of probability 1e-12 is off by at most a few units, not by a relative 1e-12.
    #[test]
    fn absolute_error_is_a_few_units_for_extreme_skew() {
        let weights = [1e12, 1.0, 1.0];
        let table = AliasTable::new(&weights).unwrap();
        let unit = 1.0 / (3.0 * ONE as f64);
        for (p, w) in table.probabilities().iter().zip(weights) {
            let exact = w / (1e12 + 2.0);
            assert!(
                (p - exact).abs() <= 4.0 * unit + exact * 1e-15,
                "{p} vs {exact}"
            );
        }
    }

    #[test]
    fn exact_for_skewed_small_tables() {
        assert!(max_relative_error(&[1e6, 1.0, 1.0]) < 1e-12);
        assert!(max_relative_error(&[3.0, 50.0, 50.0, 0.0]) < 1e-14);
        assert!(max_relative_error(&[1.0]) == 0.0);
    }

    #[test]
    fn zero_weight_is_never_drawn() {
        let table = AliasTable::new(&[0.0, 5.0, 0.0, 1.0]).unwrap();
        assert_eq!(table.probabilities()[0], 0.0);
        assert_eq!(table.probabilities()[2], 0.0);
        let rng = CounterRng::new(9);
        for g in 0..200_000 {
            let k = table.draw(rng.value(stream::USER, g));
            assert!(k == 1 || k == 3);
        }
        // Extremes of the u64 range too.
        for x in [0u64, 1, u64::MAX, u64::MAX - 1, 1 << 63] {
            let k = table.draw(x);
            assert!(k == 1 || k == 3, "x={x} drew {k}");
        }
    }

    #[test]
    fn errors_are_typed() {
        assert!(matches!(
            AliasTable::new(&[]),
            Err(SampleError::Empty { .. })
        ));
        assert!(matches!(
            AliasTable::new(&[1.0, f64::NAN]),
            Err(SampleError::NanWeight { index: 1, .. })
        ));
        assert!(matches!(
            AliasTable::new(&[1.0, -2.0]),
            Err(SampleError::NegativeWeight { index: 1, .. })
        ));
        assert!(matches!(
            AliasTable::new(&[f64::INFINITY]),
            Err(SampleError::InfiniteWeight { index: 0, .. })
        ));
        assert!(matches!(
            AliasTable::new(&[0.0, 0.0]),
            Err(SampleError::ZeroSum { len: 2, .. })
        ));
    }

    #[test]
    fn chi_square_goodness_of_fit() {
        let weights = [1.0, 2.0, 3.0, 4.0, 10.0, 0.5];
        let table = AliasTable::new(&weights).unwrap();
        let rng = CounterRng::new(11);
        let n = 1_000_000u64;
        let mut counts = [0f64; 6];
        for g in 0..n {
            counts[table.draw(rng.value(stream::USER, g)) as usize] += 1.0;
        }
        let total: f64 = weights.iter().sum();
        let chi2: f64 = weights
            .iter()
            .zip(counts)
            .map(|(&w, c)| {
                let e = w / total * n as f64;
                (c - e) * (c - e) / e
            })
            .sum();
        // 5 degrees of freedom: P(chi2 > 20.5) = 0.001.
        assert!(chi2 < 20.5, "chi2 = {chi2}, counts {counts:?}");
    }
}

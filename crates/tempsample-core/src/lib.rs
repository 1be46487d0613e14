//! tempsample-core: the pure-Rust engine behind tempsample_rs (no Python dependency).
//!
//! - [`rng`]: a counter-based RNG (keyed SplitMix64): every random value is a pure function of
//!   (seed, purpose, counter), so sample streams can be resumed and split without state.
//! - [`alias`]: Vose alias tables for O(1) draws from a discrete distribution.
//! - [`schedule`] and [`mixture`]: the temperature policy p_i ∝ (w_i n_i)^(1/tau(t)) and friends.
//! - [`sampler`]: the global index stream over an episode table, with and without replacement.
//! - [`partition`]: splitting global batches over ranks and DataLoader workers.
//! - [`store`]: the sharded safetensors trajectory store (writer, mmap reader, window gather).

pub mod alias;
pub mod episodes;
pub mod error;
pub mod huge_pages;
mod lookup;
pub mod mixture;
pub mod parallel;
pub mod partition;
pub mod permutation;
pub mod rng;
pub mod sampler;
pub mod schedule;
pub mod simd;
pub mod store;

pub use error::{Result, SampleError};

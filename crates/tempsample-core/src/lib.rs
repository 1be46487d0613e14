//! tempsample-core: the pure-Rust engine behind tempsample_rs (no Python dependency).
//!
//! - [`rng`]: a counter-based RNG (keyed SplitMix64): every random value is a pure function of
//!   (seed, purpose, counter), so sample streams can be resumed and split without state.
//! - [`alias`]: Vose alias tables for O(1) draws from a discrete distribution.
//! - [`schedule`] and [`mixture`]: the temperature policy p_i ∝ (w_i n_i)^(1/tau(t)) and friends.
//! - [`sampler`]: the global index stream over an episode table, with and without replacement.
//! - [`locality`]: shard-local frame order (windows of blocks that never cross a shard).
//! - [`simd`]: AVX-512 versions of the sampler's hot loops (chosen at run time, bit-identical).
//! - [`partition`]: splitting global batches over ranks and DataLoader workers.
//! - [`resize`]: antialiased bilinear image resizing (Pillow's BILINEAR), uint8, GIL-free.
//! - [`store`]: the sharded safetensors trajectory store (writer, mmap reader, window gather).

// The vector kernels' plumbing (simd.rs and the tables it reads) is compiled everywhere but only
// called on x86-64.
#![cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]

pub mod alias;
pub mod episodes;
pub mod error;
pub mod huge_pages;
pub mod locality;
mod lookup;
pub mod mixture;
pub mod parallel;
pub mod partition;
pub mod permutation;
pub mod resize;
pub mod rng;
pub mod sampler;
pub mod schedule;
pub mod simd;
pub mod store;

pub use error::{Result, SampleError};

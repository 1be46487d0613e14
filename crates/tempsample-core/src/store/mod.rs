//! The sharded trajectory store: a directory with `manifest.json`, a binary episode table and
//! safetensors shards (format: `docs/store-format.md`).
//!
//! - [`StoreWriter`] appends episodes and commits atomically (manifest last).
//! - [`Store`] opens with cheap checks, mmaps the shards and gathers rows and windows.
//! - [`Store::verify_path`] runs the full checks, checksums included.

mod dtype;
mod error;
mod fsutil;
mod gather;
mod manifest;
mod reader;
mod safetensors;
mod table;
mod writer;

pub use dtype::DType;
pub use error::{Result, StoreError};
pub use gather::{FeatureRequest, GatherMeta, PARALLEL_MIN_BYTES};
pub use manifest::{
    shard_file_name, EpisodeTableEntry, Feature, Manifest, Schema, ShardEntry, Task, Totals,
    EPISODES_FILE, FORMAT_NAME, FORMAT_VERSION, LOCK_FILE, MANIFEST_FILE, SHARDS_DIR,
};
pub use reader::{Advice, Store};
pub use table::Episode;
pub use writer::{EpisodeData, StoreWriter, WriterOptions};

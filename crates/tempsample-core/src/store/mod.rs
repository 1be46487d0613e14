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
mod image;
mod manifest;
mod reader;
mod safetensors;
mod stats;
mod table;
mod writer;

pub use dtype::DType;
pub use error::{Result, StoreError};
pub use fsutil::hash_file as xxh3_file;
pub use gather::{FeatureRequest, GatherMeta, PARALLEL_MIN_BYTES};
pub use image::{
    read_header as read_image_header, vector_path as image_vector_path, ImageEncoding, ImageHeader,
    ImageSpec, MAX_IMAGE_SIDE,
};
pub use manifest::{
    check_relative_path, shard_file_name, EpisodeTableEntry, Feature, Manifest, Schema, ShardEntry,
    StatsEntry, Task, Totals, EPISODES_FILE, FORMAT_NAME, FORMAT_VERSION, IMAGE_OFFSETS_SUFFIX,
    LOCK_FILE, MANIFEST_FILE, MAX_MANIFEST_BYTES, READ_VERSIONS, SHARDS_DIR, TABLE_VERSION,
};
pub use reader::{Advice, Store};
pub use safetensors::MAX_HEADER_BYTES;
pub use stats::{
    f16_to_f64, image_stats_frames, stats_shape, Moments, StatsAccumulator, MAX_STATS_BYTES,
    MAX_TASK_STATS_ELEMENTS, STATS_FILE, STATS_FORMAT, STATS_VERSION,
};
pub use table::Episode;
pub use writer::{EncodedFrames, EpisodeData, StoreWriter, WriterOptions};

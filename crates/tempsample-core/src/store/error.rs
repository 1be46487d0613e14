//! The store's error type: one variant per failure, each naming the file, field and value.

use std::io;
use std::path::PathBuf;

/// Everything that can go wrong while writing, opening, verifying or gathering from a store.
///
/// The Python binding maps each variant to one class of `tempsample_rs.errors`.
#[non_exhaustive]
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// The store directory, its manifest, or a file it lists does not exist.
    #[error("{path}: {what} not found")]
    NotFound { path: PathBuf, what: String },

    /// A directory without `manifest.json` that holds what a writer leaves behind.
    #[error("{path}: not a committed store (no manifest.json): {detail}")]
    Incomplete { path: PathBuf, detail: String },

    /// A writer was pointed at a path that already holds a store or other files.
    #[error("{path}: {reason}")]
    Exists { path: PathBuf, reason: String },

    /// Another writer holds the lock on this path.
    #[error(
        "{path}: another writer holds the lock {lock} (pid {pid}); a store can have one writer"
    )]
    Locked {
        path: PathBuf,
        lock: PathBuf,
        pid: String,
    },

    /// An operating-system error on a file.
    #[error("{path}: cannot {op}: {source}")]
    Io {
        path: PathBuf,
        op: &'static str,
        #[source]
        source: io::Error,
    },

    /// The manifest names another format or a version this library does not read.
    #[error("{path}: {field} is {found:?}, this library reads {expected:?}")]
    UnsupportedFormat {
        path: PathBuf,
        field: &'static str,
        found: String,
        expected: String,
    },

    /// A manifest or episode-table file that cannot be parsed or is inconsistent with itself.
    #[error("{path}: {reason}")]
    BadManifest { path: PathBuf, reason: String },

    /// A file whose size differs from what the manifest records (truncated or appended to).
    #[error("{path}: size is {actual} bytes, manifest says {expected} (truncated or modified?)")]
    SizeMismatch {
        path: PathBuf,
        expected: u64,
        actual: u64,
    },

    /// A safetensors shard header that is malformed or disagrees with the manifest.
    #[error("{path}: bad safetensors header: {reason}")]
    BadShardHeader { path: PathBuf, reason: String },

    /// An episode-table entry that points outside its shard or disagrees with the totals.
    #[error("{path}: {reason}")]
    BadEpisodeTable { path: PathBuf, reason: String },

    /// A lazily opened store (a local cache of a remote store) whose shard file is not there.
    #[error("{path}: shard {shard} is not present (a lazily opened store maps shards on demand; fetch the file first)")]
    ShardNotPresent { path: PathBuf, shard: usize },

    /// A path the store lists that is a FIFO, device, socket or directory: opening a FIFO
    /// would block forever, so it is refused before anything reads from it.
    #[error("{path}: is a {kind}, not a regular file")]
    NotRegularFile { path: PathBuf, kind: &'static str },

    /// A file (or a count it declares) larger than the reader's limit or than the memory it
    /// could allocate.
    #[error("{path}: {what} is {size} bytes, more than {limit}")]
    TooLarge {
        path: PathBuf,
        what: &'static str,
        size: u64,
        limit: String,
    },

    /// A file whose xxh3-64 checksum differs from the manifest.
    #[error(
        "{path}: xxh3-64 checksum is {actual:016x}, manifest says {expected:016x} (data corrupted)"
    )]
    ChecksumMismatch {
        path: PathBuf,
        expected: u64,
        actual: u64,
    },

    /// A feature declaration that cannot be stored (unknown dtype, bad shape, duplicate name).
    #[error("feature {feature:?}: {reason}")]
    InvalidSchema { feature: String, reason: String },

    /// Episode data that does not match the declared schema.
    #[error("episode {episode}{task}: feature {feature:?}: {reason}")]
    Schema {
        episode: u64,
        task: String,
        feature: String,
        reason: String,
    },

    /// A feature name that the store does not hold.
    #[error("unknown feature {name:?}; the store has: {}", available.join(", "))]
    UnknownFeature {
        name: String,
        available: Vec<String>,
    },

    /// A global frame id outside `[0, num_frames)`.
    #[error("index[{position}] = {index} is out of range for a store of {num_frames} frames (valid: 0 <= index < {num_frames})")]
    IndexOutOfRange {
        position: usize,
        index: i64,
        num_frames: u64,
    },

    /// An argument with a wrong value, shape or length.
    #[error("{name}: {reason}")]
    InvalidArgument { name: String, reason: String },

    /// A writer committed without any episode.
    #[error("{path}: no episodes were added; a store needs at least one (pass allow_empty=True to write an empty store)")]
    Empty { path: PathBuf },

    /// A stored image that does not decode (corrupt, truncated) or whose decoded shape is
    /// not the declared one.
    #[error("{path}: image feature {feature:?}, frame {frame} of episode {episode} (index {index}): {reason}")]
    ImageDecode {
        path: PathBuf,
        feature: String,
        episode: u64,
        frame: u64,
        index: u64,
        reason: String,
    },

    /// The writer was already committed or aborted.
    #[error("{path}: the writer is already {state}")]
    Closed { path: PathBuf, state: &'static str },
}

impl StoreError {
    pub(crate) fn io(path: impl Into<PathBuf>, op: &'static str, source: io::Error) -> Self {
        let path = path.into();
        if source.kind() == io::ErrorKind::NotFound && op.starts_with("open") {
            return StoreError::NotFound {
                path,
                what: "file".into(),
            };
        }
        StoreError::Io { path, op, source }
    }

    pub(crate) fn arg(name: impl Into<String>, reason: impl Into<String>) -> Self {
        StoreError::InvalidArgument {
            name: name.into(),
            reason: reason.into(),
        }
    }
}

pub type Result<T, E = StoreError> = std::result::Result<T, E>;

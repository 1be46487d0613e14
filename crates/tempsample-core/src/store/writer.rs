//! Writing a store: episodes are appended to an in-memory shard buffer that is flushed to a
//! safetensors file whenever it reaches `shard_bytes`; the manifest is written last.

use std::collections::HashMap;
use std::fs;
use std::path::{Path, PathBuf};

use super::dtype::DType;
use super::error::{Result, StoreError};
use super::fsutil::{fsync_dir, tmp_path, write_atomic, WriterLock};
use super::manifest::{
    shard_file_name, EpisodeTableEntry, Manifest, Schema, ShardEntry, StatsEntry, Task, Totals,
    EPISODES_FILE, FORMAT_NAME, FORMAT_VERSION, LOCK_FILE, MANIFEST_FILE, SHARDS_DIR,
};
use super::safetensors::{encode_header, layout_order};
use super::stats::{StatsAccumulator, STATS_FILE};
use super::table::{self, Episode};

/// Writer settings; see [`StoreWriter::create`].
#[derive(Clone, Debug)]
pub struct WriterOptions {
    /// Target shard size: a shard is closed once its buffer holds this many bytes. An episode
    /// is never split, so a shard can exceed it by one episode.
    pub shard_bytes: u64,
    /// Store NaN / infinity in float features instead of rejecting the episode.
    pub allow_nan: bool,
    /// Replace a store (or an uncommitted writer's leftovers) at the path.
    pub overwrite: bool,
    /// Let `commit` write a store with zero episodes.
    pub allow_empty: bool,
    /// fsync files and directories (turn off only for scratch data).
    pub fsync: bool,
    /// Compute per-feature statistics while writing and store them as `stats.json`.
    pub stats: bool,
}

impl Default for WriterOptions {
    fn default() -> Self {
        WriterOptions {
            shard_bytes: 256 << 20,
            allow_nan: false,
            overwrite: false,
            allow_empty: false,
            fsync: true,
            stats: true,
        }
    }
}

/// One feature's frames for `add_episode`: raw little-endian bytes of a C-contiguous array.
#[derive(Clone, Copy, Debug)]
pub struct EpisodeData<'a> {
    pub name: &'a str,
    pub dtype: DType,
    /// Full array shape, `[T, *feature_shape]`.
    pub shape: &'a [u64],
    pub bytes: &'a [u8],
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum State {
    Open,
    Committed,
    Aborted,
}

/// Writes one store directory. Not thread-safe by itself; the binding wraps it in a mutex.
pub struct StoreWriter {
    root: PathBuf,
    schema: Schema,
    opts: WriterOptions,
    lock: Option<WriterLock>,
    created_root: bool,
    tasks: Vec<Task>,
    task_ids: HashMap<String, u32>,
    episodes: Vec<Episode>,
    shards: Vec<ShardEntry>,
    bufs: Vec<Vec<u8>>,
    buf_frames: u64,
    total_frames: u64,
    stats: Option<StatsAccumulator>,
    state: State,
}

/// Files a writer may leave in its directory; anything else means the path is not ours.
/// Files an importer writes beside the manifest (before it, inside the commit): a writer
/// replacing a store with `overwrite` removes them with the rest, after checking that the
/// directory holds nothing else.
const SIDECAR_FILES: [&str; 4] = [
    "sources.json",
    "sources.json.tmp",
    "source_episodes.npy",
    "source_episodes.npy.tmp",
];

fn is_store_file(name: &str) -> bool {
    SIDECAR_FILES.contains(&name)
        || matches!(
            name,
            MANIFEST_FILE
                | "manifest.json.tmp"
                | EPISODES_FILE
                | "episodes.bin.tmp"
                | STATS_FILE
                | "stats.json.tmp"
                | LOCK_FILE
                | SHARDS_DIR
        )
}

fn is_shard_file(name: &str) -> bool {
    name.starts_with("shard-")
        && (name.ends_with(".safetensors") || name.ends_with(".safetensors.tmp"))
}

impl StoreWriter {
    /// Creates `root` (and parents), takes the writer lock and checks that the path is free.
    ///
    /// Fails with [`StoreError::Exists`] when the path holds a store (unless `overwrite`), an
    /// uncommitted writer's files (unless `overwrite`) or anything else, and with
    /// [`StoreError::Locked`] while another writer works on it.
    pub fn create(
        root: impl AsRef<Path>,
        schema: Schema,
        opts: WriterOptions,
    ) -> Result<StoreWriter> {
        let root = root.as_ref().to_path_buf();
        if opts.shard_bytes == 0 {
            return Err(StoreError::arg("shard_bytes", "must be > 0"));
        }
        if root.exists() && !root.is_dir() {
            return Err(StoreError::Exists {
                path: root,
                reason: "exists and is not a directory".into(),
            });
        }
        let manifest = root.join(MANIFEST_FILE);
        // A committed store is final: refuse before creating anything inside it.
        if manifest.exists() && !opts.overwrite {
            return Err(StoreError::Exists {
                path: root,
                reason: "already holds a store (manifest.json); pass overwrite=True to replace it"
                    .into(),
            });
        }
        let created_root = !root.exists();
        fs::create_dir_all(&root).map_err(|e| StoreError::io(&root, "create directory", e))?;
        let lock = WriterLock::acquire(&root, &root.join(LOCK_FILE))?;
        let stats = opts.stats.then(|| StatsAccumulator::new(&schema));
        let mut w = StoreWriter {
            root,
            stats,
            bufs: vec![Vec::new(); schema.0.len()],
            schema,
            opts,
            lock: Some(lock),
            created_root,
            tasks: Vec::new(),
            task_ids: HashMap::new(),
            episodes: Vec::new(),
            shards: Vec::new(),
            buf_frames: 0,
            total_frames: 0,
            state: State::Open,
        };
        if let Err(e) = w.claim_directory() {
            // Whatever is in the directory is not ours: leave it exactly as it was.
            w.state = State::Aborted;
            return Err(e);
        }
        Ok(w)
    }

    /// With the lock held: make sure the directory holds nothing but our own files.
    fn claim_directory(&mut self) -> Result<()> {
        let root = self.root.clone();
        let manifest = root.join(MANIFEST_FILE);
        let committed = manifest.exists();
        if committed && !self.opts.overwrite {
            return Err(StoreError::Exists {
                path: root,
                reason: "already holds a store (manifest.json); pass overwrite=True to replace it"
                    .into(),
            });
        }
        let mut leftovers = Vec::new();
        for entry in fs::read_dir(&root).map_err(|e| StoreError::io(&root, "list directory", e))? {
            let entry = entry.map_err(|e| StoreError::io(&root, "list directory", e))?;
            let name = entry.file_name().to_string_lossy().into_owned();
            if !is_store_file(&name) {
                return Err(StoreError::Exists {
                    path: root,
                    reason: format!(
                        "is not empty and does not look like a store (found {name:?}); \
                         refusing to write into it"
                    ),
                });
            }
            if name == SHARDS_DIR {
                let dir = entry.path();
                for e in
                    fs::read_dir(&dir).map_err(|e| StoreError::io(&dir, "list directory", e))?
                {
                    let e = e.map_err(|e| StoreError::io(&dir, "list directory", e))?;
                    let n = e.file_name().to_string_lossy().into_owned();
                    if !is_shard_file(&n) {
                        return Err(StoreError::Exists {
                            path: root,
                            reason: format!("{SHARDS_DIR}/ holds {n:?}, which is not a shard; refusing to write"),
                        });
                    }
                    leftovers.push(e.path());
                }
            } else if name != LOCK_FILE {
                leftovers.push(entry.path());
            }
        }
        // Only now, with no foreign file found, retire the old store: manifest first, so from
        // here on it no longer opens as valid.
        if committed {
            fs::remove_file(&manifest).map_err(|e| StoreError::io(&manifest, "remove", e))?;
            if self.opts.fsync {
                fsync_dir(&root)?;
            }
            leftovers.retain(|p| p != &manifest);
        }
        if !leftovers.is_empty() {
            if !self.opts.overwrite {
                return Err(StoreError::Exists {
                    path: root,
                    reason: format!(
                        "holds an incomplete store ({} files, no manifest.json) left by a writer \
                         that did not commit; pass overwrite=True to replace it",
                        leftovers.len()
                    ),
                });
            }
            for p in leftovers {
                fs::remove_file(&p).map_err(|e| StoreError::io(&p, "remove", e))?;
            }
        }
        let shards = root.join(SHARDS_DIR);
        fs::create_dir_all(&shards).map_err(|e| StoreError::io(&shards, "create directory", e))?;
        Ok(())
    }

    pub fn path(&self) -> &Path {
        &self.root
    }

    pub fn schema(&self) -> &Schema {
        &self.schema
    }

    pub fn num_episodes(&self) -> u64 {
        self.episodes.len() as u64
    }

    pub fn num_frames(&self) -> u64 {
        self.total_frames
    }

    fn check_open(&self) -> Result<()> {
        match self.state {
            State::Open => Ok(()),
            State::Committed => Err(StoreError::Closed {
                path: self.root.clone(),
                state: "committed",
            }),
            State::Aborted => Err(StoreError::Closed {
                path: self.root.clone(),
                state: "aborted",
            }),
        }
    }

    /// Validates one episode against the schema and appends it; returns its `episode_index`.
    ///
    /// Nothing is written when validation fails, so the caller may skip the episode and go on.
    pub fn add_episode(
        &mut self,
        task: &str,
        instruction: Option<&str>,
        data: &[EpisodeData<'_>],
    ) -> Result<u64> {
        self.check_open()?;
        let episode = self.episodes.len() as u64;
        let ordered = self.validate(episode, task, data)?;
        let frames = ordered[0].shape[0];

        let task_id = match self.task_ids.get(task) {
            Some(&id) => {
                let known = &mut self.tasks[id as usize].instruction;
                match (known.as_deref(), instruction) {
                    (Some(a), Some(b)) if a != b => {
                        return Err(StoreError::arg(
                            "instruction",
                            format!(
                                "episode {episode}: task {task:?} already has instruction {a:?}, got {b:?} \
                                 (instructions are stored per task)"
                            ),
                        ))
                    }
                    (None, Some(b)) => *known = Some(b.to_string()),
                    _ => {}
                }
                id
            }
            None => {
                if task.is_empty() {
                    return Err(StoreError::arg(
                        "task",
                        format!("episode {episode}: task name is empty"),
                    ));
                }
                let id = u32::try_from(self.tasks.len())
                    .map_err(|_| StoreError::arg("task", "too many tasks"))?;
                self.tasks.push(Task {
                    name: task.to_string(),
                    instruction: instruction.map(str::to_string),
                });
                self.task_ids.insert(task.to_string(), id);
                id
            }
        };

        let moments = self.stats.as_ref().map(|acc| {
            let bytes: Vec<&[u8]> = ordered.iter().map(|d| d.bytes).collect();
            acc.episode(&self.schema, frames, &bytes)
        });
        let episode_bytes = frames * self.schema.frame_bytes();
        let buffered = self.buf_frames * self.schema.frame_bytes();
        if self.buf_frames > 0 && buffered + episode_bytes > self.opts.shard_bytes {
            self.flush_shard()?;
        }
        for (buf, d) in self.bufs.iter_mut().zip(&ordered) {
            buf.extend_from_slice(d.bytes);
        }
        let shard = u32::try_from(self.shards.len())
            .map_err(|_| StoreError::arg("shard_bytes", "too many shards"))?;
        self.episodes.push(Episode {
            task: task_id,
            shard,
            first_row: self.buf_frames,
            length: frames,
        });
        self.buf_frames += frames;
        self.total_frames += frames;
        if let (Some(acc), Some(m)) = (&mut self.stats, &moments) {
            acc.add(task_id, m);
        }
        if self.buf_frames * self.schema.frame_bytes() >= self.opts.shard_bytes {
            self.flush_shard()?;
        }
        Ok(episode)
    }

    /// Checks names, dtypes, shapes, lengths and finiteness; returns the data in schema order.
    fn validate<'a>(
        &self,
        episode: u64,
        task: &str,
        data: &[EpisodeData<'a>],
    ) -> Result<Vec<EpisodeData<'a>>> {
        let err = |feature: &str, reason: String| StoreError::Schema {
            episode,
            task: format!(" (task {task:?})"),
            feature: feature.to_string(),
            reason,
        };
        for (i, d) in data.iter().enumerate() {
            if self.schema.get(d.name).is_none() {
                return Err(err(
                    d.name,
                    format!(
                        "not in the store's schema (declared: {})",
                        self.schema.names().join(", ")
                    ),
                ));
            }
            if data[..i].iter().any(|o| o.name == d.name) {
                return Err(err(d.name, "given twice".into()));
            }
        }
        let mut ordered = Vec::with_capacity(self.schema.0.len());
        let mut frames: Option<(u64, &str)> = None;
        for f in &self.schema.0 {
            let Some(d) = data.iter().find(|d| d.name == f.name) else {
                let given: Vec<&str> = data.iter().map(|d| d.name).collect();
                return Err(err(
                    &f.name,
                    format!(
                        "missing from the episode data (given: {})",
                        given.join(", ")
                    ),
                ));
            };
            if d.dtype != f.dtype {
                return Err(err(
                    &f.name,
                    format!("dtype is {}, expected {}", d.dtype, f.dtype),
                ));
            }
            let mut expected = vec!["T".to_string()];
            expected.extend(f.shape.iter().map(u64::to_string));
            if d.shape.len() != f.shape.len() + 1 || d.shape[1..] != f.shape[..] {
                return Err(err(
                    &f.name,
                    format!(
                        "shape is {:?}, expected [{}] (T frames of shape {:?})",
                        d.shape,
                        expected.join(", "),
                        f.shape
                    ),
                ));
            }
            let t = d.shape[0];
            if t == 0 {
                return Err(err(
                    &f.name,
                    "episode has 0 frames; episodes must not be empty".into(),
                ));
            }
            match frames {
                Some((t0, first)) if t0 != t => {
                    return Err(err(
                        &f.name,
                        format!("has {t} frames but feature {first:?} has {t0}; all features need the same T"),
                    ))
                }
                None => frames = Some((t, &f.name)),
                _ => {}
            }
            if Some(d.bytes.len() as u64) != t.checked_mul(f.row_bytes()) {
                return Err(err(
                    &f.name,
                    format!(
                        "buffer holds {} bytes, shape {:?} of {} needs {}",
                        d.bytes.len(),
                        d.shape,
                        f.dtype,
                        t.saturating_mul(f.row_bytes())
                    ),
                ));
            }
            if f.dtype.is_float() && !self.opts.allow_nan {
                if let Some((i, value)) = f.dtype.first_non_finite(d.bytes) {
                    let per = f.elements().max(1);
                    return Err(err(
                        &f.name,
                        format!(
                            "value {value} at frame {}, element {} is not finite; pass allow_nan=True to store it",
                            i as u64 / per,
                            i as u64 % per
                        ),
                    ));
                }
            }
            ordered.push(*d);
        }
        Ok(ordered)
    }

    fn flush_shard(&mut self) -> Result<()> {
        if self.buf_frames == 0 {
            return Ok(());
        }
        let index = self.shards.len();
        let file = shard_file_name(index);
        let path = self.root.join(&file);
        let (header, _) = encode_header(&self.schema, self.buf_frames, index);
        let mut parts: Vec<&[u8]> = vec![&header];
        for i in layout_order(&self.schema) {
            parts.push(&self.bufs[i]);
        }
        let num_bytes = parts.iter().map(|p| p.len() as u64).sum();
        let xxh3_64 = write_atomic(&path, &parts, self.opts.fsync)?;
        self.shards.push(ShardEntry {
            file,
            num_frames: self.buf_frames,
            num_bytes,
            xxh3_64,
        });
        for b in &mut self.bufs {
            b.clear();
        }
        self.buf_frames = 0;
        Ok(())
    }

    /// Flushes the last shard, writes the episode table and then the manifest; returns the path.
    ///
    /// Until the manifest's rename the directory does not open as a store, so a crash at any
    /// point leaves nothing that looks valid.
    pub fn commit(&mut self) -> Result<PathBuf> {
        self.check_open()?;
        if self.episodes.is_empty() && !self.opts.allow_empty {
            return Err(StoreError::Empty {
                path: self.root.clone(),
            });
        }
        self.flush_shard()?;
        let fsync = self.opts.fsync;
        if fsync {
            fsync_dir(&self.root.join(SHARDS_DIR))?;
        }
        let table_bytes = table::encode(&self.episodes);
        let table_hash = write_atomic(&self.root.join(EPISODES_FILE), &[&table_bytes], fsync)?;
        // Before the manifest, which records its checksum: a crash leaves no valid store
        // without its statistics.
        let stats = match &self.stats {
            Some(acc) => {
                let mut text = serde_json::to_string(&acc.to_json(&self.schema, &self.tasks))
                    .expect("stats serialise");
                text.push('\n');
                let xxh3_64 = write_atomic(&self.root.join(STATS_FILE), &[text.as_bytes()], fsync)?;
                Some(StatsEntry {
                    file: STATS_FILE.into(),
                    num_bytes: text.len() as u64,
                    xxh3_64,
                })
            }
            None => None,
        };
        let manifest = Manifest {
            format: FORMAT_NAME.into(),
            version: FORMAT_VERSION,
            created_by: Some(format!("tempsample_rs {}", env!("CARGO_PKG_VERSION"))),
            features: self.schema.clone(),
            tasks: self.tasks.clone(),
            episodes: EpisodeTableEntry {
                file: EPISODES_FILE.into(),
                num_episodes: self.episodes.len() as u64,
                num_bytes: table_bytes.len() as u64,
                xxh3_64: table_hash,
            },
            totals: Totals {
                num_frames: self.total_frames,
                num_episodes: self.episodes.len() as u64,
                num_tasks: self.tasks.len() as u64,
                num_shards: self.shards.len() as u64,
                num_bytes: self.shards.iter().map(|s| s.num_bytes).sum(),
            },
            shards: std::mem::take(&mut self.shards),
            stats,
        };
        if fsync {
            fsync_dir(&self.root)?;
        }
        write_atomic(
            &self.root.join(MANIFEST_FILE),
            &[manifest.to_json_pretty().as_bytes()],
            fsync,
        )?;
        if fsync {
            fsync_dir(&self.root)?;
        }
        self.shards = manifest.shards;
        self.state = State::Committed;
        self.bufs = Vec::new();
        self.lock = None;
        Ok(self.root.clone())
    }

    /// Removes everything this writer wrote (and the directory if it created it).
    pub fn abort(&mut self) -> Result<()> {
        if self.state != State::Open {
            return Ok(());
        }
        self.state = State::Aborted;
        self.bufs = Vec::new();
        let mut files: Vec<PathBuf> = (0..=self.shards.len())
            .map(|i| self.root.join(shard_file_name(i)))
            .collect();
        files.push(self.root.join(EPISODES_FILE));
        files.push(self.root.join(STATS_FILE));
        let tmps: Vec<PathBuf> = files.iter().map(|p| tmp_path(p)).collect();
        files.extend(tmps);
        files.push(tmp_path(&self.root.join(MANIFEST_FILE)));
        for f in files {
            match fs::remove_file(&f) {
                Err(e) if e.kind() != std::io::ErrorKind::NotFound => {
                    return Err(StoreError::io(f, "remove", e));
                }
                _ => {}
            }
        }
        if self.created_root {
            let _ = fs::remove_dir(self.root.join(SHARDS_DIR));
            let _ = fs::remove_file(self.root.join(LOCK_FILE));
            let _ = fs::remove_dir(&self.root);
        }
        self.lock = None;
        Ok(())
    }
}

impl std::fmt::Debug for StoreWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StoreWriter")
            .field("root", &self.root)
            .field("episodes", &self.episodes.len())
            .field("state", &self.state)
            .finish()
    }
}

impl Drop for StoreWriter {
    /// A writer dropped without `commit` is aborted: its partial files could never be opened.
    fn drop(&mut self) {
        let _ = self.abort();
    }
}

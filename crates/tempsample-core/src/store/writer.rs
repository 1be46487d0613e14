//! Writing a store: episodes are appended to an in-memory shard buffer that is flushed to a
//! safetensors file whenever it reaches `shard_bytes`; the manifest is written last.
//!
//! Image features are buffered encoded: frames given as pixels are encoded here (JPEG at
//! `image_quality`, PNG lossless), frames given encoded are stored as they are after a check
//! of their headers.

use std::borrow::Cow;
use std::collections::HashMap;
use std::fs;
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use super::dtype::DType;
use super::error::{Result, StoreError};
use super::fsutil::{fsync_dir, tmp_path, write_atomic, WriterLock};
use super::image::ImageSpec;
use super::manifest::{
    shard_file_name, EpisodeTableEntry, Feature, Manifest, Schema, ShardEntry, StatsEntry, Task,
    Totals, EPISODES_FILE, FORMAT_NAME, FORMAT_VERSION, LOCK_FILE, MANIFEST_FILE, SHARDS_DIR,
};
use super::safetensors::{encode_header, shard_tensors, TensorRole};
use super::stats::{image_stats_frames, push_stats_pixels, StatsAccumulator, STATS_FILE};
use super::table::{self, Episode};
use crate::parallel as pool;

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
    /// JPEG quality (1..=100) for image frames the writer encodes.
    pub image_quality: u8,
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
            image_quality: 95,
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

/// One image feature's frames for `add_episode_with_images`, already encoded (JPEG or PNG
/// bytes, one per frame): stored as they are, after their headers are checked.
#[derive(Clone, Copy, Debug)]
pub struct EncodedFrames<'a> {
    pub name: &'a str,
    pub frames: &'a [&'a [u8]],
}

/// A feature's input after validation.
#[derive(Clone, Copy)]
enum Input<'a> {
    Array(EpisodeData<'a>),
    Encoded(EncodedFrames<'a>),
}

impl Input<'_> {
    fn frames(&self) -> u64 {
        match self {
            Input::Array(d) => d.shape[0],
            Input::Encoded(e) => e.frames.len() as u64,
        }
    }
}

/// Frames of one episode's image feature, encoded, ready to buffer.
struct ImageFrames<'a> {
    frames: Vec<Cow<'a, [u8]>>,
    /// Decoded pixels of the frames that enter the statistics (empty without statistics).
    stats_pixels: Vec<u8>,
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
    /// Per feature: rows (numeric) or encoded frames back to back (image).
    bufs: Vec<Vec<u8>>,
    /// Per image feature: where each buffered frame ends in its blob (empty otherwise).
    ends: Vec<Vec<u64>>,
    /// Bytes the buffered shard will hold (rows, blobs and offsets), header excluded.
    buf_bytes: u64,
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
        if !(1..=100).contains(&opts.image_quality) {
            return Err(StoreError::arg(
                "image_quality",
                format!("must be 1..=100, got {}", opts.image_quality),
            ));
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
            ends: vec![Vec::new(); schema.0.len()],
            buf_bytes: 0,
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
    /// An image feature's `data` entry holds its pixels (`uint8 [T, H, W, C]`), which the
    /// writer encodes; [`add_episode_with_images`](Self::add_episode_with_images) also takes
    /// frames already encoded.
    pub fn add_episode(
        &mut self,
        task: &str,
        instruction: Option<&str>,
        data: &[EpisodeData<'_>],
    ) -> Result<u64> {
        self.add_episode_with_images(task, instruction, data, &[])
    }

    /// [`add_episode`](Self::add_episode) where image features may also come as `encoded`
    /// frames (each feature in exactly one of `data` and `encoded`).
    pub fn add_episode_with_images(
        &mut self,
        task: &str,
        instruction: Option<&str>,
        data: &[EpisodeData<'_>],
        encoded: &[EncodedFrames<'_>],
    ) -> Result<u64> {
        self.check_open()?;
        let episode = self.episodes.len() as u64;
        let ordered = self.validate(episode, task, data, encoded)?;
        let frames = ordered[0].frames();
        let images = self.prepare_images(episode, task, &ordered)?;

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
            let bytes: Vec<&[u8]> = ordered
                .iter()
                .zip(&images)
                .map(|(d, img)| match (d, img) {
                    (_, Some(img)) => &img.stats_pixels[..],
                    (Input::Array(d), None) => d.bytes,
                    (Input::Encoded(_), None) => unreachable!("validated: encoded means image"),
                })
                .collect();
            acc.episode(&self.schema, frames, &bytes)
        });
        let episode_bytes: u64 = ordered
            .iter()
            .zip(&images)
            .map(|(d, img)| match (d, img) {
                (_, Some(img)) => {
                    img.frames.iter().map(|f| f.len() as u64).sum::<u64>() + 8 * frames
                }
                (Input::Array(d), None) => d.bytes.len() as u64,
                (Input::Encoded(_), None) => 0,
            })
            .sum();
        if self.buf_frames > 0 && self.buf_bytes + episode_bytes > self.opts.shard_bytes {
            self.flush_shard()?;
        }
        for (i, (d, img)) in ordered.iter().zip(&images).enumerate() {
            match (d, img) {
                (_, Some(img)) => {
                    for f in &img.frames {
                        self.bufs[i].extend_from_slice(f);
                        self.ends[i].push(self.bufs[i].len() as u64);
                    }
                }
                (Input::Array(d), None) => self.bufs[i].extend_from_slice(d.bytes),
                (Input::Encoded(_), None) => {}
            }
        }
        self.buf_bytes += episode_bytes;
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
            acc.add(task_id, frames, m);
        }
        if self.buf_bytes >= self.opts.shard_bytes {
            self.flush_shard()?;
        }
        Ok(episode)
    }

    /// Encodes the pixel frames of image features (on the pool) and collects the pixels of
    /// the frames that enter the statistics (decoding those of encoded frames). `None` for
    /// numeric features. Fails, before anything is buffered, on a frame that does not
    /// encode or (statistics only) decode.
    fn prepare_images<'a>(
        &self,
        episode: u64,
        task: &str,
        ordered: &[Input<'a>],
    ) -> Result<Vec<Option<ImageFrames<'a>>>> {
        let mut out = Vec::with_capacity(ordered.len());
        for (f, d) in self.schema.0.iter().zip(ordered) {
            let Some(spec) = f.image else {
                out.push(None);
                continue;
            };
            let frame_err = |frame: usize, reason: String| StoreError::Schema {
                episode,
                task: format!(" (task {task:?})"),
                feature: f.name.clone(),
                reason: format!("frame {frame}: {reason}"),
            };
            let px = spec.pixel_bytes();
            let frames: Vec<Cow<'a, [u8]>> = match d {
                Input::Encoded(e) => e.frames.iter().map(|b| Cow::Borrowed(*b)).collect(),
                Input::Array(d) => {
                    let quality = self.opts.image_quality;
                    let encoded = map_frames(d.shape[0] as usize, d.bytes.len(), |j| {
                        spec.encode(&d.bytes[j * px..(j + 1) * px], quality)
                    });
                    let mut frames = Vec::with_capacity(encoded.len());
                    for (j, e) in encoded.into_iter().enumerate() {
                        frames.push(Cow::Owned(e.map_err(|r| frame_err(j, r))?));
                    }
                    frames
                }
            };
            let mut stats_pixels = Vec::new();
            if self.stats.is_some() {
                let picks = image_stats_frames(frames.len() as u64);
                let decoded: Vec<std::result::Result<Cow<'_, [u8]>, String>> = match d {
                    Input::Array(d) => picks
                        .iter()
                        .map(|&j| Ok(Cow::Borrowed(&d.bytes[j as usize * px..][..px])))
                        .collect(),
                    Input::Encoded(_) => map_frames(picks.len(), picks.len() * px, |k| {
                        let mut buf = vec![0u8; px];
                        spec.decode_into(&frames[picks[k] as usize], &mut buf)
                            .map(|()| Cow::Owned(buf))
                    }),
                };
                for (&j, p) in picks.iter().zip(decoded) {
                    let p =
                        p.map_err(|r| frame_err(j as usize, format!("does not decode ({r})")))?;
                    push_stats_pixels(&spec, &p, &mut stats_pixels);
                }
            }
            out.push(Some(ImageFrames {
                frames,
                stats_pixels,
            }));
        }
        Ok(out)
    }

    /// Checks names, dtypes, shapes, lengths, finiteness and image headers; returns the data
    /// in schema order.
    fn validate<'a>(
        &self,
        episode: u64,
        task: &str,
        data: &[EpisodeData<'a>],
        encoded: &[EncodedFrames<'a>],
    ) -> Result<Vec<Input<'a>>> {
        let err = |feature: &str, reason: String| StoreError::Schema {
            episode,
            task: format!(" (task {task:?})"),
            feature: feature.to_string(),
            reason,
        };
        let names: Vec<&str> = data
            .iter()
            .map(|d| d.name)
            .chain(encoded.iter().map(|e| e.name))
            .collect();
        for (i, &name) in names.iter().enumerate() {
            if self.schema.get(name).is_none() {
                return Err(err(
                    name,
                    format!(
                        "not in the store's schema (declared: {})",
                        self.schema.names().join(", ")
                    ),
                ));
            }
            if names[..i].contains(&name) {
                return Err(err(name, "given twice".into()));
            }
        }
        let mut ordered = Vec::with_capacity(self.schema.0.len());
        let mut frames: Option<(u64, &str)> = None;
        for f in &self.schema.0 {
            if let Some(e) = encoded.iter().find(|e| e.name == f.name) {
                let t = self.check_encoded(f, e, &err)?;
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
                ordered.push(Input::Encoded(*e));
                continue;
            }
            let Some(d) = data.iter().find(|d| d.name == f.name) else {
                return Err(err(
                    &f.name,
                    format!(
                        "missing from the episode data (given: {})",
                        names.join(", ")
                    ),
                ));
            };
            if f.is_image() && d.dtype != DType::U8 {
                return Err(err(
                    &f.name,
                    format!(
                        "dtype is {}; an image feature takes uint8 pixels [T, {}] or T encoded \
                         images (bytes)",
                        d.dtype,
                        f.shape
                            .iter()
                            .map(u64::to_string)
                            .collect::<Vec<_>>()
                            .join(", ")
                    ),
                ));
            }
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
            ordered.push(Input::Array(*d));
        }
        Ok(ordered)
    }

    /// Checks T encoded frames of image feature `f`: header format and shape; returns T.
    fn check_encoded(
        &self,
        f: &Feature,
        e: &EncodedFrames<'_>,
        err: &dyn Fn(&str, String) -> StoreError,
    ) -> Result<u64> {
        let Some(spec) = f.image else {
            return Err(err(
                &f.name,
                format!(
                    "encoded image bytes given for a {} feature; only image features take them",
                    f.dtype
                ),
            ));
        };
        if e.frames.is_empty() {
            return Err(err(
                &f.name,
                "episode has 0 frames; episodes must not be empty".into(),
            ));
        }
        let checked = map_frames(
            e.frames.len(),
            e.frames.iter().map(|b| b.len()).sum::<usize>() / 8,
            |j| check_frame(&spec, e.frames[j]),
        );
        if let Some((j, Err(reason))) = checked.into_iter().enumerate().find(|(_, r)| r.is_err()) {
            return Err(err(&f.name, format!("frame {j}: {reason}")));
        }
        Ok(e.frames.len() as u64)
    }

    fn flush_shard(&mut self) -> Result<()> {
        if self.buf_frames == 0 {
            return Ok(());
        }
        let index = self.shards.len();
        let file = shard_file_name(index);
        let path = self.root.join(&file);
        let blob_bytes: Vec<u64> = self.bufs.iter().map(|b| b.len() as u64).collect();
        let tensors = shard_tensors(&self.schema, self.buf_frames, &blob_bytes);
        let header = encode_header(&self.schema, &tensors, index);
        let offsets: Vec<Vec<u8>> = self
            .ends
            .iter()
            .map(|ends| {
                std::iter::once(0u64)
                    .chain(ends.iter().copied())
                    .flat_map(|v| v.to_le_bytes())
                    .collect()
            })
            .collect();
        let mut parts: Vec<&[u8]> = vec![&header];
        for t in &tensors {
            parts.push(match t.role {
                TensorRole::Data => &self.bufs[t.feature],
                TensorRole::ImageOffsets => &offsets[t.feature],
            });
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
        for e in &mut self.ends {
            e.clear();
        }
        self.buf_frames = 0;
        self.buf_bytes = 0;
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
        self.ends = Vec::new();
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

/// One encoded frame's header against the declaration (the message names what differs).
fn check_frame(spec: &ImageSpec, bytes: &[u8]) -> std::result::Result<(), String> {
    spec.check_header(bytes).map(|_| ())
}

/// `f(0), ..., f(n - 1)`: on the store's pool when the work (about `bytes` of image data)
/// is worth it, on the calling thread otherwise. Never on rayon's global pool, which a
/// forked child cannot use.
fn map_frames<R: Send>(n: usize, bytes: usize, f: impl Fn(usize) -> R + Sync + Send) -> Vec<R> {
    let pool = if n > 1 && bytes >= 64 << 10 {
        pool::pool(pool::default_threads())
    } else {
        None
    };
    match pool {
        Some(p) => p.install(|| (0..n).into_par_iter().with_max_len(1).map(f).collect()),
        None => (0..n).map(f).collect(),
    }
}

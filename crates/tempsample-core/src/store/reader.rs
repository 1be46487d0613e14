//! Opening a store: cheap consistency checks, then one read-only mmap per shard.

use std::fs;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use memmap2::{Advice as MmapAdvice, Mmap};

use super::error::{Result, StoreError};
use rayon::prelude::*;

use super::fsutil::{hash_file, irregular_kind, open_regular};
use super::manifest::{
    confine, Manifest, Schema, ShardEntry, LOCK_FILE, MANIFEST_FILE, MAX_MANIFEST_BYTES, SHARDS_DIR,
};
use super::safetensors::{check_header, check_image_offsets, header_len, FeatureSpan};
use super::stats::MAX_STATS_BYTES;
use super::table::{self, try_vec, Episode};
use crate::parallel as pool;

/// Access pattern hint passed to `madvise` for every shard.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Advice {
    /// `MADV_RANDOM`: fault in only the touched page. Random row gathers from a cold cache run
    /// about 10x faster than with the kernel's read-around.
    #[default]
    Random,
    /// The kernel default (read-around): better for sequential scans.
    Normal,
    /// `MADV_SEQUENTIAL`: aggressive read-ahead.
    Sequential,
}

impl Advice {
    pub fn from_name(name: &str) -> Option<Advice> {
        match name {
            "random" => Some(Advice::Random),
            "normal" => Some(Advice::Normal),
            "sequential" => Some(Advice::Sequential),
            _ => None,
        }
    }
}

#[derive(Clone, Copy, Debug)]
pub(crate) struct EpRec {
    /// Global index of the first frame; the episode ends where the next record starts.
    pub(crate) start: u64,
    pub(crate) shard: u32,
    pub(crate) task: u32,
}

pub(crate) struct Shard {
    pub(crate) path: PathBuf,
    /// `None` only inside `verify` for a shard that failed its checks.
    pub(crate) map: Option<Mmap>,
    /// Absolute byte offset of each feature's data (schema order): rows, or an image
    /// feature's blob.
    pub(crate) offsets: Vec<u64>,
    /// Where each feature's data lies, image offsets included (schema order).
    pub(crate) spans: Vec<FeatureSpan>,
}

/// Shards of a store opened with [`Store::open_lazy`]: each is mapped on first use (or by
/// [`Store::attach_shard`]) and can be unmapped again ([`Store::release_shard`]).
pub(crate) struct LazyShards {
    advice: Advice,
    canonical_root: PathBuf,
    slots: Vec<Mutex<Option<Arc<Shard>>>>,
}

/// An open, validated, read-only store.
pub struct Store {
    pub(crate) root: PathBuf,
    pub(crate) manifest: Manifest,
    pub(crate) manifest_text: String,
    pub(crate) shards: Vec<Shard>,
    pub(crate) episodes: Vec<Episode>,
    /// Global index of each episode's first frame, plus the total at the end.
    pub(crate) starts: Vec<u64>,
    /// Frame-id buckets of `1 << bucket_shift` frames: the episode holding each bucket's first
    /// frame. Turns the per-id binary search over all episodes (~30 ns, cache-missing) into one
    /// load and a search over the one or two episodes that share a bucket.
    pub(crate) buckets: Vec<u32>,
    pub(crate) bucket_shift: u32,
    /// What gather needs per episode in one 16-byte record (plus a sentinel holding
    /// `num_frames`), so resolving an id touches one cache line instead of three arrays.
    pub(crate) recs: Vec<EpRec>,
    /// Global index of each shard's first frame: an episode's row in its shard is
    /// `start - shard_starts[shard]`, since episodes tile the shards in order.
    pub(crate) shard_starts: Vec<u64>,
    pub(crate) shard_frames: Vec<u64>,
    pub(crate) row_bytes: Vec<u64>,
    /// `Some` for a store opened with [`Store::open_lazy`]; `shards` then holds no maps.
    pub(crate) lazy: Option<LazyShards>,
}

impl std::fmt::Debug for Store {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Store")
            .field("root", &self.root)
            .field("num_frames", &self.num_frames())
            .field("num_episodes", &self.num_episodes())
            .finish()
    }
}

/// Describes the leftovers of a writer that never committed, for the error message.
fn describe_incomplete(root: &Path) -> Option<String> {
    let shards = fs::read_dir(root.join(SHARDS_DIR))
        .map(|d| {
            d.filter_map(|e| e.ok())
                .filter(|e| e.file_name().to_string_lossy().starts_with("shard-"))
                .count()
        })
        .unwrap_or(0);
    let lock = root.join(LOCK_FILE).exists();
    let tmp = root.join("manifest.json.tmp").exists();
    if shards == 0 && !lock && !tmp {
        return None;
    }
    Some(format!(
        "{shards} shard file(s){}{}: a writer was probably killed or aborted before commit",
        if lock { ", a writer lock file" } else { "" },
        if tmp {
            ", a half-written manifest.json.tmp"
        } else {
            ""
        },
    ))
}

impl Store {
    /// Opens and checks a store: manifest, episode table, every shard's size and header.
    /// Checksums are left to [`Store::verify`].
    pub fn open(root: impl AsRef<Path>, advice: Advice) -> Result<Store> {
        Store::load(root.as_ref(), advice, None, false)
    }

    /// Opens a store whose shard files may be missing (a local cache of a remote store):
    /// the manifest, episode table and `stats.json` size are checked as by [`Store::open`],
    /// but no shard is opened. A shard is opened, checked against the manifest (size and
    /// header, as `open` does) and mapped when a gather first needs it or on
    /// [`Store::attach_shard`]; a gather that needs a shard whose file is absent fails with
    /// [`StoreError::ShardNotPresent`] before writing any output.
    pub fn open_lazy(root: impl AsRef<Path>, advice: Advice) -> Result<Store> {
        Store::load(root.as_ref(), advice, None, true)
    }

    /// With `problems`, shard failures are collected instead of returned (for `verify`).
    fn load(
        root: &Path,
        advice: Advice,
        mut problems: Option<&mut Vec<StoreError>>,
        lazy: bool,
    ) -> Result<Store> {
        if !root.is_dir() {
            let what = if root.exists() {
                "store directory (the path is not a directory)"
            } else {
                "store directory"
            };
            return Err(StoreError::NotFound {
                path: root.into(),
                what: what.into(),
            });
        }
        let mpath = root.join(MANIFEST_FILE);
        let manifest_text = match read_capped(&mpath, MAX_MANIFEST_BYTES) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Err(match describe_incomplete(root) {
                    Some(detail) => StoreError::Incomplete {
                        path: root.into(),
                        detail,
                    },
                    None => StoreError::NotFound {
                        path: mpath,
                        what: "manifest.json (not a store)".into(),
                    },
                });
            }
            Err(e) if e.kind() == std::io::ErrorKind::InvalidData => {
                return Err(StoreError::BadManifest {
                    path: mpath,
                    reason: "is not UTF-8 text".into(),
                });
            }
            Err(e) if e.kind() == std::io::ErrorKind::InvalidInput => {
                return Err(StoreError::BadManifest {
                    path: mpath,
                    reason: e.to_string(),
                });
            }
            Err(e) => return Err(StoreError::io(mpath, "read", e)),
        };
        let manifest = Manifest::parse(&mpath, &manifest_text)?;
        let canonical_root =
            fs::canonicalize(root).map_err(|e| StoreError::io(root, "resolve", e))?;

        confine(
            &mpath,
            &canonical_root,
            root,
            "episodes.file",
            &manifest.episodes.file,
        )?;
        let tpath = root.join(&manifest.episodes.file);
        // Size first: a table that is not the size the manifest says is never read.
        check_size(&tpath, manifest.episodes.num_bytes)?;
        let table_file = open_regular(&tpath)?;
        let mut tiling = Tiling::new(&tpath, &manifest);
        let episodes = table::decode(
            &tpath,
            manifest.episodes.num_bytes,
            manifest.episodes.num_episodes,
            |buf, at| {
                table_file
                    .read_exact_at(buf, at)
                    .map_err(|e| StoreError::io(&tpath, "read", e))
            },
            |i, e| tiling.entry(i, e),
        )?;
        drop(table_file);
        tiling.finish()?;
        let mut starts = try_vec(&tpath, "the episode start offsets", episodes.len() + 1)?;
        let mut at = 0u64;
        starts.push(0);
        for e in &episodes {
            at += e.length;
            starts.push(at);
        }

        if let Some(st) = &manifest.stats {
            confine(&mpath, &canonical_root, root, "stats.file", &st.file)?;
            let spath = root.join(&st.file);
            check_size(&spath, st.num_bytes)?;
            check_stats_size(&spath, st.num_bytes)?;
        }

        let open_one = |(i, entry): (usize, &ShardEntry)| {
            let path = root.join(&entry.file);
            let field = format!("shards[{i}].file");
            let opened =
                confine(&mpath, &canonical_root, root, &field, &entry.file).and_then(|()| {
                    open_shard(
                        &path,
                        &manifest.features,
                        entry.num_frames,
                        entry.num_bytes,
                        advice,
                    )
                });
            (path, opened)
        };
        // Opening is a handful of syscalls per shard; with thousands of shards doing them on
        // several threads keeps `open` well under a second.
        let pool = if manifest.shards.len() >= 256 {
            pool::pool(1)
        } else {
            None
        };
        let opened: Vec<_> = match pool {
            _ if lazy => manifest
                .shards
                .iter()
                .map(|entry| {
                    let path = root.join(&entry.file);
                    let placeholder = Ok(Shard {
                        path: path.clone(),
                        map: None,
                        offsets: Vec::new(),
                        spans: Vec::new(),
                    });
                    (path, placeholder)
                })
                .collect(),
            Some(p) => p.install(|| {
                manifest
                    .shards
                    .par_iter()
                    .enumerate()
                    .map(open_one)
                    .collect()
            }),
            None => manifest.shards.iter().enumerate().map(open_one).collect(),
        };
        let mut shards = Vec::with_capacity(manifest.shards.len());
        for (path, opened) in opened {
            match opened {
                Ok(s) => shards.push(s),
                Err(e) => match problems.as_deref_mut() {
                    Some(p) => {
                        p.push(e);
                        shards.push(Shard {
                            path,
                            map: None,
                            offsets: Vec::new(),
                            spans: Vec::new(),
                        });
                    }
                    None => return Err(e),
                },
            }
        }
        let row_bytes = manifest.features.0.iter().map(|f| f.row_bytes()).collect();
        let mut recs: Vec<EpRec> = try_vec(&tpath, "the episode lookup", episodes.len() + 1)?;
        recs.extend(episodes.iter().zip(&starts).map(|(e, &start)| EpRec {
            start,
            shard: e.shard,
            task: e.task,
        }));
        recs.push(EpRec {
            start: at,
            shard: 0,
            task: 0,
        });
        let mut shard_starts = vec![0u64; manifest.shards.len()];
        for (e, &start) in episodes.iter().zip(&starts) {
            if e.first_row == 0 {
                shard_starts[e.shard as usize] = start;
            }
        }
        let (buckets, bucket_shift) = build_buckets(&recs, at);
        let shard_frames = manifest.shards.iter().map(|s| s.num_frames).collect();
        let lazy = lazy.then(|| LazyShards {
            advice,
            canonical_root,
            slots: (0..manifest.shards.len())
                .map(|_| Mutex::new(None))
                .collect(),
        });
        Ok(Store {
            root: root.into(),
            manifest,
            manifest_text,
            shards,
            episodes,
            starts,
            buckets,
            bucket_shift,
            recs,
            shard_starts,
            shard_frames,
            row_bytes,
            lazy,
        })
    }

    /// Full check: everything `open` checks, for every shard, plus the xxh3-64 checksum of
    /// every file. Returns the problems found; empty means the store is intact.
    pub fn verify_path(root: impl AsRef<Path>) -> Vec<StoreError> {
        let root = root.as_ref();
        let mut problems = Vec::new();
        let store = match Store::load(root, Advice::Normal, Some(&mut problems), false) {
            Ok(s) => s,
            Err(e) => {
                problems.push(e);
                return problems;
            }
        };
        problems.extend(store.verify_checksums());
        problems
    }

    /// Checksums of the episode table and of every shard that passed the open checks.
    pub fn verify(&self) -> Vec<StoreError> {
        Store::verify_path(&self.root)
    }

    fn verify_checksums(&self) -> Vec<StoreError> {
        let mut problems = Vec::new();
        let mut check = |path: &Path, expected_hash: u64, expected_len: u64| match hash_file(path) {
            Ok((_, len)) if len != expected_len => problems.push(StoreError::SizeMismatch {
                path: path.into(),
                expected: expected_len,
                actual: len,
            }),
            Ok((h, _)) if h != expected_hash => problems.push(StoreError::ChecksumMismatch {
                path: path.into(),
                expected: expected_hash,
                actual: h,
            }),
            Ok(_) => {}
            Err(e) => problems.push(e),
        };
        let e = &self.manifest.episodes;
        check(&self.root.join(&e.file), e.xxh3_64, e.num_bytes);
        if let Some(st) = &self.manifest.stats {
            check(&self.root.join(&st.file), st.xxh3_64, st.num_bytes);
        }
        for (shard, entry) in self.shards.iter().zip(&self.manifest.shards) {
            if shard.map.is_some() {
                check(&shard.path, entry.xxh3_64, entry.num_bytes);
            }
        }
        problems
    }

    pub fn path(&self) -> &Path {
        &self.root
    }

    /// Whether the store was opened with [`Store::open_lazy`].
    pub fn is_lazy(&self) -> bool {
        self.lazy.is_some()
    }

    /// Lazy stores: opens, checks and maps shard `shard` now if it is not mapped yet; returns
    /// whether it was newly mapped. Eager stores have every shard mapped: always `false`.
    pub fn attach_shard(&self, shard: usize) -> Result<bool> {
        self.check_shard_number(shard)?;
        match &self.lazy {
            None => Ok(false),
            Some(_) => self.pin_shard(shard).map(|(_, new)| new),
        }
    }

    /// Lazy stores: drops this store's map of shard `shard` (gathers running now keep theirs
    /// until they finish), so the file can be deleted without pinning its disk space; a
    /// later gather maps it again. Returns whether it was mapped. Eager stores: `false`.
    pub fn release_shard(&self, shard: usize) -> Result<bool> {
        self.check_shard_number(shard)?;
        Ok(match &self.lazy {
            None => false,
            Some(l) => lock_slot(&l.slots[shard]).take().is_some(),
        })
    }

    /// Shards mapped right now (all of them for an eager store).
    pub fn attached_shards(&self) -> Vec<usize> {
        match &self.lazy {
            None => (0..self.shards.len()).collect(),
            Some(l) => (0..l.slots.len())
                .filter(|&i| lock_slot(&l.slots[i]).is_some())
                .collect(),
        }
    }

    fn check_shard_number(&self, shard: usize) -> Result<()> {
        if shard >= self.shards.len() {
            return Err(StoreError::arg(
                "shard",
                format!(
                    "shard {shard} is out of range: the store has {} shards",
                    self.shards.len()
                ),
            ));
        }
        Ok(())
    }

    /// A lazy store's map of `shard`, opening and checking the file if needed.
    pub(crate) fn pin_shard(&self, shard: usize) -> Result<(Arc<Shard>, bool)> {
        let lazy = self.lazy.as_ref().expect("pin_shard on a lazy store");
        let mut slot = lock_slot(&lazy.slots[shard]);
        if let Some(s) = slot.as_ref() {
            return Ok((Arc::clone(s), false));
        }
        let entry = &self.manifest.shards[shard];
        let path = self.root.join(&entry.file);
        let mpath = self.root.join(MANIFEST_FILE);
        confine(
            &mpath,
            &lazy.canonical_root,
            &self.root,
            &format!("shards[{shard}].file"),
            &entry.file,
        )?;
        let opened = open_shard(
            &path,
            &self.manifest.features,
            entry.num_frames,
            entry.num_bytes,
            lazy.advice,
        )
        .map_err(|e| match e {
            StoreError::NotFound { path, .. } => StoreError::ShardNotPresent { path, shard },
            other => other,
        })?;
        let opened = Arc::new(opened);
        *slot = Some(Arc::clone(&opened));
        Ok((opened, true))
    }

    /// The text of `stats.json`, checked against the manifest's size and xxh3-64; `None` for a
    /// store without statistics (format version 1, or written with `stats: false`).
    pub fn stats_text(&self) -> Result<Option<String>> {
        let Some(st) = &self.manifest.stats else {
            return Ok(None);
        };
        let path = self.root.join(&st.file);
        check_size(&path, st.num_bytes)?;
        check_stats_size(&path, st.num_bytes)?;
        let bytes = read_exact_len(&path, st.num_bytes)?;
        let hash = xxhash_rust::xxh3::xxh3_64(&bytes);
        if hash != st.xxh3_64 {
            return Err(StoreError::ChecksumMismatch {
                path,
                expected: st.xxh3_64,
                actual: hash,
            });
        }
        String::from_utf8(bytes)
            .map(Some)
            .map_err(|_| StoreError::BadManifest {
                path,
                reason: "is not UTF-8 text".into(),
            })
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// The manifest exactly as stored.
    pub fn manifest_text(&self) -> &str {
        &self.manifest_text
    }

    pub fn schema(&self) -> &Schema {
        &self.manifest.features
    }

    pub fn num_frames(&self) -> u64 {
        self.manifest.totals.num_frames
    }

    pub fn num_episodes(&self) -> u64 {
        self.episodes.len() as u64
    }

    pub fn num_tasks(&self) -> u64 {
        self.manifest.tasks.len() as u64
    }

    pub fn episodes(&self) -> &[Episode] {
        &self.episodes
    }

    /// Global index of each episode's first frame (length `num_episodes`).
    pub fn episode_starts(&self) -> &[u64] {
        &self.starts[..self.episodes.len()]
    }

    /// Episode holding global frame `index` (which must be `< num_frames`).
    #[inline]
    pub(crate) fn episode_of(&self, index: u64) -> usize {
        find_episode(&self.recs, &self.buckets, self.bucket_shift, index)
    }

    /// Bytes of one frame of feature `i`.
    pub fn row_bytes(&self, feature: usize) -> u64 {
        self.row_bytes[feature]
    }

    /// Bytes of the encoded frames of image feature `feature` over the shards mapped now
    /// (every shard of an eager store) and the frames they hold; `None` for a numeric feature.
    pub fn encoded_bytes(&self, feature: usize) -> Option<(u64, u64)> {
        if !self.manifest.features.0.get(feature)?.is_image() {
            return None;
        }
        let mut total = (0u64, 0u64);
        let mut add = |shard: usize, s: &Shard| {
            if let Some(span) = s.spans.get(feature) {
                total.0 += span.blob_bytes;
                total.1 += self.shard_frames[shard];
            }
        };
        match &self.lazy {
            None => self.shards.iter().enumerate().for_each(|(i, s)| add(i, s)),
            Some(l) => {
                for (i, slot) in l.slots.iter().enumerate() {
                    if let Some(s) = lock_slot(slot).as_ref() {
                        add(i, s);
                    }
                }
            }
        }
        Some(total)
    }

    /// Resolves a feature name, or names the ones that exist.
    pub fn feature_index(&self, name: &str) -> Result<usize> {
        self.manifest
            .features
            .get(name)
            .map(|(i, _)| i)
            .ok_or_else(|| StoreError::UnknownFeature {
                name: name.into(),
                available: self.manifest.features.names(),
            })
    }
}

/// A poisoned slot only means another thread panicked while holding it; the slot itself is
/// always a valid `Option`.
fn lock_slot(slot: &Mutex<Option<Arc<Shard>>>) -> std::sync::MutexGuard<'_, Option<Arc<Shard>>> {
    slot.lock().unwrap_or_else(|p| p.into_inner())
}

/// Bucket size: the average episode length rounded up to a power of two, so there are at
/// most as many buckets as episodes.
fn build_buckets(recs: &[EpRec], frames: u64) -> (Vec<u32>, u32) {
    let episodes = recs.len() - 1;
    if episodes == 0 || frames == 0 {
        return (Vec::new(), 0);
    }
    let shift = frames
        .div_ceil(episodes as u64)
        .next_power_of_two()
        .trailing_zeros();
    let count = frames.div_ceil(1 << shift) as usize;
    let mut buckets = Vec::with_capacity(count);
    let mut e = 0usize;
    for b in 0..count as u64 {
        let first = b << shift;
        while e + 1 < episodes && recs[e + 1].start <= first {
            e += 1;
        }
        buckets.push(e as u32);
    }
    (buckets, shift)
}

#[inline]
fn find_episode(recs: &[EpRec], buckets: &[u32], shift: u32, index: u64) -> usize {
    let b = (index >> shift) as usize;
    let lo = buckets[b] as usize;
    let hi = buckets.get(b + 1).map_or(recs.len() - 2, |&e| e as usize);
    if hi == lo {
        return lo;
    }
    // The answer is in [lo, hi]: count the later episodes there that start at or before it.
    lo + recs[lo + 1..hi + 1].partition_point(|r| r.start <= index)
}

/// The table must tile the shards in order: episode after episode, each inside its shard.
/// Fed one entry at a time while the table is read, so a bad table stops at its first bad
/// entry.
struct Tiling<'a> {
    path: &'a Path,
    m: &'a Manifest,
    shard: usize,
    row: u64,
    frames: u64,
}

impl<'a> Tiling<'a> {
    fn new(path: &'a Path, m: &'a Manifest) -> Self {
        Tiling {
            path,
            m,
            shard: 0,
            row: 0,
            frames: 0,
        }
    }

    fn bad(&self, reason: String) -> Result<()> {
        Err(StoreError::BadEpisodeTable {
            path: self.path.into(),
            reason,
        })
    }

    fn entry(&mut self, i: usize, e: &Episode) -> Result<()> {
        let m = self.m;
        if e.task as usize >= m.tasks.len() {
            return self.bad(format!(
                "episode {i} has task {} but the manifest lists {} tasks",
                e.task,
                m.tasks.len()
            ));
        }
        if e.length == 0 {
            return self.bad(format!("episode {i} has length 0"));
        }
        let Some(s) = m.shards.get(e.shard as usize) else {
            return self.bad(format!(
                "episode {i} points at shard {} but the manifest lists {} shards",
                e.shard,
                m.shards.len()
            ));
        };
        let end = e.first_row.checked_add(e.length);
        if !matches!(end, Some(end) if end <= s.num_frames) {
            return self.bad(format!(
                "episode {i} points at rows [{}, {}) of shard {} ({}), which holds {} frames",
                e.first_row,
                e.first_row as u128 + e.length as u128,
                e.shard,
                s.file,
                s.num_frames
            ));
        }
        if self.shard < m.shards.len() && self.row == m.shards[self.shard].num_frames {
            self.shard += 1;
            self.row = 0;
        }
        if e.shard as usize != self.shard || e.first_row != self.row {
            return self.bad(format!(
                "episode {i} starts at shard {} row {}, expected shard {} row {} \
                 (episodes must tile the shards in order)",
                e.shard, e.first_row, self.shard, self.row
            ));
        }
        self.row += e.length;
        let Some(frames) = self.frames.checked_add(e.length) else {
            return self.bad(format!("episodes up to {i} hold more than 2^64 frames"));
        };
        self.frames = frames;
        Ok(())
    }

    fn finish(&self) -> Result<()> {
        let m = self.m;
        let covered = match m.shards.len() {
            0 => true,
            n => self.shard == n - 1 && self.row == m.shards[n - 1].num_frames,
        };
        if !covered || self.frames != m.totals.num_frames {
            return self.bad(format!(
                "episodes cover {} frames ending at shard {} row {}, but the manifest lists \
                 {} frames in {} shards",
                self.frames,
                self.shard,
                self.row,
                m.totals.num_frames,
                m.shards.len()
            ));
        }
        Ok(())
    }
}

/// Reads a text file of at most `limit` bytes; a larger one is an error, never a huge read.
fn read_capped(path: &Path, limit: u64) -> std::io::Result<String> {
    use std::io::Read;
    use std::os::unix::fs::OpenOptionsExt;
    let mut text = String::new();
    // Non-blocking, so a FIFO put in place of the file cannot hang the open.
    let file = fs::OpenOptions::new()
        .read(true)
        .custom_flags(libc::O_NONBLOCK)
        .open(path)?;
    if let Some(kind) = irregular_kind(file.metadata()?.file_type()) {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("is a {kind}, not a regular file"),
        ));
    }
    file.take(limit + 1).read_to_string(&mut text)?;
    if text.len() as u64 > limit {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            format!("is larger than {limit} bytes, the most a manifest may hold"),
        ));
    }
    Ok(text)
}

fn check_stats_size(path: &Path, len: u64) -> Result<()> {
    if len > MAX_STATS_BYTES {
        return Err(StoreError::TooLarge {
            path: path.into(),
            what: "stats.json",
            size: len,
            limit: format!("the {MAX_STATS_BYTES} bytes statistics may hold"),
        });
    }
    Ok(())
}

/// The file at `path` must be exactly `expected` bytes long.
fn check_size(path: &Path, expected: u64) -> Result<()> {
    let meta = fs::metadata(path).map_err(|e| StoreError::io(path, "open", e))?;
    if let Some(kind) = irregular_kind(meta.file_type()) {
        return Err(StoreError::NotRegularFile {
            path: path.into(),
            kind,
        });
    }
    let len = meta.len();
    if len != expected {
        return Err(StoreError::SizeMismatch {
            path: path.into(),
            expected,
            actual: len,
        });
    }
    Ok(())
}

/// Reads exactly `len` bytes (a size already checked against the manifest and the file).
fn read_exact_len(path: &Path, len: u64) -> Result<Vec<u8>> {
    let file = open_regular(path)?;
    let mut buf: Vec<u8> = try_vec(path, "the file", len as usize)?;
    buf.resize(len as usize, 0);
    file.read_exact_at(&mut buf, 0)
        .map_err(|e| StoreError::io(path, "read", e))?;
    Ok(buf)
}

fn open_shard(
    path: &Path,
    schema: &Schema,
    num_frames: u64,
    num_bytes: u64,
    advice: Advice,
) -> Result<Shard> {
    let file = open_regular(path)?;
    let len = file
        .metadata()
        .map_err(|e| StoreError::io(path, "stat", e))?
        .len();
    if len != num_bytes {
        return Err(StoreError::SizeMismatch {
            path: path.into(),
            expected: num_bytes,
            actual: len,
        });
    }
    // One read usually covers the whole header (a few hundred bytes).
    let mut head = vec![0u8; 4096.min(len as usize)];
    file.read_exact_at(&mut head, 0)
        .map_err(|e| StoreError::io(path, "read", e))?;
    let n = header_len(path, &head, len)? as usize;
    if 8 + n > head.len() {
        head.resize(8 + n, 0);
        file.read_exact_at(&mut head, 0)
            .map_err(|e| StoreError::io(path, "read", e))?;
    }
    let spans = check_header(path, &head[8..8 + n], schema, num_frames, len)?;
    // SAFETY: the map is read-only and the store is immutable by contract. We checked the
    // size just now, so every offset we read is inside the file as it is; a file truncated
    // by someone else *after* this point would raise SIGBUS on access (documented in
    // docs/store-format.md), which no mmap reader can prevent.
    let map = unsafe { Mmap::map(&file) }.map_err(|e| StoreError::io(path, "mmap", e))?;
    let hint = match advice {
        Advice::Random => Some(MmapAdvice::Random),
        Advice::Sequential => Some(MmapAdvice::Sequential),
        Advice::Normal => None,
    };
    if let Some(h) = hint {
        map.advise(h)
            .map_err(|e| StoreError::io(path, "madvise", e))?;
    }
    // Image offsets are data, not header: check them all now (8 bytes a frame, read once),
    // so that a gather can slice every frame's bytes without a bounds failure.
    for (f, span) in schema.0.iter().zip(&spans) {
        if f.is_image() {
            let at = span.image_offsets as usize;
            let raw = &map[at..at + (num_frames as usize + 1) * 8];
            check_image_offsets(path, &f.name, raw, span.blob_bytes)?;
        }
    }
    Ok(Shard {
        path: path.into(),
        map: Some(map),
        offsets: spans.iter().map(|s| s.data).collect(),
        spans,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bucket_lookup_matches_binary_search() {
        // Skewed lengths: runs of 1-frame episodes between long ones.
        let mut lengths = Vec::new();
        for i in 0..500u64 {
            lengths.push(match i % 10 {
                0 => 1000,
                1..=6 => 1,
                _ => 1 + (i * 7919) % 37,
            });
        }
        for lengths in [lengths, vec![1], vec![5], vec![3, 1 << 20, 2]] {
            let mut starts = vec![0u64];
            for l in &lengths {
                starts.push(starts.last().unwrap() + l);
            }
            let recs: Vec<EpRec> = starts
                .iter()
                .map(|&start| EpRec {
                    start,
                    shard: 0,
                    task: 0,
                })
                .collect();
            let total = *starts.last().unwrap();
            let (buckets, shift) = build_buckets(&recs, total);
            assert!(buckets.len() <= lengths.len());
            for id in (0..total)
                .step_by(1 + total as usize / 20_000)
                .chain([total - 1])
            {
                let want = starts.partition_point(|&s| s <= id) - 1;
                assert_eq!(find_episode(&recs, &buckets, shift, id), want, "id {id}");
            }
        }
    }
}

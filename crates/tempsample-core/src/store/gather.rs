//! Gathering rows and windows of rows into caller-provided buffers.
//!
//! Every id (and episode hint) is validated first, so a bad id fails before a single byte of
//! the output is touched; after that nothing can fail. Each id is then resolved to its
//! episode and each requested feature is copied, chunk by chunk on the gather pool.

use std::sync::Arc;

use rayon::prelude::*;

use super::error::{Result, StoreError};
use super::reader::{Shard, Store};
use crate::parallel as pool;

/// Where a gather finds each shard's map: the store's own list (eager), or the maps a lazy
/// store pinned for this one gather. Generic, so the eager path compiles to what it was.
trait Shards: Sync {
    fn shard(&self, shard: u32) -> &Shard;
}

impl Shards for [Shard] {
    #[inline]
    fn shard(&self, shard: u32) -> &Shard {
        &self[shard as usize]
    }
}

/// The maps of the shards one lazy gather touches, held for its duration: a concurrent
/// `release_shard` cannot unmap them underneath it.
struct Pinned(Vec<Option<Arc<Shard>>>);

impl Shards for Pinned {
    #[inline]
    fn shard(&self, shard: u32) -> &Shard {
        self.0[shard as usize]
            .as_deref()
            .expect("the gather pinned every shard it touches")
    }
}

/// Below this many bytes a gather runs on the calling thread: handing work to the pool costs
/// a few microseconds, more than copying this much.
pub const PARALLEL_MIN_BYTES: usize = 256 << 10;

/// One feature to gather.
pub struct FeatureRequest<'a> {
    /// Index in the schema (see [`Store::feature_index`]).
    pub feature: usize,
    /// Frame offsets relative to each id; `None` gathers the frame itself, without a time axis.
    pub deltas: Option<&'a [i64]>,
    /// `B * T * row_bytes` bytes (`T = 1` without deltas), filled in row-major order.
    pub out: &'a mut [u8],
    /// `B * T` flags, set where the window left the episode (only with deltas).
    pub pad: Option<&'a mut [bool]>,
}

/// Optional per-id outputs, each of length `B`.
#[derive(Default)]
pub struct GatherMeta<'a> {
    pub index: Option<&'a mut [i64]>,
    pub episode_index: Option<&'a mut [i64]>,
    pub frame_index: Option<&'a mut [i64]>,
    pub task_index: Option<&'a mut [i64]>,
}

/// Where one requested id lives.
#[derive(Clone, Copy)]
struct Loc {
    episode: usize,
    task: u32,
    shard: u32,
    /// Row of the episode's first frame in the shard.
    base: u64,
    len: u64,
    frame: u64,
}

/// The slice of one request's outputs that belongs to a chunk of ids.
struct Part<'s> {
    feature: usize,
    row: usize,
    deltas: Option<&'s [i64]>,
    out: &'s mut [u8],
    pad: Option<&'s mut [bool]>,
}

type MetaPart<'s> = [Option<&'s mut [i64]>; 4];

impl Store {
    /// Gathers `requests` for the global frame ids `index`.
    ///
    /// `episode_index`, when given (e.g. from the sampler), must hold each id's episode; it
    /// is checked, which is cheaper than the lookup it replaces. `threads` caps the
    /// parallelism (`None`: [`pool::default_threads`]).
    pub fn gather(
        &self,
        index: &[i64],
        episode_index: Option<&[i64]>,
        requests: &mut [FeatureRequest<'_>],
        meta: GatherMeta<'_>,
        threads: Option<usize>,
    ) -> Result<()> {
        let b = index.len();
        self.check_requests(b, episode_index, requests, &meta)?;
        self.validate(index, episode_index)?;
        if self.lazy.is_none() {
            return self.gather_from(
                &self.shards[..],
                index,
                episode_index,
                requests,
                meta,
                threads,
            );
        }
        // Lazy: map (and check) every shard this gather touches before writing anything.
        let mut pinned: Vec<Option<Arc<Shard>>> = vec![None; self.shards.len()];
        for (pos, &id) in index.iter().enumerate() {
            let ep = match episode_index {
                Some(e) => e[pos] as usize,
                None => self.episode_of(id as u64),
            };
            let shard = self.recs[ep].shard as usize;
            if pinned[shard].is_none() {
                pinned[shard] = Some(self.pin_shard(shard)?.0);
            }
        }
        self.gather_from(
            &Pinned(pinned),
            index,
            episode_index,
            requests,
            meta,
            threads,
        )
    }

    fn gather_from<S: Shards + ?Sized>(
        &self,
        src: &S,
        index: &[i64],
        episode_index: Option<&[i64]>,
        requests: &mut [FeatureRequest<'_>],
        meta: GatherMeta<'_>,
        threads: Option<usize>,
    ) -> Result<()> {
        let b = index.len();

        let total: usize = requests.iter().map(|r| r.out.len()).sum();
        let threads = match threads {
            _ if total < PARALLEL_MIN_BYTES || b < 2 => 1,
            Some(t) => t.max(1),
            None => pool::default_threads(),
        };
        let mut parts: Vec<Part<'_>> = requests
            .iter_mut()
            .map(|r| Part {
                feature: r.feature,
                row: self.row_bytes(r.feature) as usize,
                deltas: r.deltas,
                out: &mut *r.out,
                pad: r.pad.as_deref_mut(),
            })
            .collect();
        let meta: MetaPart<'_> = [
            meta.index,
            meta.episode_index,
            meta.frame_index,
            meta.task_index,
        ];
        let pool = if threads > 1 {
            pool::pool(threads)
        } else {
            None
        };
        let Some(pool) = pool else {
            self.gather_chunk(src, index, episode_index, &mut parts, meta);
            return Ok(());
        };
        // Split every output along B into the same chunks; each chunk is one task.
        let per = b.div_ceil((threads * 4).min(b));
        let n_chunks = b.div_ceil(per);
        let mut chunk_parts: Vec<Vec<Part<'_>>> = (0..n_chunks).map(|_| Vec::new()).collect();
        for p in parts {
            let t = p.deltas.map_or(1, <[i64]>::len);
            let mut pads = p.pad.map(|pad| pad.chunks_mut(per * t));
            for (c, out) in chunk_parts
                .iter_mut()
                .zip(p.out.chunks_mut(per * t * p.row))
            {
                let pad = pads.as_mut().and_then(Iterator::next);
                c.push(Part {
                    feature: p.feature,
                    row: p.row,
                    deltas: p.deltas,
                    out,
                    pad,
                });
            }
        }
        let mut chunk_meta: Vec<MetaPart<'_>> = (0..n_chunks).map(|_| Default::default()).collect();
        for (k, m) in meta.into_iter().enumerate() {
            if let Some(m) = m {
                for (c, piece) in chunk_meta.iter_mut().zip(m.chunks_mut(per)) {
                    c[k] = Some(piece);
                }
            }
        }
        let ids = index.chunks(per);
        let eps: Vec<Option<&[i64]>> = match episode_index {
            Some(e) => e.chunks(per).map(Some).collect(),
            None => vec![None; n_chunks],
        };
        let tasks: Vec<_> = ids.zip(eps).zip(chunk_parts).zip(chunk_meta).collect();
        pool.install(|| {
            tasks
                .into_par_iter()
                .with_max_len(1)
                .for_each(|(((ids, eps), mut parts), meta)| {
                    self.gather_chunk(src, ids, eps, &mut parts, meta);
                })
        });
        Ok(())
    }

    fn check_requests(
        &self,
        b: usize,
        episode_index: Option<&[i64]>,
        requests: &[FeatureRequest<'_>],
        meta: &GatherMeta<'_>,
    ) -> Result<()> {
        if let Some(e) = episode_index {
            if e.len() != b {
                return Err(StoreError::arg(
                    "episode_index",
                    format!("has {} entries but index has {b}", e.len()),
                ));
            }
        }
        let nf = self.manifest.features.0.len();
        for r in requests {
            if r.feature >= nf {
                return Err(StoreError::arg(
                    "features",
                    format!("feature number {} of {nf}", r.feature),
                ));
            }
            let name = &self.manifest.features.0[r.feature].name;
            let t = match r.deltas {
                Some([]) => {
                    return Err(StoreError::arg(
                        "deltas",
                        format!("deltas for {name:?} are empty"),
                    ))
                }
                Some(d) => d.len(),
                None => 1,
            };
            let want = b
                .checked_mul(t)
                .and_then(|n| n.checked_mul(self.row_bytes(r.feature) as usize));
            if want != Some(r.out.len()) {
                return Err(StoreError::arg(
                    "out",
                    format!(
                        "buffer for {name:?} holds {} bytes, {b} x {t} rows need {:?}",
                        r.out.len(),
                        want
                    ),
                ));
            }
            match (&r.pad, r.deltas) {
                (Some(p), Some(_)) if p.len() != b * t => {
                    return Err(StoreError::arg(
                        "out",
                        format!("{name}_is_pad holds {} flags, needs {}", p.len(), b * t),
                    ))
                }
                (Some(_), None) => {
                    return Err(StoreError::arg(
                        "out",
                        format!("{name}_is_pad given without deltas"),
                    ))
                }
                _ => {}
            }
        }
        for (field, m) in [
            ("index", &meta.index),
            ("episode_index", &meta.episode_index),
            ("frame_index", &meta.frame_index),
            ("task_index", &meta.task_index),
        ] {
            if let Some(m) = m {
                if m.len() != b {
                    return Err(StoreError::arg(
                        "out",
                        format!("{field} holds {} entries, needs {b}", m.len()),
                    ));
                }
            }
        }
        Ok(())
    }

    /// Range checks and episode-hint checks; nothing is written.
    fn validate(&self, index: &[i64], episode_index: Option<&[i64]>) -> Result<()> {
        let n = self.num_frames();
        // A negative id wraps to a huge u64 and fails the same comparison.
        if let Some(pos) = index.iter().position(|&id| id as u64 >= n) {
            return Err(StoreError::IndexOutOfRange {
                position: pos,
                index: index[pos],
                num_frames: n,
            });
        }
        let Some(eps) = episode_index else {
            return Ok(());
        };
        let ne = self.episodes.len();
        let inside = |e: i64, id: u64| {
            e >= 0
                && (e as usize) < ne
                && (self.recs[e as usize].start..self.recs[e as usize + 1].start).contains(&id)
        };
        if let Some(pos) = index
            .iter()
            .zip(eps)
            .position(|(&id, &e)| !inside(e, id as u64))
        {
            let (id, e) = (index[pos] as u64, eps[pos]);
            let actual = self.episode_of(id);
            return Err(StoreError::arg(
                "episode_index",
                format!(
                    "episode_index[{pos}] = {e} but index[{pos}] = {id} is in episode {actual} \
                     (frames [{}, {}))",
                    self.recs[actual].start,
                    self.recs[actual + 1].start
                ),
            ));
        }
        Ok(())
    }

    #[inline]
    fn loc(&self, id: u64, ep: usize) -> Loc {
        let r = &self.recs[ep];
        Loc {
            episode: ep,
            task: r.task,
            shard: r.shard,
            base: r.start - self.shard_starts[r.shard as usize],
            len: self.recs[ep + 1].start - r.start,
            frame: id - r.start,
        }
    }

    /// Resolves and copies one chunk of validated ids, in separate tight passes: a loop that
    /// only looks ids up keeps many of its cache misses in flight at once, which a loop that
    /// also calls memcpy for every id cannot (measured: fusing them was 1.7x slower).
    fn gather_chunk<S: Shards + ?Sized>(
        &self,
        src: &S,
        ids: &[i64],
        eps: Option<&[i64]>,
        parts: &mut [Part<'_>],
        meta: MetaPart<'_>,
    ) {
        let locs: Vec<Loc> = match eps {
            Some(e) => ids
                .iter()
                .zip(e)
                .map(|(&id, &ep)| self.loc(id as u64, ep as usize))
                .collect(),
            None => ids
                .iter()
                .map(|&id| self.loc(id as u64, self.episode_of(id as u64)))
                .collect(),
        };
        for p in parts.iter_mut() {
            if p.deltas.is_none() {
                // Consecutive ids mostly share a shard: look its tensor up only on a change.
                let (row, mut shard, mut data) = (p.row, u32::MAX, &[][..]);
                // No prefetches here: they measured no faster for single rows, whose copies
                // already keep the fill buffers busy (BENCHMARKS.md, store gather).
                for (l, dst) in locs.iter().zip(p.out.chunks_exact_mut(row)) {
                    if l.shard != shard {
                        shard = l.shard;
                        data = self.tensor(src.shard(shard), shard, p.feature);
                    }
                    let at = (l.base + l.frame) as usize * row;
                    dst.copy_from_slice(&data[at..at + row]);
                }
            } else {
                let deltas = p.deltas.unwrap_or(&[0]);
                let (lowest, highest) = deltas
                    .iter()
                    .fold((i64::MAX, i64::MIN), |(a, b), &d| (a.min(d), b.max(d)));
                let rb = self.row_bytes[p.feature];
                for (i, l) in locs.iter().enumerate() {
                    if let Some(ahead) = locs.get(i + PREFETCH_IDS) {
                        // The rows its window spans (clamped to its episode, as copied).
                        let last = (ahead.len - 1) as i64;
                        let frame = ahead.frame as i64;
                        let first = frame.saturating_add(lowest).clamp(0, last) as u64;
                        let end = frame.saturating_add(highest).clamp(0, last) as u64;
                        let s = src.shard(ahead.shard);
                        let span = (end - first + 1) as usize;
                        prefetch_bytes(row_slice(s, rb, p.feature, ahead.base + first, span));
                    }
                    self.copy_window(src.shard(l.shard), l, i, p);
                }
            }
        }
        let [m_index, m_episode, m_frame, m_task] = meta;
        if let Some(out) = m_index {
            out.copy_from_slice(ids);
        }
        if let Some(out) = m_episode {
            out.iter_mut()
                .zip(&locs)
                .for_each(|(o, l)| *o = l.episode as i64);
        }
        if let Some(out) = m_frame {
            out.iter_mut()
                .zip(&locs)
                .for_each(|(o, l)| *o = l.frame as i64);
        }
        if let Some(out) = m_task {
            out.iter_mut()
                .zip(&locs)
                .for_each(|(o, l)| *o = i64::from(l.task));
        }
    }

    /// Copies the window of id number `i` of the chunk, merging runs of consecutive rows into
    /// one `memcpy`.
    #[inline]
    fn copy_window(&self, s: &Shard, l: &Loc, i: usize, p: &mut Part<'_>) {
        let row = p.row;
        let deltas = p.deltas.unwrap_or(&[0]);
        let t = deltas.len();
        let dst = &mut p.out[i * t * row..(i + 1) * t * row];
        let last = (l.len - 1) as i64;
        let frame = l.frame as i64;
        let mut run_start = 0usize; // first t of the current run
        let mut run_row = 0u64; // its source row (in episode frames)
        for (k, &d) in deltas.iter().enumerate() {
            let want = frame.saturating_add(d);
            let got = want.clamp(0, last);
            if let Some(pad) = p.pad.as_deref_mut() {
                pad[i * t + k] = want != got;
            }
            let got = got as u64;
            if k == 0 {
                run_row = got;
            } else if got != run_row + (k - run_start) as u64 {
                let src = row_slice(
                    s,
                    self.row_bytes[p.feature],
                    p.feature,
                    l.base + run_row,
                    k - run_start,
                );
                dst[run_start * row..k * row].copy_from_slice(src);
                run_start = k;
                run_row = got;
            }
        }
        let src = row_slice(
            s,
            self.row_bytes[p.feature],
            p.feature,
            l.base + run_row,
            t - run_start,
        );
        dst[run_start * row..].copy_from_slice(src);
    }

    /// The bytes of feature `feature` in shard `shard` (all its rows); `s` is its map.
    #[inline]
    fn tensor<'a>(&self, s: &'a Shard, shard: u32, feature: usize) -> &'a [u8] {
        let map = s.map.as_ref().expect("open checked every shard");
        let rows = self.shard_frames[shard as usize] as usize;
        let at = s.offsets[feature] as usize;
        &map[at..at + rows * self.row_bytes[feature] as usize]
    }
}

/// Ids ahead of the one being copied whose window rows are prefetched. Random windows of a
/// store larger than the caches each miss; fetching several at once overlaps the misses
/// (BENCHMARKS.md, store gather).
const PREFETCH_IDS: usize = 4;
/// Lines fetched per id at most: longer rows are read sequentially, which the hardware
/// prefetcher already follows.
const PREFETCH_LINES: usize = 16;

/// Prefetches the cache lines of `bytes` (at most `PREFETCH_LINES`); only a hint, it never
/// faults, even on a page of a mapped file that is not in memory.
#[inline(always)]
fn prefetch_bytes(bytes: &[u8]) {
    let Some(last) = bytes.len().checked_sub(1) else {
        return;
    };
    let start = bytes.as_ptr() as usize;
    let (first_line, last_line) = (start / 64, (start + last) / 64);
    for line in first_line..=last_line.min(first_line + PREFETCH_LINES - 1) {
        crate::lookup::prefetch((line * 64) as *const u8);
    }
}

#[inline]
fn row_slice(s: &Shard, row_bytes: u64, feature: usize, row: u64, rows: usize) -> &[u8] {
    let map = s.map.as_ref().expect("open checked every shard");
    let rb = row_bytes as usize;
    let at = s.offsets[feature] as usize + row as usize * rb;
    &map[at..at + rows * rb]
}

//! Gathering rows and windows of rows into caller-provided buffers.
//!
//! All ids are resolved and validated first, so a bad id fails before a single byte of the
//! output is touched; the copy itself cannot fail.

use rayon::prelude::*;

use super::error::{Result, StoreError};
use super::pool;
use super::reader::Store;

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
    shard: u32,
    /// Row of the episode's first frame in the shard.
    base: u64,
    len: u64,
    frame: u64,
}

impl Store {
    /// Gathers `requests` for the global frame ids `index`.
    ///
    /// `episode_index`, when given (e.g. from the sampler), must hold each id's episode; it
    /// is checked, which is cheaper than the binary search it replaces. `threads` caps the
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
        let locs = self.resolve(index, episode_index)?;
        self.write_meta(index, &locs, meta);

        let total: usize = requests.iter().map(|r| r.out.len()).sum();
        let threads = threads.unwrap_or_else(pool::default_threads).max(1);
        if threads == 1 || total < PARALLEL_MIN_BYTES || b < 2 {
            for r in requests.iter_mut() {
                self.copy_feature(&locs, r.feature, r.deltas, r.out, r.pad.as_deref_mut());
            }
            return Ok(());
        }
        // Split every output along B into the same chunks; each chunk is one task.
        let chunks = (threads * 4).min(b);
        let per = b.div_ceil(chunks);
        type Part<'s> = (
            usize,
            Option<&'s [i64]>,
            &'s mut [u8],
            Option<&'s mut [bool]>,
        );
        let mut tasks: Vec<(usize, Vec<Part<'_>>)> = (0..b.div_ceil(per))
            .map(|c| (c * per, Vec::new()))
            .collect();
        for r in requests.iter_mut() {
            let t = r.deltas.map_or(1, <[i64]>::len);
            let row = self.row_bytes(r.feature) as usize;
            let pads: Vec<Option<&mut [bool]>> = match r.pad.as_deref_mut() {
                Some(p) => p.chunks_mut(per * t).map(Some).collect(),
                None => (0..tasks.len()).map(|_| None).collect(),
            };
            for ((task, out), pad) in tasks
                .iter_mut()
                .zip(r.out.chunks_mut(per * t * row))
                .zip(pads)
            {
                task.1.push((r.feature, r.deltas, out, pad));
            }
        }
        pool::pool(threads).install(|| {
            tasks
                .into_par_iter()
                .with_max_len(1)
                .for_each(|(start, parts)| {
                    for (feature, deltas, out, pad) in parts {
                        let n = out.len()
                            / (deltas.map_or(1, <[i64]>::len) * self.row_bytes(feature) as usize);
                        self.copy_feature(&locs[start..start + n], feature, deltas, out, pad);
                    }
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

    fn resolve(&self, index: &[i64], episode_index: Option<&[i64]>) -> Result<Vec<Loc>> {
        let n = self.num_frames();
        let ne = self.episodes.len();
        let mut locs = Vec::with_capacity(index.len());
        for (pos, &id) in index.iter().enumerate() {
            if id < 0 || id as u64 >= n {
                return Err(StoreError::IndexOutOfRange {
                    position: pos,
                    index: id,
                    num_frames: n,
                });
            }
            let id = id as u64;
            let ep = match episode_index {
                Some(eps) => {
                    let e = eps[pos];
                    if e < 0
                        || e as usize >= ne
                        || !(self.starts[e as usize]..self.starts[e as usize + 1]).contains(&id)
                    {
                        let actual = self.episode_of(id);
                        return Err(StoreError::arg(
                            "episode_index",
                            format!(
                                "episode_index[{pos}] = {e} but index[{pos}] = {id} is in episode {actual} \
                                 (frames [{}, {}))",
                                self.starts[actual],
                                self.starts[actual + 1]
                            ),
                        ));
                    }
                    e as usize
                }
                None => self.episode_of(id),
            };
            let e = &self.episodes[ep];
            locs.push(Loc {
                episode: ep,
                shard: e.shard,
                base: e.first_row,
                len: e.length,
                frame: id - self.starts[ep],
            });
        }
        Ok(locs)
    }

    fn write_meta(&self, index: &[i64], locs: &[Loc], meta: GatherMeta<'_>) {
        if let Some(out) = meta.index {
            out.copy_from_slice(index);
        }
        if meta.episode_index.is_none() && meta.task_index.is_none() && meta.frame_index.is_none() {
            return;
        }
        let mut ep = meta.episode_index;
        let mut fr = meta.frame_index;
        let mut tk = meta.task_index;
        for (i, l) in locs.iter().enumerate() {
            let e = l.episode;
            if let Some(o) = ep.as_deref_mut() {
                o[i] = e as i64;
            }
            if let Some(o) = fr.as_deref_mut() {
                o[i] = l.frame as i64;
            }
            if let Some(o) = tk.as_deref_mut() {
                o[i] = i64::from(self.episodes[e].task);
            }
        }
    }

    /// Copies one feature for `locs` into `out` (and `pad`), merging runs of consecutive rows
    /// into one `memcpy`.
    fn copy_feature(
        &self,
        locs: &[Loc],
        feature: usize,
        deltas: Option<&[i64]>,
        out: &mut [u8],
        mut pad: Option<&mut [bool]>,
    ) {
        let row = self.row_bytes(feature) as usize;
        let Some(deltas) = deltas else {
            for (l, dst) in locs.iter().zip(out.chunks_exact_mut(row)) {
                let src = self.row_slice(l.shard, feature, l.base + l.frame, 1);
                dst.copy_from_slice(src);
            }
            return;
        };
        let t = deltas.len();
        for (i, (l, dst)) in locs.iter().zip(out.chunks_exact_mut(row * t)).enumerate() {
            let last = (l.len - 1) as i64;
            let frame = l.frame as i64;
            let mut run_start = 0usize; // first t of the current run
            let mut run_row = 0u64; // its source row (in episode frames)
            for (k, &d) in deltas.iter().enumerate() {
                let want = frame.saturating_add(d);
                let got = want.clamp(0, last);
                if let Some(p) = pad.as_deref_mut() {
                    p[i * t + k] = want != got;
                }
                let got = got as u64;
                if k == 0 {
                    run_row = got;
                } else if got != run_row + (k - run_start) as u64 {
                    let src = self.row_slice(l.shard, feature, l.base + run_row, k - run_start);
                    dst[run_start * row..k * row].copy_from_slice(src);
                    run_start = k;
                    run_row = got;
                }
            }
            let src = self.row_slice(l.shard, feature, l.base + run_row, t - run_start);
            dst[run_start * row..].copy_from_slice(src);
        }
    }

    #[inline]
    fn row_slice(&self, shard: u32, feature: usize, row: u64, rows: usize) -> &[u8] {
        let s = &self.shards[shard as usize];
        let map = s.map.as_ref().expect("open checked every shard");
        let rb = self.row_bytes[feature] as usize;
        let at = s.offsets[feature] as usize + row as usize * rb;
        &map[at..at + rows * rb]
    }
}

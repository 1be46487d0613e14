//! `episodes.bin`: the binary episode table.
//!
//! Layout (little-endian): a 24-byte header `b"TSEPISOD"`, `u32` version, `u32` reserved (0),
//! `u64` count; then `count` entries of 24 bytes: `u32` task, `u32` shard, `u64` first row in
//! the shard, `u64` length in frames.

use std::path::Path;

use super::error::{Result, StoreError};
use super::manifest::TABLE_VERSION;

pub const MAGIC: &[u8; 8] = b"TSEPISOD";
pub const HEADER_BYTES: usize = 24;
pub const ENTRY_BYTES: usize = 24;

/// Where one episode's frames live.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Episode {
    pub task: u32,
    pub shard: u32,
    pub first_row: u64,
    pub length: u64,
}

pub fn encode(episodes: &[Episode]) -> Vec<u8> {
    let mut out = Vec::with_capacity(HEADER_BYTES + ENTRY_BYTES * episodes.len());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&TABLE_VERSION.to_le_bytes());
    out.extend_from_slice(&0u32.to_le_bytes());
    out.extend_from_slice(&(episodes.len() as u64).to_le_bytes());
    for e in episodes {
        out.extend_from_slice(&e.task.to_le_bytes());
        out.extend_from_slice(&e.shard.to_le_bytes());
        out.extend_from_slice(&e.first_row.to_le_bytes());
        out.extend_from_slice(&e.length.to_le_bytes());
    }
    out
}

fn u32_at(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes(b[at..at + 4].try_into().expect("4 bytes"))
}

fn u64_at(b: &[u8], at: usize) -> u64 {
    u64::from_le_bytes(b[at..at + 8].try_into().expect("8 bytes"))
}

/// Entries read per piece: the table is read and checked piece by piece, so the count a
/// file declares never sizes an allocation by itself (a sparse file declaring billions of
/// episodes fails at its first bad entry, having allocated one piece).
const PIECE_ENTRIES: usize = 1 << 15;

/// A vector with room for `n` more items, or a typed error where the memory is not there.
pub(crate) fn try_vec<T>(path: &Path, what: &'static str, n: usize) -> Result<Vec<T>> {
    let mut v = Vec::new();
    v.try_reserve_exact(n)
        .map_err(|_| too_large(path, what, n, std::mem::size_of::<T>()))?;
    Ok(v)
}

fn too_large(path: &Path, what: &'static str, n: usize, item: usize) -> StoreError {
    StoreError::TooLarge {
        path: path.into(),
        what,
        size: (n as u64).saturating_mul(item as u64),
        limit: "the memory this process could allocate".into(),
    }
}

/// Decodes a table of `len` bytes read through `read_at(buf, offset)`: checks the header and
/// that the byte count matches `expected_count`, then hands each entry to `check` as it is
/// read, before the next piece is read.
pub fn decode(
    path: &Path,
    len: u64,
    expected_count: u64,
    mut read_at: impl FnMut(&mut [u8], u64) -> Result<()>,
    mut check: impl FnMut(usize, &Episode) -> Result<()>,
) -> Result<Vec<Episode>> {
    let bad = |reason: String| StoreError::BadEpisodeTable {
        path: path.into(),
        reason,
    };
    if len < HEADER_BYTES as u64 {
        return Err(bad(format!(
            "{len} bytes is shorter than the {HEADER_BYTES}-byte header"
        )));
    }
    let mut head = [0u8; HEADER_BYTES];
    read_at(&mut head, 0)?;
    if &head[..8] != MAGIC {
        return Err(bad(format!(
            "magic is {:?}, expected {:?}",
            &head[..8],
            MAGIC
        )));
    }
    let version = u32_at(&head, 8);
    if version != TABLE_VERSION {
        return Err(bad(format!(
            "table version is {version}, this library reads {TABLE_VERSION}"
        )));
    }
    let count = u64_at(&head, 16);
    if count != expected_count {
        return Err(bad(format!(
            "header holds {count} episodes, manifest says {expected_count}"
        )));
    }
    let body = len - HEADER_BYTES as u64;
    if count.checked_mul(ENTRY_BYTES as u64) != Some(body) {
        return Err(bad(format!(
            "{count} entries need {} bytes after the header, file has {body}",
            count.saturating_mul(ENTRY_BYTES as u64)
        )));
    }
    let mut episodes: Vec<Episode> = Vec::new();
    let mut piece = vec![0u8; PIECE_ENTRIES.min(count as usize) * ENTRY_BYTES];
    let mut done = 0u64;
    while done < count {
        let n = (count - done).min(PIECE_ENTRIES as u64) as usize;
        let buf = &mut piece[..n * ENTRY_BYTES];
        read_at(buf, HEADER_BYTES as u64 + done * ENTRY_BYTES as u64)?;
        episodes
            .try_reserve(n)
            .map_err(|_| too_large(path, "the episode table", count as usize, ENTRY_BYTES))?;
        for c in buf.chunks_exact(ENTRY_BYTES) {
            let e = Episode {
                task: u32_at(c, 0),
                shard: u32_at(c, 4),
                first_row: u64_at(c, 8),
                length: u64_at(c, 16),
            };
            check(episodes.len(), &e)?;
            episodes.push(e);
        }
        done += n as u64;
    }
    Ok(episodes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_errors() {
        let eps = vec![
            Episode {
                task: 0,
                shard: 0,
                first_row: 0,
                length: 5,
            },
            Episode {
                task: 2,
                shard: 1,
                first_row: 0,
                length: 1 << 40,
            },
        ];
        let bytes = encode(&eps);
        assert_eq!(bytes.len(), HEADER_BYTES + 2 * ENTRY_BYTES);
        let p = Path::new("episodes.bin");
        let dec = |b: &[u8], n: u64| {
            decode(
                p,
                b.len() as u64,
                n,
                |buf, at| {
                    buf.copy_from_slice(&b[at as usize..at as usize + buf.len()]);
                    Ok(())
                },
                |_, _| Ok(()),
            )
        };
        assert_eq!(dec(&bytes, 2).unwrap(), eps);
        assert!(dec(&bytes, 3)
            .unwrap_err()
            .to_string()
            .contains("manifest says 3"));
        assert!(dec(&bytes[..bytes.len() - 1], 2).is_err());
        let mut bad = bytes.clone();
        bad[0] = b'X';
        assert!(dec(&bad, 2).unwrap_err().to_string().contains("magic"));
        assert!(dec(&bytes[..10], 2).is_err());
    }
}

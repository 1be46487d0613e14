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

/// Decodes the table; checks the header and that the byte count matches `expected_count`.
pub fn decode(path: &Path, bytes: &[u8], expected_count: u64) -> Result<Vec<Episode>> {
    let bad = |reason: String| StoreError::BadEpisodeTable {
        path: path.into(),
        reason,
    };
    if bytes.len() < HEADER_BYTES {
        return Err(bad(format!(
            "{} bytes is shorter than the {HEADER_BYTES}-byte header",
            bytes.len()
        )));
    }
    if &bytes[..8] != MAGIC {
        return Err(bad(format!(
            "magic is {:?}, expected {:?}",
            &bytes[..8],
            MAGIC
        )));
    }
    let version = u32_at(bytes, 8);
    if version != TABLE_VERSION {
        return Err(bad(format!(
            "table version is {version}, this library reads {TABLE_VERSION}"
        )));
    }
    let count = u64_at(bytes, 16);
    if count != expected_count {
        return Err(bad(format!(
            "header holds {count} episodes, manifest says {expected_count}"
        )));
    }
    let body = (bytes.len() - HEADER_BYTES) as u64;
    if count.checked_mul(ENTRY_BYTES as u64) != Some(body) {
        return Err(bad(format!(
            "{count} entries need {} bytes after the header, file has {body}",
            count.saturating_mul(ENTRY_BYTES as u64)
        )));
    }
    Ok(bytes[HEADER_BYTES..]
        .chunks_exact(ENTRY_BYTES)
        .map(|c| Episode {
            task: u32_at(c, 0),
            shard: u32_at(c, 4),
            first_row: u64_at(c, 8),
            length: u64_at(c, 16),
        })
        .collect())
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
        assert_eq!(decode(p, &bytes, 2).unwrap(), eps);
        assert!(decode(p, &bytes, 3)
            .unwrap_err()
            .to_string()
            .contains("manifest says 3"));
        assert!(decode(p, &bytes[..bytes.len() - 1], 2).is_err());
        let mut bad = bytes.clone();
        bad[0] = b'X';
        assert!(decode(p, &bad, 2)
            .unwrap_err()
            .to_string()
            .contains("magic"));
        assert!(decode(p, &bytes[..10], 2).is_err());
    }
}

//! Just enough safetensors to write shards and to check their headers on open.
//!
//! A shard is `u64` LE header length `n`, `n` bytes of JSON (padded with spaces so the data
//! starts 8-byte aligned), then the tensors' bytes, back to back as the format requires.
//! Each feature is one `[N, *shape]` tensor named after it.

use std::path::Path;

use serde_json::{json, Map, Value};

use super::error::{Result, StoreError};
use super::manifest::{Feature, Schema, FORMAT_NAME};

/// Largest header we accept; safetensors uses the same 100 MB bound against hostile files.
pub const MAX_HEADER_BYTES: u64 = 100_000_000;

/// Tensor order in a shard: widest elements first, so that every tensor starts at a multiple
/// of its element size (safetensors forbids gaps, so this is the only way to align them all).
pub fn layout_order(schema: &Schema) -> Vec<usize> {
    let mut order: Vec<usize> = (0..schema.0.len()).collect();
    order.sort_by_key(|&i| std::cmp::Reverse(schema.0[i].dtype.size()));
    order
}

/// The header bytes (length prefix included) and, per feature in schema order, the byte
/// offset of its data from the start of the file.
pub fn encode_header(schema: &Schema, num_frames: u64, shard: usize) -> (Vec<u8>, Vec<u64>) {
    let mut map = Map::new();
    map.insert(
        "__metadata__".into(),
        json!({"format": FORMAT_NAME, "shard": shard.to_string()}),
    );
    let mut rel = vec![0u64; schema.0.len()];
    let mut at = 0u64;
    for i in layout_order(schema) {
        let f = &schema.0[i];
        let bytes = num_frames * f.row_bytes();
        let mut shape = vec![num_frames];
        shape.extend(&f.shape);
        map.insert(
            f.name.clone(),
            json!({"dtype": f.dtype.safetensors_code(), "shape": shape, "data_offsets": [at, at + bytes]}),
        );
        rel[i] = at;
        at += bytes;
    }
    let mut text = serde_json::to_vec(&Value::Object(map)).expect("header serialises");
    while !(8 + text.len()).is_multiple_of(8) {
        text.push(b' ');
    }
    let mut out = (text.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&text);
    let data_start = out.len() as u64;
    (out, rel.into_iter().map(|r| r + data_start).collect())
}

/// Length of the JSON header, from the first 8 bytes of a shard of `file_len` bytes.
pub fn header_len(path: &Path, prefix: &[u8], file_len: u64) -> Result<u64> {
    let bad = |reason: String| StoreError::BadShardHeader {
        path: path.into(),
        reason,
    };
    if prefix.len() < 8 {
        return Err(bad(format!(
            "file is {file_len} bytes, shorter than the 8-byte length prefix"
        )));
    }
    let n = u64::from_le_bytes(prefix[..8].try_into().expect("8 bytes"));
    if n > MAX_HEADER_BYTES || n.saturating_add(8) > file_len {
        return Err(bad(format!(
            "header length {n} does not fit in a file of {file_len} bytes"
        )));
    }
    Ok(n)
}

fn as_u64s(v: Option<&Value>) -> Option<Vec<u64>> {
    v?.as_array()?.iter().map(Value::as_u64).collect()
}

/// Checks a shard header against the schema and frame count; returns each feature's absolute
/// data offset (schema order).
pub fn check_header(
    path: &Path,
    header: &[u8],
    schema: &Schema,
    num_frames: u64,
    file_len: u64,
) -> Result<Vec<u64>> {
    let bad = |reason: String| StoreError::BadShardHeader {
        path: path.into(),
        reason,
    };
    let value: Value = serde_json::from_slice(header)
        .map_err(|e| bad(format!("header is not valid JSON: {e}")))?;
    let Value::Object(map) = value else {
        return Err(bad("header is not a JSON object".into()));
    };
    let data_start = 8 + header.len() as u64;
    let data_len = file_len - data_start;
    let mut offsets = vec![0u64; schema.0.len()];
    let mut spans: Vec<(u64, u64)> = Vec::with_capacity(schema.0.len());
    for (name, entry) in &map {
        if name == "__metadata__" {
            continue;
        }
        let Some((i, f)) = schema.get(name) else {
            return Err(bad(format!(
                "tensor {name:?} is not a feature of the manifest schema ({})",
                schema.names().join(", ")
            )));
        };
        check_tensor(f, entry, num_frames).map_err(|r| bad(format!("tensor {name:?}: {r}")))?;
        let off = as_u64s(entry.get("data_offsets")).expect("checked by check_tensor");
        offsets[i] = data_start + off[0];
        spans.push((off[0], off[1]));
    }
    if let Some(missing) = schema.0.iter().find(|f| !map.contains_key(&f.name)) {
        return Err(bad(format!(
            "feature {:?} of the manifest has no tensor",
            missing.name
        )));
    }
    // The safetensors rule: tensors tile the data area exactly, no gaps, no overlaps.
    spans.sort_unstable();
    let mut at = 0u64;
    for (s, e) in spans {
        if s != at {
            return Err(bad(format!(
                "tensor data at [{s}, {e}) does not start where the previous one ends ({at})"
            )));
        }
        at = e;
    }
    if at != data_len {
        return Err(bad(format!(
            "tensors cover {at} bytes but the data area after the header is {data_len} bytes"
        )));
    }
    Ok(offsets)
}

fn check_tensor(f: &Feature, entry: &Value, num_frames: u64) -> std::result::Result<(), String> {
    let dtype = entry
        .get("dtype")
        .and_then(Value::as_str)
        .ok_or("no dtype")?;
    if dtype != f.dtype.safetensors_code() {
        return Err(format!(
            "dtype is {dtype:?}, manifest says {} ({:?})",
            f.dtype,
            f.dtype.safetensors_code()
        ));
    }
    let shape = as_u64s(entry.get("shape")).ok_or("shape is not a list of integers")?;
    let mut expected = vec![num_frames];
    expected.extend(&f.shape);
    if shape != expected {
        return Err(format!("shape is {shape:?}, manifest says {expected:?}"));
    }
    let off = as_u64s(entry.get("data_offsets")).ok_or("data_offsets is not a list of integers")?;
    let [s, e] = off[..] else {
        return Err(format!("data_offsets {off:?} is not [begin, end]"));
    };
    let want = num_frames.saturating_mul(f.row_bytes());
    if e < s || e - s != want {
        return Err(format!(
            "data_offsets [{s}, {e}] span {} bytes, {num_frames} frames need {want}",
            e.wrapping_sub(s) as i64
        ));
    }
    Ok(())
}

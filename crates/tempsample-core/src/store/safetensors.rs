//! Just enough safetensors to write shards and to check their headers on open.
//!
//! A shard is `u64` LE header length `n`, `n` bytes of JSON (padded with spaces so the data
//! starts 8-byte aligned), then the tensors' bytes, back to back as the format requires.
//! Each numeric feature is one `[N, *shape]` tensor named after it. An image feature is two:
//! `name`, a `U8` blob `[L]` holding the N encoded images back to back, and
//! `name#offsets`, `I64` `[N + 1]`, where image `i` is `blob[offsets[i]..offsets[i + 1]]`.

use std::path::Path;

use serde_json::{json, Map, Value};

use super::dtype::DType;
use super::error::{Result, StoreError};
use super::manifest::{Feature, Schema, FORMAT_NAME, IMAGE_OFFSETS_SUFFIX};

/// Largest header we accept; safetensors uses the same 100 MB bound against hostile files.
pub const MAX_HEADER_BYTES: u64 = 100_000_000;

/// Which of a feature's tensors a [`Tensor`] is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TensorRole {
    /// A numeric feature's `[N, *shape]` rows, or an image feature's blob of encoded bytes.
    Data,
    /// An image feature's `[N + 1]` offsets into its blob.
    ImageOffsets,
}

/// One tensor of a shard, in file order.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Tensor {
    pub feature: usize,
    pub role: TensorRole,
    pub dtype: DType,
    pub shape: Vec<u64>,
    pub bytes: u64,
}

/// A shard's tensors in file order: widest elements first, so that every tensor starts at a
/// multiple of its element size (safetensors forbids gaps, so this is the only way to align
/// them all); schema order among equals. `blob_bytes[i]` is the blob length of image
/// feature `i` (ignored for numeric features).
pub fn shard_tensors(schema: &Schema, num_frames: u64, blob_bytes: &[u64]) -> Vec<Tensor> {
    let mut out = Vec::with_capacity(schema.0.len() + 1);
    for (i, f) in schema.0.iter().enumerate() {
        if f.is_image() {
            out.push(Tensor {
                feature: i,
                role: TensorRole::ImageOffsets,
                dtype: DType::I64,
                shape: vec![num_frames + 1],
                bytes: (num_frames + 1) * 8,
            });
            out.push(Tensor {
                feature: i,
                role: TensorRole::Data,
                dtype: DType::U8,
                shape: vec![blob_bytes[i]],
                bytes: blob_bytes[i],
            });
        } else {
            let mut shape = vec![num_frames];
            shape.extend(&f.shape);
            out.push(Tensor {
                feature: i,
                role: TensorRole::Data,
                dtype: f.dtype,
                shape,
                bytes: num_frames * f.row_bytes(),
            });
        }
    }
    out.sort_by_key(|t| std::cmp::Reverse(t.dtype.size()));
    out
}

/// The header bytes (length prefix included) for `tensors` (from [`shard_tensors`]).
pub fn encode_header(schema: &Schema, tensors: &[Tensor], shard: usize) -> Vec<u8> {
    let mut map = Map::new();
    map.insert(
        "__metadata__".into(),
        json!({"format": FORMAT_NAME, "shard": shard.to_string()}),
    );
    let mut at = 0u64;
    for t in tensors {
        let f = &schema.0[t.feature];
        let name = match t.role {
            TensorRole::Data => f.name.clone(),
            TensorRole::ImageOffsets => f.offsets_tensor_name(),
        };
        map.insert(
            name,
            json!({"dtype": t.dtype.safetensors_code(), "shape": t.shape, "data_offsets": [at, at + t.bytes]}),
        );
        at += t.bytes;
    }
    let mut text = serde_json::to_vec(&Value::Object(map)).expect("header serialises");
    while !(8 + text.len()).is_multiple_of(8) {
        text.push(b' ');
    }
    let mut out = (text.len() as u64).to_le_bytes().to_vec();
    out.extend_from_slice(&text);
    out
}

/// Where one feature's data lies in a shard file (absolute byte offsets).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FeatureSpan {
    /// Start of the rows (numeric) or of the blob (image).
    pub data: u64,
    /// Image features: start of the `[N + 1]` offsets tensor and length of the blob.
    pub image_offsets: u64,
    pub blob_bytes: u64,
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

/// Checks a shard header against the schema and frame count; returns where each feature's
/// data lies (schema order). An image feature's offsets are checked later, against the data.
pub fn check_header(
    path: &Path,
    header: &[u8],
    schema: &Schema,
    num_frames: u64,
    file_len: u64,
) -> Result<Vec<FeatureSpan>> {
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
    let mut offsets = vec![FeatureSpan::default(); schema.0.len()];
    let mut spans: Vec<(u64, u64)> = Vec::with_capacity(schema.0.len());
    for (name, entry) in &map {
        if name == "__metadata__" {
            continue;
        }
        let (found, role) = match name.strip_suffix(IMAGE_OFFSETS_SUFFIX) {
            Some(base) => (
                schema.get(base).filter(|(_, f)| f.is_image()),
                TensorRole::ImageOffsets,
            ),
            None => (schema.get(name), TensorRole::Data),
        };
        let Some((i, f)) = found else {
            return Err(bad(format!(
                "tensor {name:?} is not a feature of the manifest schema ({})",
                schema.names().join(", ")
            )));
        };
        check_tensor(f, role, entry, num_frames)
            .map_err(|r| bad(format!("tensor {name:?}: {r}")))?;
        let off = as_u64s(entry.get("data_offsets")).expect("checked by check_tensor");
        match role {
            TensorRole::Data => {
                offsets[i].data = data_start + off[0];
                offsets[i].blob_bytes = off[1] - off[0];
            }
            TensorRole::ImageOffsets => offsets[i].image_offsets = data_start + off[0],
        }
        spans.push((off[0], off[1]));
    }
    for f in &schema.0 {
        let missing = if !map.contains_key(&f.name) {
            Some(f.name.clone())
        } else if f.is_image() && !map.contains_key(&f.offsets_tensor_name()) {
            Some(f.offsets_tensor_name())
        } else {
            None
        };
        if let Some(missing) = missing {
            return Err(bad(format!(
                "feature {:?} of the manifest has no tensor {missing:?}",
                f.name
            )));
        }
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

/// Checks an image feature's offsets (`[N + 1]` little-endian i64, as read from the shard):
/// they start at 0, grow strictly (no frame is empty) and end at the blob's length, so every
/// frame's bytes lie inside the blob.
pub fn check_image_offsets(path: &Path, feature: &str, raw: &[u8], blob_bytes: u64) -> Result<()> {
    let bad = |reason: String| StoreError::BadShardHeader {
        path: path.into(),
        reason: format!("image feature {feature:?}: {reason}"),
    };
    let mut prev: Option<i64> = None;
    let n = raw.len() / 8;
    for (i, c) in raw.chunks_exact(8).enumerate() {
        let v = i64::from_le_bytes(c.try_into().expect("8 bytes"));
        match prev {
            None if v != 0 => return Err(bad(format!("offsets[0] is {v}, must be 0"))),
            Some(p) if v <= p => {
                return Err(bad(format!(
                    "offsets[{i}] = {v} is not greater than offsets[{}] = {p} (frame {} would be \
                     empty or overlap)",
                    i - 1,
                    i - 1
                )))
            }
            _ => {}
        }
        prev = Some(v);
    }
    let last = prev.unwrap_or(0);
    if last < 0 || last as u64 != blob_bytes {
        return Err(bad(format!(
            "offsets[{}] = {last} but the blob holds {blob_bytes} bytes",
            n.saturating_sub(1)
        )));
    }
    Ok(())
}

fn check_tensor(
    f: &Feature,
    role: TensorRole,
    entry: &Value,
    num_frames: u64,
) -> std::result::Result<(), String> {
    let dtype = entry
        .get("dtype")
        .and_then(Value::as_str)
        .ok_or("no dtype")?;
    let want_dtype = match role {
        TensorRole::ImageOffsets => DType::I64,
        TensorRole::Data => f.dtype,
    };
    if dtype != want_dtype.safetensors_code() {
        return Err(format!(
            "dtype is {dtype:?}, manifest says {} ({:?})",
            want_dtype,
            want_dtype.safetensors_code()
        ));
    }
    let shape = as_u64s(entry.get("shape")).ok_or("shape is not a list of integers")?;
    let off = as_u64s(entry.get("data_offsets")).ok_or("data_offsets is not a list of integers")?;
    let [s, e] = off[..] else {
        return Err(format!("data_offsets {off:?} is not [begin, end]"));
    };
    let want = match (role, f.is_image()) {
        (TensorRole::Data, true) => {
            // The blob: any length, as long as its shape says it.
            if shape.len() != 1 {
                return Err(format!(
                    "shape is {shape:?}, an image blob is one-dimensional [bytes]"
                ));
            }
            shape[0]
        }
        (TensorRole::ImageOffsets, _) => {
            let expected = vec![num_frames.saturating_add(1)];
            if shape != expected {
                return Err(format!(
                    "shape is {shape:?}, {num_frames} frames need {expected:?}"
                ));
            }
            expected[0].saturating_mul(8)
        }
        (TensorRole::Data, false) => {
            let mut expected = vec![num_frames];
            expected.extend(&f.shape);
            if shape != expected {
                return Err(format!("shape is {shape:?}, manifest says {expected:?}"));
            }
            num_frames.saturating_mul(f.row_bytes())
        }
    };
    if e < s || e - s != want {
        return Err(format!(
            "data_offsets [{s}, {e}] span {} bytes, {num_frames} frames need {want}",
            e.wrapping_sub(s) as i64
        ));
    }
    Ok(())
}

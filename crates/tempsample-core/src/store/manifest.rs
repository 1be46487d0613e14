//! `manifest.json`: the format name and version, the feature schema, tasks, files and totals.

use std::fmt;
use std::path::Path;

use serde::de::{self, MapAccess, Visitor};
use serde::ser::SerializeMap;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use super::dtype::DType;
use super::error::{Result, StoreError};
use super::image::ImageSpec;
use super::table;

/// Value of the manifest's `format` field.
pub const FORMAT_NAME: &str = "tempsample-store";
/// The manifest version this library writes. Version 2 is version 1 plus the optional
/// `stats` entry (`stats.json`); version 3 adds image features (`"dtype": "image"`). All
/// three are read.
pub const FORMAT_VERSION: u32 = 3;
/// Manifest versions this library reads.
pub const READ_VERSIONS: [u32; 3] = [1, 2, 3];
/// Suffix of the offsets tensor that accompanies an image feature's blob in each shard.
pub const IMAGE_OFFSETS_SUFFIX: &str = "#offsets";
/// Version of the `episodes.bin` layout (unchanged since format version 1).
pub const TABLE_VERSION: u32 = 1;
/// Largest `manifest.json` we read: a store with 100,000 shards has a manifest of ~15 MB.
pub const MAX_MANIFEST_BYTES: u64 = 256 << 20;
pub const MANIFEST_FILE: &str = "manifest.json";
pub const EPISODES_FILE: &str = "episodes.bin";
pub const SHARDS_DIR: &str = "shards";
pub const LOCK_FILE: &str = ".tempsample-writer.lock";

/// File name (relative to the store root) of shard `i`.
pub fn shard_file_name(i: usize) -> String {
    format!("{SHARDS_DIR}/shard-{i:06}.safetensors")
}

/// One feature: element type and per-frame shape, as in LeRobot's `info.json`.
///
/// An image feature (`"dtype": "image"`) has `dtype` `U8` and `shape` `[H, W, C]`: what a
/// gather decodes it into. Its frames are stored encoded (see [`ImageSpec`]).
#[derive(Clone, Debug, PartialEq)]
pub struct Feature {
    pub name: String,
    pub dtype: DType,
    pub shape: Vec<u64>,
    /// LeRobot's optional `names` annotation, kept verbatim.
    pub names: Option<serde_json::Value>,
    /// `Some` for an image feature.
    pub image: Option<ImageSpec>,
}

impl Feature {
    pub fn is_image(&self) -> bool {
        self.image.is_some()
    }

    /// The manifest's dtype spelling (`"image"` for image features).
    pub fn dtype_name(&self) -> &'static str {
        if self.is_image() {
            "image"
        } else {
            self.dtype.name()
        }
    }

    /// Name of the offsets tensor of an image feature in a shard.
    pub fn offsets_tensor_name(&self) -> String {
        format!("{}{IMAGE_OFFSETS_SUFFIX}", self.name)
    }

    /// Elements per frame.
    pub fn elements(&self) -> u64 {
        self.shape.iter().product()
    }

    /// Bytes per frame.
    pub fn row_bytes(&self) -> u64 {
        self.elements() * self.dtype.size() as u64
    }
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct FeatureJson {
    dtype: String,
    shape: Vec<serde_json::Value>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    names: Option<serde_json::Value>,
    /// Image features only: `"jpeg"` or `"png"`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    encoding: Option<String>,
}

/// The feature schema in declaration order (JSON objects keep their order on disk, and the
/// Python dict a user declares has one, so we keep it instead of sorting by name).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Schema(pub Vec<Feature>);

impl Schema {
    /// Parses `{"name": {"dtype": ..., "shape": [...]}, ...}` and validates every entry.
    pub fn from_json(text: &str) -> Result<Schema> {
        serde_json::from_str::<Schema>(text).map_err(|e| {
            let msg = e.to_string();
            // Our own validation errors travel through serde as custom messages.
            match msg.split_once("\u{1}") {
                Some((feature, reason)) => StoreError::InvalidSchema {
                    feature: feature.to_string(),
                    reason: reason
                        .split(" at line ")
                        .next()
                        .unwrap_or(reason)
                        .to_string(),
                },
                None => StoreError::InvalidSchema {
                    feature: "<schema>".into(),
                    reason: msg,
                },
            }
        })
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("schema serialises")
    }

    pub fn get(&self, name: &str) -> Option<(usize, &Feature)> {
        self.0.iter().enumerate().find(|(_, f)| f.name == name)
    }

    pub fn names(&self) -> Vec<String> {
        self.0.iter().map(|f| f.name.clone()).collect()
    }

    /// Bytes of one frame over all features.
    pub fn frame_bytes(&self) -> u64 {
        self.0.iter().map(Feature::row_bytes).sum()
    }

    pub fn has_images(&self) -> bool {
        self.0.iter().any(Feature::is_image)
    }
}

fn parse_feature(name: &str, raw: FeatureJson) -> std::result::Result<Feature, String> {
    let is_image = raw.dtype == "image";
    let dtype = if is_image {
        DType::U8
    } else {
        DType::from_name(&raw.dtype).ok_or_else(|| {
            format!(
                "dtype {:?} is not supported; use one of {}, or \"image\" with an \"encoding\"",
                raw.dtype,
                DType::all_names()
            )
        })?
    };
    if !is_image && raw.encoding.is_some() {
        return Err(format!(
            "\"encoding\" is only for image features (\"dtype\": \"image\"), this one has dtype {:?}",
            raw.dtype
        ));
    }
    let mut shape = Vec::with_capacity(raw.shape.len());
    for dim in &raw.shape {
        match dim.as_u64() {
            Some(d) if d > 0 => shape.push(d),
            _ => {
                return Err(format!(
                    "shape {:?} must be a list of integers > 0",
                    raw.shape
                ))
            }
        }
    }
    let elements = shape.iter().try_fold(1u64, |acc, &d| acc.checked_mul(d));
    match elements.and_then(|e| e.checked_mul(dtype.size() as u64)) {
        Some(bytes) if bytes <= 1 << 40 => {}
        _ => return Err(format!("shape {shape:?} is too large for one frame")),
    }
    if name.is_empty() {
        return Err("feature names must not be empty".into());
    }
    if name.starts_with("__") {
        return Err("feature names starting with '__' are reserved by safetensors".into());
    }
    if name.ends_with(IMAGE_OFFSETS_SUFFIX) {
        return Err(format!(
            "feature names ending in {IMAGE_OFFSETS_SUFFIX:?} are reserved for the offsets of image features"
        ));
    }
    let image = if is_image {
        let encoding = raw
            .encoding
            .as_deref()
            .ok_or("an image feature needs \"encoding\": \"jpeg\" or \"png\"")?;
        Some(ImageSpec::new(encoding, &shape)?)
    } else {
        None
    };
    Ok(Feature {
        name: name.to_string(),
        dtype,
        shape,
        names: raw.names,
        image,
    })
}

impl Serialize for Schema {
    fn serialize<S: Serializer>(&self, serializer: S) -> std::result::Result<S::Ok, S::Error> {
        let mut map = serializer.serialize_map(Some(self.0.len()))?;
        for f in &self.0 {
            let raw = FeatureJson {
                dtype: f.dtype_name().to_string(),
                shape: f.shape.iter().map(|&d| d.into()).collect(),
                names: f.names.clone(),
                encoding: f.image.map(|i| i.encoding.name().to_string()),
            };
            map.serialize_entry(&f.name, &raw)?;
        }
        map.end()
    }
}

impl<'de> Deserialize<'de> for Schema {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> std::result::Result<Schema, D::Error> {
        struct SchemaVisitor;
        impl<'de> Visitor<'de> for SchemaVisitor {
            type Value = Schema;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("an object mapping feature names to {\"dtype\", \"shape\"}")
            }
            fn visit_map<A: MapAccess<'de>>(
                self,
                mut map: A,
            ) -> std::result::Result<Schema, A::Error> {
                let mut out: Vec<Feature> = Vec::new();
                while let Some(name) = map.next_key::<String>()? {
                    let raw: FeatureJson = map
                        .next_value()
                        .map_err(|e| de::Error::custom(format!("{name}\u{1}{e}")))?;
                    if out.iter().any(|f| f.name == name) {
                        return Err(de::Error::custom(format!("{name}\u{1}declared twice")));
                    }
                    let feature = parse_feature(&name, raw)
                        .map_err(|e| de::Error::custom(format!("{name}\u{1}{e}")))?;
                    out.push(feature);
                }
                if out.is_empty() {
                    return Err(de::Error::custom(
                        "<schema>\u{1}at least one feature is required",
                    ));
                }
                Ok(Schema(out))
            }
        }
        deserializer.deserialize_map(SchemaVisitor)
    }
}

/// A task: its name and optional language instruction.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Task {
    pub name: String,
    #[serde(default)]
    pub instruction: Option<String>,
}

/// Checksums are hex strings: JSON numbers above 2^53 lose precision in many readers.
fn ser_hex<S: Serializer>(v: &u64, s: S) -> std::result::Result<S::Ok, S::Error> {
    s.serialize_str(&format!("{v:016x}"))
}

fn de_hex<'de, D: Deserializer<'de>>(d: D) -> std::result::Result<u64, D::Error> {
    let s = String::deserialize(d)?;
    // `from_str_radix` accepts a leading sign ("+123456789abcdef"): require 16 hex digits.
    if s.len() != 16 || !s.bytes().all(|b| b.is_ascii_hexdigit()) {
        return Err(de::Error::custom(format!(
            "checksum {s:?} is not 16 hex digits"
        )));
    }
    u64::from_str_radix(&s, 16).map_err(|_| de::Error::custom(format!("checksum {s:?} is not hex")))
}

/// A data file listed in the manifest.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ShardEntry {
    /// Path relative to the store root.
    pub file: String,
    pub num_frames: u64,
    pub num_bytes: u64,
    #[serde(serialize_with = "ser_hex", deserialize_with = "de_hex")]
    pub xxh3_64: u64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EpisodeTableEntry {
    pub file: String,
    pub num_episodes: u64,
    pub num_bytes: u64,
    #[serde(serialize_with = "ser_hex", deserialize_with = "de_hex")]
    pub xxh3_64: u64,
}

/// The statistics file (`stats.json`, format version 2): size and checksum, like a shard.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StatsEntry {
    pub file: String,
    pub num_bytes: u64,
    #[serde(serialize_with = "ser_hex", deserialize_with = "de_hex")]
    pub xxh3_64: u64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Totals {
    pub num_frames: u64,
    pub num_episodes: u64,
    pub num_tasks: u64,
    pub num_shards: u64,
    /// Bytes of the shard files together.
    pub num_bytes: u64,
}

/// The parsed `manifest.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format: String,
    pub version: u32,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub created_by: Option<String>,
    pub features: Schema,
    pub tasks: Vec<Task>,
    pub episodes: EpisodeTableEntry,
    pub shards: Vec<ShardEntry>,
    pub totals: Totals,
    /// Per-feature statistics (version 2; absent in version 1 and when the writer skipped them).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stats: Option<StatsEntry>,
}

#[derive(Deserialize)]
struct Header {
    format: serde_json::Value,
    version: serde_json::Value,
}

impl Manifest {
    /// Parses and checks a manifest's own consistency (no file access).
    pub fn parse(path: &Path, text: &str) -> Result<Manifest> {
        // Format and version first, so that a future version with other fields reports the
        // version instead of an unknown field.
        let header: Header = serde_json::from_str(text).map_err(|e| StoreError::BadManifest {
            path: path.into(),
            reason: format!("not a tempsample-store manifest: {e}"),
        })?;
        if header.format.as_str() != Some(FORMAT_NAME) {
            return Err(StoreError::UnsupportedFormat {
                path: path.into(),
                field: "format",
                found: header.format.to_string(),
                expected: FORMAT_NAME.into(),
            });
        }
        let readable = header
            .version
            .as_u64()
            .is_some_and(|v| READ_VERSIONS.iter().any(|&r| u64::from(r) == v));
        if !readable {
            return Err(StoreError::UnsupportedFormat {
                path: path.into(),
                field: "version",
                found: header.version.to_string(),
                expected: READ_VERSIONS.map(|v| v.to_string()).join(" or "),
            });
        }
        let m: Manifest = serde_json::from_str(text).map_err(|e| StoreError::BadManifest {
            path: path.into(),
            reason: e.to_string().replace('\u{1}', ": "),
        })?;
        m.check(path)?;
        Ok(m)
    }

    fn check(&self, path: &Path) -> Result<()> {
        let bad = |reason: String| {
            Err(StoreError::BadManifest {
                path: path.into(),
                reason,
            })
        };
        let t = &self.totals;
        if t.num_shards != self.shards.len() as u64 {
            return bad(format!(
                "totals.num_shards is {} but the shard list has {} entries",
                t.num_shards,
                self.shards.len()
            ));
        }
        if t.num_tasks != self.tasks.len() as u64 {
            return bad(format!(
                "totals.num_tasks is {} but the task list has {} entries",
                t.num_tasks,
                self.tasks.len()
            ));
        }
        if t.num_episodes != self.episodes.num_episodes {
            return bad(format!(
                "totals.num_episodes is {} but episodes.num_episodes is {}",
                t.num_episodes, self.episodes.num_episodes
            ));
        }
        let frames = self
            .shards
            .iter()
            .try_fold(0u64, |a, s| a.checked_add(s.num_frames));
        if frames != Some(t.num_frames) {
            return bad(format!(
                "totals.num_frames is {} but the shards hold {} frames",
                t.num_frames,
                frames.map_or("too many".into(), |f| f.to_string())
            ));
        }
        let bytes = self
            .shards
            .iter()
            .try_fold(0u64, |a, s| a.checked_add(s.num_bytes));
        if bytes != Some(t.num_bytes) {
            return bad(format!(
                "totals.num_bytes is {} but the shards hold {} bytes",
                t.num_bytes,
                bytes.map_or("too many".into(), |b| b.to_string())
            ));
        }
        // Lets gather compute global ids in i64 without overflow checks.
        if t.num_episodes > u64::from(u32::MAX) {
            return bad(format!(
                "totals.num_episodes {} is too large",
                t.num_episodes
            ));
        }
        if t.num_frames > i64::MAX as u64 / 2 {
            return bad(format!("totals.num_frames {} is too large", t.num_frames));
        }
        let mut seen = std::collections::HashSet::with_capacity(self.tasks.len());
        for task in &self.tasks {
            if !seen.insert(task.name.as_str()) {
                return bad(format!("task name {:?} appears twice in tasks", task.name));
            }
        }
        if let Err(why) = check_relative_path(&self.episodes.file) {
            return bad(format!("episodes.file {:?} {why}", self.episodes.file));
        }
        let want_table = (table::HEADER_BYTES as u64).checked_add(
            self.episodes
                .num_episodes
                .saturating_mul(table::ENTRY_BYTES as u64),
        );
        if want_table != Some(self.episodes.num_bytes) {
            return bad(format!(
                "episodes.num_bytes is {} but a table of {} episodes has {} bytes",
                self.episodes.num_bytes,
                self.episodes.num_episodes,
                want_table.map_or("too many".into(), |b| b.to_string())
            ));
        }
        if let Some(f) = self.features.0.iter().find(|f| f.is_image()) {
            if self.version < 3 {
                return bad(format!(
                    "feature {:?} is an image feature, which needs format version 3; the manifest \
                     says version {}",
                    f.name, self.version
                ));
            }
        }
        if let Some(st) = &self.stats {
            if self.version < 2 {
                return bad(format!(
                    "a \"stats\" entry needs format version 2, the manifest says version {}",
                    self.version
                ));
            }
            if let Err(why) = check_relative_path(&st.file) {
                return bad(format!("stats.file {:?} {why}", st.file));
            }
        }
        let mut seen = std::collections::HashSet::with_capacity(self.shards.len());
        for (i, s) in self.shards.iter().enumerate() {
            if let Err(why) = check_relative_path(&s.file) {
                return bad(format!("shards[{i}].file {:?} {why}", s.file));
            }
            if s.num_frames == 0 {
                return bad(format!("shards[{i}] ({}) has num_frames 0", s.file));
            }
            if !seen.insert(s.file.as_str()) {
                return bad(format!("shards[{i}].file {:?} is listed twice", s.file));
            }
        }
        Ok(())
    }

    /// Every file the manifest lists, as `(manifest field, relative path)`.
    pub fn files(&self) -> Vec<(String, &str)> {
        let mut out = vec![("episodes.file".to_string(), self.episodes.file.as_str())];
        if let Some(st) = &self.stats {
            out.push(("stats.file".to_string(), st.file.as_str()));
        }
        for (i, s) in self.shards.iter().enumerate() {
            out.push((format!("shards[{i}].file"), s.file.as_str()));
        }
        out
    }

    pub fn to_json_pretty(&self) -> String {
        let mut s = serde_json::to_string_pretty(self).expect("manifest serialises");
        s.push('\n');
        s
    }
}

/// A manifest path must name a file strictly inside the store: relative, `/`-separated
/// plain names only (no `..`, no `.`, no empty parts, no backslashes, no NUL). Symlinks are
/// checked where the files are opened ([`confine`]).
pub fn check_relative_path(file: &str) -> std::result::Result<(), String> {
    if file.is_empty() {
        return Err("is empty".into());
    }
    if file.starts_with('/') {
        return Err("is an absolute path; paths must be relative to the store directory".into());
    }
    if file.contains('\\') || file.contains('\0') {
        return Err("holds a backslash or NUL byte".into());
    }
    for part in file.split('/') {
        match part {
            "" => return Err("has an empty path component".into()),
            "." => return Err("has a '.' component".into()),
            ".." => return Err("leaves the store directory ('..')".into()),
            _ => {}
        }
    }
    Ok(())
}

/// Resolves `root/file` (symlinks included) and checks that it stays inside `root`, whose
/// canonical form is `canonical_root`. A symlink that points inside the store is accepted;
/// one that leads out of it is a `BadManifest` naming the manifest field. A file that does
/// not exist is left for the caller to report as not found.
pub fn confine(
    manifest_path: &Path,
    canonical_root: &Path,
    root: &Path,
    field: &str,
    file: &str,
) -> Result<()> {
    let full = root.join(file);
    match std::fs::canonicalize(&full) {
        Ok(real) if real.starts_with(canonical_root) => Ok(()),
        Ok(real) => Err(StoreError::BadManifest {
            path: manifest_path.into(),
            reason: format!(
                "{field} {file:?} resolves to {}, outside the store directory {} \
                 (a symlink leaving the store)",
                real.display(),
                canonical_root.display()
            ),
        }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(StoreError::io(full, "resolve", e)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relative_paths_are_confined() {
        for ok in ["episodes.bin", "shards/shard-000000.safetensors", "a..b"] {
            assert!(check_relative_path(ok).is_ok(), "{ok}");
        }
        for bad in [
            "",
            "/etc/passwd",
            "../x",
            "shards/../../x",
            "./x",
            "a//b",
            "a\\b",
            "x/..",
        ] {
            assert!(check_relative_path(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn schema_keeps_order_and_validates() {
        let s = Schema::from_json(
            r#"{"b": {"dtype": "float32", "shape": [7]}, "a": {"dtype": "uint8", "shape": [2, 3], "names": ["x"]}}"#,
        )
        .unwrap();
        assert_eq!(s.names(), ["b", "a"]);
        assert_eq!(s.0[1].row_bytes(), 6);
        let back = Schema::from_json(&s.to_json()).unwrap();
        assert_eq!(back, s);

        let err = Schema::from_json(r#"{"x": {"dtype": "video", "shape": [3]}}"#).unwrap_err();
        assert!(
            matches!(&err, StoreError::InvalidSchema { feature, .. } if feature == "x"),
            "{err}"
        );
        assert!(err.to_string().contains("video"), "{err}");
        let err = Schema::from_json(r#"{"x": {"dtype": "int8", "shape": [0]}}"#).unwrap_err();
        assert!(err.to_string().contains("> 0"), "{err}");
        let err =
            Schema::from_json(r#"{"x": {"dtype": "int8", "shape": [1], "shpae": 1}}"#).unwrap_err();
        assert!(err.to_string().contains("shpae"), "{err}");
        let err = Schema::from_json(
            r#"{"x": {"dtype": "int8", "shape": [1]}, "x": {"dtype": "int8", "shape": [1]}}"#,
        )
        .unwrap_err();
        assert!(err.to_string().contains("twice"), "{err}");
        assert!(Schema::from_json("{}").is_err());
    }
}

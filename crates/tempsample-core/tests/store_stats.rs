//! stats.json from the writer, and manifest paths confined to the store.

use std::fs;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};

use serde_json::Value;
use tempsample_core::store::{
    Advice, DType, EpisodeData, Schema, Store, StoreError, StoreWriter, WriterOptions,
};

struct TempDir(PathBuf);

impl TempDir {
    fn new(tag: &str) -> TempDir {
        static N: AtomicUsize = AtomicUsize::new(0);
        let p = std::env::temp_dir().join(format!(
            "tempsample-stats-test-{}-{tag}-{}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
        let _ = fs::remove_dir_all(&p);
        TempDir(p)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = fs::remove_dir_all(&self.0);
    }
}

/// Episode `e` of `len` frames: x = [1e6 + e + t / 8, -t], in two tasks.
fn write(root: &PathBuf, shard_bytes: u64, stats: bool) -> Store {
    let schema = Schema::from_json(r#"{"x": {"dtype": "float64", "shape": [2]}}"#).unwrap();
    let opts = WriterOptions {
        shard_bytes,
        fsync: false,
        stats,
        ..WriterOptions::default()
    };
    let mut w = StoreWriter::create(root, schema, opts).unwrap();
    for e in 0..12u64 {
        let len = 1 + (e * 7) % 9;
        let bytes: Vec<u8> = (0..len)
            .flat_map(|t| [1e6 + e as f64 + t as f64 / 8.0, -(t as f64)])
            .flat_map(f64::to_le_bytes)
            .collect();
        let shape = [len, 2];
        let data = [EpisodeData {
            name: "x",
            dtype: DType::F64,
            shape: &shape,
            bytes: &bytes,
        }];
        w.add_episode(if e % 3 == 0 { "a" } else { "b" }, None, &data)
            .unwrap();
    }
    w.commit().unwrap();
    Store::open(root, Advice::Random).unwrap()
}

#[test]
fn stats_do_not_depend_on_sharding() {
    let d = TempDir::new("shards");
    let one = write(&d.0.join("one"), 1 << 30, true);
    let many = write(&d.0.join("many"), 64, true);
    assert!(many.manifest().shards.len() > 5);
    let parse =
        |s: &Store| -> Value { serde_json::from_str(&s.stats_text().unwrap().unwrap()).unwrap() };
    let (a, b) = (parse(&one), parse(&many));
    assert_eq!(
        a, b,
        "episode-order merges: identical bits for any shard size"
    );
    let x = &a["features"]["x"];
    assert_eq!(x["count"], one.num_frames());
    assert_eq!(x["max"][1], 0.0);
    assert!(a["tasks"]["a"]["x"]["count"].as_u64().unwrap() < one.num_frames());
    assert!(Store::verify_path(one.path()).is_empty());

    let none = write(&d.0.join("none"), 1 << 30, false);
    assert!(none.stats_text().unwrap().is_none());
    assert!(!none.path().join("stats.json").exists());
}

#[test]
fn paths_leaving_the_store_are_rejected() {
    let d = TempDir::new("paths");
    let root = d.0.join("s");
    write(&root, 64, true);
    let mpath = root.join("manifest.json");
    let text = fs::read_to_string(&mpath).unwrap();
    for (from, to, field) in [
        (
            "\"shards/shard-000001.safetensors\"",
            "\"../shard.safetensors\"",
            "shards[1].file",
        ),
        ("\"episodes.bin\"", "\"/tmp/episodes.bin\"", "episodes.file"),
        ("\"stats.json\"", "\"./stats.json\"", "stats.file"),
    ] {
        fs::write(&mpath, text.replacen(from, to, 1)).unwrap();
        let e = Store::open(&root, Advice::Random).unwrap_err();
        assert!(
            matches!(&e, StoreError::BadManifest { .. }) && e.to_string().contains(field),
            "{e}"
        );
        assert_eq!(Store::verify_path(&root).len(), 1);
    }
    fs::write(&mpath, &text).unwrap();
    // A shard moved out of the store and linked back in.
    let shard = root.join("shards/shard-000000.safetensors");
    let outside = d.0.join("outside.safetensors");
    fs::rename(&shard, &outside).unwrap();
    std::os::unix::fs::symlink(&outside, &shard).unwrap();
    let e = Store::open(&root, Advice::Random).unwrap_err();
    assert!(
        e.to_string().contains("shards[0].file") && e.to_string().contains("outside the store"),
        "{e}"
    );
}

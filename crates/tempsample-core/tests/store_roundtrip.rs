//! Writer -> reader round trips, window/pad semantics and the error variants.

use std::fs;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use tempsample_core::store::{
    Advice, DType, EpisodeData, FeatureRequest, GatherMeta, Schema, Store, StoreError, StoreWriter,
    WriterOptions,
};

struct TempDir(PathBuf);

impl TempDir {
    fn new(tag: &str) -> TempDir {
        static N: AtomicUsize = AtomicUsize::new(0);
        let p = std::env::temp_dir().join(format!(
            "tempsample-core-test-{}-{tag}-{}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
        let _ = fs::remove_dir_all(&p);
        TempDir(p)
    }
    fn store(&self) -> PathBuf {
        self.0.join("store")
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = fs::remove_dir_all(&self.0);
    }
}

fn schema() -> Schema {
    Schema::from_json(r#"{"state": {"dtype": "float32", "shape": [3]}, "flag": {"dtype": "uint8", "shape": [2, 2]}}"#)
        .unwrap()
}

fn opts(shard_bytes: u64) -> WriterOptions {
    WriterOptions {
        shard_bytes,
        fsync: false,
        ..WriterOptions::default()
    }
}

/// Episode `e` frame `t`: state = [g, e, t] (g = global id), flag = 4 bytes of g.
fn episode_bytes(e: u64, start: u64, len: u64) -> (Vec<u8>, Vec<u8>) {
    let mut state = Vec::new();
    let mut flag = Vec::new();
    for t in 0..len {
        let g = start + t;
        for v in [g as f32, e as f32, t as f32] {
            state.extend_from_slice(&v.to_le_bytes());
        }
        flag.extend_from_slice(&(g as u32).to_le_bytes());
    }
    (state, flag)
}

const LENGTHS: [u64; 6] = [5, 1, 12, 7, 3, 9];
const TASKS: [&str; 6] = ["pick", "place", "pick", "push", "place", "pick"];

fn write_store(path: &Path, shard_bytes: u64) -> PathBuf {
    let mut w = StoreWriter::create(path, schema(), opts(shard_bytes)).unwrap();
    let mut start = 0;
    for (e, (&len, task)) in LENGTHS.iter().zip(TASKS).enumerate() {
        let (state, flag) = episode_bytes(e as u64, start, len);
        let data = [
            EpisodeData {
                name: "state",
                dtype: DType::F32,
                shape: &[len, 3],
                bytes: &state,
            },
            EpisodeData {
                name: "flag",
                dtype: DType::U8,
                shape: &[len, 2, 2],
                bytes: &flag,
            },
        ];
        let instruction = (task == "pick").then_some("pick up the cube");
        assert_eq!(w.add_episode(task, instruction, &data).unwrap(), e as u64);
        start += len;
    }
    w.commit().unwrap()
}

fn gather_state(
    store: &Store,
    index: &[i64],
    deltas: Option<&[i64]>,
    threads: usize,
) -> (Vec<f32>, Vec<bool>, Vec<i64>) {
    let t = deltas.map_or(1, <[i64]>::len);
    let mut out = vec![0u8; index.len() * t * 12];
    let mut pad = vec![false; index.len() * t];
    let mut frame = vec![0i64; index.len()];
    let mut req = [FeatureRequest {
        feature: store.feature_index("state").unwrap(),
        deltas,
        out: &mut out,
        pad: deltas.map(|_| &mut pad[..]),
    }];
    let meta = GatherMeta {
        frame_index: Some(&mut frame),
        ..GatherMeta::default()
    };
    store
        .gather(index, None, &mut req, meta, Some(threads))
        .unwrap();
    let values = out
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    (values, pad, frame)
}

#[test]
fn round_trip_counts_and_rows() {
    let dir = TempDir::new("rt");
    // 16 bytes per frame and a 100-byte target: episodes 0 and 1 (80 + 16 bytes) share a shard,
    // the others overflow it and get their own; an episode is never split.
    let root = write_store(&dir.store(), 100);
    let store = Store::open(&root, Advice::Random).unwrap();
    let total: u64 = LENGTHS.iter().sum();
    assert_eq!(store.num_frames(), total);
    assert_eq!(store.num_episodes(), 6);
    assert_eq!(store.num_tasks(), 3);
    let m = store.manifest();
    assert_eq!(
        m.tasks.iter().map(|t| t.name.as_str()).collect::<Vec<_>>(),
        ["pick", "place", "push"]
    );
    assert_eq!(m.tasks[0].instruction.as_deref(), Some("pick up the cube"));
    assert_eq!(m.tasks[1].instruction, None);
    assert_eq!(
        store.episodes().iter().map(|e| e.shard).collect::<Vec<_>>(),
        [0, 0, 1, 2, 3, 4]
    );
    assert_eq!(
        store
            .episodes()
            .iter()
            .map(|e| e.first_row)
            .collect::<Vec<_>>(),
        [0, 5, 0, 0, 0, 0]
    );
    assert_eq!(m.shards.len(), 5);
    assert_eq!(
        store.episodes().iter().map(|e| e.task).collect::<Vec<_>>(),
        [0, 1, 0, 2, 1, 0]
    );
    assert_eq!(store.episode_starts(), [0, 5, 6, 18, 25, 28]);

    let all: Vec<i64> = (0..total as i64).rev().collect();
    let (values, _, frames) = gather_state(&store, &all, None, 1);
    for (i, &g) in all.iter().enumerate() {
        assert_eq!(values[i * 3], g as f32);
        let ep = store.episode_starts().partition_point(|&s| s <= g as u64) - 1;
        assert_eq!(values[i * 3 + 1], ep as f32);
        assert_eq!(values[i * 3 + 2], frames[i] as f32);
    }
    assert!(Store::verify_path(&root).is_empty());
}

#[test]
fn windows_replicate_edges_and_mark_pads() {
    let dir = TempDir::new("pad");
    let root = write_store(&dir.store(), 1 << 20);
    let store = Store::open(&root, Advice::Normal).unwrap();
    assert_eq!(store.manifest().shards.len(), 1);
    let deltas = [-2i64, 0, 1, 3];
    // Episode 2 covers global [6, 18): id 6 is its first frame, 17 its last; id 5 is the single
    // frame of episode 1.
    let index = [6i64, 17, 5, 10];
    let (values, pad, _) = gather_state(&store, &index, Some(&deltas), 1);
    let globals: Vec<f32> = values.chunks(3).map(|r| r[0]).collect();
    assert_eq!(
        globals,
        [6., 6., 7., 9., 15., 17., 17., 17., 5., 5., 5., 5., 8., 10., 11., 13.]
    );
    let expect_pad = [
        true, false, false, false, false, false, true, true, true, false, true, true, false, false,
        false, false,
    ];
    assert_eq!(pad, expect_pad);
}

#[test]
fn parallel_gather_matches_serial() {
    let dir = TempDir::new("par");
    let schema = Schema::from_json(r#"{"x": {"dtype": "uint8", "shape": [4096]}}"#).unwrap();
    let mut w = StoreWriter::create(dir.store(), schema, opts(1 << 20)).unwrap();
    for e in 0..40u64 {
        let len = 10 + e % 7;
        let bytes: Vec<u8> = (0..len * 4096)
            .map(|i| (i * 31 + e * 7 + i / 4096) as u8)
            .collect();
        w.add_episode(
            "t",
            None,
            &[EpisodeData {
                name: "x",
                dtype: DType::U8,
                shape: &[len, 4096],
                bytes: &bytes,
            }],
        )
        .unwrap();
    }
    let root = w.commit().unwrap();
    let store = Store::open(&root, Advice::Random).unwrap();
    let n = store.num_frames() as i64;
    let index: Vec<i64> = (0..300).map(|i| (i * 7919) % n).collect();
    let deltas: Vec<i64> = (-1..16).collect();
    let run = |threads| {
        let mut out = vec![0u8; index.len() * deltas.len() * 4096];
        let mut pad = vec![false; index.len() * deltas.len()];
        let mut req = [FeatureRequest {
            feature: 0,
            deltas: Some(&deltas),
            out: &mut out,
            pad: Some(&mut pad),
        }];
        store
            .gather(&index, None, &mut req, GatherMeta::default(), Some(threads))
            .unwrap();
        (out, pad)
    };
    let serial = run(1);
    assert_eq!(run(2), serial);
    assert_eq!(run(3), serial);
    assert!(serial.1.iter().any(|&p| p) && serial.1.iter().any(|&p| !p));
}

#[test]
fn schema_errors_name_feature_episode_and_values() {
    let dir = TempDir::new("schema");
    let mut w = StoreWriter::create(dir.store(), schema(), opts(1 << 20)).unwrap();
    let (state, flag) = episode_bytes(0, 0, 4);
    let good = |state: &[u8], flag: &[u8], t: u64| -> Vec<(String, DType, Vec<u64>, Vec<u8>)> {
        vec![
            ("state".into(), DType::F32, vec![t, 3], state.to_vec()),
            ("flag".into(), DType::U8, vec![t, 2, 2], flag.to_vec()),
        ]
    };
    let add = |w: &mut StoreWriter, items: &[(String, DType, Vec<u64>, Vec<u8>)]| {
        let data: Vec<EpisodeData> = items
            .iter()
            .map(|(n, d, s, b)| EpisodeData {
                name: n,
                dtype: *d,
                shape: s,
                bytes: b,
            })
            .collect();
        w.add_episode("pick", None, &data).map(|_| ()).unwrap_err()
    };
    let msg = |e: StoreError| {
        assert!(matches!(e, StoreError::Schema { .. }), "{e:?}");
        e.to_string()
    };

    let mut items = good(&state, &flag, 4);
    items[0].1 = DType::F64;
    let m = msg(add(&mut w, &items));
    assert!(
        m.contains("\"state\"")
            && m.contains("float64")
            && m.contains("expected float32")
            && m.contains("episode 0"),
        "{m}"
    );

    let mut items = good(&state, &flag, 4);
    items[1].2 = vec![4, 4];
    let m = msg(add(&mut w, &items));
    assert!(
        m.contains("\"flag\"") && m.contains("[4, 4]") && m.contains("[T, 2, 2]"),
        "{m}"
    );

    let items = good(&state, &flag, 4)[..1].to_vec();
    assert!(msg(add(&mut w, &items)).contains("missing"));

    let mut items = good(&state, &flag, 4);
    items.push(("extra".into(), DType::U8, vec![4], vec![0; 4]));
    assert!(msg(add(&mut w, &items)).contains("not in the store's schema"));

    let items = good(&[], &[], 0);
    assert!(msg(add(&mut w, &items)).contains("0 frames"));

    let mut items = good(&state, &flag, 4);
    items[1] = ("flag".into(), DType::U8, vec![3, 2, 2], flag[..12].to_vec());
    let m = msg(add(&mut w, &items));
    assert!(m.contains("has 3 frames") && m.contains("has 4"), "{m}");

    let mut nan_state = state.clone();
    nan_state[20..24].copy_from_slice(&f32::NAN.to_le_bytes());
    let m = msg(add(&mut w, &good(&nan_state, &flag, 4)));
    assert!(
        m.contains("NaN") && m.contains("frame 1, element 2") && m.contains("allow_nan"),
        "{m}"
    );

    // Nothing was added by the failures; a good episode still goes in as episode 0.
    let items = good(&state, &flag, 4);
    let data: Vec<EpisodeData> = items
        .iter()
        .map(|(n, d, s, b)| EpisodeData {
            name: n,
            dtype: *d,
            shape: s,
            bytes: b,
        })
        .collect();
    assert_eq!(w.add_episode("pick", None, &data).unwrap(), 0);
}

#[test]
fn nan_allowed_when_asked() {
    let dir = TempDir::new("nan");
    let s = Schema::from_json(r#"{"x": {"dtype": "float64", "shape": []}}"#).unwrap();
    let mut w = StoreWriter::create(
        dir.store(),
        s,
        WriterOptions {
            allow_nan: true,
            ..opts(1 << 20)
        },
    )
    .unwrap();
    let bytes: Vec<u8> = [1.0f64, f64::NAN]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    w.add_episode(
        "t",
        None,
        &[EpisodeData {
            name: "x",
            dtype: DType::F64,
            shape: &[2],
            bytes: &bytes,
        }],
    )
    .unwrap();
    w.commit().unwrap();
}

#[test]
fn gather_errors() {
    let dir = TempDir::new("gerr");
    let root = write_store(&dir.store(), 1 << 20);
    let store = Store::open(&root, Advice::Random).unwrap();
    let mut out = vec![0u8; 12];
    let mut req = [FeatureRequest {
        feature: 0,
        deltas: None,
        out: &mut out,
        pad: None,
    }];
    let e = store
        .gather(&[37], None, &mut req, GatherMeta::default(), None)
        .unwrap_err();
    assert!(
        matches!(
            e,
            StoreError::IndexOutOfRange {
                index: 37,
                num_frames: 37,
                ..
            }
        ),
        "{e:?}"
    );
    let e = store
        .gather(&[-1], None, &mut req, GatherMeta::default(), None)
        .unwrap_err();
    assert!(e.to_string().contains("index[0] = -1"), "{e}");
    let e = store
        .gather(&[6], Some(&[1]), &mut req, GatherMeta::default(), None)
        .unwrap_err();
    assert!(e.to_string().contains("is in episode 2"), "{e}");
    let e = store
        .gather(&[6, 7], None, &mut req, GatherMeta::default(), None)
        .unwrap_err();
    assert!(matches!(e, StoreError::InvalidArgument { .. }), "{e:?}");
    let e = store.feature_index("nope").unwrap_err();
    assert!(e.to_string().contains("state, flag"), "{e}");
    // The episode hint is only checked, never trusted: the right hint gives the same rows.
    let mut a = vec![0u8; 12];
    let mut req = [FeatureRequest {
        feature: 0,
        deltas: None,
        out: &mut a,
        pad: None,
    }];
    store
        .gather(&[6], Some(&[2]), &mut req, GatherMeta::default(), None)
        .unwrap();
    assert_eq!(f32::from_le_bytes(a[..4].try_into().unwrap()), 6.0);
}

#[test]
fn writer_refuses_existing_and_locked_paths() {
    let dir = TempDir::new("exist");
    let root = write_store(&dir.store(), 1 << 20);
    let e = StoreWriter::create(&root, schema(), opts(1 << 20)).unwrap_err();
    assert!(
        matches!(e, StoreError::Exists { .. }) && e.to_string().contains("overwrite"),
        "{e}"
    );
    assert!(
        Store::open(&root, Advice::Random).is_ok(),
        "a refused writer must not touch the store"
    );

    let other = dir.0.join("other");
    let mut first = StoreWriter::create(&other, schema(), opts(1 << 20)).unwrap();
    let e = StoreWriter::create(&other, schema(), opts(1 << 20)).unwrap_err();
    assert!(matches!(e, StoreError::Locked { .. }), "{e:?}");
    let (state, flag) = episode_bytes(0, 0, 2);
    first
        .add_episode(
            "t",
            None,
            &[
                EpisodeData {
                    name: "state",
                    dtype: DType::F32,
                    shape: &[2, 3],
                    bytes: &state,
                },
                EpisodeData {
                    name: "flag",
                    dtype: DType::U8,
                    shape: &[2, 2, 2],
                    bytes: &flag,
                },
            ],
        )
        .unwrap();
    first.commit().unwrap();
    assert_eq!(Store::open(&other, Advice::Random).unwrap().num_frames(), 2);

    // overwrite replaces a store
    let mut w = StoreWriter::create(
        &root,
        schema(),
        WriterOptions {
            overwrite: true,
            ..opts(1 << 20)
        },
    )
    .unwrap();
    assert!(matches!(
        Store::open(&root, Advice::Random),
        Err(StoreError::Incomplete { .. })
    ));
    w.abort().unwrap();

    // a directory with foreign files is never written into
    let foreign = dir.0.join("foreign");
    fs::create_dir_all(&foreign).unwrap();
    fs::write(foreign.join("notes.txt"), "mine").unwrap();
    let e = StoreWriter::create(
        &foreign,
        schema(),
        WriterOptions {
            overwrite: true,
            ..opts(1 << 20)
        },
    )
    .unwrap_err();
    assert!(e.to_string().contains("notes.txt"), "{e}");
    assert!(foreign.join("notes.txt").exists());
}

#[test]
fn empty_store_policy() {
    let dir = TempDir::new("empty");
    let mut w = StoreWriter::create(dir.store(), schema(), opts(1 << 20)).unwrap();
    assert!(matches!(w.commit(), Err(StoreError::Empty { .. })));
    drop(w);
    assert!(
        !dir.store().exists(),
        "a dropped writer removes what it created"
    );
    let mut w = StoreWriter::create(
        dir.store(),
        schema(),
        WriterOptions {
            allow_empty: true,
            ..opts(1 << 20)
        },
    )
    .unwrap();
    w.commit().unwrap();
    let s = Store::open(dir.store(), Advice::Random).unwrap();
    assert_eq!((s.num_frames(), s.num_episodes()), (0, 0));
    let mut out = vec![];
    let mut req = [FeatureRequest {
        feature: 0,
        deltas: None,
        out: &mut out,
        pad: None,
    }];
    s.gather(&[], None, &mut req, GatherMeta::default(), None)
        .unwrap();
    let mut out = vec![0u8; 12];
    let mut req = [FeatureRequest {
        feature: 0,
        deltas: None,
        out: &mut out,
        pad: None,
    }];
    let e = s
        .gather(&[0], None, &mut req, GatherMeta::default(), None)
        .unwrap_err();
    assert!(matches!(e, StoreError::IndexOutOfRange { .. }));
    assert!(Store::verify_path(dir.store()).is_empty());
}

fn shard0(root: &Path) -> PathBuf {
    root.join("shards/shard-000000.safetensors")
}

#[test]
fn corruption_is_reported_not_crashed() {
    let dir = TempDir::new("corrupt");
    let root = write_store(&dir.store(), 1 << 20);
    let pristine = fs::read(shard0(&root)).unwrap();

    // truncated shard: open fails on size
    fs::write(shard0(&root), &pristine[..pristine.len() - 5]).unwrap();
    let e = Store::open(&root, Advice::Random).unwrap_err();
    assert!(
        matches!(e, StoreError::SizeMismatch { .. }) && e.to_string().contains("shard-000000"),
        "{e}"
    );

    // flipped byte in the JSON header: open fails on the header
    let mut bad = pristine.clone();
    let pos = bad.windows(4).position(|w| w == b"F32\"").unwrap();
    bad[pos] = b'I';
    fs::write(shard0(&root), &bad).unwrap();
    let e = Store::open(&root, Advice::Random).unwrap_err();
    assert!(
        matches!(e, StoreError::BadShardHeader { .. }) && e.to_string().contains("I32"),
        "{e}"
    );

    // flipped data byte: open succeeds (cheap checks), verify finds the checksum
    let mut bad = pristine.clone();
    let last = bad.len() - 1;
    bad[last] ^= 0xff;
    fs::write(shard0(&root), &bad).unwrap();
    Store::open(&root, Advice::Random).unwrap();
    let problems = Store::verify_path(&root);
    assert!(
        matches!(problems[..], [StoreError::ChecksumMismatch { .. }]),
        "{problems:?}"
    );

    // missing shard
    fs::remove_file(shard0(&root)).unwrap();
    let e = Store::open(&root, Advice::Random).unwrap_err();
    assert!(matches!(e, StoreError::NotFound { .. }), "{e:?}");
    fs::write(shard0(&root), &pristine).unwrap();
    assert!(Store::verify_path(&root).is_empty());

    // wrong format version
    let mpath = root.join("manifest.json");
    let manifest = fs::read_to_string(&mpath).unwrap();
    fs::write(&mpath, manifest.replace("\"version\": 3", "\"version\": 4")).unwrap();
    let e = Store::open(&root, Advice::Random).unwrap_err();
    assert!(
        matches!(
            e,
            StoreError::UnsupportedFormat {
                field: "version",
                ..
            }
        ),
        "{e:?}"
    );

    // a manifest that lies about the shape
    fs::write(
        &mpath,
        manifest.replace(
            "\"shape\": [\n        3\n      ]",
            "\"shape\": [\n        4\n      ]",
        ),
    )
    .unwrap();
    let e = Store::open(&root, Advice::Random).unwrap_err();
    assert!(
        matches!(e, StoreError::BadShardHeader { .. }) && e.to_string().contains("[37, 3]"),
        "{e}"
    );

    // missing manifest with shards left: an incomplete store
    fs::remove_file(&mpath).unwrap();
    let e = Store::open(&root, Advice::Random).unwrap_err();
    assert!(matches!(e, StoreError::Incomplete { .. }), "{e:?}");
}

#[test]
fn episode_table_outside_shard() {
    let dir = TempDir::new("table");
    let root = write_store(&dir.store(), 1 << 20);
    let tpath = root.join("episodes.bin");
    let mut t = fs::read(&tpath).unwrap();
    // episode 5 (last) length: header 24 + 5 * 24 entries, length at +16
    let at = 24 + 5 * 24 + 16;
    t[at..at + 8].copy_from_slice(&100u64.to_le_bytes());
    fs::write(&tpath, &t).unwrap();
    let e = Store::open(&root, Advice::Random).unwrap_err();
    assert!(
        matches!(e, StoreError::BadEpisodeTable { .. })
            && e.to_string().contains("holds 37 frames"),
        "{e}"
    );
}

#[test]
fn lazy_open_maps_shards_on_demand() {
    let dir = TempDir::new("lazy");
    // 16 bytes per frame, 100-byte target: several shards.
    let root = write_store(&dir.store(), 100);
    let eager = Store::open(&root, Advice::Random).unwrap();
    let n = eager.manifest().shards.len();
    assert!(n >= 3, "{n} shards");
    let all: Vec<i64> = (0..eager.num_frames() as i64).collect();
    let want = gather_state(&eager, &all, Some(&[-1, 0, 2]), 1);

    // Move every shard away: a lazy open still works and knows the episode table.
    let aside = dir.0.join("aside");
    fs::rename(root.join("shards"), &aside).unwrap();
    fs::create_dir(root.join("shards")).unwrap();
    assert!(Store::open(&root, Advice::Random).is_err());
    let lazy = Store::open_lazy(&root, Advice::Random).unwrap();
    assert!(lazy.is_lazy() && !eager.is_lazy());
    assert_eq!(lazy.num_frames(), eager.num_frames());
    assert!(lazy.attached_shards().is_empty());

    // A gather touching a missing shard is a typed error and writes nothing.
    let mut out = vec![7u8; 12];
    let mut req = [FeatureRequest {
        feature: 0,
        deltas: None,
        out: &mut out,
        pad: None,
    }];
    let e = lazy
        .gather(&[0], None, &mut req, GatherMeta::default(), Some(1))
        .unwrap_err();
    assert!(
        matches!(e, StoreError::ShardNotPresent { shard: 0, .. }),
        "{e}"
    );
    assert!(req[0].out.iter().all(|&b| b == 7));
    assert!(lazy.attach_shard(0).is_err());

    // Put the files back one by one: gathers map what they need, then match the eager store.
    for i in 0..n {
        let name = format!("shard-{i:06}.safetensors");
        fs::copy(aside.join(&name), root.join("shards").join(&name)).unwrap();
    }
    assert!(lazy.attach_shard(1).unwrap());
    assert!(!lazy.attach_shard(1).unwrap());
    assert_eq!(lazy.attached_shards(), vec![1]);
    for threads in [1, 3] {
        assert_eq!(gather_state(&lazy, &all, Some(&[-1, 0, 2]), threads), want);
    }
    assert_eq!(lazy.attached_shards(), (0..n).collect::<Vec<_>>());

    // Release, delete, and the shard is missing again; an eager store's release is a no-op.
    assert!(lazy.release_shard(0).unwrap());
    assert!(!lazy.release_shard(0).unwrap());
    fs::remove_file(shard0(&root)).unwrap();
    let e = lazy
        .gather(&[0], None, &mut req, GatherMeta::default(), Some(1))
        .unwrap_err();
    assert!(matches!(e, StoreError::ShardNotPresent { .. }), "{e}");
    assert!(!eager.release_shard(0).unwrap());
    assert!(lazy.attach_shard(n).is_err());

    // A shard whose header disagrees with the manifest fails when it is mapped.
    let mut bad = fs::read(aside.join("shard-000000.safetensors")).unwrap();
    let pos = bad.windows(4).position(|w| w == b"F32\"").unwrap();
    bad[pos] = b'I';
    fs::write(shard0(&root), &bad).unwrap();
    let e = lazy.attach_shard(0).unwrap_err();
    assert!(matches!(e, StoreError::BadShardHeader { .. }), "{e}");
}

//! Image features end to end in the core: writer (pixels and encoded frames), gather decode,
//! windows, threads, read_encoded, and the typed errors of bad frames.

use std::fs;
use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};

use tempsample_core::store::{
    Advice, DType, EncodedFrames, EpisodeData, FeatureRequest, GatherMeta, ImageSpec, Schema,
    Store, StoreError, StoreWriter, WriterOptions,
};

struct TempDir(PathBuf);

impl TempDir {
    fn new(tag: &str) -> TempDir {
        static N: AtomicUsize = AtomicUsize::new(0);
        let p = std::env::temp_dir().join(format!(
            "tempsample-core-img-{}-{tag}-{}",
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

const H: usize = 24;
const W: usize = 32;

fn schema() -> Schema {
    Schema::from_json(
        r#"{"cam": {"dtype": "image", "shape": [24, 32, 3], "encoding": "png"},
            "jpg": {"dtype": "image", "shape": [24, 32, 1], "encoding": "jpeg"},
            "x": {"dtype": "int64", "shape": []}}"#,
    )
    .unwrap()
}

/// Frame `g` of the PNG camera: every pixel's first channel is `g`, so frames are told apart.
fn frame(g: u64) -> Vec<u8> {
    let mut v = vec![0u8; H * W * 3];
    for (i, p) in v.chunks_exact_mut(3).enumerate() {
        p[0] = g as u8;
        p[1] = (i % 251) as u8;
        p[2] = (i / W * 9) as u8;
    }
    v
}

fn gray(g: u64) -> Vec<u8> {
    (0..H * W)
        .map(|i| ((i % W) * 6 + g as usize) as u8)
        .collect()
}

const LENGTHS: [u64; 3] = [4, 6, 3];

fn write(root: &std::path::Path, shard_bytes: u64) -> Store {
    let spec = ImageSpec::new("png", &[H as u64, W as u64, 3]).unwrap();
    let mut w = StoreWriter::create(
        root,
        schema(),
        WriterOptions {
            shard_bytes,
            fsync: false,
            ..WriterOptions::default()
        },
    )
    .unwrap();
    let mut g = 0u64;
    for (e, &n) in LENGTHS.iter().enumerate() {
        let pixels: Vec<u8> = (g..g + n).flat_map(frame).collect();
        let grays: Vec<u8> = (g..g + n).flat_map(gray).collect();
        let xs: Vec<u8> = (g..g + n).flat_map(|v| (v as i64).to_le_bytes()).collect();
        let shape = [n, H as u64, W as u64, 3];
        let gshape = [n, H as u64, W as u64, 1];
        let xshape = [n];
        let mut data = vec![
            EpisodeData {
                name: "jpg",
                dtype: DType::U8,
                shape: &gshape,
                bytes: &grays,
            },
            EpisodeData {
                name: "x",
                dtype: DType::I64,
                shape: &xshape,
                bytes: &xs,
            },
        ];
        // Episode 1 gives the PNG camera already encoded, the others as pixels.
        let encoded: Vec<Vec<u8>> = (g..g + n)
            .map(|v| spec.encode(&frame(v), 95).unwrap())
            .collect();
        let refs: Vec<&[u8]> = encoded.iter().map(Vec::as_slice).collect();
        let images = [EncodedFrames {
            name: "cam",
            frames: &refs,
        }];
        if e == 1 {
            w.add_episode_with_images("t", None, &data, &images)
                .unwrap();
        } else {
            data.push(EpisodeData {
                name: "cam",
                dtype: DType::U8,
                shape: &shape,
                bytes: &pixels,
            });
            w.add_episode("t", None, &data).unwrap();
        }
        g += n;
    }
    w.commit().unwrap();
    Store::open(root, Advice::Random).unwrap()
}

fn gather_cam(
    s: &Store,
    ids: &[i64],
    deltas: Option<&[i64]>,
    threads: usize,
) -> Result<(Vec<u8>, Vec<bool>), StoreError> {
    let t = deltas.map_or(1, <[i64]>::len);
    let mut out = vec![0u8; ids.len() * t * H * W * 3];
    let mut pad = vec![false; ids.len() * t];
    let mut req = [FeatureRequest {
        feature: s.feature_index("cam").unwrap(),
        deltas,
        out: &mut out,
        pad: deltas.map(|_| &mut pad[..]),
    }];
    s.gather(ids, None, &mut req, GatherMeta::default(), Some(threads))?;
    Ok((out, pad))
}

#[test]
fn pixels_and_encoded_frames_round_trip() {
    let dir = TempDir::new("rt");
    let s = write(&dir.0, 3_000);
    assert!(
        s.manifest().shards.len() > 1,
        "small shards split the store"
    );
    assert_eq!(s.manifest().version, 3);
    let ids: Vec<i64> = (0..13).collect();
    let (out, _) = gather_cam(&s, &ids, None, 1).unwrap();
    for (g, got) in out.chunks_exact(H * W * 3).enumerate() {
        assert_eq!(got, frame(g as u64), "PNG is lossless, frame {g}");
    }
    // Windows: clamped at the episode edges, flagged, identical on 2 threads.
    let deltas = [-2i64, 0, 3];
    let (one, pad1) = gather_cam(&s, &ids, Some(&deltas), 1).unwrap();
    let (two, pad2) = gather_cam(&s, &ids, Some(&deltas), 2).unwrap();
    assert_eq!(one, two);
    assert_eq!(pad1, pad2);
    let starts = [0i64, 4, 10, 13];
    for (i, &id) in ids.iter().enumerate() {
        let e = starts.iter().rposition(|&s| s <= id).unwrap();
        for (k, d) in deltas.iter().enumerate() {
            let src = (id + d).clamp(starts[e], starts[e + 1] - 1);
            let slot = &one[(i * 3 + k) * H * W * 3..][..H * W * 3];
            assert_eq!(slot[0], src as u8, "id {id} delta {d}");
            assert_eq!(pad1[i * 3 + k], src != id + d);
        }
    }
    // The encoded frames of episode 1 are stored as they were given.
    let spec = ImageSpec::new("png", &[H as u64, W as u64, 3]).unwrap();
    let cam = s.feature_index("cam").unwrap();
    assert_eq!(
        s.read_encoded(cam, 5).unwrap(),
        spec.encode(&frame(5), 95).unwrap()
    );
    assert!(matches!(
        s.read_encoded(s.feature_index("x").unwrap(), 0),
        Err(StoreError::InvalidArgument { .. })
    ));
    assert!(Store::verify_path(&dir.0).is_empty());
}

#[test]
fn bad_frames_are_typed_errors() {
    let dir = TempDir::new("bad");
    let root = dir.0.join("s");
    let spec = ImageSpec::new("png", &[H as u64, W as u64, 3]).unwrap();
    let schema = Schema::from_json(
        r#"{"cam": {"dtype": "image", "shape": [24, 32, 3], "encoding": "png"}}"#,
    )
    .unwrap();
    let mut w = StoreWriter::create(
        &root,
        schema,
        WriterOptions {
            fsync: false,
            stats: false,
            ..WriterOptions::default()
        },
    )
    .unwrap();
    let mut frames: Vec<Vec<u8>> = (0..3)
        .map(|g| spec.encode(&frame(g), 95).unwrap())
        .collect();
    // A frame of another size: the writer names episode, frame and feature.
    let small = ImageSpec::new("png", &[8, 8, 3]).unwrap();
    let wrong = small.encode(&[0u8; 8 * 8 * 3], 95).unwrap();
    let refs: Vec<&[u8]> = vec![&frames[0], &wrong, &frames[2]];
    let err = w
        .add_episode_with_images(
            "t",
            None,
            &[],
            &[EncodedFrames {
                name: "cam",
                frames: &refs,
            }],
        )
        .unwrap_err();
    let msg = err.to_string();
    assert!(
        matches!(err, StoreError::Schema { episode: 0, .. }) && msg.contains("frame 1"),
        "{msg}"
    );
    assert!(msg.contains("8x8x3") && msg.contains("24x32x3"), "{msg}");
    // A bit flipped in the compressed data passes the header check and fails the decode.
    let mid = frames[1].len() / 2;
    frames[1][mid] ^= 0x20;
    let refs: Vec<&[u8]> = frames.iter().map(Vec::as_slice).collect();
    w.add_episode_with_images(
        "t",
        None,
        &[],
        &[EncodedFrames {
            name: "cam",
            frames: &refs,
        }],
    )
    .unwrap();
    w.commit().unwrap();
    let s = Store::open(&root, Advice::Random).unwrap();
    for threads in [1, 2] {
        let err = gather_cam(&s, &[0, 1, 2], None, threads).unwrap_err();
        assert!(
            matches!(
                &err,
                StoreError::ImageDecode {
                    episode: 0,
                    frame: 1,
                    index: 1,
                    ..
                }
            ),
            "{err}"
        );
    }
    assert!(gather_cam(&s, &[0, 2], None, 1).is_ok());
}

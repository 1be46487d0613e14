"""Image features in the store: writing (pixels or encoded bytes), gather decoding, corruption."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import tempsample_rs
from PIL import Image
from tempsample_rs.errors import (
    GatherIndexError,
    ImageDecodeError,
    InvalidArgumentError,
    SchemaError,
    StoreCorruptError,
    StoreFormatError,
    TempsampleError,
)
from tempsample_rs.store import Store, StoreWriter, verify

H, W = 48, 64
#: Largest per-pixel difference allowed between our JPEG decode (zune-jpeg) and Pillow's
#: (libjpeg-turbo) of the same bytes: the integer IDCTs round differently (measured <= 3 at
#: full-resolution chroma, 4:4:4) and chroma upsampling differs (<= 4 with 4:2:0 subsampling,
#: mean |difference| ~0.4), over qualities 30-95, baseline and progressive.
PILLOW_BOUND = 4
PILLOW_BOUND_444 = 3


def scene(t: int, h: int = H, w: int = W, c: int = 3, seed: int = 0) -> np.ndarray:
    """A camera-like frame: smooth gradients, a moving square and mild noise."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    rng = np.random.default_rng(seed * 1000 + t)
    chans = [
        96 + 80 * np.sin(x / 9 + t / 5),
        96 + 80 * np.cos(y / 7 - t / 3),
        (x + y) * 255 / (h + w),
    ]
    img = np.stack(chans[:c] if c == 3 else [chans[0] * 0.5 + chans[1] * 0.5], -1)
    x0, y0 = (5 + 3 * t) % (w - 12), (4 + 2 * t) % (h - 12)
    img[y0 : y0 + 10, x0 : x0 + 10] = 230
    img += rng.normal(0, 2, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def episode(t0: int, n: int, c: int = 3, **kw) -> np.ndarray:
    return np.stack([scene(t0 + t, c=c, **kw) for t in range(n)])


def encode(frame: np.ndarray, fmt: str, **kw) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(frame[..., 0] if frame.shape[-1] == 1 else frame).save(buf, format=fmt, **kw)
    return buf.getvalue()


def pillow_decode(data: bytes) -> np.ndarray:
    arr = np.asarray(Image.open(io.BytesIO(data)))
    return arr[..., None] if arr.ndim == 2 else arr


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return float(10 * np.log10(255.0**2 / max(mse, 1e-12)))


FEATURES = {
    "cam": {"dtype": "image", "shape": [H, W, 3], "encoding": "jpeg"},
    "wrist": {"dtype": "image", "shape": [H, W, 1], "encoding": "png"},
    "state": {"dtype": "float32", "shape": [3]},
}
LENGTHS = [7, 12, 5]


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """A store with a JPEG camera (pixels, writer-encoded) and a PNG camera (Pillow bytes)."""
    path = tmp_path_factory.mktemp("img") / "s"
    eps = []
    with StoreWriter(path, FEATURES, shard_bytes=40_000, fsync=False) as w:
        start = 0
        for e, n in enumerate(LENGTHS):
            cam = episode(start, n, seed=e)
            wrist = episode(start, n, c=1, seed=e + 7)
            state = np.arange(start * 3, (start + n) * 3, dtype=np.float32).reshape(n, 3)
            w.add_episode(
                f"task{e % 2}",
                {"cam": cam, "wrist": [encode(f, "PNG") for f in wrist], "state": state},
            )
            eps.append({"cam": cam, "wrist": wrist, "state": state})
            start += n
    return path, eps


def frames(eps, name):
    return np.concatenate([e[name] for e in eps])


def test_schema_round_trip_and_version(written):
    path, _ = written
    s = Store.open(path)
    m = s.manifest
    assert m["version"] == 3
    assert m["features"]["cam"] == {"dtype": "image", "shape": [H, W, 3], "encoding": "jpeg"}
    assert s.features["wrist"] == {"dtype": "image", "shape": [H, W, 1], "encoding": "png"}
    assert s.image_features == ["cam", "wrist"]
    assert len(m["shards"]) > 1, "small shard_bytes must split the store"
    assert verify(path) == []


def test_png_round_trip_is_exact_and_bytes_pass_through(written):
    path, eps = written
    s = Store.open(path)
    want = frames(eps, "wrist")
    got = s.gather(np.arange(s.num_frames), features="wrist")["wrist"]
    assert got.shape == (s.num_frames, H, W, 1) and got.dtype == np.uint8
    np.testing.assert_array_equal(got, want)
    for i in (0, 8, s.num_frames - 1):
        assert s.read_encoded("wrist", i) == encode(want[i], "PNG"), "stored bit-exact"


def test_jpeg_quality_and_agreement_with_pillow(written):
    path, eps = written
    s = Store.open(path)
    want = frames(eps, "cam")
    got = s.gather(np.arange(s.num_frames), features="cam")["cam"]
    assert got.shape == (s.num_frames, H, W, 3)
    for i in range(s.num_frames):
        assert psnr(got[i], want[i]) >= 35.0, (i, psnr(got[i], want[i]))
        data = s.read_encoded("cam", i)
        assert data[:3] == b"\xff\xd8\xff"
        ref = pillow_decode(data)
        diff = np.abs(ref.astype(np.int16) - got[i].astype(np.int16))
        # The writer keeps full-resolution chroma at quality >= 90.
        assert diff.max() <= PILLOW_BOUND_444, (i, int(diff.max()))
        assert diff.mean() < 0.05


def test_jpeg_passthrough_is_bit_exact(tmp_path):
    feats = {"cam": {"dtype": "image", "shape": [H, W, 3], "encoding": "jpeg"}}
    imgs = episode(0, 6)
    blobs = [encode(f, "JPEG", quality=q) for f, q in zip(imgs, [50, 75, 90, 95, 98, 60])]
    # Pillow subsamples chroma 4:2:0 by default; a progressive file decodes too.
    blobs[5] = encode(imgs[5], "JPEG", quality=80, progressive=True)
    with StoreWriter(tmp_path / "s", feats, fsync=False) as w:
        w.add_episode("t", {"cam": blobs})
    s = Store.open(tmp_path / "s")
    got = s.gather(np.arange(6))["cam"]
    for i, b in enumerate(blobs):
        assert s.read_encoded("cam", i) == b
        diff = np.abs(pillow_decode(b).astype(np.int16) - got[i].astype(np.int16))
        assert diff.max() <= PILLOW_BOUND, (i, int(diff.max()))
        assert diff.mean() < 0.5


def test_windows_pad_and_out_reuse(written):
    path, eps = written
    s = Store.open(path)
    want = frames(eps, "wrist")
    starts = np.cumsum([0] + LENGTHS)
    idx = np.array([0, 3, starts[1], starts[2] - 1, s.num_frames - 1])
    deltas = [-2, -1, 0, 2]
    b = s.gather(idx, deltas={"wrist": deltas, "cam": deltas})
    assert b["wrist"].shape == (5, 4, H, W, 1) and b["cam"].shape == (5, 4, H, W, 3)
    for r, i in enumerate(idx):
        e = int(np.searchsorted(starts, i, side="right") - 1)
        lo, hi = starts[e], starts[e + 1] - 1
        for k, d in enumerate(deltas):
            src = min(max(i + d, lo), hi)
            np.testing.assert_array_equal(b["wrist"][r, k], want[src])
            assert b["wrist_is_pad"][r, k] == (i + d != src)
            np.testing.assert_array_equal(b["cam"][r, k], s.gather([src])["cam"][0])
    np.testing.assert_array_equal(b["cam_is_pad"], b["wrist_is_pad"])
    # out= reuse fills the same arrays in place.
    out = {k: np.full_like(v, 7) for k, v in b.items()}
    again = s.gather(idx, deltas={"wrist": deltas, "cam": deltas}, out=out)
    for k in b:
        assert again[k] is out[k]
        np.testing.assert_array_equal(again[k], b[k])
    with pytest.raises(InvalidArgumentError, match="cam"):
        s.gather(idx, features="cam", out={"cam": np.zeros((5, H, W, 3), np.float32)})


def test_threads_match_one_thread(written):
    path, _ = written
    s = Store.open(path)
    idx = np.random.default_rng(3).integers(0, s.num_frames, 64)
    one = s.gather(idx, deltas={"cam": [-1, 0, 1]}, threads=1)
    many = s.gather(idx, deltas={"cam": [-1, 0, 1]}, threads=2)
    for k in one:
        np.testing.assert_array_equal(one[k], many[k])


def test_gather_releases_the_gil(written):
    path, _ = written
    s = Store.open(path)
    idx = np.random.default_rng(0).integers(0, s.num_frames, 600)
    ticks = []
    done = threading.Event()
    barrier = threading.Barrier(2)

    def ticker():
        barrier.wait()
        while not done.is_set():
            ticks.append(time.perf_counter())
            time.sleep(0.001)

    th = threading.Thread(target=ticker)
    th.start()
    barrier.wait()
    t0 = time.perf_counter()
    s.gather(idx, features=["cam", "wrist"], deltas={"cam": [0, 1]}, threads=1)
    t1 = time.perf_counter()
    done.set()
    th.join()
    during = [t for t in ticks if t0 < t < t1]
    # With the GIL held during the decode the ticker could not run at all.
    assert len(during) >= 3, (len(during), t1 - t0)


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(sys.path)
    return env


def test_fork_after_threaded_decode(written):
    path, _ = written
    code = textwrap.dedent(
        f"""
        import os, sys, numpy as np
        from tempsample_rs.store import Store
        s = Store.open({str(path)!r})
        idx = np.random.default_rng(0).integers(0, s.num_frames, 64)
        want = s.gather(idx, features="cam", threads=2)["cam"]  # starts the pool
        pids = []
        for _ in range(2):
            pid = os.fork()
            if pid == 0:
                got = s.gather(idx, features="cam", threads=2)["cam"]
                os._exit(0 if np.array_equal(got, want) else 1)
            pids.append(pid)
        codes = [os.waitpid(p, 0)[1] for p in pids]
        sys.exit(0 if codes == [0, 0] else 1)
        """
    )
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=_env(), timeout=60
    )
    assert r.returncode == 0, r.stdout + r.stderr


def test_read_encoded_errors(written):
    path, _ = written
    s = Store.open(path)
    with pytest.raises(InvalidArgumentError, match="state"):
        s.read_encoded("state", 0)
    with pytest.raises(GatherIndexError):
        s.read_encoded("cam", s.num_frames)
    with pytest.raises(KeyError):
        s.read_encoded("nope", 0)


def test_error_class_is_public():
    assert tempsample_rs.ImageDecodeError is ImageDecodeError
    assert issubclass(ImageDecodeError, TempsampleError)
    assert "ImageDecodeError" in tempsample_rs.__all__


# -- the writer's checks ----------------------------------------------------------------------


@pytest.mark.parametrize(
    "spec, match",
    [
        ({"dtype": "image", "shape": [4, 4, 3]}, "encoding"),
        ({"dtype": "image", "shape": [4, 4, 3], "encoding": "webp"}, "webp"),
        ({"dtype": "image", "shape": [4, 4, 4], "encoding": "png"}, "channels"),
        ({"dtype": "image", "shape": [4, 4], "encoding": "png"}, r"\[H, W, C\]"),
        ({"dtype": "uint8", "shape": [4], "encoding": "png"}, "only for image"),
    ],
)
def test_bad_declarations(tmp_path, spec, match):
    with pytest.raises(SchemaError, match=match):
        StoreWriter(tmp_path / "s", {"cam": spec})


def test_writer_checks_each_header(tmp_path):
    feats = {"cam": {"dtype": "image", "shape": [H, W, 3], "encoding": "jpeg"}}
    good = [encode(f, "JPEG") for f in episode(0, 4)]
    cases = [
        (encode(scene(0, h=W, w=H), "JPEG"), r"64x48x3.*declared 48x64x3"),
        (encode(scene(0, c=1), "JPEG"), r"48x64x1"),
        (encode(scene(0), "PNG"), "PNG image, the feature is declared jpeg"),
        (b"not an image at all", "neither JPEG"),
    ]
    with StoreWriter(tmp_path / "s", feats, fsync=False) as w:
        for bad, match in cases:
            frames = list(good)
            frames[2] = bad
            with pytest.raises(SchemaError, match=rf'episode 0 .*"cam".*frame 2: .*{match}'):
                w.add_episode("t", {"cam": frames})
        with pytest.raises(SchemaError, match="uint8 pixels"):
            w.add_episode("t", {"cam": episode(0, 2).astype(np.float32)})
        with pytest.raises(SchemaError, match=r"shape"):
            w.add_episode("t", {"cam": episode(0, 2)[:, :, :10]})
        with pytest.raises(SchemaError, match="frame 1 is str"):
            w.add_episode("t", {"cam": [good[0], "x"]})
        assert w.add_episode("t", {"cam": good}) == 0, "failed episodes write nothing"
    assert Store.open(tmp_path / "s").num_frames == 4


def test_image_quality(tmp_path):
    feats = {"cam": {"dtype": "image", "shape": [H, W, 3], "encoding": "jpeg"}}
    imgs = episode(0, 3)
    sizes = {}
    for q in (30, 95):
        with StoreWriter(tmp_path / f"q{q}", feats, fsync=False, image_quality=q) as w:
            w.add_episode("t", {"cam": imgs})
        s = Store.open(tmp_path / f"q{q}")
        sizes[q] = sum(len(s.read_encoded("cam", i)) for i in range(3))
    assert sizes[30] < sizes[95]
    with pytest.raises(InvalidArgumentError, match="image_quality"):
        StoreWriter(tmp_path / "bad", feats, image_quality=0)


def test_manifest_version_2_cannot_hold_images(written, tmp_path):
    path, _ = written
    import shutil

    copy = tmp_path / "v2"
    shutil.copytree(path, copy)
    m = json.loads((copy / "manifest.json").read_text())
    m["version"] = 2
    (copy / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(StoreFormatError, match="version 3"):
        Store.open(copy)


# -- corruption in a store --------------------------------------------------------------------


def _shard_layout(path: Path):
    """(file bytes, data start, header) of a shard."""
    data = bytearray(path.read_bytes())
    n = int.from_bytes(data[:8], "little")
    return data, 8 + n, json.loads(data[8 : 8 + n])


def _one_episode_store(path: Path, feats, value, **kw) -> Path:
    with StoreWriter(path, feats, fsync=False, **kw) as w:
        w.add_episode("t", value)
    return path / "shards" / "shard-000000.safetensors"


@pytest.mark.parametrize("fmt", ["jpeg", "png"])
def test_truncated_image_raises_image_decode_error(tmp_path, fmt):
    feats = {"cam": {"dtype": "image", "shape": [H, W, 3], "encoding": fmt}}
    blobs = [encode(f, fmt.upper()) for f in episode(0, 5)]
    blobs[3] = blobs[3][: len(blobs[3]) * 2 // 3]  # header intact, data cut
    # With statistics the writer decodes the frames it samples and finds it ...
    with pytest.raises(SchemaError, match="frame 3"):
        _one_episode_store(tmp_path / "with_stats", feats, {"cam": blobs})
    # ... without, only the header is checked (PNG: zune reads every chunk header).
    try:
        _one_episode_store(tmp_path / "s", feats, {"cam": blobs}, stats=False)
    except SchemaError as e:
        assert fmt == "png" and "frame 3" in str(e)
        return
    s = Store.open(tmp_path / "s")
    pattern = r'shard-000000.*"cam", frame 3 of episode 0 \(index 3\)'
    with pytest.raises(ImageDecodeError, match=pattern):
        s.gather(np.arange(5))
    out = {"cam": np.zeros((5, H, W, 3), np.uint8)}
    for k in ("index", "episode_index", "frame_index", "task_index"):
        out[k] = np.zeros(5, np.int64)
    with pytest.raises(ImageDecodeError):
        s.gather(np.arange(5), out=out, threads=2)
    # The other frames still decode; a window that reaches frame 3 does not.
    assert s.gather([0, 1, 2, 4])["cam"].shape == (4, H, W, 3)
    with pytest.raises(ImageDecodeError, match="frame 3"):
        s.gather([2], deltas={"cam": [0, 1]})


def test_bit_flipped_png_in_shard_raises(tmp_path):
    feats = {"cam": {"dtype": "image", "shape": [H, W, 3], "encoding": "png"}}
    shard = _one_episode_store(tmp_path / "s", feats, {"cam": episode(0, 4)})
    data, start, header = _shard_layout(shard)
    off_begin = start + header["cam#offsets"]["data_offsets"][0]
    offsets = np.frombuffer(bytes(data[off_begin : off_begin + 5 * 8]), "<i8")
    blob = start + header["cam"]["data_offsets"][0]
    at = blob + int(offsets[2] + offsets[3]) // 2  # inside frame 2's compressed data
    data[at] ^= 0x04
    shard.write_bytes(bytes(data))
    s = Store.open(tmp_path / "s")  # sizes and offsets are fine; only the checksum differs
    assert any("checksum" in p for p in verify(tmp_path / "s"))
    with pytest.raises(ImageDecodeError, match="frame 2 of episode 0"):
        s.gather(np.arange(4))


def test_bit_flipped_jpeg_header_raises(tmp_path):
    feats = {"cam": {"dtype": "image", "shape": [H, W, 3], "encoding": "jpeg"}}
    shard = _one_episode_store(tmp_path / "s", feats, {"cam": episode(0, 3)})
    data, start, header = _shard_layout(shard)
    blob = start + header["cam"]["data_offsets"][0]
    off_begin = start + header["cam#offsets"]["data_offsets"][0]
    offsets = np.frombuffer(bytes(data[off_begin : off_begin + 4 * 8]), "<i8")
    frame = bytes(data[blob + offsets[1] : blob + offsets[2]])
    sof = frame.index(b"\xff\xc0")  # baseline frame header: length, precision, height, width
    data[blob + offsets[1] + sof + 5] ^= 0x01  # height 48 -> 304
    shard.write_bytes(bytes(data))
    s = Store.open(tmp_path / "s")
    with pytest.raises(ImageDecodeError, match=r"frame 1 .*declared 48x64x3"):
        s.gather([0, 1, 2])


@pytest.mark.parametrize(
    "patch, match",
    [
        (lambda o: o.__setitem__(0, 5), r"offsets\[0\] is 5"),
        (lambda o: o.__setitem__(2, o[1]), r"offsets\[2\].*not greater"),
        (lambda o: o.__setitem__(3, 10**15), r"offsets\[3\]"),
        (lambda o: o.__setitem__(2, -1), r"offsets\[2\] = -1"),
        (lambda o: o.__setitem__(4, o[4] - 1), "blob holds"),
    ],
)
def test_hostile_offsets_fail_at_open(tmp_path, patch, match):
    feats = {"cam": {"dtype": "image", "shape": [H, W, 3], "encoding": "png"}}
    shard = _one_episode_store(tmp_path / "s", feats, {"cam": episode(0, 4)})
    data, start, header = _shard_layout(shard)
    begin = start + header["cam#offsets"]["data_offsets"][0]
    offsets = np.frombuffer(bytes(data[begin : begin + 5 * 8]), "<i8").copy()
    patch(offsets)
    data[begin : begin + 5 * 8] = offsets.astype("<i8").tobytes()
    shard.write_bytes(bytes(data))
    with pytest.raises(StoreCorruptError, match=match):
        Store.open(tmp_path / "s")
    with pytest.raises(StoreCorruptError, match=match):
        Store.open(tmp_path / "s", lazy_shards=True).gather([0])


def test_lazy_store_decodes_and_reads_encoded(written):
    path, eps = written
    s = Store.open(path, lazy_shards=True)
    np.testing.assert_array_equal(s.gather([5])["wrist"][0], frames(eps, "wrist")[5])
    assert s.read_encoded("wrist", 20) == encode(frames(eps, "wrist")[20], "PNG")


# -- statistics -------------------------------------------------------------------------------


def _lerobot_sample(n: int) -> np.ndarray:
    """LeRobot's compute_stats.sample_indices."""
    lo = min(n, 100)
    k = max(lo, min(int(n**0.75), 10_000))
    return np.round(np.linspace(0, n - 1, k)).astype(int)


def test_image_stats_per_channel_like_lerobot(written):
    path, eps = written
    s = Store.open(path)
    st = s.stats["features"]
    # Frames given as pixels enter with those pixels; frames given encoded, decoded.
    source = {"cam": frames(eps, "cam"), "wrist": s.gather(np.arange(s.num_frames))["wrist"]}
    starts = np.cumsum([0] + LENGTHS)
    for name, c in (("cam", 3), ("wrist", 1)):
        picked = np.concatenate(
            [source[name][starts[e] + _lerobot_sample(n)] for e, n in enumerate(LENGTHS)]
        )
        x = picked.astype(np.float64) / 255.0
        assert np.shape(st[name]["mean"]) == (c, 1, 1)
        np.testing.assert_allclose(
            np.asarray(st[name]["mean"]).reshape(c), x.mean(axis=(0, 1, 2)), atol=1e-12
        )
        np.testing.assert_allclose(
            np.asarray(st[name]["std"]).reshape(c), x.std(axis=(0, 1, 2)), atol=1e-12
        )
        np.testing.assert_allclose(np.asarray(st[name]["min"]).reshape(c), x.min(axis=(0, 1, 2)))
        np.testing.assert_allclose(np.asarray(st[name]["max"]).reshape(c), x.max(axis=(0, 1, 2)))
        assert st[name]["count"] == len(picked)
    assert s.stats["tasks"]["task0"]["cam"]["count"] == len(_lerobot_sample(7)) + len(
        _lerobot_sample(5)
    )


# -- CLI ----------------------------------------------------------------------------------------


def test_inspect_shows_image_features(written, capsys):
    from tempsample_rs.cli import main

    path, _ = written
    assert main(["inspect", "--json", str(path)]) == 0
    info = json.loads(capsys.readouterr().out)
    cam = info["features"]["cam"]
    assert cam["encoding"] == "jpeg" and cam["row_bytes"] == H * W * 3
    assert 0 < cam["encoded_bytes_per_frame"] < cam["row_bytes"]
    s = Store.open(path)
    total = sum(len(s.read_encoded("cam", i)) for i in range(s.num_frames))
    assert cam["encoded_bytes"] == total
    assert main(["inspect", str(path)]) == 0
    text = capsys.readouterr().out
    assert "jpeg:" in text and "B/frame stored" in text


def test_verify_decode_reports_bad_frames(written, tmp_path, capsys):
    from tempsample_rs.cli import main

    path, _ = written
    assert main(["verify", "--decode", str(path)]) == 0
    assert f"{2 * sum(LENGTHS)} image frames decoded" in capsys.readouterr().out
    # A truncated JPEG written without statistics: the checksums match (the bytes are what
    # was written), only decoding finds it.
    feats = {"cam": {"dtype": "image", "shape": [H, W, 3], "encoding": "jpeg"}}
    blobs = [encode(f, "JPEG") for f in episode(0, 6)]
    blobs[4] = blobs[4][:-40]
    _one_episode_store(tmp_path / "s", feats, {"cam": blobs}, stats=False)
    assert main(["verify", str(tmp_path / "s")]) == 0
    capsys.readouterr()
    assert main(["verify", "--decode", "--json", str(tmp_path / "s")]) == 1
    report = json.loads(capsys.readouterr().out)
    assert report["image_frames_decoded"] == 6 and len(report["problems"]) == 1
    assert 'image feature "cam", frame 4 of episode 0' in report["problems"][0]


def test_compute_stats_matches_the_writer(written):
    from tempsample_rs.stats import compute_stats

    path, _ = written
    s = Store.open(path)
    got = compute_stats(s, features=["wrist", "state"])  # PNG: decoded = written pixels
    for name in ("wrist", "state"):
        for k in ("mean", "std", "min", "max"):
            np.testing.assert_allclose(got["features"][name][k], s.stats["features"][name][k])
        assert got["features"][name]["count"] == s.stats["features"][name]["count"]
    np.testing.assert_allclose(
        got["tasks"]["task1"]["wrist"]["mean"], s.stats["tasks"]["task1"]["wrist"]["mean"]
    )


def test_mean_std_normalizes_images_in_either_layout(written):
    from tempsample_rs.stats import Normalizer

    path, _ = written
    s = Store.open(path)
    norm = Normalizer(s.stats, "mean_std", s.features)
    assert set(norm.modes) == {"cam", "wrist", "state"}
    batch = s.gather([0, 9, 20], deltas={"cam": [0, 1]})
    out = norm.normalize(batch)
    st = s.stats["features"]["cam"]
    mean = np.asarray(st["mean"]).reshape(3)
    std = np.asarray(st["std"]).reshape(3)
    want = (batch["cam"].astype(np.float64) / 255 - mean) / std
    assert out["cam"].dtype == np.float32 and out["cam"].shape == (3, 2, H, W, 3)
    np.testing.assert_allclose(out["cam"], want, rtol=1e-5, atol=1e-5)
    chw = np.ascontiguousarray(np.moveaxis(batch["cam"], -1, -3))  # [B, T, C, H, W]
    np.testing.assert_allclose(
        norm.normalize({"cam": chw})["cam"], np.moveaxis(want, -1, -3), rtol=1e-5, atol=1e-5
    )
    back = norm.unnormalize(out)["cam"]
    np.testing.assert_allclose(back, batch["cam"], atol=1e-3)
    with pytest.raises(InvalidArgumentError, match="channels"):
        norm.normalize({"cam": np.zeros((2, 5, 5), np.uint8)})

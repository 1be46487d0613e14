"""RLDS/TFDS import without TensorFlow: fixture TFRecords written by an independent encoder."""

from __future__ import annotations

import gzip
import json
import struct
from pathlib import Path

import numpy as np
import pytest
import tempsample_rs as ts
from hypothesis import given, settings
from hypothesis import strategies as st
from tempsample_rs.cli import main as cli_main
from tempsample_rs.ingest import combine, tfrecord
from tempsample_rs.ingest.rlds import RLDSReader

# -- a tiny, independent protobuf + TFRecord encoder ------------------------------------------


def crc32c_ref(data: bytes) -> int:
    """Bit-at-a-time CRC32C: slow, obviously right."""
    crc = 0xFFFFFFFF
    for b in data:
        crc ^= b
        for _ in range(8):
            crc = (crc >> 1) ^ (0x82F63B78 if crc & 1 else 0)
    return crc ^ 0xFFFFFFFF


def masked(data: bytes) -> int:
    c = crc32c_ref(data)
    return ((((c >> 15) | (c << 17)) & 0xFFFFFFFF) + 0xA282EAD8) & 0xFFFFFFFF


def varint(n: int) -> bytes:
    n &= (1 << 64) - 1
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def key(field: int, wire: int) -> bytes:
    return varint(field << 3 | wire)


def ld(field: int, payload: bytes) -> bytes:
    return key(field, 2) + varint(len(payload)) + payload


def feature(kind: str, values, packed: bool = True) -> bytes:
    if kind == "bytes":
        return ld(1, b"".join(ld(1, v) for v in values))
    if kind == "float":
        if packed:
            inner = ld(1, struct.pack(f"<{len(values)}f", *values)) if len(values) else b""
        else:
            inner = b"".join(key(1, 5) + struct.pack("<f", v) for v in values)
        return ld(2, inner)
    if packed:
        inner = ld(1, b"".join(varint(int(v)) for v in values)) if len(values) else b""
    else:
        inner = b"".join(key(1, 0) + varint(int(v)) for v in values)
    return ld(3, inner)


def features_msg(feats: dict) -> bytes:
    return b"".join(ld(1, ld(1, k.encode()) + ld(2, v)) for k, v in feats.items())


def example(feats: dict) -> bytes:
    return ld(1, features_msg(feats))


def sequence_example(context: dict, lists: dict) -> bytes:
    fl = b"".join(
        ld(1, ld(1, k.encode()) + ld(2, b"".join(ld(1, f) for f in items)))
        for k, items in lists.items()
    )
    return ld(1, features_msg(context)) + ld(2, fl)


def frame(record: bytes) -> bytes:
    length = struct.pack("<Q", len(record))
    return length + struct.pack("<I", masked(length)) + record + struct.pack("<I", masked(record))


# -- fixture dataset ---------------------------------------------------------------------------

INSTRUCTIONS = ["put carrot in pot", "open the drawer", ""]


def tensor(shape, dtype):
    return {
        "pythonClassName": "tensorflow_datasets.core.features.tensor_feature.Tensor",
        "tensor": {
            "shape": {"dimensions": [str(d) for d in shape]},
            "dtype": dtype,
            "encoding": "none",
        },
    }


def scalar(dtype):
    return {
        "pythonClassName": "tensorflow_datasets.core.features.scalar.Scalar",
        "tensor": {"shape": {}, "dtype": dtype, "encoding": "none"},
    }


TEXT = {"pythonClassName": "tensorflow_datasets.core.features.text_feature.Text", "text": {}}
FEATURES_JSON = {
    "pythonClassName": "tensorflow_datasets.core.features.features_dict.FeaturesDict",
    "featuresDict": {
        "features": {
            "steps": {
                "pythonClassName": "tensorflow_datasets.core.features.dataset_feature.Dataset",
                "sequence": {
                    "feature": {
                        "pythonClassName": "tensorflow_datasets.core.features.features_dict."
                        "FeaturesDict",
                        "featuresDict": {
                            "features": {
                                "observation": {
                                    "pythonClassName": "tensorflow_datasets.core.features."
                                    "features_dict.FeaturesDict",
                                    "featuresDict": {
                                        "features": {
                                            "image": {
                                                "pythonClassName": "tensorflow_datasets.core."
                                                "features.image_feature.Image",
                                                "image": {
                                                    "shape": {"dimensions": ["4", "4", "3"]},
                                                    "dtype": "uint8",
                                                    "encodingFormat": "jpeg",
                                                },
                                            },
                                            "state": tensor([7], "float32"),
                                            "grid": tensor([2, 3], "int32"),
                                        }
                                    },
                                },
                                "action": tensor([7], "float32"),
                                "language_instruction": TEXT,
                                "is_first": scalar("bool"),
                                "is_last": scalar("bool"),
                                "is_terminal": scalar("bool"),
                                "reward": scalar("float32"),
                                "discount": scalar("float64"),
                            }
                        },
                    },
                    "length": "-1",
                },
            },
            "episode_metadata": {
                "pythonClassName": "tensorflow_datasets.core.features.features_dict.FeaturesDict",
                "featuresDict": {"features": {"file_path": TEXT}},
            },
        }
    },
}
NUMERIC = {
    "observation.state": ("float32", (7,)),
    "observation.grid": ("int32", (2, 3)),
    "action": ("float32", (7,)),
    "is_first": ("bool", ()),
    "is_last": ("bool", ()),
    "is_terminal": ("bool", ()),
    "reward": ("float32", ()),
    "discount": ("float64", ()),
}


def episode_values(e: int, t: int):
    steps = np.arange(t)
    base = (e * 100 + steps).astype(np.float32)
    return {
        "observation.state": (base[:, None] + np.arange(7) / 8).astype(np.float32),
        "observation.grid": (np.arange(6)[None, :] - 3 * steps[:, None] - e * 1000)
        .reshape(t, 2, 3)
        .astype(np.int32),
        "action": (-base[:, None] * np.arange(1, 8) / 4).astype(np.float32),
        "is_first": steps == 0,
        "is_last": steps == t - 1,
        "is_terminal": steps == t - 1,
        "reward": (steps == t - 1).astype(np.float32),
        "discount": np.full(t, 0.5, dtype=np.float64),
    }


def encode_episode(e, t, instruction, mode="example", drop=(), override=None):
    v = episode_values(e, t)

    def num(name, kind):
        return (
            v[name].reshape(-1).tolist()
            if kind == "float"
            else v[name].reshape(-1).astype(np.int64).tolist()
        )

    kinds = {
        "observation/state": ("observation.state", "float"),
        "observation/grid": ("observation.grid", "int64"),
        "action": ("action", "float"),
        "is_first": ("is_first", "int64"),
        "is_last": ("is_last", "int64"),
        "is_terminal": ("is_terminal", "int64"),
        "reward": ("reward", "float"),
        "discount": ("discount", "float"),
    }
    packed = mode != "example-unpacked"
    if mode == "sequence":
        lists = {}
        for rel, (name, kind) in kinds.items():
            per = v[name].reshape(t, -1)
            lists[f"steps/{rel}"] = [
                feature(kind, per[i].tolist() if kind == "float" else per[i].astype(int).tolist())
                for i in range(t)
            ]
        lists["steps/observation/image"] = [feature("bytes", [b"\xff\xd8jpeg"]) for _ in range(t)]
        lists["steps/language_instruction"] = [
            feature("bytes", [instruction.encode()]) for _ in range(t)
        ]
        for d in drop:
            lists.pop(d, None)
        if override:
            lists.update(override)
        return sequence_example({"episode_metadata/file_path": feature("bytes", [b"x"])}, lists)
    feats = {
        f"steps/{rel}": feature(kind, num(name, kind), packed)
        for rel, (name, kind) in kinds.items()
    }
    feats["steps/observation/image"] = feature("bytes", [b"\xff\xd8jpeg"] * t)
    feats["steps/language_instruction"] = feature("bytes", [instruction.encode()] * t)
    feats["episode_metadata/file_path"] = feature("bytes", [f"/raw/{e}.npy".encode()])
    for d in drop:
        feats.pop(d, None)
    if override:
        feats.update(override)
    return example(feats)


EPISODES = [(0, 5, 0), (1, 3, 1), (2, 6, 0), (3, 2, 2), (4, 4, 1)]  # (episode, steps, instr)


def make_rlds(
    root: Path, mode="example", features_json=True, shards=((0, 1, 2), (3, 4)), compress=False, **kw
):
    root.mkdir(parents=True)
    lengths = []
    for s, eps in enumerate(shards):
        data = b""
        for e in eps:
            _, t, ins = EPISODES[e]
            data += frame(encode_episode(e, t, INSTRUCTIONS[ins], mode, **kw))
        name = f"bridge-train.tfrecord-{s:05d}-of-{len(shards):05d}"
        (root / name).write_bytes(gzip.compress(data) if compress else data)
        lengths.append(str(len(eps)))
    info = {
        "name": "bridge",
        "version": "0.1.0",
        "splits": [
            {
                "name": "train",
                "shardLengths": lengths,
                "filepathTemplate": "{DATASET}-{SPLIT}.{FILEFORMAT}-{SHARD_X_OF_Y}",
            }
        ],
    }
    (root / "dataset_info.json").write_text(json.dumps(info))
    if features_json:
        (root / "features.json").write_text(json.dumps(FEATURES_JSON))
    return root


def check(store, name="bridge", first_episode=0, inferred=False):
    for k, (e, t, ins) in enumerate(EPISODES):
        ep = first_episode + k
        start = int(store.episode_starts[ep])
        assert int(store.episode_lengths[ep]) == t
        got = store.gather(np.arange(start, start + t))
        for f, arr in episode_values(e, t).items():
            if inferred and f == "observation.grid":
                arr = arr.reshape(t, 6).astype(np.int64)
            if inferred and f in ("reward", "discount"):
                arr = arr.astype(np.float32)
            np.testing.assert_array_equal(got[f], arr, err_msg=f"episode {e} {f}")
            assert got[f].dtype == arr.dtype, f
        task = store.task_names[int(store.episode_tasks[ep])]
        assert task == f"{name}/{INSTRUCTIONS[ins] or name}"
        instr = store.task_instructions[int(store.episode_tasks[ep])]
        assert instr == (INSTRUCTIONS[ins] or None)


@pytest.mark.parametrize("mode", ["example", "example-unpacked", "sequence"])
def test_import_every_value(tmp_path, mode):
    make_rlds(tmp_path / "bridge" / "0.1.0", mode)
    reader = RLDSReader(tmp_path / "bridge" / "0.1.0")
    assert reader.name == "bridge" and reader.num_episodes == 5
    assert {k: (v["dtype"], tuple(v["shape"])) for k, v in reader.features.items()} == NUMERIC
    assert "observation.image" in reader.skipped and "jpeg" in reader.skipped["observation.image"]
    assert "used as the task" in reader.skipped["language_instruction"]
    assert "episode_metadata/file_path" in reader.skipped
    combine.ingest_sources([reader], tmp_path / "store", progress=False, fsync=False)
    store = ts.Store.open(tmp_path / "store")
    check(store)
    assert store.num_tasks == 3
    meta = combine.read_sources(store)
    assert meta["sources"][0]["metadata"]["instruction_key"] == "language_instruction"
    np.testing.assert_array_equal(meta["source_episodes"][:, 1], np.arange(5))


def test_inferred_schema_and_gzip(tmp_path):
    make_rlds(tmp_path / "d", features_json=False, compress=True)
    reader = RLDSReader(tmp_path / "d")
    assert reader.features["observation.grid"] == {"dtype": "int64", "shape": [6]}
    assert reader.features["is_first"] == {"dtype": "bool", "shape": []}
    combine.ingest_sources([reader], tmp_path / "store", progress=False, fsync=False)
    check(ts.Store.open(tmp_path / "store"), inferred=True)


def test_cli_task_flags(tmp_path, capsys):
    make_rlds(tmp_path / "d")
    rc = cli_main(
        [
            "ingest",
            "rlds",
            f"br={tmp_path / 'd'}",
            "--out",
            str(tmp_path / "s"),
            "--task-from",
            "dataset",
            "--task",
            "bridge-all",
            "--no-progress",
            "--max-episodes",
            "4",
            "--json",
        ]
    )
    out = capsys.readouterr()
    assert rc == 0, out.err
    report = json.loads(out.out)
    assert report["num_episodes"] == 4
    store = ts.Store.open(tmp_path / "s")
    assert store.task_names == ["br/bridge-all"]
    assert store.task_instructions == [INSTRUCTIONS[0]]


def test_split_selection(tmp_path):
    root = make_rlds(tmp_path / "d")
    with pytest.raises(ts.IngestError, match="no files of split 'val'; splits: train"):
        RLDSReader(root, split="val")


def _ingest(root):
    return combine.ingest_sources([RLDSReader(root)], root.parent / "out", progress=False)


def test_bad_crc(tmp_path):
    root = make_rlds(tmp_path / "d")
    path = root / "bridge-train.tfrecord-00000-of-00002"
    data = bytearray(path.read_bytes())
    first = struct.unpack("<Q", data[:8])[0]
    data[12 + first + 4 + 12 + 20] ^= 0x40  # a byte inside record 1's data
    path.write_bytes(bytes(data))
    with pytest.raises(ts.IngestError, match=r"00000-of-00002: record 1 at byte \d+: data CRC"):
        _ingest(root)
    assert not (tmp_path / "out").exists()
    data[12 + first + 4 + 2] ^= 0x01  # record 1's length
    path.write_bytes(bytes(data))
    with pytest.raises(tfrecord.TFRecordError, match=r"record 1 at byte \d+: length CRC"):
        list(tfrecord.read_records(path))
    # without CRC checks the corrupted record is read (and may fail later as a proto)
    assert (
        len(
            list(
                tfrecord.read_records(
                    root / "bridge-train.tfrecord-00001-of-00002", verify_crc=False
                )
            )
        )
        == 2
    )


def test_truncated(tmp_path):
    root = make_rlds(tmp_path / "d")
    path = root / "bridge-train.tfrecord-00001-of-00002"
    data = path.read_bytes()
    path.write_bytes(data[:-7])
    with pytest.raises(
        ts.IngestError, match=r"00001-of-00002: record 1 at byte \d+: truncated record"
    ):
        _ingest(root)
    path.write_bytes(data + b"\x01\x02\x03")
    with pytest.raises(ts.IngestError, match=r"record 2 at byte \d+: truncated header"):
        _ingest(root)


def test_shard_length_mismatch(tmp_path):
    root = make_rlds(tmp_path / "d")
    info = json.loads((root / "dataset_info.json").read_text())
    info["splits"][0]["shardLengths"][1] = "3"
    (root / "dataset_info.json").write_text(json.dumps(info))
    with pytest.raises(ts.IngestError, match="2 records, but dataset_info.json lists 3"):
        _ingest(root)


@pytest.mark.parametrize("mode", ["example", "sequence"])
def test_missing_field(tmp_path, mode):
    root = make_rlds(tmp_path / "d", mode, drop=("steps/action",))
    with pytest.raises(
        ts.IngestError, match=r"record 0 \(episode 0\): missing field 'steps/action'"
    ):
        _ingest(root)


def test_mismatched_lengths(tmp_path):
    root = make_rlds(tmp_path / "d", override={"steps/action": feature("float", [1.0] * 34)})
    with pytest.raises(
        ts.IngestError,
        match=r"record 0 \(episode 0\): field 'steps/action' holds 34 values, expected 5 steps",
    ):
        _ingest(root)


def test_wrong_kind_and_range(tmp_path):
    root = make_rlds(tmp_path / "a", override={"steps/reward": feature("int64", [1] * 5)})
    with pytest.raises(ts.IngestError, match="field 'steps/reward' is int64_list, expected float"):
        _ingest(root)
    root = make_rlds(tmp_path / "b", override={"steps/is_last": feature("int64", [0, 0, 2, 0, 1])})
    with pytest.raises(ts.IngestError, match=r"field 'steps/is_last': value 2 at step 2 is not a"):
        _ingest(root)
    big = [2**40] * 30
    root = make_rlds(tmp_path / "c", override={"steps/observation/grid": feature("int64", big)})
    with pytest.raises(ts.IngestError, match="does not fit int32"):
        _ingest(root)


def test_sequence_step_shape(tmp_path):
    bad = [feature("float", [0.0] * 7)] * 4 + [feature("float", [0.0] * 6)]
    root = make_rlds(tmp_path / "d", "sequence", override={"steps/action": bad})
    with pytest.raises(ts.IngestError, match=r"field 'steps/action' step 4 holds 6 values"):
        _ingest(root)


def test_not_a_proto(tmp_path):
    root = tmp_path / "d"
    root.mkdir()
    (root / "x-train.tfrecord-00000-of-00001").write_bytes(frame(b"\x0a\xff\x01garbage"))
    with pytest.raises(ts.IngestError, match=r"record 0 \(episode 0\): not a tf.train.Example"):
        RLDSReader(root)


# -- codec properties --------------------------------------------------------------------------

_values = st.one_of(
    st.tuples(st.just("float"), st.lists(st.floats(width=32, allow_nan=False), max_size=20)),
    st.tuples(st.just("int64"), st.lists(st.integers(-(2**63), 2**63 - 1), max_size=20)),
    st.tuples(st.just("bytes"), st.lists(st.binary(max_size=40), max_size=5)),
)


@settings(max_examples=60, deadline=None)
@given(
    st.dictionaries(st.text(min_size=1, max_size=12), _values, max_size=6),
    st.booleans(),
)
def test_example_roundtrip(tmp_path_factory, feats, packed):
    record = example({k: feature(kind, v, packed) for k, (kind, v) in feats.items()})
    path = tmp_path_factory.mktemp("rt") / "r.tfrecord"
    path.write_bytes(frame(record) + frame(b""))
    got = list(tfrecord.read_records(path))
    assert got == [record, b""]
    parsed = tfrecord.parse_example(got[0])
    assert set(parsed) == set(feats)
    for k, (kind, v) in feats.items():
        values = parsed[k].values()
        if kind == "bytes":
            assert values == v
        elif kind == "float":
            np.testing.assert_array_equal(values, np.asarray(v, dtype=np.float32))
        else:
            assert values.dtype == np.int64 and values.tolist() == v


@settings(max_examples=25, deadline=None)
@given(st.binary(min_size=0, max_size=3000))
def test_crc32c_matches_reference(data):
    assert tfrecord.crc32c(data) == crc32c_ref(data)


def test_crc32c_known_values():
    assert tfrecord.crc32c(b"123456789") == 0xE3069283
    assert tfrecord.crc32c(b"") == 0
    big = bytes(range(256)) * 259  # long enough to be checksummed with the GIL released
    assert tfrecord.crc32c(big) == crc32c_ref(big)
    assert tfrecord.crc32c(memoryview(big)[3:]) == crc32c_ref(big[3:])
    with pytest.raises(ts.InvalidArgumentError):
        tfrecord.crc32c(memoryview(big)[::2])  # not contiguous


@pytest.mark.parametrize("encoding", ["bytes", "zlib"])
def test_tensor_bytes_encoding(tmp_path, encoding):
    import zlib

    spec = json.loads(json.dumps(FEATURES_JSON))
    steps = spec["featuresDict"]["features"]["steps"]["sequence"]["feature"]["featuresDict"]
    depth = tensor([2], "uint16")
    depth["tensor"]["encoding"] = encoding
    steps["features"] = {"depth": depth, "is_first": scalar("bool")}
    root = tmp_path / "d"
    root.mkdir()
    (root / "features.json").write_text(json.dumps(spec))
    values = np.array([[1, 65535], [7, 300], [0, 2]], dtype="<u2")
    blobs = [v.tobytes() for v in values]
    if encoding == "zlib":
        blobs = [zlib.compress(b) for b in blobs]
    rec = example(
        {"steps/depth": feature("bytes", blobs), "steps/is_first": feature("int64", [1, 0, 0])}
    )
    (root / "d-train.tfrecord-00000-of-00001").write_bytes(frame(rec))
    reader = RLDSReader(root)
    (ep,) = list(reader.episodes())
    assert ep.data["depth"].dtype == np.uint16
    np.testing.assert_array_equal(ep.data["depth"], values)
    assert ep.task == "d" and ep.instruction is None


def test_help_lists_formats(capsys):
    with pytest.raises(SystemExit):
        cli_main(["ingest", "--help"])
    out = capsys.readouterr().out
    assert "lerobot" in out and "rlds" in out
    with pytest.raises(SystemExit):
        cli_main(["ingest", "rlds", "--help"])
    assert "--instruction-key" in capsys.readouterr().out

"""MCAP ingest: sim round trip, ROS 2 CDR channels, resampling, errors."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

pytest.importorskip("mujoco")
pytest.importorskip("mcap")
pytest.importorskip("mcap_ros2")

import tempsample_rs as ts  # noqa: E402
from tempsample_rs.cli import main  # noqa: E402
from tempsample_rs.ingest.mcap import (  # noqa: E402
    MappingConfigError,
    ingest_mcap,
    load_mapping,
    read_mcap_episode,
)
from tempsample_rs.sim.record import record_demos  # noqa: E402
from tempsample_rs.sim.rollout import collect_episode  # noqa: E402

DEMOS = {"press_button": 2, "close_drawer": 1}


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("mcap")
    results = record_demos(DEMOS, out, seed=5, progress=False)
    return out, results


def _episodes_in_file_order(results):
    done = [r for r in results if r["path"]]
    return sorted(done, key=lambda r: r["path"])


def test_sim_round_trip_arrays_equal_store(demos, tmp_path):
    out, results = demos
    summary = ingest_mcap(out, tmp_path / "store", progress=False)
    assert summary.episodes == 3 and not summary.skipped
    store = ts.Store.open(tmp_path / "store")
    assert store.num_episodes == 3
    assert store.features["observation.state"]["shape"] == [38]
    batch = store.gather(np.arange(store.num_frames))
    starts = np.concatenate([[0], np.cumsum(store.episode_lengths)])
    for e, r in enumerate(_episodes_in_file_order(results)):
        truth = collect_episode(r["task"], r["seed"])  # the sim is deterministic per seed
        sl = slice(starts[e], starts[e + 1])
        assert store.task_names[store.episode_tasks[e]] == r["task"]
        np.testing.assert_array_equal(batch["observation.state"][sl], truth["observation.state"])
        np.testing.assert_array_equal(batch["action"][sl], truth["action"])
    assert store.task_instructions[store.task_names.index("press_button")] == (
        "press the yellow button"
    )


def test_sim_topics_mapping_assembles_state_from_raw_and_cdr_topics(demos, tmp_path):
    out, results = demos
    r = _episodes_in_file_order(results)[0]
    ep = read_mcap_episode(r["path"], "sim-topics")
    truth = collect_episode(r["task"], r["seed"])
    want = np.concatenate(
        [
            truth["joint_positions"],
            truth["finger_positions"],
            truth["tcp_pose"],
            truth["cube_pose"],
            truth["puck_pose"],
            truth["button_joint"][:, None],
            truth["drawer_joint"][:, None],
        ],
        axis=1,
    ).astype(np.float32)
    np.testing.assert_array_equal(ep["features"]["observation.state"], want)
    assert ep["task"] == r["task"] and len(ep["timestamp"]) == truth["length"]


def test_corrupt_and_truncated_files_are_skipped_with_a_message(demos, tmp_path, capsys):
    out, _ = demos
    src = tmp_path / "in"
    shutil.copytree(out, src)
    good = sorted(src.glob("*.mcap"))[0]
    data = good.read_bytes()
    (src / "zz_truncated.mcap").write_bytes(data[: len(data) // 2])
    (src / "zz_garbage.mcap").write_bytes(b"not an mcap file at all" * 10)
    rc = main(["ingest", "mcap", str(src), "--out", str(tmp_path / "store"), "--quiet"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "ingested 3 of 5 files" in printed and "skipped 2 file(s)" in printed
    assert "zz_truncated.mcap" in printed and "zz_garbage.mcap" in printed
    assert ts.Store.open(tmp_path / "store").num_episodes == 3
    with pytest.raises(ts.IngestError, match="zz_garbage.mcap"):
        ingest_mcap(src, tmp_path / "strict", strict=True, progress=False)
    assert not (tmp_path / "strict" / "manifest.json").exists()


# -- ROS 2 CDR channels and resampling ------------------------------------------------------------

POSE_STAMPED = """std_msgs/Header header
geometry_msgs/Pose pose
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
================================================================================
MSG: geometry_msgs/Pose
Point position
Quaternion orientation
================================================================================
MSG: geometry_msgs/Point
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x 0
float64 y 0
float64 z 0
float64 w 1
"""

JOINT_STATE = """std_msgs/Header header
string[] name
float64[] position
float64[] velocity
float64[] effort
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""

ROS_MAPPING = {
    "hz": 10,
    "max_gap": 0.25,
    "task": {"metadata": "episode", "key": "task"},
    "features": {
        "ee": {
            "dtype": "float64",
            "topic": "/ee_pose",
            "fields": ["pose.position", "pose.orientation"],
            "stamp": "header",
        },
        "joints": {"topic": "/joint_states", "fields": ["position[0:2]"], "dtype": "float32"},
    },
}

T0 = 1_700_000_000 * 10**9  # a wall-clock start, as a real log has


def _write_ros_file(path, gap_at=None):
    """PoseStamped at 50 Hz (header stamps 3 ms before log time) and JointState at 25 Hz."""
    from mcap_ros2.writer import Writer

    with open(path, "wb") as f:
        w = Writer(f)
        pose_schema = w.register_msgdef("geometry_msgs/msg/PoseStamped", POSE_STAMPED)
        js_schema = w.register_msgdef("sensor_msgs/msg/JointState", JOINT_STATE)
        for k in range(50):  # 1 s
            t = T0 + k * 20_000_000
            stamp = t - 3_000_000
            msg = {
                "header": {"stamp": {"sec": stamp // 10**9, "nanosec": stamp % 10**9}},
                "pose": {
                    "position": {"x": k * 1.0, "y": 0.5, "z": -1.0},
                    "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                },
            }
            w.write_message("/ee_pose", pose_schema, msg, log_time=t)
        for k in range(26):  # 0 .. 1 s
            t = T0 + k * 40_000_000
            if gap_at is not None and gap_at <= k < gap_at + 10:
                continue
            msg = {
                "header": {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}},
                "name": ["a", "b"],
                "position": [float(k), -float(k)],
                "velocity": [],
                "effort": [],
            }
            w.write_message("/joint_states", js_schema, msg, log_time=t)
        w.add_metadata("episode", {"task": "reach"})
        w.finish()


def test_ros2_pose_stamped_and_joint_state_decode_and_resample(tmp_path):
    path = tmp_path / "ros.mcap"
    _write_ros_file(path)
    ep = read_mcap_episode(path, ROS_MAPPING)
    assert ep["task"] == "reach"
    ee, joints = ep["features"]["ee"], ep["features"]["joints"]
    # Span: pose (header) stamps -3 ms .. 977 ms, joints 0 .. 1000 ms -> ticks 0, 100, ..., 900 ms.
    assert len(ep["timestamp"]) == 10
    np.testing.assert_allclose(ep["timestamp"], np.arange(10) / 10)
    ticks_ms = np.arange(10) * 100
    # Latest pose at or before each tick: stamp 20k - 3 <= tick -> k = floor((tick + 3) / 20).
    np.testing.assert_array_equal(ee[:, 0], np.floor((ticks_ms + 3) / 20))
    np.testing.assert_array_equal(ee[0, 1:], [0.5, -1.0, 0.0, 0.0, 0.0, 1.0])
    assert ee.dtype == np.float64 and joints.dtype == np.float32
    np.testing.assert_array_equal(joints[:, 0], np.floor(ticks_ms / 40))
    np.testing.assert_array_equal(joints[:, 1], -np.floor(ticks_ms / 40))


def test_gap_longer_than_bound_names_file_topic_and_time(tmp_path):
    path = tmp_path / "gappy.mcap"
    _write_ros_file(path, gap_at=5)  # joint states missing from 0.2 s to 0.6 s
    with pytest.raises(ts.IngestError, match=r"gappy.mcap.*/joint_states.*gap of 0.440 s.*0.160"):
        read_mcap_episode(path, ROS_MAPPING)
    ep = read_mcap_episode(path, ROS_MAPPING, max_gap=0.5)
    assert len(ep["timestamp"]) == 10


def test_task_flag_and_missing_task(tmp_path):
    path = tmp_path / "ros.mcap"
    _write_ros_file(path)
    mapping = dict(ROS_MAPPING, task={"metadata": "episode", "key": "nope"})
    with pytest.raises(ts.IngestError, match="no task"):
        read_mcap_episode(path, mapping)
    assert read_mcap_episode(path, mapping, task="wave")["task"] == "wave"


# -- mapping errors -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "mapping, match",
    [
        ({"features": {}}, "'features' must be a non-empty"),
        ({"fps": 3, "features": {"a": {"topic": "/x"}}}, r"unknown key\(s\) \['fps'\]"),
        ({"features": {"a": {"topic": "/x", "dtype": "float8"}}}, "dtype 'float8'"),
        ({"features": {"a": {"topic": "/x", "fields": ["pos[a:b]"]}}}, r"bad selector \[a:b\]"),
        ({"features": {"a": {"topic": "/x", "fields": ["p..q"]}}}, "cannot parse field path"),
        ({"features": {"a": {"fields": ["p"]}}}, "needs 'topic'"),
        ({"features": {"a": {"topic": "/x", "stamp": "recv"}}}, "stamp 'recv'"),
        ({"hz": 0, "features": {"a": {"topic": "/x"}}}, "'hz' must be a number > 0"),
        ({"features": {"a": {"topic": "/x"}}, "task": 3}, "'task' must be a string"),
    ],
)
def test_mapping_errors_name_the_key(mapping, match):
    with pytest.raises(MappingConfigError, match=match):
        load_mapping(mapping)


def test_mapping_file_errors(tmp_path):
    with pytest.raises(MappingConfigError, match="does not exist"):
        load_mapping(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(MappingConfigError, match="not valid JSON"):
        load_mapping(bad)
    good = tmp_path / "good.json"
    good.write_text(json.dumps(ROS_MAPPING))
    assert load_mapping(os.fspath(good))["hz"] == 10


def test_missing_topic_and_field_errors_name_them(tmp_path):
    path = tmp_path / "ros.mcap"
    _write_ros_file(path)
    with pytest.raises(ts.IngestError, match=r"topic\(s\) \['/cmd'\] not in the file"):
        read_mcap_episode(path, {"task": "t", "features": {"a": {"topic": "/cmd"}}})
    wrong = {"task": "t", "features": {"a": {"topic": "/ee_pose", "fields": ["pose.twist"]}}}
    with pytest.raises(ts.IngestError, match=r"field 'pose.twist'.*fields \['header', 'pose'\]"):
        read_mcap_episode(path, wrong)


def test_unsupported_encoding_and_truncation_messages(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "proto.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema(name="Foo", encoding="protobuf", data=b"")
        cid = w.register_channel(topic="/foo", message_encoding="protobuf", schema_id=sid)
        w.add_message(channel_id=cid, log_time=0, publish_time=0, data=b"\x00")
        w.finish()
    mapping = {"task": "t", "features": {"a": {"topic": "/foo"}}}
    with pytest.raises(ts.IngestError, match="proto.mcap.*supported: json, and cdr"):
        read_mcap_episode(path, mapping)
    data = path.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) - 40])
    with pytest.raises(ts.IngestError, match="cut.mcap.*truncated"):
        read_mcap_episode(tmp_path / "cut.mcap", mapping)

"""MCAP recording of scripted demonstrations (tempsample_rs.sim.record)."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

pytest.importorskip("mujoco")
pytest.importorskip("gymnasium_robotics")
pytest.importorskip("mcap")

from mcap.reader import make_reader  # noqa: E402
from tempsample_rs.errors import InvalidArgumentError  # noqa: E402
from tempsample_rs.sim.record import (  # noqa: E402
    FORMAT,
    JOINT_NAMES,
    TOPICS,
    read_episode_mcap,
    record_demos,
)
from tempsample_rs.sim.rollout import EVAL_SEED, collect_episode  # noqa: E402
from tempsample_rs.sim.tasks import OBS_SIZE  # noqa: E402


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos")
    results = record_demos({"press_button": 1, "close_drawer": 1}, out, seed=3, progress=False)
    return out, results


def test_record_writes_one_file_per_successful_episode(recorded):
    out, results = recorded
    assert [(r["task"], r["seed"], r["success"]) for r in results] == [
        ("press_button", 3, True),
        ("close_drawer", 3, True),
    ]
    names = sorted(os.listdir(out))
    assert names == ["close_drawer_seed0000003.mcap", "press_button_seed0000003.mcap"]


@pytest.mark.parametrize("index", [0, 1])
def test_mcap_topics_counts_metadata_and_values(recorded, index):
    _, results = recorded
    r = results[index]
    ep = collect_episode(r["task"], r["seed"])
    n = ep["length"]
    assert n == r["length"]

    with open(r["path"], "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        channels = {c.topic: c for c in summary.channels.values()}
        assert sorted(channels) == sorted(TOPICS)
        counts = summary.statistics.channel_message_counts
        for topic, channel in channels.items():
            assert counts[channel.id] == n, topic
            schema = summary.schemas[channel.schema_id]
            if channel.message_encoding == "json":
                assert schema.encoding == "jsonschema"
                assert json.loads(schema.data)["type"] == "object"
            else:
                assert (channel.message_encoding, schema.encoding) == ("cdr", "ros2msg")
                assert schema.name == "sensor_msgs/msg/JointState"
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    assert meta["episode"]["format"] == FORMAT
    assert meta["episode"]["task"] == r["task"]
    assert meta["episode"]["instruction"] == ep["instruction"]
    assert meta["episode"]["seed"] == str(r["seed"])
    assert meta["episode"]["task_index"] == str(ep["task_index"])
    assert meta["episode"]["success"] == "true" and meta["episode"]["length"] == str(n)

    back = read_episode_mcap(r["path"])
    np.testing.assert_array_equal(back["log_time_ns"], np.arange(n, dtype=np.int64) * 50_000_000)
    assert back["observation.state"].shape == (n, OBS_SIZE)
    # JSON keeps every float64 (and so every float32) exactly: the values are bit-identical.
    for key in (
        "observation.state",
        "action",
        "joint_positions",
        "joint_velocities",
        "finger_positions",
        "tcp_pose",
        "cube_pose",
        "puck_pose",
        "button_joint",
        "drawer_joint",
    ):
        np.testing.assert_array_equal(back[key], ep[key], err_msg=key)


def test_cdr_joint_states_decode(recorded):
    pytest.importorskip("mcap_ros2")
    from mcap_ros2.decoder import DecoderFactory

    _, results = recorded
    ep = collect_episode(results[0]["task"], results[0]["seed"])
    with open(results[0]["path"], "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        decoded = [m for *_, m in reader.iter_decoded_messages(topics=["/joint_states_cdr"])]
    assert len(decoded) == ep["length"]
    assert list(decoded[0].name) == list(JOINT_NAMES)
    positions = np.array([list(m.position) for m in decoded])
    np.testing.assert_array_equal(positions[:, :7], ep["joint_positions"])
    np.testing.assert_array_equal(positions[:, 7:], ep["finger_positions"])
    last = decoded[-1].header.stamp
    assert last.sec * 10**9 + last.nanosec == (ep["length"] - 1) * 50_000_000


def test_record_refuses_seeds_that_reach_evaluation_seeds(tmp_path):
    with pytest.raises(InvalidArgumentError, match="EVAL_SEED"):
        record_demos({"press_button": 1}, tmp_path, seed=EVAL_SEED - 1, progress=False)
    with pytest.raises(InvalidArgumentError, match="unknown task"):
        record_demos({"fold_towel": 1}, tmp_path, progress=False)

"""Tests of the MuJoCo Panda harness (tempsample_rs.sim)."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

pytest.importorskip("mujoco")
pytest.importorskip("gymnasium_robotics")

from tempsample_rs.errors import InvalidArgumentError  # noqa: E402
from tempsample_rs.sim import (  # noqa: E402
    ACTION_SIZE,
    MAX_DELTA,
    OBS_LAYOUT,
    OBS_SIZE,
    TASK_NAMES,
    TASKS,
    PandaEnv,
    expert_for,
    get_task,
)
from tempsample_rs.sim.rollout import (  # noqa: E402
    RenderUnavailableError,
    collect_episode,
    evaluate,
    render_rollout,
)

EXPERT_EPISODES = 20


@pytest.fixture(scope="module")
def envs():
    return {name: PandaEnv(name) for name in TASK_NAMES}


def test_core_package_does_not_import_mujoco():
    code = "import sys, tempsample_rs; assert 'mujoco' not in sys.modules, 'mujoco imported'"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path))
    subprocess.run([sys.executable, "-c", code], check=True, env=env)


def test_task_list_is_fixed():
    assert TASK_NAMES == (
        "pick_place_goal",
        "pick_place_bin",
        "stack_on_puck",
        "push_puck",
        "press_button",
        "open_drawer",
        "close_drawer",
        "pick_place_side",
    )
    assert [t.index for t in TASKS] == list(range(8))
    assert [t.high_resource for t in TASKS] == [True] * 3 + [False] * 5
    assert all(t.instruction and t.horizon > 0 for t in TASKS)
    assert get_task("push_puck") is TASKS[3] and get_task(3) is TASKS[3]


def test_unknown_task_and_bad_arguments_raise():
    with pytest.raises(InvalidArgumentError, match="unknown task"):
        PandaEnv("fold_towel")
    with pytest.raises(InvalidArgumentError):
        get_task(8)
    env = PandaEnv("press_button")
    with pytest.raises(InvalidArgumentError, match="reset"):
        env.step(np.zeros(ACTION_SIZE))
    env.reset(seed=0)
    with pytest.raises(InvalidArgumentError, match="4 finite floats"):
        env.step(np.zeros(3))
    with pytest.raises(InvalidArgumentError, match="4 finite floats"):
        env.step([0.0, np.nan, 0.0, 0.0])
    with pytest.raises(InvalidArgumentError):
        env.reset(seed=-1)


def test_observation_layout_is_contiguous_and_documented_size():
    stop = 0
    for name, sl in OBS_LAYOUT.items():
        assert sl.start == stop, name
        stop = sl.stop
    assert stop == OBS_SIZE == 38
    assert PandaEnv.observation_size == OBS_SIZE and PandaEnv.action_size == ACTION_SIZE == 4


@pytest.mark.parametrize("task", TASK_NAMES)
def test_observation_stable_shape_dtype_finite(envs, task):
    env = envs[task]
    rng = np.random.default_rng(0)
    obs = env.reset(seed=3)
    for _ in range(20):
        assert obs.shape == (OBS_SIZE,) and obs.dtype == np.float32
        assert np.all(np.isfinite(obs))
        action = np.concatenate([rng.uniform(-MAX_DELTA, MAX_DELTA, 3), rng.uniform(-1, 1, 1)])
        obs, _, _, _ = env.step(action)
    # The observation agrees with the raw state accessors.
    np.testing.assert_allclose(obs[OBS_LAYOUT["joint_pos"]], env.joint_positions(), atol=1e-6)
    np.testing.assert_allclose(obs[OBS_LAYOUT["tcp_pos"]], env.tcp_pose()[:3], atol=1e-6)
    np.testing.assert_allclose(
        obs[OBS_LAYOUT["cube_pos"]], env.object_poses()["cube"][:3], atol=1e-6
    )


@pytest.mark.parametrize("task", TASK_NAMES)
def test_reset_is_deterministic_per_seed_and_differs_across_seeds(envs, task):
    env = envs[task]
    a = env.reset(seed=11)
    env.step([0.01, -0.01, 0.0, 1.0])
    b = env.reset(seed=11)
    np.testing.assert_array_equal(a, b)
    c = env.reset(seed=12)
    assert not np.array_equal(a, c)
    # A fresh env reproduces it too, and the env's own seed stream is reproducible.
    np.testing.assert_array_equal(PandaEnv(task).reset(seed=11), a)
    s1 = PandaEnv(task, seed=5)
    s2 = PandaEnv(task, seed=5)
    np.testing.assert_array_equal(s1.reset(), s2.reset())
    np.testing.assert_array_equal(s1.reset(), s2.reset())


def test_rollouts_are_deterministic():
    a = collect_episode("push_puck", seed=2)
    b = collect_episode("push_puck", seed=2)
    np.testing.assert_array_equal(a["observation.state"], b["observation.state"])
    np.testing.assert_array_equal(a["action"], b["action"])


@pytest.mark.parametrize("task", TASK_NAMES)
def test_detector_false_at_start_and_under_do_nothing(envs, task):
    env = envs[task]
    for seed in (0, 1, 2):
        env.reset(seed=seed)
        assert not env.detect()
        done = False
        while not done:
            _, success, done, info = env.step(np.zeros(ACTION_SIZE))
            assert not success and not info["success_now"]
        assert env.t == env.horizon


@pytest.mark.parametrize("task", TASK_NAMES)
def test_expert_success_rate(envs, task):
    env = envs[task]
    expert = expert_for(task)
    wins = 0
    lengths = []
    for seed in range(EXPERT_EPISODES):
        obs = env.reset(seed=seed)
        expert.reset()
        done = success = False
        while not done:
            obs, success, done, _ = env.step(expert.act(obs))
        wins += success
        lengths.append(env.t)
    assert wins / EXPERT_EPISODES >= 0.95, (task, wins, lengths)
    # Horizons are ~2-3x the expert's episode length.
    assert max(lengths) < env.horizon


def test_side_marker_lies_outside_the_object_region(envs):
    # pick_place_side: the same draw as pick_place_goal's, mapped beside the cabinet, and shown.
    from tempsample_rs.sim.tasks import OBS_LAYOUT

    env = envs["pick_place_side"]
    for seed in range(5):
        goal = env.reset(seed=seed)[OBS_LAYOUT["goal_pos"]]
        assert 0.32 <= goal[0] <= 0.44 and -0.34 <= goal[1] <= -0.20
        marker = env.model.body_pos[env._goal_body]
        assert marker[2] == 0.0 and np.allclose(marker[:2], goal[:2])


def test_success_is_latched():
    env = PandaEnv("press_button", horizon=80)
    expert = expert_for("press_button")
    obs = env.reset(seed=0)
    expert.reset()
    done = False
    while not done:
        obs, success, done, info = env.step(expert.act(obs))
    assert success and info["success_now"]
    # Lift off: the button springs back (detector false) but the episode stays successful.
    for _ in range(15):
        obs, success, done, info = env.step([0.0, 0.0, MAX_DELTA, 1.0])
    assert not info["success_now"] and success and done


def test_collect_episode_arrays():
    ep = collect_episode("open_drawer", seed=4)
    n = ep["length"]
    assert ep["success"] and ep["next.success"][-1] and not ep["next.success"][:-1].any()
    assert ep["next.done"][-1] and not ep["next.done"][:-1].any()
    assert ep["observation.state"].shape == (n, OBS_SIZE)
    assert ep["observation.state"].dtype == np.float32
    assert ep["action"].shape == (n, ACTION_SIZE) and ep["action"].dtype == np.float32
    assert np.all(np.abs(ep["action"][:, :3]) <= MAX_DELTA + 1e-7)
    assert np.all(np.abs(ep["action"][:, 3]) <= 1.0)
    np.testing.assert_allclose(np.diff(ep["timestamp"]), 1 / 20)
    assert ep["timestamp"][0] == 0.0 and ep["timestamp"].dtype == np.float64
    for key, width in [
        ("joint_positions", 7),
        ("joint_velocities", 7),
        ("tcp_pose", 7),
        ("cube_pose", 7),
        ("puck_pose", 7),
        ("finger_positions", 2),
    ]:
        assert ep[key].shape == (n, width), key
    assert ep["drawer_joint"].shape == (n,)
    np.testing.assert_allclose(
        ep["observation.state"][:, OBS_LAYOUT["joint_pos"]], ep["joint_positions"], atol=1e-6
    )
    assert ep["task"] == "open_drawer" and ep["task_index"] == 5 and ep["seed"] == 4
    assert ep["final_observation"][OBS_LAYOUT["drawer_joint"]][0] > 0.10


def test_evaluate_generic_policy():
    calls = {"reset": 0, "task_index": set()}

    class Idle:
        def reset(self):
            calls["reset"] += 1

        def __call__(self, obs, task_index):
            calls["task_index"].add(task_index)
            return np.zeros(4)

    rate, episodes = evaluate(Idle(), "close_drawer", episodes=2, seed=100, return_episodes=True)
    assert rate == 0.0 and calls["reset"] == 2 and calls["task_index"] == {6}
    assert [e["seed"] for e in episodes] == [100, 101]
    assert evaluate(None, "press_button", episodes=3) == 1.0

    expert = expert_for("close_drawer")
    assert evaluate(lambda obs, i: expert.act(obs), "close_drawer", episodes=1) == 1.0


def test_render_rollout_png(tmp_path):
    path = tmp_path / "press.png"
    try:
        out = render_rollout("press_button", seed=0, path=path, width=64, height=48)
    except RenderUnavailableError as exc:
        pytest.skip(f"no GL: {exc}")
    assert out["success"] and path.stat().st_size > 0

"""Record scripted demonstrations as MCAP files, the way a robot logs them.

One file per episode, named ``<task>_seed<seed>.mcap``. Channels (one message per control step, log
time = ``start_ns`` + the step's timestamp):

=======================  ===========  =======================================================
topic                    encoding     content
=======================  ===========  =======================================================
``/joint_states``        json         ``{"name": [9], "position": [9], "velocity": [9]}``
                                      (arm joints 1-7, then the two fingers; rad, m, rad/s)
``/joint_states_cdr``    cdr          the same as ROS 2 ``sensor_msgs/msg/JointState``
``/tcp_pose``            json         ``{"position": [3], "orientation": [4] (w, x, y, z)}``
``/objects``             json         cube / puck poses, ``button_joint``, ``drawer_joint``
``/action``              json         ``{"delta_pos": [3], "gripper": g}`` (as applied)
``/observation/state``   json         ``{"data": [OBS_SIZE]}``: the policy observation
=======================  ===========  =======================================================

JSON channels carry a ``jsonschema`` schema; the CDR channel a ``ros2msg`` schema. The file's
``episode`` metadata record holds task, task_index, instruction, seed, success, length, control_hz
and the observation layout (JSON). A message at step t describes the state before action t; the
``/action`` message at step t is the action then applied.
"""

from __future__ import annotations

import json
import os
from typing import Any, Dict, Iterable, List, Optional, Union

import numpy as np

from tempsample_rs.errors import InvalidArgumentError
from tempsample_rs.sim.env import PandaEnv
from tempsample_rs.sim.rollout import EVAL_SEED, collect_episode
from tempsample_rs.sim.scene import ARM_JOINTS, FINGER_JOINTS
from tempsample_rs.sim.tasks import OBS_LAYOUT, get_task

__all__ = [
    "JOINT_NAMES",
    "TOPICS",
    "FORMAT",
    "record_demos",
    "write_episode_mcap",
    "read_episode_mcap",
]

#: Names in ``/joint_states`` (ROS-style: no ``robot:`` prefix).
JOINT_NAMES = tuple(n.split(":", 1)[1] for n in (*ARM_JOINTS, *FINGER_JOINTS))
#: Topics written for every episode.
TOPICS = (
    "/joint_states",
    "/joint_states_cdr",
    "/tcp_pose",
    "/objects",
    "/action",
    "/observation/state",
)
#: Value of the ``format`` metadata key (bump when the channel layout changes).
FORMAT = "tempsample_rs.sim.mcap/1"

_VEC = {"type": "array", "items": {"type": "number"}}


def _vec(n: int) -> Dict[str, Any]:
    return {**_VEC, "minItems": n, "maxItems": n}


def _pose_schema() -> Dict[str, Any]:
    return {
        "type": "object",
        "properties": {"position": _vec(3), "orientation": _vec(4)},
        "required": ["position", "orientation"],
    }


_SCHEMAS: Dict[str, Dict[str, Any]] = {
    "/joint_states": {
        "title": "JointState",
        "type": "object",
        "properties": {
            "name": {"type": "array", "items": {"type": "string"}},
            "position": _VEC,
            "velocity": _VEC,
        },
        "required": ["name", "position", "velocity"],
    },
    "/tcp_pose": {"title": "Pose", **_pose_schema()},
    "/objects": {
        "title": "Objects",
        "type": "object",
        "properties": {
            "cube": _pose_schema(),
            "puck": _pose_schema(),
            "button_joint": {"type": "number"},
            "drawer_joint": {"type": "number"},
        },
        "required": ["cube", "puck", "button_joint", "drawer_joint"],
    },
    "/action": {
        "title": "Action",
        "type": "object",
        "properties": {"delta_pos": _vec(3), "gripper": {"type": "number"}},
        "required": ["delta_pos", "gripper"],
    },
    "/observation/state": {
        "title": "ObservationState",
        "type": "object",
        "properties": {"data": _VEC},
        "required": ["data"],
    },
}

_JOINT_STATE_MSGDEF = """std_msgs/Header header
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


def _floats(a: Iterable[float]) -> List[float]:
    # float() of a float32 is exact and JSON keeps a float64 exactly: values round-trip bit for bit.
    return [float(x) for x in a]


def _pose(p: np.ndarray) -> Dict[str, List[float]]:
    return {"position": _floats(p[:3]), "orientation": _floats(p[3:7])}


def _cdr_encoder():
    """The CDR encoder of sensor_msgs/msg/JointState, or None without mcap-ros2-support."""
    try:
        from mcap_ros2._dynamic import serialize_dynamic
    except ImportError:  # pragma: no cover - optional dependency
        return None
    return serialize_dynamic("sensor_msgs/msg/JointState", _JOINT_STATE_MSGDEF)[
        "sensor_msgs/msg/JointState"
    ]


def write_episode_mcap(
    episode: Dict[str, Any], path: Union[str, os.PathLike], *, start_ns: int = 0
) -> str:
    """Write one episode (a :func:`~tempsample_rs.sim.rollout.collect_episode` dict) to ``path``.

    The file is written to a temporary name and renamed into place, so a reader never sees half a
    file. Returns the path.
    """
    from mcap.writer import CompressionType, Writer

    path = os.fspath(path)
    tmp = path + ".tmp"
    encoder = _cdr_encoder()
    n = int(episode["length"])
    times = [int(start_ns) + int(round(t * 1e9)) for t in episode["timestamp"]]
    with open(tmp, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="tempsample_rs.sim")
        channels: Dict[str, int] = {}
        for topic, schema in _SCHEMAS.items():
            sid = w.register_schema(
                name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode()
            )
            channels[topic] = w.register_channel(
                topic=topic, message_encoding="json", schema_id=sid
            )
        if encoder is not None:
            sid = w.register_schema(
                name="sensor_msgs/msg/JointState",
                encoding="ros2msg",
                data=_JOINT_STATE_MSGDEF.encode(),
            )
            channels["/joint_states_cdr"] = w.register_channel(
                topic="/joint_states_cdr", message_encoding="cdr", schema_id=sid
            )

        def put(topic: str, t: int, data: bytes) -> None:
            w.add_message(
                channel_id=channels[topic],
                log_time=times[t],
                publish_time=times[t],
                data=data,
                sequence=t,
            )

        for t in range(n):
            position = [*episode["joint_positions"][t], *episode["finger_positions"][t]]
            velocity = [*episode["joint_velocities"][t], *episode["finger_velocities"][t]]
            js = {
                "name": list(JOINT_NAMES),
                "position": _floats(position),
                "velocity": _floats(velocity),
            }
            put("/joint_states", t, json.dumps(js).encode())
            if encoder is not None:
                stamp = {"sec": times[t] // 10**9, "nanosec": times[t] % 10**9}
                msg = {"header": {"stamp": stamp, "frame_id": "panda0_link0"}, **js, "effort": []}
                put("/joint_states_cdr", t, encoder(msg))
            put("/tcp_pose", t, json.dumps(_pose(episode["tcp_pose"][t])).encode())
            objects = {
                "cube": _pose(episode["cube_pose"][t]),
                "puck": _pose(episode["puck_pose"][t]),
                "button_joint": float(episode["button_joint"][t]),
                "drawer_joint": float(episode["drawer_joint"][t]),
            }
            put("/objects", t, json.dumps(objects).encode())
            a = episode["action"][t]
            put(
                "/action",
                t,
                json.dumps({"delta_pos": _floats(a[:3]), "gripper": float(a[3])}).encode(),
            )
            obs = {"data": _floats(episode["observation.state"][t])}
            put("/observation/state", t, json.dumps(obs).encode())
        layout = {k: [s.start, s.stop] for k, s in OBS_LAYOUT.items()}
        w.add_metadata(
            "episode",
            {
                "format": FORMAT,
                "task": str(episode["task"]),
                "task_index": str(episode["task_index"]),
                "instruction": str(episode["instruction"]),
                "seed": str(episode["seed"]),
                "success": "true" if episode["success"] else "false",
                "length": str(n),
                "control_hz": str(episode["control_hz"]),
                "observation_layout": json.dumps(layout),
            },
        )
        w.finish()
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path


def read_episode_mcap(path: Union[str, os.PathLike]) -> Dict[str, Any]:
    """Read a file written by :func:`write_episode_mcap` back into arrays.

    Returns ``metadata`` (the ``episode`` record, values as strings), ``log_time_ns`` [T] int64 and
    the arrays ``observation.state`` [T, OBS_SIZE] float32, ``action`` [T, 4] float32,
    ``joint_positions`` / ``joint_velocities`` [T, 7], ``finger_positions`` [T, 2], ``tcp_pose``,
    ``cube_pose``, ``puck_pose`` [T, 7], ``button_joint``, ``drawer_joint`` [T] (float64).
    """
    from mcap.reader import make_reader

    msgs: Dict[str, List[Any]] = {t: [] for t in TOPICS}
    times: List[int] = []
    metadata: Dict[str, str] = {}
    with open(os.fspath(path), "rb") as f:
        reader = make_reader(f)
        for record in reader.iter_metadata():
            if record.name == "episode":
                metadata = dict(record.metadata)
        for _schema, channel, message in reader.iter_messages(log_time_order=True):
            if channel.message_encoding != "json":
                continue
            msgs[channel.topic].append(json.loads(message.data))
            if channel.topic == "/action":
                times.append(message.log_time)
    js = msgs["/joint_states"]

    def poses(items: List[Dict[str, Any]]) -> np.ndarray:
        return np.array([[*p["position"], *p["orientation"]] for p in items], dtype=np.float64)

    return {
        "metadata": metadata,
        "log_time_ns": np.array(times, dtype=np.int64),
        "observation.state": np.array([m["data"] for m in msgs["/observation/state"]], np.float32),
        "action": np.array(
            [[*m["delta_pos"], m["gripper"]] for m in msgs["/action"]], dtype=np.float32
        ),
        "joint_positions": np.array([m["position"][:7] for m in js], dtype=np.float64),
        "joint_velocities": np.array([m["velocity"][:7] for m in js], dtype=np.float64),
        "finger_positions": np.array([m["position"][7:] for m in js], dtype=np.float64),
        "tcp_pose": poses(msgs["/tcp_pose"]),
        "cube_pose": poses([m["cube"] for m in msgs["/objects"]]),
        "puck_pose": poses([m["puck"] for m in msgs["/objects"]]),
        "button_joint": np.array([m["button_joint"] for m in msgs["/objects"]], np.float64),
        "drawer_joint": np.array([m["drawer_joint"] for m in msgs["/objects"]], np.float64),
    }


def record_demos(
    demos: Dict[str, int],
    out_dir: Union[str, os.PathLike],
    seed: int = 0,
    progress: bool = True,
    *,
    max_attempts_factor: int = 3,
) -> List[Dict[str, Any]]:
    """Record ``demos[task]`` successful expert episodes per task as MCAP files in ``out_dir``.

    Episode seeds of a task are ``seed, seed + 1, ...``; a seed whose expert episode fails is
    skipped (and listed in the result), so every written file is a successful demonstration. Seeds
    must stay below :data:`~tempsample_rs.sim.rollout.EVAL_SEED` so that demos never share an
    initial state with the default evaluation episodes.

    Args:
        demos: task name -> number of demonstrations.
        out_dir: directory (created if missing).
        seed: first episode seed.
        progress: show a tqdm progress bar.
        max_attempts_factor: give up on a task after ``factor * n`` attempted seeds.

    Returns:
        One dict per attempted episode: ``task``, ``seed``, ``success``, ``length``, ``path``
        (``None`` for skipped failures).

    Raises:
        InvalidArgumentError: unknown task, negative count, or seeds reaching EVAL_SEED.
        RuntimeError: the expert failed too often on a task.
    """
    from tqdm.auto import tqdm

    plan = {get_task(t).name: int(n) for t, n in demos.items()}
    for task, n in plan.items():
        if n < 0:
            raise InvalidArgumentError(f"demos[{task!r}] must be >= 0, got {n}")
        if seed < 0 or seed + max_attempts_factor * n > EVAL_SEED:
            raise InvalidArgumentError(
                f"demo seeds {seed}..{seed + max_attempts_factor * n} of {task!r} would reach "
                f"EVAL_SEED={EVAL_SEED}; use a smaller seed"
            )
    os.makedirs(out_dir, exist_ok=True)
    results: List[Dict[str, Any]] = []
    bar: Optional[Any] = tqdm(
        total=sum(plan.values()), disable=not progress, desc="recording demos", unit="ep"
    )
    try:
        for task, n in plan.items():
            env = PandaEnv(task)
            written = 0
            s = seed
            while written < n:
                if s - seed >= max_attempts_factor * max(n, 1):
                    raise RuntimeError(
                        f"the {task} expert succeeded on only {written} of {s - seed} seeds"
                    )
                ep = collect_episode(task, s, env=env)
                path = None
                if ep["success"]:
                    path = write_episode_mcap(
                        ep, os.path.join(os.fspath(out_dir), f"{task}_seed{s:07d}.mcap")
                    )
                    written += 1
                    bar.update(1)
                    bar.set_postfix(task=task)
                results.append(
                    {
                        "task": task,
                        "seed": s,
                        "success": ep["success"],
                        "length": ep["length"],
                        "path": path,
                    }
                )
                s += 1
    finally:
        bar.close()
    return results

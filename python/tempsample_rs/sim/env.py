"""``PandaEnv``: the tabletop scene run as a 20 Hz, delta-TCP-position environment.

Control: each :meth:`PandaEnv.step` takes a 4-vector (TCP displacement target in metres, clipped to
``MAX_DELTA`` per axis, and a gripper command in [-1, 1]); a damped-least-squares IK step turns the
displacement (and a fixed top-down orientation) into joint-position targets for the asset's joint
servos, and the physics runs 25 substeps of 2 ms.
"""

from __future__ import annotations

import functools
from typing import Any, Dict, Optional, Tuple

import mujoco
import numpy as np

from tempsample_rs.errors import InvalidArgumentError
from tempsample_rs.sim.scene import ARM_JOINTS, FINGER_JOINTS, load_model
from tempsample_rs.sim.tasks import (
    ACTION_SIZE,
    MAX_DELTA,
    OBS_LAYOUT,
    OBS_SIZE,
    TaskSpec,
    get_task,
)

__all__ = ["PandaEnv", "CONTROL_HZ", "SUBSTEPS", "HOME_TCP", "TOP_DOWN"]

#: Control rate of :meth:`PandaEnv.step` (Hz).
CONTROL_HZ = 20
#: Physics substeps per control step (25 x 2 ms = 50 ms).
SUBSTEPS = 25
#: TCP position of the (noise-free) home pose.
HOME_TCP = np.array([0.42, 0.0, 0.22])
#: Desired TCP orientation: fingers pointing down, closing along world y.
TOP_DOWN = np.diag([1.0, -1.0, -1.0])

# The asset's joint servos are heavily damped (damping / kp ~ 0.1 s), so within one 50 ms control
# step an arm reaches only ~30% of a step change of its targets. Scaling the IK step by this gain
# makes a constant action move the TCP by about `delta` per control step once moving (the arm still
# lags ~0.1 s behind, which the TCP velocity in the observation exposes).
_IK_GAIN = 3.0
_IK_DAMPING = 0.05
# Pull towards the home posture inside the 1-D null space of the 6-D task, so the elbow does not
# drift over an episode. Projected with the undamped pseudo-inverse so that it cannot leak into the
# TCP.
_POSTURE_GAIN = 0.2
# TCP targets are clipped to this box: it keeps the fingertips above the table (the TCP is 1.5 cm
# above them) and the arm inside its comfortable reach.
_WS_LO = np.array([0.22, -0.45, 0.012])
_WS_HI = np.array([0.78, 0.45, 0.40])
_FINGER_OPEN = 0.04  # metres per finger

# Initial-state distribution (metres / radians). See docs/sim.md for the layout drawing.
_OBJ_LO = np.array([0.36, -0.12])
_OBJ_HI = np.array([0.56, 0.10])
# pick_place_side's marker region: in front of the cabinet's -y half, >= 8 cm from the object
# region and >= 10 cm from the closed drawer's handle.
_SIDE_LO = np.array([0.32, -0.34])
_SIDE_HI = np.array([0.44, -0.20])
_CUBE_HALF = 0.02
_PUCK_HALF_HEIGHT = 0.015
_PUCK_RADIUS = 0.03
_BIN_CENTER = np.array([0.43, 0.25])
_BUTTON_CENTER = np.array([0.62, 0.25])
_CABINET_CENTER = np.array([0.70, -0.28])
_HANDLE_IN_CABINET = np.array([-0.16, 0.0, 0.07])  # at drawer_joint = 0
_BUTTON_TRAVEL = 0.012
_BUTTON_TOP_UP = 0.06  # cap top height when released

# Success thresholds (documented in docs/sim.md).
_PLACE_TOL = 0.03
_BIN_INNER_HALF = 0.055
_BIN_RIM = 0.06
_STACK_TOL = 0.025
_PUSH_TOL = 0.03
_BUTTON_PRESSED = -0.008
_DRAWER_OPEN = 0.10
_DRAWER_CLOSED = 0.01
_OPEN_GOAL = 0.12  # drawer opening the open_drawer goal_pos refers to


@functools.lru_cache(maxsize=1)
def _home_qpos() -> np.ndarray:
    """Arm joints that put the TCP at HOME_TCP, top-down (solved once by kinematic IK)."""
    model = load_model()
    data = mujoco.MjData(model)
    data.qpos[:7] = [0.0, -0.2, 0.0, -2.4, 0.0, 0.65, 0.0]
    site = model.site("tcp").id
    jac = np.zeros((6, model.nv))
    for _ in range(200):
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        err = _pose_error(data, site, HOME_TCP)
        mujoco.mj_jacSite(model, data, jac[:3], jac[3:], site)
        j = jac[:, :7]
        data.qpos[:7] += j.T @ np.linalg.solve(j @ j.T + 1e-4 * np.eye(6), err)
    return data.qpos[:7].copy()


def _pose_error(data: mujoco.MjData, site: int, target: np.ndarray) -> np.ndarray:
    """6-vector: position error, and rotation error to TOP_DOWN as a small-angle axis.

    The rotation part is 0.5 * sum_i R[:, i] x TOP_DOWN[:, i], expanded for
    TOP_DOWN = diag(1, -1, -1) (np.cross costs more than the rest of the IK step).
    """
    r = data.site_xmat[site]  # row-major 3x3: r[3 * row + col]
    err = np.empty(6)
    err[:3] = target - data.site_xpos[site]
    err[3] = 0.5 * (r[7] - r[5])
    err[4] = 0.5 * (r[6] + r[2])
    err[5] = -0.5 * (r[3] + r[1])
    return err


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


class PandaEnv:
    """A Franka Panda tabletop environment for one task of :data:`~tempsample_rs.sim.TASKS`.

    Args:
        task: task name, index or :class:`~tempsample_rs.sim.TaskSpec`.
        seed: seed of the episode stream. ``reset()`` without a seed draws the next episode seed
            from it; ``reset(seed=s)`` gives the initial state of seed ``s`` (a pure function of
            ``s`` and the task). ``None`` seeds from OS entropy.
        horizon: override of the task's horizon (control steps).

    Attributes:
        task: the :class:`TaskSpec`.
        task_index: its index in ``TASKS``.
        instruction: its language instruction.
        horizon: control steps before ``done`` is set without success.
        observation_size, action_size, control_hz: the fixed sizes and rate.
        model, data: the underlying ``mujoco.MjModel`` / ``mujoco.MjData`` (read them, do not
            change the model between resets).
    """

    observation_size: int = OBS_SIZE
    action_size: int = ACTION_SIZE
    control_hz: int = CONTROL_HZ

    def __init__(
        self,
        task: str | int | TaskSpec,
        seed: Optional[int] = None,
        horizon: Optional[int] = None,
    ) -> None:
        self.task = get_task(task)
        self.task_index = self.task.index
        self.instruction = self.task.instruction
        self.horizon = int(horizon) if horizon is not None else self.task.horizon
        if self.horizon <= 0:
            raise InvalidArgumentError(f"horizon must be a positive integer, got {horizon!r}")
        self._seeds = np.random.default_rng(seed)
        self.model = load_model()
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._home = _home_qpos()
        self._tcp = m.site("tcp").id
        self._arm_qpos = np.array([m.jnt_qposadr[m.joint(j).id] for j in ARM_JOINTS])
        self._arm_dof = np.array([m.jnt_dofadr[m.joint(j).id] for j in ARM_JOINTS])
        self._finger_qpos = np.array([m.jnt_qposadr[m.joint(j).id] for j in FINGER_JOINTS])
        if not (
            np.array_equal(self._arm_qpos, np.arange(7))
            and np.array_equal(self._arm_dof, np.arange(7))
        ):
            raise RuntimeError("scene layout changed: the arm joints must come first")
        self._arm_lo = m.jnt_range[:7, 0].copy()
        self._arm_hi = m.jnt_range[:7, 1].copy()
        self._cube_q = m.jnt_qposadr[m.joint("cube_joint").id]
        self._puck_q = m.jnt_qposadr[m.joint("puck_joint").id]
        self._button_q = m.jnt_qposadr[m.joint("button_joint").id]
        self._drawer_q = m.jnt_qposadr[m.joint("drawer_joint").id]
        self._cube_body = m.body("cube").id
        self._puck_body = m.body("puck").id
        self._bin_body = m.body("bin").id
        self._button_body = m.body("button").id
        self._cabinet_body = m.body("cabinet").id
        self._goal_body = m.body("goal").id
        self._button_site = m.site("button_top").id
        self._handle_site = m.site("drawer_handle").id
        self._cube_geom = m.geom("cube_geom").id
        gripper_bodies = {
            m.body(n).id for n in ("panda0_link7", "panda0_leftfinger", "panda0_rightfinger")
        }
        self._gripper_geoms = np.array(
            [g for g in range(m.ngeom) if m.geom_bodyid[g] in gripper_bodies]
        )
        self._jac = np.zeros((6, m.nv))
        self._eye6 = np.eye(6)
        self._eye7 = np.eye(7)
        self._vel6 = np.zeros(6)
        self._obs = np.zeros(OBS_SIZE, dtype=np.float32)
        self._goal_static = np.zeros(3)
        self._t = 0
        self._success = False
        self._episode_seed: Optional[int] = None
        self._reset_called = False

    # ------------------------------------------------------------------ episode control
    @property
    def episode_seed(self) -> Optional[int]:
        """Seed of the current episode's initial state (``None`` before the first reset)."""
        return self._episode_seed

    @property
    def t(self) -> int:
        """Control steps taken in the current episode."""
        return self._t

    @property
    def success(self) -> bool:
        """Latched success of the current episode: true once the detector has fired."""
        return self._success

    def reset(self, seed: Optional[int] = None) -> np.ndarray:
        """Start an episode; returns the first observation (a fresh float32 array).

        The initial state is a pure function of ``seed`` and the task; with ``seed=None`` the next
        seed of the env's seed stream is used.
        """
        if seed is None:
            seed = int(self._seeds.integers(0, 2**31 - 1))
        if not isinstance(seed, (int, np.integer)) or seed < 0:
            raise InvalidArgumentError(f"seed must be a non-negative integer, got {seed!r}")
        self._episode_seed = int(seed)
        rng = np.random.default_rng(int(seed))
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        init = _sample_initial_state(self.task.name, rng)

        m.body_pos[self._bin_body, :2] = init["bin_xy"]
        m.body_pos[self._button_body, :2] = init["button_xy"]
        m.body_pos[self._cabinet_body, :2] = init["cabinet_xy"]
        marker_task = self.task.name in ("pick_place_goal", "push_puck", "pick_place_side")
        # The marker is visual only; tasks without one park it under the table top.
        m.body_pos[self._goal_body] = (*init["goal_xy"], 0.0) if marker_task else (0.4, 0.0, -0.05)

        q = d.qpos
        q[:7] = np.clip(self._home + init["arm_noise"], self._arm_lo, self._arm_hi)
        q[self._finger_qpos] = _FINGER_OPEN
        q[self._cube_q : self._cube_q + 3] = (*init["cube_xy"], _CUBE_HALF)
        q[self._cube_q + 3 : self._cube_q + 7] = _yaw_quat(init["cube_yaw"])
        q[self._puck_q : self._puck_q + 3] = (*init["puck_xy"], _PUCK_HALF_HEIGHT)
        q[self._puck_q + 3 : self._puck_q + 7] = (1.0, 0.0, 0.0, 0.0)
        q[self._drawer_q] = init["drawer"]
        d.ctrl[:7] = q[:7]
        d.ctrl[7:9] = _FINGER_OPEN
        mujoco.mj_forward(m, d)
        # Let contacts and the button spring settle so that step 0 starts from rest.
        mujoco.mj_step(m, d, nstep=SUBSTEPS)
        mujoco.mj_forward(m, d)

        self._goal_static = _static_goal(self.task.name, init)
        self._t = 0
        self._success = False
        self._reset_called = True
        return self._observe().copy()

    def step(
        self, action: np.ndarray | list[float]
    ) -> Tuple[np.ndarray, bool, bool, Dict[str, Any]]:
        """Apply one action for one control step (50 ms).

        Args:
            action: 4 floats: TCP displacement target (x, y, z) in metres, clipped to
                ``+-MAX_DELTA``, and a gripper command in [-1, 1] (-1 open, +1 closed).

        Returns:
            ``(obs, success, done, info)``: ``success`` is latched (true from the first step the
            detector fires); ``done`` is true on success or when ``t`` reaches the horizon;
            ``info`` has ``success_now`` (the detector at this step), ``t``, ``time`` (sim s) and
            ``action`` (the action as applied, after clipping).
        """
        if not self._reset_called:
            raise InvalidArgumentError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (ACTION_SIZE,) or not np.all(np.isfinite(a)):
            raise InvalidArgumentError(
                f"action must be {ACTION_SIZE} finite floats (dx, dy, dz, gripper), got {action!r}"
            )
        m, d = self.model, self.data
        delta = np.clip(a[:3], -MAX_DELTA, MAX_DELTA)
        grip = float(np.clip(a[3], -1.0, 1.0))
        target = np.clip(d.site_xpos[self._tcp] + delta, _WS_LO, _WS_HI)
        d.ctrl[:7] = np.clip(d.qpos[:7] + self._ik_step(target), self._arm_lo, self._arm_hi)
        d.ctrl[7:9] = _FINGER_OPEN * (1.0 - grip) / 2.0
        mujoco.mj_step(m, d, nstep=SUBSTEPS)
        # mj_step leaves positions-derived quantities one substep stale; refresh them (and the
        # contact list the detectors read) so the observation matches qpos exactly.
        mujoco.mj_forward(m, d)
        self._t += 1
        obs = self._observe().copy()
        now = self.detect()
        self._success = self._success or now
        done = self._success or self._t >= self.horizon
        info = {
            "success_now": now,
            "t": self._t,
            "time": float(d.time),
            "action": np.array([*delta, grip], dtype=np.float32),
        }
        return obs, self._success, done, info

    def observation(self) -> np.ndarray:
        """The current observation (a fresh float32 array of size ``observation_size``)."""
        return self._observe().copy()

    # ------------------------------------------------------------------ raw state for logging
    def joint_positions(self) -> np.ndarray:
        """Arm joint positions (7,), radians."""
        return self.data.qpos[:7].copy()

    def joint_velocities(self) -> np.ndarray:
        """Arm joint velocities (7,), rad/s."""
        return self.data.qvel[:7].copy()

    def finger_positions(self) -> np.ndarray:
        """The two finger joint positions (2,), metres."""
        return self.data.qpos[self._finger_qpos].copy()

    def finger_velocities(self) -> np.ndarray:
        """The two finger joint velocities (2,), m/s."""
        m = self.model
        return self.data.qvel[[m.jnt_dofadr[m.joint(j).id] for j in FINGER_JOINTS]].copy()

    def tcp_pose(self) -> np.ndarray:
        """TCP pose (7,): position (3) and quaternion (w, x, y, z)."""
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, self.data.site_xmat[self._tcp])
        return np.concatenate([self.data.site_xpos[self._tcp], quat])

    def object_poses(self) -> Dict[str, np.ndarray]:
        """Poses (7,: position + wxyz quaternion) of the cube and puck, world frame."""
        q = self.data.qpos
        return {
            "cube": q[self._cube_q : self._cube_q + 7].copy(),
            "puck": q[self._puck_q : self._puck_q + 7].copy(),
        }

    def fixture_state(self) -> Dict[str, Any]:
        """Fixture positions and joints: bin, button, cabinet (positions), button/drawer joints."""
        m, q = self.model, self.data.qpos
        return {
            "bin": m.body_pos[self._bin_body].copy(),
            "button": m.body_pos[self._button_body].copy(),
            "cabinet": m.body_pos[self._cabinet_body].copy(),
            "button_joint": float(q[self._button_q]),
            "drawer_joint": float(q[self._drawer_q]),
        }

    # ------------------------------------------------------------------ internals
    def _ik_step(self, target: np.ndarray) -> np.ndarray:
        m, d = self.model, self.data
        err = _pose_error(d, self._tcp, target)
        mujoco.mj_jacSite(m, d, self._jac[:3], self._jac[3:], self._tcp)
        j = self._jac[:, :7]
        jjt = j @ j.T
        dq = _IK_GAIN * (j.T @ np.linalg.solve(jjt + _IK_DAMPING**2 * self._eye6, err))
        # Null-space projector with a negligible regulariser (not the IK's damping, which would let
        # the posture pull leak into the TCP position).
        null = self._eye7 - j.T @ np.linalg.solve(jjt + 1e-9 * self._eye6, j)
        return dq + null @ (_POSTURE_GAIN * (self._home - d.qpos[:7]))

    def _observe(self) -> np.ndarray:
        m, d, o, L = self.model, self.data, self._obs, OBS_LAYOUT
        q = d.qpos
        o[L["joint_pos"]] = q[:7]
        o[L["gripper_width"]] = q[self._finger_qpos].sum()
        o[L["tcp_pos"]] = d.site_xpos[self._tcp]
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_SITE, self._tcp, self._vel6, 0)
        o[L["tcp_vel"]] = self._vel6[3:]
        o[L["cube_pos"]] = q[self._cube_q : self._cube_q + 3]
        o[L["cube_quat"]] = q[self._cube_q + 3 : self._cube_q + 7]
        o[L["puck_pos"]] = q[self._puck_q : self._puck_q + 3]
        o[L["bin_pos"]] = m.body_pos[self._bin_body]
        o[L["button_pos"]] = d.site_xpos[self._button_site]
        o[L["button_joint"]] = q[self._button_q]
        o[L["handle_pos"]] = d.site_xpos[self._handle_site]
        o[L["drawer_joint"]] = q[self._drawer_q]
        o[L["goal_pos"]] = self._goal_pos()
        return o

    def _goal_pos(self) -> np.ndarray:
        if self.task.name == "stack_on_puck":
            # The target moves with the puck: the cube centre resting on the puck's top face.
            p = self.data.qpos[self._puck_q : self._puck_q + 3]
            return p + (0.0, 0.0, _PUCK_HALF_HEIGHT + _CUBE_HALF)
        return self._goal_static

    def _cube_touches_gripper(self) -> bool:
        d = self.data
        if d.ncon == 0:
            return False
        pairs = d.contact.geom[: d.ncon]
        with_cube = (pairs == self._cube_geom).any(axis=1)
        if not with_cube.any():
            return False
        other = np.where(
            pairs[with_cube, 0] == self._cube_geom, pairs[with_cube, 1], pairs[with_cube, 0]
        )
        return bool(np.isin(other, self._gripper_geoms).any())

    def detect(self) -> bool:
        """The task's success detector at the current state (instantaneous, not latched)."""
        name, q = self.task.name, self.data.qpos
        cube = q[self._cube_q : self._cube_q + 3]
        puck = q[self._puck_q : self._puck_q + 3]
        if name in ("pick_place_goal", "pick_place_side"):
            g = self._goal_static
            ok = np.linalg.norm(cube[:2] - g[:2]) < _PLACE_TOL and cube[2] < _CUBE_HALF + 0.01
            return bool(ok and not self._cube_touches_gripper())
        if name == "pick_place_bin":
            b = self.model.body_pos[self._bin_body]
            ok = np.all(np.abs(cube[:2] - b[:2]) < _BIN_INNER_HALF) and cube[2] < _BIN_RIM
            return bool(ok and not self._cube_touches_gripper())
        if name == "stack_on_puck":
            dz = cube[2] - puck[2]
            ok = np.linalg.norm(cube[:2] - puck[:2]) < _STACK_TOL and 0.028 < dz < 0.045
            return bool(ok and not self._cube_touches_gripper())
        if name == "push_puck":
            return bool(np.linalg.norm(puck[:2] - self._goal_static[:2]) < _PUSH_TOL)
        if name == "press_button":
            return bool(q[self._button_q] < _BUTTON_PRESSED)
        if name == "open_drawer":
            return bool(q[self._drawer_q] > _DRAWER_OPEN)
        if name == "close_drawer":
            return bool(q[self._drawer_q] < _DRAWER_CLOSED)
        raise AssertionError(name)  # unreachable: get_task validated the name


def _uniform(rng: np.random.Generator, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    return lo + (hi - lo) * rng.random(len(lo))


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    s = np.clip(np.dot(p - a, ab) / max(np.dot(ab, ab), 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + s * ab)))


def _sample_initial_state(task: str, rng: np.random.Generator) -> Dict[str, Any]:
    """Draw an initial state. Every task draws the same quantities in the same order, so one seed
    gives related layouts across tasks; the task only adds rejection constraints and its drawer."""
    init: Dict[str, Any] = {
        "arm_noise": rng.uniform(-0.02, 0.02, 7),
        "cube_yaw": float(rng.uniform(-0.6, 0.6)),
        "bin_xy": _BIN_CENTER + rng.uniform(-0.03, 0.03, 2),
        "button_xy": _BUTTON_CENTER + rng.uniform([-0.02, -0.03], [0.02, 0.03]),
        "cabinet_xy": _CABINET_CENTER + rng.uniform(-0.02, 0.02, 2),
    }
    drawer = float(rng.uniform(0.0, 0.015))
    if task == "close_drawer":
        drawer = float(rng.uniform(0.10, 0.14))
    init["drawer"] = drawer
    for _ in range(10_000):
        cube = _uniform(rng, _OBJ_LO, _OBJ_HI)
        puck = _uniform(rng, _OBJ_LO, _OBJ_HI)
        goal = _uniform(rng, _OBJ_LO, _OBJ_HI)
        if np.linalg.norm(cube - puck) < 0.10:
            continue
        if task == "pick_place_side":
            # The same draw, mapped into the side region (so the draw order stays shared).
            goal = _SIDE_LO + (goal - _OBJ_LO) / (_OBJ_HI - _OBJ_LO) * (_SIDE_HI - _SIDE_LO)
        if task == "pick_place_goal":
            if np.linalg.norm(goal - cube) < 0.10 or np.linalg.norm(goal - puck) < 0.08:
                continue
        elif task == "push_puck":
            dist = np.linalg.norm(goal - puck)
            if not 0.10 <= dist <= 0.20:
                continue
            # Keep the cube off the pushing path (including where the gripper starts the push).
            start = puck - (goal - puck) / dist * 0.08
            if _segment_distance(cube, start, goal) < 0.07:
                continue
            # Where the push starts the fingers go down to the table: beyond x = 0.56 the hand
            # (~20 cm wide along y) would hit the cabinet top, beyond y = 0.10 the fingers can land
            # on the bin wall.
            if not (0.30 <= start[0] <= _OBJ_HI[0] and -0.18 <= start[1] <= 0.10):
                continue
        init.update(cube_xy=cube, puck_xy=puck, goal_xy=goal)
        return init
    raise RuntimeError(f"could not sample an initial state for {task}")  # pragma: no cover


def _static_goal(task: str, init: Dict[str, Any]) -> np.ndarray:
    """goal_pos of tasks whose goal does not move during the episode."""
    if task in ("pick_place_goal", "pick_place_side"):
        return np.array([*init["goal_xy"], _CUBE_HALF])
    if task == "push_puck":
        return np.array([*init["goal_xy"], _PUCK_HALF_HEIGHT])
    if task == "pick_place_bin":
        return np.array([*init["bin_xy"], 0.01 + _CUBE_HALF])
    if task == "press_button":
        return np.array([*init["button_xy"], _BUTTON_TOP_UP - _BUTTON_TRAVEL])
    cab = np.array([*init["cabinet_xy"], 0.0]) + _HANDLE_IN_CABINET
    if task == "open_drawer":
        return cab - (_OPEN_GOAL, 0.0, 0.0)
    if task == "close_drawer":
        return cab
    return np.zeros(3)  # stack_on_puck: computed live from the puck

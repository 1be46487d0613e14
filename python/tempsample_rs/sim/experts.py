"""Scripted experts: closed-loop state machines on the observation vector.

An expert reads only the observation (the fields of ``OBS_LAYOUT``), so a recorded demonstration
is (observation, action) pairs a behaviour-cloning policy can be trained on directly. Each keeps a
small phase variable; it re-plans from the current object state every step, and falls back to an
earlier phase when the state says a step failed (a missed grasp, a dropped cube, a pusher off the
puck's line, fingers out of the drawer handle).
"""

from __future__ import annotations

from typing import Callable, Dict, Union

import numpy as np

from tempsample_rs.sim.tasks import MAX_DELTA, OBS_LAYOUT, TaskSpec, get_task

__all__ = [
    "Expert",
    "PickPlaceExpert",
    "PushExpert",
    "ButtonExpert",
    "DrawerExpert",
    "expert_for",
]

_OPEN, _CLOSE = -1.0, 1.0
_CARRY_Z = 0.15
# Proportional gain from TCP position error to the per-step displacement target. The arm lags its
# targets by ~0.1 s; gains near 1 overshoot by up to a centimetre, 0.6 settles without overshoot.
_GAIN = 0.6
# The TCP sits 1.5 cm above the fingertips.
_TIP = 0.015


def _field(obs: np.ndarray, name: str) -> np.ndarray:
    return np.asarray(obs[OBS_LAYOUT[name]], dtype=np.float64)


def _toward(tcp: np.ndarray, target: np.ndarray, gain: float = _GAIN, limit: float = MAX_DELTA):
    return np.clip(gain * (target - tcp), -limit, limit)


class Expert:
    """Base class: ``act(obs_or_env) -> action`` (float32, shape (4,)), ``reset()`` per episode.

    ``act`` accepts an observation vector or a :class:`~tempsample_rs.sim.PandaEnv` (whose current
    observation is used). Subclasses implement :meth:`_act` on the observation.
    """

    def __init__(self) -> None:
        self.phase = "start"
        self._count = 0
        self.reset()

    def reset(self) -> None:
        """Forget the episode: back to the first phase."""
        self.phase = "start"
        self._count = 0

    def act(self, obs_or_env) -> np.ndarray:
        """The action for the current observation (or env)."""
        obs = obs_or_env.observation() if hasattr(obs_or_env, "observation") else obs_or_env
        delta, grip = self._act(np.asarray(obs))
        return np.array([*delta, grip], dtype=np.float32)

    def __call__(self, obs_or_env) -> np.ndarray:
        return self.act(obs_or_env)

    def _goto(self, phase: str) -> None:
        self.phase = phase
        self._count = 0

    def _act(self, obs: np.ndarray):  # pragma: no cover - abstract
        raise NotImplementedError


class PickPlaceExpert(Expert):
    """Pick the cube and bring it to ``goal_pos``.

    Args:
        mode: ``"place"`` (set it down at the goal: pick_place_goal, pick_place_side,
            stack_on_puck) or ``"drop"``
            (release it above the goal, pick_place_bin).
    """

    def __init__(self, mode: str = "place") -> None:
        if mode not in ("place", "drop"):
            raise ValueError(f"mode must be 'place' or 'drop', got {mode!r}")
        self.mode = mode
        super().__init__()

    def _act(self, obs):
        tcp, cube = _field(obs, "tcp_pos"), _field(obs, "cube_pos")
        goal, width = _field(obs, "goal_pos"), float(obs[OBS_LAYOUT["gripper_width"]][0])
        self._count += 1
        held = np.linalg.norm(cube - tcp) < 0.03
        if self.phase == "start":
            self._goto("approach")
        if self.phase == "approach":
            target = np.array([cube[0], cube[1], max(cube[2] + 0.08, 0.10)])
            if np.linalg.norm((target - tcp)[:2]) < 0.01 and abs(target[2] - tcp[2]) < 0.03:
                self._goto("descend")
            return _toward(tcp, target), _OPEN
        if self.phase == "descend":
            if np.linalg.norm((cube - tcp)[:2]) > 0.02:
                self._goto("approach")
                return _toward(tcp, tcp), _OPEN
            if np.linalg.norm(cube - tcp) < 0.007 or (self._count > 25 and held):
                self._goto("grasp")
            return _toward(tcp, cube), _OPEN
        if self.phase == "grasp":
            if self._count > 6:
                if width < 0.02:  # closed on nothing
                    self._goto("approach")
                    return _toward(tcp, tcp), _OPEN
                self._goto("lift")
            return _toward(tcp, cube), _CLOSE
        if self.phase in ("lift", "carry", "lower"):
            if not held or width < 0.02:
                self._goto("approach")
                return _toward(tcp, tcp + (0, 0, 0.02)), _OPEN
            # Steer the cube, not the TCP: the grasp offset is whatever the fingers ended up with.
            offset = tcp - cube
            if self.phase == "lift":
                if tcp[2] > _CARRY_Z - 0.03:
                    self._goto("carry")
                return _toward(tcp, np.array([tcp[0], tcp[1], _CARRY_Z])), _CLOSE
            if self.phase == "carry":
                target = np.array([goal[0], goal[1], _CARRY_Z - offset[2]]) + offset
                if np.linalg.norm((goal - cube)[:2]) < 0.01:
                    self._goto("lower")
                return _toward(tcp, target), _CLOSE
            # lower
            if self.mode == "drop":
                release_z = 0.11
                target = np.array([goal[0], goal[1], release_z]) + offset
                if cube[2] < release_z + 0.01 and np.linalg.norm((goal - cube)[:2]) < 0.015:
                    self._goto("release")
                return _toward(tcp, target), _CLOSE
            target = goal + (0.0, 0.0, 0.004) + offset
            if cube[2] - goal[2] < 0.008 and np.linalg.norm((goal - cube)[:2]) < 0.01:
                self._goto("release")
            return _toward(tcp, target, limit=0.012), _CLOSE
        if self.phase == "release":
            if self._count > 5:
                self._goto("retreat")
            return _toward(tcp, tcp), _OPEN
        # retreat: straight up, then check the result and try again if the cube is not there
        target = np.array([tcp[0], tcp[1], _CARRY_Z])
        tol = 0.05 if self.mode == "drop" else 0.025
        if self._count > 12 and np.linalg.norm((goal - cube)[:2]) > tol:
            self._goto("approach")
        return _toward(tcp, target), _OPEN


class PushExpert(Expert):
    """Push the puck to ``goal_pos`` with the closed fingers, never grasping it."""

    _CONTACT = 0.046  # TCP-to-puck-centre distance at contact (puck radius + half finger width)

    def _act(self, obs):
        tcp, puck, goal = _field(obs, "tcp_pos"), _field(obs, "puck_pos"), _field(obs, "goal_pos")
        self._count += 1
        to_goal = (goal - puck)[:2]
        dist = float(np.linalg.norm(to_goal))
        u = to_goal / max(dist, 1e-6)
        behind = puck[:2] - u * (self._CONTACT + 0.03)
        rel = (tcp - puck)[:2]
        along, lateral = float(rel @ u), float(rel @ np.array([-u[1], u[0]]))
        if self.phase == "start":
            self._goto("approach")
        if self.phase == "done":
            if dist > 0.025:
                self._goto("approach")
            return _toward(tcp, np.array([tcp[0], tcp[1], 0.10])), _CLOSE
        if dist < 0.008:
            self._goto("done")
            return _toward(tcp, np.array([tcp[0], tcp[1], 0.10])), _CLOSE
        if self.phase == "approach":
            target = np.array([behind[0], behind[1], 0.10])
            if np.linalg.norm((target - tcp)[:2]) < 0.01:
                self._goto("descend")
            return _toward(tcp, target), _CLOSE
        if self.phase == "descend":
            target = np.array([behind[0], behind[1], 0.025])
            if np.linalg.norm((target - tcp)[:2]) > 0.02:
                self._goto("approach")
            elif tcp[2] < 0.035:
                self._goto("push")
            return _toward(tcp, target), _CLOSE
        # push: aim a little past the contact point along the puck-goal line; slow down near the
        # goal
        if abs(lateral) > 0.02 or along > -self._CONTACT + 0.012 or tcp[2] > 0.05:
            self._goto("approach")
            return _toward(tcp, tcp + (0, 0, 0.02)), _CLOSE
        reach = min(0.02, dist)
        target_xy = puck[:2] - u * (self._CONTACT - reach)
        target = np.array([target_xy[0], target_xy[1], 0.025])
        return _toward(tcp, target, gain=0.8, limit=0.012), _CLOSE


class ButtonExpert(Expert):
    """Press the button cap down with the closed fingers, then lift off."""

    def _act(self, obs):
        tcp, button = _field(obs, "tcp_pos"), _field(obs, "button_pos")
        pressed = float(obs[OBS_LAYOUT["button_joint"]][0]) < -0.0095
        self._count += 1
        if self.phase == "start":
            self._goto("approach")
        if self.phase == "approach":
            target = np.array([button[0], button[1], 0.13])
            if np.linalg.norm((target - tcp)[:2]) < 0.006:
                self._goto("press")
            return _toward(tcp, target), _CLOSE
        if self.phase == "press":
            if np.linalg.norm((button - tcp)[:2]) > 0.015:
                self._goto("approach")
            if pressed:
                self._goto("lift")
            # Aim below the cap's stop; the stop, not the target, ends the travel.
            target = np.array([button[0], button[1], 0.04 + _TIP])
            return _toward(tcp, target, limit=0.015), _CLOSE
        return _toward(tcp, np.array([tcp[0], tcp[1], 0.13])), _CLOSE


class DrawerExpert(Expert):
    """Hook the closed fingers between the handle bar and the drawer front, then pull or push.

    Args:
        opening: ``True`` to open (pull towards -x), ``False`` to close (push towards +x).
    """

    _HOOK = np.array([0.034, 0.0, -0.015])  # TCP relative to the handle bar centre, in the gap

    def __init__(self, opening: bool) -> None:
        self.opening = opening
        super().__init__()

    def _act(self, obs):
        tcp, handle = _field(obs, "tcp_pos"), _field(obs, "handle_pos")
        joint = float(obs[OBS_LAYOUT["drawer_joint"]][0])
        hook = handle + self._HOOK
        self._count += 1
        finished = joint > 0.13 if self.opening else joint < 0.004
        if self.phase == "start":
            self._goto("approach")
        if self.phase == "done":
            return _toward(tcp, np.array([tcp[0], tcp[1], 0.15])), _CLOSE
        if finished and self.phase == "move":
            self._goto("done")
        if self.phase == "approach":
            target = hook + (0.0, 0.0, 0.085)
            if np.linalg.norm((target - tcp)[:2]) < 0.006:
                self._goto("descend")
            return _toward(tcp, target), _CLOSE
        if self.phase == "descend":
            if np.linalg.norm((hook - tcp)[:2]) > 0.012:
                self._goto("approach")
            elif tcp[2] < hook[2] + 0.008:
                self._goto("move")
            return _toward(tcp, hook, limit=0.02), _CLOSE
        # move: the target runs 3 cm ahead of the hook point so the fingers keep pressing the bar
        # (opening) or the drawer front (closing); y and z stay on the hook point.
        if abs((hook - tcp)[1]) > 0.02 or tcp[2] > hook[2] + 0.03:
            self._goto("approach")
        target = hook + ((-0.03 if self.opening else 0.03), 0.0, 0.0)
        return _toward(tcp, target, gain=0.8, limit=0.015), _CLOSE


_FACTORIES: Dict[str, Callable[[], Expert]] = {
    "pick_place_goal": lambda: PickPlaceExpert("place"),
    "pick_place_bin": lambda: PickPlaceExpert("drop"),
    "stack_on_puck": lambda: PickPlaceExpert("place"),
    "pick_place_side": lambda: PickPlaceExpert("place"),
    "push_puck": PushExpert,
    "press_button": ButtonExpert,
    "open_drawer": lambda: DrawerExpert(opening=True),
    "close_drawer": lambda: DrawerExpert(opening=False),
}


def expert_for(task: Union[str, int, TaskSpec]) -> Expert:
    """A fresh scripted expert for a task (name, index or spec)."""
    return _FACTORIES[get_task(task).name]()

"""The tabletop MJCF: the Franka Panda from gymnasium-robotics plus a table, objects and fixtures.

One scene holds every task's objects and fixtures, so that a single multi-task policy sees the same
observation layout in every task; a task decides which of them matter and where they start.

World frame: the robot base is at the origin, +x points away from the robot, +z up, and the table
top is the plane z = 0. Lengths are metres.
"""

from __future__ import annotations

import copy
import functools
import importlib.util
import os
import pathlib
import xml.etree.ElementTree as ET

import mujoco

from tempsample_rs.errors import InvalidArgumentError

__all__ = [
    "ARM_JOINTS",
    "FINGER_JOINTS",
    "TIMESTEP",
    "franka_assets_dir",
    "scene_xml",
    "load_model",
]

#: Physics step in seconds; the env runs 25 of them per 20 Hz control step.
TIMESTEP = 0.002

#: Joint names of the arm in kinematic order, as the gymnasium-robotics asset spells them.
ARM_JOINTS = tuple(f"robot:panda0_joint{i}" for i in range(1, 8))
#: The two finger slide joints (each 0 .. 0.04 m).
FINGER_JOINTS = ("robot:panda0_finger_joint1", "robot:panda0_finger_joint2")

# Distance from the link7 flange frame to the tool centre point, along its z axis. The lowest finger
# capsules end ~0.260 m from the flange; the TCP sits ~1.5 cm above the fingertips, between the
# pads, so that "TCP at the cube centre" is a grasp that holds.
_TCP_OFFSET = 0.245

# Links whose collision meshes we keep. The upper arm never touches the table or the objects in
# these tasks; dropping links 0-6 from collision checking saves most of the mesh-mesh narrow phase.
_COLLIDING_LINKS = {"panda0_link7"}


def franka_assets_dir() -> str:
    """Directory of the installed gymnasium-robotics Franka assets (chain.xml, meshes, ...).

    Raises:
        InvalidArgumentError: gymnasium-robotics is not installed or lacks the Franka assets.
    """
    spec = importlib.util.find_spec("gymnasium_robotics")
    if spec is None or spec.origin is None:
        raise InvalidArgumentError(
            "tempsample_rs.sim needs the 'gymnasium-robotics' package for the Franka Panda model; "
            "install the 'sim' extra (pip install 'tempsample_rs[sim]')"
        )
    path = os.path.join(
        os.path.dirname(spec.origin), "envs", "assets", "kitchen_franka", "franka_assets"
    )
    if not os.path.isfile(os.path.join(path, "chain.xml")):
        raise InvalidArgumentError(
            f"gymnasium-robotics at {os.path.dirname(spec.origin)} has no Franka assets at {path}"
        )
    return path


def _robot_chain(assets: str) -> str:
    """chain.xml, edited: gravity compensation, a TCP site, and fewer colliding links."""
    tree = ET.parse(os.path.join(assets, "chain.xml"))
    root = tree.getroot()
    for body in root.iter("body"):
        # The joint servos are stiff but heavily damped; without gravity compensation the arm sags
        # a centimetre or more under load and the IK would chase a moving error.
        body.set("gravcomp", "1")
        name = body.get("name", "")
        if name.startswith("panda0_link") and name not in _COLLIDING_LINKS:
            for geom in body.findall("geom"):
                if geom.get("class") == "panda_col":
                    geom.set("contype", "0")
                    geom.set("conaffinity", "0")
        if name == "panda0_link7":
            # Same yaw as the hand, so the TCP frame's x axis is the fingers' closing direction.
            ET.SubElement(
                body,
                "site",
                {
                    "name": "tcp",
                    "pos": f"0 0 {_TCP_OFFSET}",
                    "quat": "0.92388 0 0 -0.382683",
                    "size": "0.006",
                    "rgba": "1 0.5 0 0.6",
                    "group": "4",
                },
            )
    return ET.tostring(root, encoding="unicode")


def _robot_assets(assets: str) -> str:
    """assets.xml with an absolute meshdir (the scene loads from a string in any directory) and
    cheaper finger contacts."""
    tree = ET.parse(os.path.join(assets, "assets.xml"))
    root = tree.getroot()
    for compiler in root.iter("compiler"):
        compiler.set("meshdir", os.path.join(assets, "meshes"))
    for default in root.iter("default"):
        if default.get("class") == "panda_finger":
            for geom in default.findall("geom"):
                # condim 6 adds rolling friction rows to every finger contact; torsional friction
                # (condim 4) is what keeps a pinched cube from spinning, and is ~15% cheaper.
                geom.set("condim", "4")
    return ET.tostring(root, encoding="unicode")


_SCENE = """
<mujoco model="tempsample_panda_tabletop">
  <include file="franka_assets.xml"/>
  <option timestep="{timestep}" integrator="implicitfast"/>
  <visual>
    <global offwidth="640" offheight="480"/>
    <quality shadowsize="2048"/>
  </visual>
  <asset>
    <texture name="floor_tex" type="2d" builtin="checker" rgb1=".25 .28 .3" rgb2=".18 .2 .22"
             width="256" height="256"/>
    <material name="floor_mat" texture="floor_tex" texrepeat="6 6"/>
    <material name="table_mat" rgba=".62 .55 .45 1"/>
    <material name="wood" rgba=".55 .38 .22 1"/>
  </asset>
  <default>
    <default class="fixture">
      <geom type="box" contype="1" conaffinity="1" friction="0.8 0.005 0.0001"/>
    </default>
    <default class="marker">
      <geom contype="0" conaffinity="0" group="1"/>
    </default>
  </default>
  <include file="franka_actuator.xml"/>
  <worldbody>
    <light directional="true" diffuse=".7 .7 .7" pos="0 0 3" dir="0 0 -1"/>
    <light directional="false" diffuse=".4 .4 .4" pos="1.5 1 2" dir="-1 -0.6 -1.3"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="3 3 0.1" material="floor_mat"
          contype="0" conaffinity="0"/>
    <!-- The table top collides as a plane (analytic box-plane and cylinder-plane contacts are
         ~2x cheaper than box-box / cylinder-box); the box is only drawn. -->
    <geom name="table" type="plane" pos="0 0 0" size="0.95 0.7 0.01" rgba="0 0 0 0"
          contype="1" conaffinity="1" friction="0.6 0.005 0.0001"/>
    <geom name="table_visual" type="box" pos="0.35 0 -0.025" size="0.6 0.7 0.025"
          material="table_mat" contype="0" conaffinity="0"/>
    <camera name="front" pos="1.2 0 0.9" xyaxes="0 1 0 -0.85 0 0.75"/>
    <camera name="top" pos="0.5 0 1.3" xyaxes="0 -1 0 1 0 0"/>

    <body name="robot" pos="0 0 0">
      <include file="franka_chain.xml"/>
    </body>

    <body name="cube" pos="0.45 0 0.02">
      <freejoint name="cube_joint"/>
      <geom name="cube_geom" type="box" size="0.02 0.02 0.02" mass="0.05" rgba=".85 .15 .12 1"
            friction="1.2 0.005 0.0001" condim="4"/>
    </body>
    <body name="puck" pos="0.45 -0.1 0.015">
      <freejoint name="puck_joint"/>
      <geom name="puck_geom" type="cylinder" size="0.03 0.015" mass="0.12" rgba=".15 .35 .85 1"
            friction="0.5 0.005 0.0001" condim="4"/>
    </body>

    <!-- Goal marker: visual only, moved per episode. -->
    <body name="goal" pos="0.5 0.1 0">
      <geom name="goal_geom" class="marker" type="cylinder" size="0.03 0.0008" pos="0 0 0.0008"
            rgba=".1 .8 .2 .6"/>
    </body>

    <!-- Open-top bin: inner 12 x 12 cm, rim 6.5 cm above the table. -->
    <body name="bin" pos="0.42 0.25 0">
      <geom name="bin_floor" class="fixture" pos="0 0 0.005" size="0.07 0.07 0.005"
            material="wood"/>
      <geom name="bin_wall_px" class="fixture" pos="0.065 0 0.0375" size="0.005 0.07 0.0275"
            material="wood"/>
      <geom name="bin_wall_nx" class="fixture" pos="-0.065 0 0.0375" size="0.005 0.07 0.0275"
            material="wood"/>
      <geom name="bin_wall_py" class="fixture" pos="0 0.065 0.0375" size="0.07 0.005 0.0275"
            material="wood"/>
      <geom name="bin_wall_ny" class="fixture" pos="0 -0.065 0.0375" size="0.07 0.005 0.0275"
            material="wood"/>
    </body>

    <!-- Push button: a spring-loaded cap on a slide joint; 0 is up, negative is pressed. -->
    <body name="button" pos="0.62 0.25 0">
      <geom name="button_base" class="fixture" pos="0 0 0.02" size="0.035 0.035 0.02"
            rgba=".3 .3 .32 1"/>
      <body name="button_cap" pos="0 0 0.04">
        <joint name="button_joint" type="slide" axis="0 0 1" range="-0.012 0" limited="true"
               stiffness="300" springref="0.005" damping="3"/>
        <geom name="button_cap_geom" type="cylinder" size="0.022 0.01" pos="0 0 0.01" mass="0.02"
              rgba=".9 .75 .1 1" friction="1 0.005 0.0001"/>
        <site name="button_top" pos="0 0 0.02" size="0.004" group="4"/>
      </body>
    </body>

    <!-- Cabinet open towards -x with one drawer on a slide joint (0 closed .. 0.16 m open). -->
    <body name="cabinet" pos="0.70 -0.28 0">
      <geom name="cab_bottom" class="fixture" pos="0 0 0.005" size="0.10 0.09 0.005"
            material="wood"/>
      <geom name="cab_top" class="fixture" pos="0 0 0.125" size="0.10 0.09 0.005" material="wood"/>
      <geom name="cab_back" class="fixture" pos="0.095 0 0.065" size="0.005 0.09 0.055"
            material="wood"/>
      <geom name="cab_left" class="fixture" pos="0 0.085 0.065" size="0.10 0.005 0.055"
            material="wood"/>
      <geom name="cab_right" class="fixture" pos="0 -0.085 0.065" size="0.10 0.005 0.055"
            material="wood"/>
      <body name="drawer" pos="0 0 0">
        <joint name="drawer_joint" type="slide" axis="-1 0 0" range="0 0.16" limited="true"
               damping="8" frictionloss="0.3"/>
        <geom name="drawer_bottom" class="fixture" pos="0 0 0.017" size="0.085 0.075 0.005"
              mass="0.2" rgba=".8 .8 .78 1"/>
        <geom name="drawer_front" class="fixture" pos="-0.095 0 0.065" size="0.005 0.078 0.05"
              mass="0.1" rgba=".8 .8 .78 1"/>
        <geom name="drawer_back" class="fixture" pos="0.08 0 0.047" size="0.005 0.075 0.03"
              mass="0.05" rgba=".8 .8 .78 1"/>
        <geom name="drawer_left" class="fixture" pos="0 0.07 0.047" size="0.085 0.005 0.03"
              mass="0.05" rgba=".8 .8 .78 1"/>
        <geom name="drawer_right" class="fixture" pos="0 -0.07 0.047" size="0.085 0.005 0.03"
              mass="0.05" rgba=".8 .8 .78 1"/>
        <geom name="handle_post_l" class="fixture" pos="-0.13 0.045 0.07" size="0.03 0.006 0.006"
              mass="0.01" rgba=".2 .2 .2 1"/>
        <geom name="handle_post_r" class="fixture" pos="-0.13 -0.045 0.07" size="0.03 0.006 0.006"
              mass="0.01" rgba=".2 .2 .2 1"/>
        <geom name="handle_bar" class="fixture" type="capsule"
              fromto="-0.16 -0.055 0.07 -0.16 0.055 0.07" size="0.008" mass="0.01"
              rgba=".2 .2 .2 1"/>
        <site name="drawer_handle" pos="-0.16 0 0.07" size="0.004" group="4"/>
      </body>
    </body>
  </worldbody>
  <contact>
    <!-- Moving parts of a fixture do not collide with the fixture's own static body: their travel
         is bounded by joint limits, not by contacts. -->
    <exclude body1="button" body2="button_cap"/>
    <exclude body1="cabinet" body2="drawer"/>
  </contact>
</mujoco>
"""


@functools.lru_cache(maxsize=1)
def _scene_files() -> tuple[str, dict[str, bytes]]:
    assets = franka_assets_dir()
    files = {
        "franka_assets.xml": _robot_assets(assets).encode(),
        "franka_chain.xml": _robot_chain(assets).encode(),
        "franka_actuator.xml": pathlib.Path(assets, "actuator.xml").read_bytes(),
    }
    return _SCENE.format(timestep=TIMESTEP), files


def scene_xml() -> str:
    """The top-level MJCF text of the scene (the Franka files are included from a VFS)."""
    return _scene_files()[0]


@functools.lru_cache(maxsize=1)
def _compiled() -> mujoco.MjModel:
    xml, files = _scene_files()
    return mujoco.MjModel.from_xml_string(xml, assets=files)


def load_model() -> mujoco.MjModel:
    """A fresh ``mujoco.MjModel`` of the scene.

    Each env gets its own copy because resets move fixtures by editing ``body_pos``; the XML is
    compiled once per process (~0.6 s) and copied after that (~20 ms).
    """
    return copy.copy(_compiled())

"""The virtual UMI gripper: a MuJoCo world recorded as GoPro MP4s with ground truth.

Headless rendering: MuJoCo picks its OpenGL backend when it is first imported, so the
default (OSMesa, software GL) is set here, before any submodule imports mujoco.
"""

import os

os.environ.setdefault("MUJOCO_GL", "osmesa")

"""Geometry of the virtual hand-held UMI gripper, in the camera frame (OpenCV, metres).

The gripper body frame *is* the camera's optical frame (x right, y down, z forward), so
a MuJoCo mocap pose of the body is ``T_world_cam``. The camera looks along the fingers:
two finger carriages slide along x at ``finger_tag_depth`` in front of the lens, below
it, carrying the finger tags that face the camera; the soft fingers run forward and down
to the fingertips, whose midpoint is the TCP (``T_cam_tcp``). Two planar side mirrors
sit in the lower periphery of the 155-degree view (UMI's implicit stereo).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from umi_ops.config import GripperGeometry

FloatArray = NDArray[np.float64]

# Geom groups (MuJoCo visual groups) so renders can hide parts: mirrors are invisible to
# the mirror cameras (a mirror does not see itself); the housing is hidden from them too.
GROUP_WORLD = 0
GROUP_FINGERS = 1
GROUP_HOUSING = 2
GROUP_MIRROR = 3


@dataclass(frozen=True)
class Mirror:
    """A planar rectangular mirror: centre, unit normal (towards the camera side), in-plane axes, half sizes."""

    center: tuple[float, float, float]
    normal: tuple[float, float, float]
    axis_u: tuple[float, float, float]
    half_u: float
    half_v: float

    @property
    def n(self) -> FloatArray:
        v = np.asarray(self.normal, dtype=np.float64)
        return v / np.linalg.norm(v)

    @property
    def u(self) -> FloatArray:
        a = np.asarray(self.axis_u, dtype=np.float64)
        a = a - a.dot(self.n) * self.n
        return a / np.linalg.norm(a)

    @property
    def v(self) -> FloatArray:
        return np.cross(self.n, self.u)

    def corners(self) -> FloatArray:
        c = np.asarray(self.center, dtype=np.float64)
        return np.array(
            [c + su * self.half_u * self.u + sv * self.half_v * self.v for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
        )

    def reflect_point(self, p: FloatArray) -> FloatArray:
        c = np.asarray(self.center, dtype=np.float64)
        return p - 2.0 * np.dot(p - c, self.n) * self.n

    def reflect_dir(self, d: FloatArray) -> FloatArray:
        return d - 2.0 * (d @ self.n)[..., None] * self.n

    def hit(self, rays: FloatArray) -> tuple[NDArray[np.bool_], FloatArray]:
        """Rays (N,3) from the camera centre: which hit the mirror's front face, and where (N,3)."""
        c = np.asarray(self.center, dtype=np.float64)
        dn = rays @ self.n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (c @ self.n) / dn
        pts = rays * t[:, None]
        rel = pts - c
        inside = (np.abs(rel @ self.u) <= self.half_u) & (np.abs(rel @ self.v) <= self.half_v)
        return (t > 0) & (dn < 0) & inside, pts


def _mirror(side: int) -> Mirror:
    # Chief ray from the lens to the mirror centre is ~75 deg off axis, low in the image;
    # it reflects into a forward view from a viewpoint displaced sideways (the virtual camera).
    center = np.array([side * 0.07, 0.038, 0.036])
    d_in = center / np.linalg.norm(center)
    d_out = np.array([-side * 0.30, 0.16, 1.0])
    d_out /= np.linalg.norm(d_out)
    n = d_out - d_in  # points back towards the camera side of the mirror
    n /= np.linalg.norm(n)
    return Mirror(
        center=tuple(center), normal=tuple(n), axis_u=(0.0, 1.0, 0.0), half_u=0.03, half_v=0.024
    )


@dataclass(frozen=True)
class GripperModel:
    geometry: GripperGeometry = field(default_factory=GripperGeometry)
    finger_tag_lateral: float = 0.022  # tag centre outboard of the fingertip's inner face
    finger_tag_drop: float = 0.066  # tag centre below the lens (camera y)
    mirrors_enabled: bool = True

    @property
    def mirrors(self) -> tuple[Mirror, ...]:
        return (_mirror(-1), _mirror(+1)) if self.mirrors_enabled else ()

    def finger_tag_center(self, side: int, width: float) -> FloatArray:
        """Centre of the finger tag of the left (-1) or right (+1) finger at opening ``width``, camera frame."""
        return np.array(
            [side * (width / 2 + self.finger_tag_lateral), self.finger_tag_drop, self.geometry.finger_tag_depth]
        )

"""A rolling shutter for the virtual camera: each image row seen at its own time.

A GoPro's CMOS sensor reads its rows top to bottom over the *readout time* (the telemetry's SROT
stream, "Sensor read out time", in ms; see :data:`HERO9_READOUT_S`). The frame's time stamp is its
middle row, as Gyroflow times GoPro frames: row ``v`` of ``H`` is exposed at
``t + ((v + 0.5) / H - 0.5) * readout``.

The virtual camera renders one global-shutter image at the frame time (at ``render`` resolution,
often below the output's) and warps it into the rolling-shutter image at the output resolution in
one ``cv2.remap``. For a grid of output pixels (every ``grid_px``): the ray of the pixel at its
row's camera pose, the depth along it from MuJoCo's ray casting at the frame time, the 3-D point
it sees, projected into the rendered image. The grid's lookups are interpolated to every pixel.
What it leaves out: objects moving during the readout (a carried cup is seen at the frame time),
occlusion changes within one readout (a pixel's depth is the one at the frame time), and rows of a
grid cell share its interpolated lookup (sharp depth edges are smoothed over ``grid_px``). Pixels
that see the gripper itself (housing, fingers, mirrors: rigid to the camera, or nearly) are not
moved, as on a real camera, where the gripper does not move against the sensor during a readout.
"""

from __future__ import annotations

from collections.abc import Callable

import cv2
import mujoco
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from umi_ops.camera.fisheye import FisheyeIntrinsics
from umi_ops.sim.gripper import GROUP_WORLD

FloatArray = NDArray[np.float64]

#: Readout time the ``hero9`` virtual camera uses, seconds. Measured, not cited: the "Sensor read
#: out time" (SROT) stream of the real GoPro files in ../shared/gopro reads 8.015 ms
#: (gopro-telemetry/hero7.raw), 8.744 ms (gopro-telemetry/consecutive1.raw, a HERO7 in another
#: mode) and 20.6 ms (gpmf-parser/max-heromode.mp4, the MAX in HERO mode). No HERO9 file is at
#: hand; the larger HERO7 figure is taken (a HERO9 reads its 2.7K 4:3 mode at 59.94 fps, so its
#: readout is under the 16.7 ms frame period).
HERO9_READOUT_S = 8.744e-3

#: Never cast rays further than this (m): the scene is a table top in a room.
_RAY_CUTOFF_M = 20.0


def row_offsets(height: int, readout_s: float) -> FloatArray:
    """(H,) time of each row relative to the frame's time stamp (its middle row), seconds."""
    return ((np.arange(height) + 0.5) / height - 0.5) * readout_s


def interpolate_poses(t: FloatArray, p: FloatArray, R: FloatArray, rate_hz: float, query: FloatArray
                      ) -> tuple[FloatArray, FloatArray]:
    """Positions (M, 3) and rotations (M, 3, 3) at ``query`` times from samples at ``rate_hz``
    (``t[k] = k / rate_hz``): linear in position, along the geodesic in rotation."""
    s = np.clip(np.asarray(query, dtype=np.float64) * rate_hz, 0, len(t) - 1)
    i = np.minimum(np.floor(s).astype(np.intp), len(t) - 2) if len(t) > 1 else np.zeros(len(s), np.intp)
    f = (s - i)[:, None] if len(t) > 1 else np.zeros((len(s), 1))
    j = np.minimum(i + 1, len(t) - 1)
    pos = p[i] * (1 - f) + p[j] * f
    rel = Rotation.from_matrix(np.einsum("nji,njk->nik", R[i], R[j])).as_rotvec()
    rot = R[i] @ Rotation.from_rotvec(rel * f).as_matrix()
    return pos, rot


class RollingShutter:
    """Warps global-shutter renders (at ``render`` intrinsics) into rolling-shutter images at ``out``.

    ``readout_s`` 0 gives the plain resize of the render to the output size (a global shutter)."""

    def __init__(self, out: FisheyeIntrinsics, render: FisheyeIntrinsics, readout_s: float,
                 model: mujoco.MjModel, lens: NDArray[np.bool_] | None = None, grid_px: int = 16) -> None:
        if readout_s < 0:
            raise ValueError(f"readout time must be >= 0, got {readout_s}")
        self.out, self.render, self.readout_s, self.model = out, render, float(readout_s), model
        W, H = out.width, out.height
        self.gw, self.gh = max(2, int(np.ceil(W / grid_px))), max(2, int(np.ceil(H / grid_px)))
        # Grid points sit where cv2.resize (pixel-centre alignment) puts its source samples.
        gx = (np.arange(self.gw) + 0.5) * W / self.gw - 0.5
        gy = (np.arange(self.gh) + 0.5) * H / self.gh - 0.5
        uu, vv = np.meshgrid(gx, gy)
        uv = np.stack([uu.ravel(), vv.ravel()], axis=1)
        rays = out.unproject(uv)
        self.rays = rays / np.linalg.norm(rays, axis=1, keepdims=True)  # (G, 3) camera frame, unit
        self.row_dt = ((gy + 0.5) / H - 0.5) * self.readout_s  # (gh,) per grid row
        self._static = self._grid_lookup(self.rays)  # (G, 2): where each grid ray lands without motion
        self._geomgroup = np.ones(6, np.uint8)
        self._world_group = model.geom_group == GROUP_WORLD
        # The lens circle is fixed on the sensor: pixels outside it stay black, whatever the warp looks up.
        self._lens = None
        if lens is not None:
            m = cv2.resize(lens.astype(np.float32), (W, H), interpolation=cv2.INTER_LINEAR)
            self._lens = np.clip(m, 0, 1)[..., None]

    def _grid_lookup(self, rays_render_cam: FloatArray) -> FloatArray:
        return self.render.project(rays_render_cam)

    def _remap(self, image: NDArray[np.uint8], uv: FloatArray) -> NDArray[np.uint8]:
        map_x, map_y = self._maps(uv)
        out = cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        if self._lens is not None:
            out = (out * self._lens).astype(np.uint8)
        return np.asarray(out)

    def _maps(self, grid_uv: FloatArray) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        g = grid_uv.reshape(self.gh, self.gw, 2).astype(np.float32)
        size = (self.out.width, self.out.height)
        mx = cv2.resize(np.ascontiguousarray(g[..., 0]), size, interpolation=cv2.INTER_LINEAR)
        my = cv2.resize(np.ascontiguousarray(g[..., 1]), size, interpolation=cv2.INTER_LINEAR)
        return np.asarray(mx, np.float32), np.asarray(my, np.float32)

    def depths(self, data: mujoco.MjData, p_cam: FloatArray, R_cam: FloatArray) -> tuple[FloatArray, NDArray[np.bool_]]:
        """Distance along every grid ray from the camera at (``p_cam``, ``R_cam``), and whether the
        ray meets the world (False: the gripper itself, or nothing within the cutoff)."""
        n = len(self.rays)
        vec = (self.rays @ R_cam.T).ravel()
        geomid = np.full(n, -1, np.int32)
        dist = np.full(n, -1.0)
        mujoco.mj_multiRay(self.model, data, np.asarray(p_cam, np.float64), vec, self._geomgroup, 1, -1,
                           geomid, dist, None, n, _RAY_CUTOFF_M)
        world = (geomid >= 0) & (dist > 0)
        world[world] = self._world_group[geomid[world]]
        return dist, world

    def warp(self, image: NDArray[np.uint8], data: mujoco.MjData,
             pose_at: Callable[[FloatArray], tuple[FloatArray, FloatArray]], t: float) -> NDArray[np.uint8]:
        """The rolling-shutter image of the frame at time ``t`` from its global-shutter ``image``.

        ``pose_at(times)`` gives the camera's world positions (M, 3) and rotations (M, 3, 3)."""
        if self.readout_s <= 0:
            return self._remap(image, self._static)
        p_all, R_all = pose_at(np.concatenate([[t], t + self.row_dt]))
        p0, R0 = p_all[0], R_all[0]
        p_row, R_row = p_all[1:], R_all[1:]
        dist, world = self.depths(data, p0, R0)
        uv = self._static.copy()
        if world.any():
            gi = np.nonzero(world)[0]
            r = gi // self.gw
            X = np.einsum("nij,nj->ni", R_row[r], self.rays[gi] * dist[gi, None]) + p_row[r]  # world points
            X0 = (X - p0) @ R0  # in the frame-time camera
            uv[gi] = self.render.project(X0)
        return self._remap(image, uv)

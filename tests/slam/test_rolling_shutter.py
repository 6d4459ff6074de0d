"""Rolling-shutter keypoint correction: rows seen at their own times, turned back to the frame time."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from umi_ops.camera.fisheye import UMI_HERO9_2_7K
from umi_ops.slam.localize import rolling_shutter_correction

INTR = UMI_HERO9_2_7K.scaled(640, 480)
READOUT = 8.744e-3
OMEGA = np.array([0.5, -2.5, 0.8])  # rad/s, camera frame


def _observe(points: np.ndarray) -> np.ndarray:
    """Where a rolling-shutter camera rotating at OMEGA sees ``points`` (camera frame at the frame time)."""
    uv = INTR.project(points)
    for _ in range(20):  # the row a point lands on sets the time it is seen at
        dt = ((uv[:, 1] + 0.5) / INTR.height - 0.5) * READOUT
        R = Rotation.from_rotvec(dt[:, None] * OMEGA[None, :]).as_matrix()  # camera at t + dt, from the frame time
        uv = INTR.project(np.einsum("nji,nj->ni", R, points))
    return uv


def test_correction_recovers_the_global_shutter_pixels() -> None:
    rng = np.random.default_rng(0)
    rays = INTR.unproject(rng.uniform([40, 40], [600, 440], (400, 2)))
    rays = rays[rays[:, 2] > np.cos(np.radians(70))][:200]  # inside the image circle SLAM uses
    points = rays * rng.uniform(0.3, 3.0, (len(rays), 1))
    truth = INTR.project(points)
    seen = _observe(points)
    before = np.linalg.norm(seen - truth, axis=1)
    assert before.max() > 1.0  # what the shutter does to a fast pan at this size
    correct = rolling_shutter_correction(INTR, READOUT, lambda k: OMEGA)
    after = np.linalg.norm(correct(0, seen) - truth, axis=1)
    assert after.max() < 0.02 * before.max() + 1e-3, (after.max(), before.max())
    # No angular velocity known: the pixels are kept.
    keep = rolling_shutter_correction(INTR, READOUT, lambda k: None)
    np.testing.assert_array_equal(keep(0, seen), seen)

"""Synthetic replay-buffer streams for the policy tests (imported by bare name: tests/policy has no package)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def smooth_lowdim(rng: np.random.Generator, n: int, n_robots: int, width: np.ndarray | None = None
                  ) -> dict[str, np.ndarray]:
    """One episode's low-dim arrays in UMI's replay-buffer layout: smooth random TCP trajectories
    (random-walk positions and rotations), ``width`` (n,) or uniform random widths, start/end poses."""
    low: dict[str, np.ndarray] = {}
    for i in range(n_robots):
        pos = np.cumsum(rng.normal(scale=0.01, size=(n, 3)), axis=0) + rng.normal(scale=0.2, size=3)
        rot = Rotation.from_rotvec(rng.normal(size=3)) * Rotation.from_rotvec(
            np.cumsum(rng.normal(scale=0.05, size=(n, 3)), axis=0))
        rv = rot.as_rotvec()
        w = rng.uniform(0.0, 0.08, size=n) if width is None else width
        low[f"robot{i}_eef_pos"] = pos.astype(np.float32)
        low[f"robot{i}_eef_rot_axis_angle"] = rv.astype(np.float32)
        low[f"robot{i}_gripper_width"] = np.asarray(w, dtype=np.float32)[:, None]
        first = np.r_[pos[0], rv[0]].astype(np.float32).astype(np.float64)
        last = np.r_[pos[-1], rv[-1]].astype(np.float32).astype(np.float64)
        low[f"robot{i}_demo_start_pose"] = np.tile(first, (n, 1))
        low[f"robot{i}_demo_end_pose"] = np.tile(last, (n, 1))
    return low

"""The virtual rolling shutter against a brute-force one: every band of rows rendered at its own time."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import mujoco
import numpy as np
from scipy.spatial.transform import Rotation

from umi_ops import se3
from umi_ops.sim.session import _world_and_renderer, hardware, plan_for
from umi_ops.sim.shutter import RollingShutter, interpolate_poses, row_offsets
from umi_ops.sim.tasks import get_task

OMEGA = np.array([0.4, 3.0, 0.0])  # rad/s, camera frame: a fast pan
VEL = np.array([0.4, 0.0, 0.1])  # m/s, camera frame


def _pose(T0: np.ndarray, dt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R = T0[:3, :3] @ Rotation.from_rotvec(np.outer(dt, OMEGA)).as_matrix()
    p = T0[:3, 3] + np.outer(dt, T0[:3, :3] @ VEL)
    return p, R


def test_interpolated_poses_follow_the_motion() -> None:
    T0 = se3.make_T(Rotation.from_rotvec([0.1, 0.2, 0.3]).as_matrix(), np.array([0.1, 0.2, 0.3]))
    t = np.arange(0, 0.05, 1e-3)
    p, R = _pose(T0, t)
    q = np.array([0.0105, 0.0333, 0.049])
    pi, Ri = interpolate_poses(t, p, R, 1000.0, q)
    pe, Re = _pose(T0, q)
    np.testing.assert_allclose(pi, pe, atol=1e-9)
    assert se3.rotation_angle(Ri, Re).max() < 1e-9


def test_row_times_are_centred_on_the_frame_time() -> None:
    dt = row_offsets(480, 0.01)
    assert abs(dt.mean()) < 1e-12 and dt[0] < 0 < dt[-1]
    assert np.isclose(dt[-1] - dt[0], 0.01 * 479 / 480)


def test_warp_matches_rows_rendered_at_their_own_times(tmp_path: Path, make_tiny_config: Any) -> None:
    readout = 0.012
    cfg = make_tiny_config(tmp_path, width=320, height=240, readout_s=readout)
    world, renderer = _world_and_renderer(cfg, 0)
    hw = hardware(cfg)
    plan = plan_for(cfg, get_task(cfg.task), "demo", 0, 0, hw.gripper.T_cam_tcp)
    world.reset(plan.initial_objects)
    traj = plan.trajectories[0]
    T0 = traj.T_world_cam(traj.duration * 0.3, hw.gripper.T_cam_tcp)
    width = float(traj.width_at(traj.duration * 0.3))

    def show(p: np.ndarray, R: np.ndarray) -> np.ndarray:
        world.set_gripper(0, se3.make_T(R, p), width)
        mujoco.mj_forward(world.model, world.data)
        return renderer.render(world.data).astype(np.float64)

    p0, R0 = _pose(T0, np.zeros(1))
    glob = show(p0[0], R0[0])
    band = 8
    truth = np.zeros_like(glob)
    dts = row_offsets(cfg.height, readout)
    for r0 in range(0, cfg.height, band):
        pb, Rb = _pose(T0, np.array([dts[r0:r0 + band].mean()]))
        truth[r0:r0 + band] = show(pb[0], Rb[0])[r0:r0 + band]
    show(p0[0], R0[0])  # the frame-time state the warp casts its rays in
    shutter = RollingShutter(cfg.intrinsics, cfg.render_intrinsics, readout, world.model,
                             lens=renderer.maps.source >= 0, grid_px=2)
    warped = shutter.warp(glob.astype(np.uint8), world.data, lambda q: _pose(T0, q), 0.0).astype(np.float64)
    inner = renderer.maps.vignette > 0.9  # away from the lens circle's edge

    def soft(img: np.ndarray) -> np.ndarray:  # compare geometry, not the resampling's softening of texture
        return np.asarray(cv2.GaussianBlur(img, (0, 0), 3.0))

    err_global = np.abs(soft(glob) - soft(truth))[inner].mean()
    err_warp = np.abs(soft(warped) - soft(truth))[inner].mean()
    print(f"global {err_global:.2f}, warped {err_warp:.2f}")
    assert err_global > 0.6, err_global  # the motion is fast enough to matter
    assert err_warp < 0.6 * err_global, (err_warp, err_global)  # the rest: resampling, edges, occlusions

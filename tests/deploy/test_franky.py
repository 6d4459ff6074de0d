"""The deploy stack on a Franka FR3 through franky-control, against the franky-sim protocol simulator.

The simulator runs as its own process (``python -m deploy.franky_server``, own process session, stopped by
pid) on a free 127.0.0.x address; everything the arm and gripper do comes from commands the client sends
over the libfranka protocol, which the server counts.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from itertools import pairwise
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("franky", reason="franky-control is not installed (pip install franky-control==2.0.0)")

from deploy.evaluation import RolloutConfig, ScriptedRunner, run_evaluation
from deploy.franky_backend import FrankyCell, calibrate_franky
from deploy.franky_server import FrankyServerConfig, ServerHandle, franky_sim_server, free_loopback_host
from deploy.latency import LatencyCalibration

# what the scene publisher may be asked besides the camera: episode resets, success checks, and the test's
# own probes of the true TCP (never used to control)
ALLOWED_COUNTS = {"frames", "robot_udp_commands", "robot_motions", "gripper_commands", "resets", "success_checks",
                  "probes"}


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerHandle]:
    log = tmp_path_factory.mktemp("franky") / "server.log"
    with franky_sim_server(FrankyServerConfig(host=free_loopback_host(), port=0), log_path=log) as h:
        try:
            yield h
        finally:
            FrankyCell.close_all()  # the client lets go before the server stops


def address(h: ServerHandle) -> str:
    return f"franky:{h.host}:{h.port}"


def test_client_pose_matches_the_simulator(server: ServerHandle) -> None:
    """The TCP the client computes from franky's O_T_EE, F_T_EE and the hand mount is the simulator's."""
    from deploy.franky_backend import FRANKY_PLACEMENT
    from deploy.tasks import get_deploy_task

    policy = os.sched_getscheduler(0)
    cell = FrankyCell.get(address(server), FRANKY_PLACEMENT)
    arm = cell.arm
    # libfranka makes a root caller's thread SCHED_FIFO 99; the backend gives it back (else it and every
    # process it spawns would starve the machine)
    assert os.sched_getscheduler(0) == policy
    arm.move_to(get_deploy_task("cup_arrangement").start_pose(0))
    T0 = arm.read_state().T_world_tcp
    target = T0.copy()
    target[:3, 3] += [0.03, -0.02, 0.02]
    now = arm.clock()
    assert arm.schedule_waypoints(np.stack([target, target]), np.array([now + 0.6, now + 1.0])) == 2
    assert arm.schedule_gripper(np.array([0.05]), np.array([now + 0.3])) == 1
    arm.sleep(1.8)
    s = arm.read_state()
    truth = cell.scene.request("probe")
    assert np.linalg.norm(s.T_world_tcp[:3, 3] - truth["T_world_tcp"][:3, 3]) < 1e-3
    assert np.linalg.norm(s.T_world_tcp[:3, 3] - target[:3, 3]) < 0.01  # the impedance tracker got there
    assert abs(s.gripper_width - 0.05) < 0.003 and abs(truth["width"] - 0.05) < 0.003
    frame = cell.camera.read_camera()
    assert frame is not None and frame.scene is not None and {"cup", "saucer", "table"} <= set(frame.scene)
    assert frame.displayed_time is not None and 0 <= frame.t_receive - frame.displayed_time < 0.5
    # states stream in (libfranka's loop runs at 1 kHz; on a busy 2-core machine the client keeps a few hundred a
    # second, 154 in 0.5 s measured under the full suite): a stream, in time order, not a rate
    recent = arm.state_history(0.5)
    assert len(recent) > 25 and all(a.t_receive <= b.t_receive for a, b in pairwise(recent))


def test_scripted_cup_arrangement_through_franky(server: ServerHandle, tmp_path: Path) -> None:
    """Calibrate through franky, then the scripted cup_arrangement episodes latency-matched: all succeed, and
    every robot and gripper command the server saw is one the client sent."""
    addr = address(server)
    cal = calibrate_franky(addr, duration_s=3.0)
    path = cal.write(tmp_path / "latency_franky.json")
    cal = LatencyCalibration.read(path)
    assert cal.robot == "franka"
    assert 0.005 < cal.arm_s < 0.3 and 0.01 < cal.gripper_s < 0.45, cal  # measured, not configured
    assert 0.0 < cal.camera_s < 0.05 and cal.details["xcorr_peak_arm"] > 0.9
    assert "cross-correlation" in cal.method["arm_s"] and "given" in cal.method["proprio_s"]
    cell = FrankyCell._open[addr]
    before = cell.scene.request("stats")["counts"]
    client_before = dict(cell.arm.commands)

    cfg = RolloutConfig(task="cup_arrangement", robot="franka", backend=addr, latency_matching=True)
    results = run_evaluation(cfg, 2, [cal], ScriptedRunner())
    rows = [r.row for r in results]
    assert all(r["success"] for r in rows), [(r["detail"], r["stop_reason"]) for r in rows]
    assert all(r["safety_events"] == 0 for r in rows)

    stats = cell.scene.request("stats")
    counts = stats["counts"]
    assert set(counts) <= ALLOWED_COUNTS, counts
    sent = {k: cell.arm.commands[k] - client_before[k] for k in cell.arm.commands}
    seen = {k: counts.get(k, 0) - before.get(k, 0) for k in counts}
    assert seen["robot_motions"] == sent["robot_moves"] > 0, (seen, sent)
    assert seen["gripper_commands"] == sent["gripper_moves"] > 2, (seen, sent)
    assert sent["impedance_targets"] > 1000 and seen["robot_udp_commands"] > 10_000, (seen, sent)
    assert seen["resets"] == 2 and seen["success_checks"] >= 2
    q = results[0].qd
    assert q.shape[1] == 7 and np.all(np.isfinite(q))


def test_wrist_camera_renders_the_fisheye(tmp_path: Path) -> None:
    """With images on, the wrist fisheye is rendered in the server from its MuJoCo model and data."""
    from deploy.franky_backend import FrankyCamera

    cfg = FrankyServerConfig(host=free_loopback_host(), port=0, camera_fps=4.0, wrist_size=(160, 120))
    with franky_sim_server(cfg, log_path=tmp_path / "server.log") as h:
        cam = FrankyCamera(h.host, h.port)
        try:
            t_end = time.monotonic() + 30.0
            while (f := cam.read_camera()) is None and time.monotonic() < t_end:
                time.sleep(0.05)
            assert f is not None and f.image is not None
            assert f.image.shape == (120, 160, 3) and f.image.dtype == np.uint8
            assert f.image.std() > 5.0  # a scene, not a blank frame
        finally:
            cam.close()

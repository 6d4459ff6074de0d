"""``umi replay``: open-loop replay of a scene's episodes. A tiny virtual scene is written by hand: episodes
sampled at 10 Hz from the scripted cup plan (known initial objects in the ground truth), one as planned, one
5 cm too high, one whose fingers never close, plus an infeasible and a rejected episode. The planned one
does the task, the corrupted ones fail with the task's reason, the others are not run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from deploy.latency import CalibrationConfig, calibrate_latency, default_latency_path
from deploy.replay import (
    REPLAY_COLUMNS,
    ReplayError,
    ReplayPolicy,
    demo_episode,
    initial_objects,
    replay_scene,
    select_episodes,
)
from deploy.sim_arm import SimArm, SimArmConfig, SimLatencies
from deploy.tasks import CupArrangementTask
from umi_ops import se3
from umi_ops.artifacts import artifact_path
from umi_ops.episodes.cut import STEPS_SCHEMA
from umi_ops.episodes.stage import episodes_schema
from umi_ops.kinematics import RobotPlacement

SCENE = "tiny_replay"
VIDEO = f"{SCENE}/GH010007"
FRAME0 = 5  # the first step's frame: the ground truth before it holds other object poses
FPS = 30.0
ROBOTS = ("ur5e", "franka")


def _plan() -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """The scripted cup plan sampled at 10 Hz: (T (N, 4, 4), widths (N,), initial objects)."""
    task = CupArrangementTask()
    objects = task.sample_objects(np.random.default_rng(4))
    plan = task.plan([task.start_pose(0)], [0.07], objects)[0]
    tau = np.arange(0.0, plan.duration + 1e-9, 0.1)
    return plan.T_world_tcp(tau), plan.width_at(tau), objects


def _steps(eid: str, T: np.ndarray, w: np.ndarray) -> list[dict[str, object]]:
    rows = []
    for k in range(len(T)):
        row: dict[str, object] = {"episode_id": eid, "step_idx": k, "robot_idx": 0, "t_ns": 1_000_000_000 + k * 10**8,
                                  "video_id": VIDEO, "frame_idx": FRAME0 + 3 * k, "gripper_width": float(w[k])}
        row.update({c: float(v[0]) for c, v in se3.pose_columns("tcp", T[k][None]).items()})
        row.update({c: None for c in se3.pose_column_names("rel")})
        rows.append(row)
    return rows


def _episode(eid: str, n: int, valid: bool = True, feasible: bool = True) -> dict[str, object]:
    row: dict[str, object] = {"scene": SCENE, "episode_id": eid, "n_grippers": 1, "video_ids": VIDEO,
                              "start_t_ns": 0, "end_t_ns": 0, "duration_s": (n - 1) * 0.1, "n_steps": n,
                              "valid": valid, "reject_reason": None if valid else "too short: 0.4 s",
                              "reject_kind": None if valid else "too_short"}
    for r in ROBOTS:
        row[f"feasible_{r}"] = (feasible if r == "ur5e" else True) if valid else None
        row[f"infeasible_step_{r}"] = None if row[f"feasible_{r}"] in (True, None) else 7
        row[f"infeasible_reason_{r}"] = None if row[f"feasible_{r}"] in (True, None) else "beyond reach (0.91 m)"
    return row


def write_scene(root: Path, with_ground_truth: bool = True) -> dict[str, np.ndarray]:
    """The tiny scene under ``root``; returns the true initial objects."""
    T, w, objects = _plan()
    n = len(T)
    high = T.copy()
    high[:, 2, 3] += 0.05
    episodes = {"good": (T, w), "high": (high, w), "open": (T, np.full(n, 0.078)), "reach": (T, w)}
    ep_rows = [_episode(e, n, feasible=e != "reach") for e in episodes] + [_episode("short", 5, valid=False)]
    steps = [s for e, (Te, we) in episodes.items() for s in _steps(e, Te, we)]
    pq.write_table(pa.Table.from_pylist(ep_rows, schema=episodes_schema(ROBOTS)),
                   _mkparent(artifact_path(root, "filtered_episodes", SCENE, "episodes")))
    pq.write_table(pa.Table.from_pylist(steps, schema=STEPS_SCHEMA),
                   _mkparent(artifact_path(root, "filtered_episodes", SCENE, "steps")))
    scene = root / "sessions" / SCENE
    (scene / "raw_videos").mkdir(parents=True)
    if with_ground_truth:
        n_frames = FRAME0 + 3 * n
        cols: dict[str, object] = {"frame_idx": np.arange(n_frames, dtype=np.int32),
                                   "t_true_s": np.arange(n_frames) / FPS}
        for name, T_obj in objects.items():
            Ts = np.repeat(T_obj[None], n_frames, axis=0)
            Ts[:FRAME0, 0, 3] += 1.0  # before the episode the objects were elsewhere
            cols.update(se3.pose_columns(name, Ts))
        pq.write_table(pa.table(cols), _mkparent(scene / "ground_truth" / "GH010007.parquet"))
        (scene / "ground_truth" / "session.json").write_text(json.dumps({"task": "cup_arrangement", "scene": SCENE}))
    return objects


def _mkparent(p: Path) -> Path:
    p.parent.mkdir(parents=True, exist_ok=True)
    return p


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, np.ndarray]]:
    root = tmp_path_factory.mktemp("replay")
    objects = write_scene(root)
    arm = SimArm(SimArmConfig(robot="ur5e"), SimLatencies())
    arm.connect()
    calibrate_latency(arm, config=CalibrationConfig(duration_s=3.0)).write(default_latency_path("ur5e", root))
    return root, objects


def test_episode_arrays_and_initial_objects(data: tuple[Path, dict[str, np.ndarray]]) -> None:
    root, objects = data
    steps = pq.read_table(artifact_path(root, "filtered_episodes", SCENE, "steps"))
    d = demo_episode(steps, "high")
    T, _, _ = _plan()
    assert d.T_world_tcp.shape == (1, len(T), 4, 4) and d.video_ids == (VIDEO,) and d.frame_idx == (FRAME0,)
    np.testing.assert_allclose(d.t, 0.1 * np.arange(len(T)), atol=1e-9)
    np.testing.assert_allclose(d.T_world_tcp[0, :, 2, 3], T[:, 2, 3] + 0.05, atol=1e-9)
    got = initial_objects(root / "sessions" / SCENE, d.video_ids[0], d.frame_idx[0], ("cup", "saucer"))
    for name in ("cup", "saucer"):  # the first step's frame, not frame 0
        np.testing.assert_allclose(got[name], objects[name], atol=1e-9)


def test_policy_targets_are_relative_to_the_start_pose(data: tuple[Path, dict[str, np.ndarray]]) -> None:
    from deploy.controller import Observation, RobotObs

    root, _ = data
    d = demo_episode(pq.read_table(artifact_path(root, "filtered_episodes", SCENE, "steps")), "good")
    T_start = se3.translation(0.01, -0.02, 0.0) @ d.T_world_tcp[0, 0]  # the robot starts 2 cm off the demo

    def obs(t: float, T: np.ndarray) -> Observation:
        return Observation(t=t, t_read=t, robots=(RobotObs(frames=(), t_capture=np.array([t]), T_world_tcp=T[None],
                                                            gripper_width=np.array([0.07])),))

    p = ReplayPolicy(d, policy_dt=0.1, horizon=4, speed=0.5)
    first = p(obs(3.0, T_start))
    np.testing.assert_allclose(first.T_world_tcp[0, 0], T_start, atol=1e-9)
    later = p(obs(4.0, np.eye(4)))  # 1 s later at half speed: plan time 0.5 s, steps 5..8; the pose now is ignored
    expect = T_start @ se3.inv(d.T_world_tcp[0, 0]) @ d.T_world_tcp[0, 5:9]
    np.testing.assert_allclose(later.T_world_tcp[0], expect, atol=1e-9)
    np.testing.assert_allclose(later.width[0], d.width[0, 5:9], atol=1e-12)
    assert p.duration_s == pytest.approx(d.duration_s / 0.5)


def test_selection_placement_and_objects_reach_the_episode(data: tuple[Path, dict[str, np.ndarray]],
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    """Without simulating: what replay_scene hands to run_episode (robots.yaml's base, the true objects)."""
    from deploy import replay

    root, objects = data
    scene = root / "sessions" / SCENE
    (scene / "robots.yaml").write_text("ur5e: [{xyz: [0.3, -0.5, 0.0], yaw_deg: 120}]\n")
    seen = []

    def fake_run(cfg, index, cals, runner, video=None, start=None):  # type: ignore[no-untyped-def]
        seen.append((cfg, runner.demo.episode_id, start))
        raise RuntimeError("no simulation in this test")

    monkeypatch.setattr(replay, "run_episode", fake_run)
    try:
        rep = replay_scene(SCENE, "ur5e", root, episode_ids=["good", "reach", "short"])
    finally:
        (scene / "robots.yaml").unlink()
    assert [e for _, e, _ in seen] == ["good"]
    cfg, _, start = seen[0]
    assert cfg.task == "cup_arrangement" and cfg.run_speed == 0.5  # the task's speed by default
    assert start.placements == (RobotPlacement.from_xyz_yaw([0.3, -0.5, 0.0], 120.0),)
    np.testing.assert_allclose(start.objects["cup"], objects["cup"], atol=1e-9)
    T, _, _ = _plan()
    np.testing.assert_allclose(start.start_poses[0], T[0], atol=1e-9)
    # the run that raised is a failed row with the error; the others are listed with their reasons
    assert len(rep.rows) == 1 and not rep.rows[0]["success"]
    assert "no simulation in this test" in rep.rows[0]["stop_reason"]
    assert rep.n_infeasible == 1
    assert dict(rep.skipped) == {"reach": "infeasible for ur5e at step 7: beyond reach (0.91 m)",
                                 "short": "not valid: too short: 0.4 s"}


def test_errors_name_the_cause(tmp_path: Path, data: tuple[Path, dict[str, np.ndarray]]) -> None:
    root, _ = data
    with pytest.raises(ReplayError, match="unknown episode"):
        replay_scene(SCENE, "ur5e", root, episode_ids=["nope"])
    real = tmp_path / "real"
    write_scene(real, with_ground_truth=False)
    with pytest.raises(ReplayError, match="recorded object poses of a virtual session"):
        replay_scene(SCENE, "ur5e", real)
    bare = tmp_path / "bare"
    write_scene(bare)
    artifact_path(bare, "filtered_episodes", SCENE, "steps").unlink()
    with pytest.raises(ReplayError, match=rf"steps\.parquet does not exist.*`umi run {SCENE}`"):
        replay_scene(SCENE, "ur5e", bare)
    eps = pq.read_table(artifact_path(root, "filtered_episodes", SCENE, "episodes"))
    with pytest.raises(ReplayError, match="not checked for robot 'ur5e'"):
        select_episodes(eps.drop_columns(["feasible_ur5e"]), "ur5e")


@pytest.mark.e2e
def test_replay_cli_good_succeeds_corrupted_fail(data: tuple[Path, dict[str, np.ndarray]], tmp_path: Path) -> None:
    from pipelines.cli import app

    root, _ = data
    res = CliRunner().invoke(app, ["replay", "--scene", SCENE, "--robot", "ur5e", "--out", str(tmp_path),
                                   "--data-root", str(root)])
    assert res.exit_code == 0, res.output
    assert "1 infeasible episode(s) for ur5e not run" in res.output
    assert "ur5e: 1/3 feasible episodes succeeded (33.3 %)" in res.output
    t = pq.read_table(tmp_path / "results.parquet")
    assert tuple(t.column_names) == REPLAY_COLUMNS
    rows = {r["episode_id"]: r for r in t.to_pylist()}
    assert set(rows) == {"good", "high", "open"}
    assert rows["good"]["success"], rows["good"]
    assert rows["good"]["stop_reason"] == "" and rows["good"]["n_steps"] == rows["high"]["n_steps"] > 50
    assert rows["good"]["duration_s"] >= (rows["good"]["n_steps"] - 1) * 0.1 / 0.5
    for bad in ("high", "open"):  # the gripper never holds the cup: it stays where it was
        assert not rows[bad]["success"]
        assert rows[bad]["detail"].startswith("not on the saucer"), rows[bad]["detail"]
        assert rows[bad]["scene"] == SCENE and rows[bad]["speed"] == 0.5 and rows[bad]["robot"] == "ur5e"

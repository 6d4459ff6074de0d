"""The ``filtered_episodes`` stage of a scene: cut episodes, then check each valid one per robot.

Tables (docs/DESIGN.md section 5):

- ``episodes``: :data:`umi_ops.episodes.cut.EPISODES_SCHEMA` plus, per robot model ``<r>``,
  ``feasible_<r>`` (null for an episode that is not valid: it was never checked),
  ``infeasible_step_<r>`` and ``infeasible_reason_<r>`` (the first step a robot could not follow and why);
- ``steps``: :data:`umi_ops.episodes.cut.STEPS_SCHEMA`;
- ``feasibility``: one row per (episode, robot model, arm): the base placement used, the verdict,
  the offending step and the reason, the peak joint speed as a fraction of its limit.

Robot base placements come from ``<scene>/robots.yaml`` when the scene has one, otherwise from
:func:`umi_ops.kinematics.default_placement` (relative to the table tag)::

    speed: 1.0             # execution speed as a fraction of the demonstration's (optional)
    ur5e:                  # per robot model: one base per arm (robot_idx 0 = left gripper)
      - {xyz: [0.35, -0.45, 0.0], yaw_deg: 128}   # yaw: heading of the robot's front, from world +x
    franka:
      - {xyz: [0.35, -0.45, 0.0], yaw_deg: 128}
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import yaml

from umi_ops import se3
from umi_ops.episodes.cut import EPISODES_SCHEMA, EpisodeConfig, cut_episodes
from umi_ops.kinematics import (
    ROBOTS,
    FeasibilityConfig,
    RobotPlacement,
    check_trajectory,
    default_placement,
)

__all__ = ["FEASIBILITY_SCHEMA", "ROBOTS_FILE", "FilterConfig", "episodes_schema", "filter_scene", "load_placements"]

ROBOTS_FILE = "robots.yaml"

FEASIBILITY_SCHEMA = pa.schema([
    pa.field("scene", pa.string(), nullable=False),
    pa.field("episode_id", pa.string(), nullable=False),
    pa.field("robot", pa.string(), nullable=False),
    pa.field("robot_idx", pa.int32(), nullable=False),
    pa.field("base_x", pa.float64(), nullable=False),
    pa.field("base_y", pa.float64(), nullable=False),
    pa.field("base_z", pa.float64(), nullable=False),
    pa.field("base_yaw_deg", pa.float64(), nullable=False),
    pa.field("speed", pa.float64(), nullable=False),
    pa.field("feasible", pa.bool_(), nullable=False),
    pa.field("step_idx", pa.int32()),
    pa.field("t_ns", pa.int64()),
    pa.field("reason", pa.string()),
    pa.field("peak_joint_speed_fraction", pa.float64()),
])


@dataclass(frozen=True)
class FilterConfig:
    cut: EpisodeConfig = field(default_factory=EpisodeConfig)
    robots: tuple[str, ...] = ROBOTS
    feasibility: FeasibilityConfig = field(default_factory=FeasibilityConfig)

    def __post_init__(self) -> None:
        unknown = [r for r in self.robots if r not in ROBOTS]
        if unknown:
            raise ValueError(f"unknown robot model(s) {unknown}; known: {', '.join(ROBOTS)}")


def episodes_schema(robots: Sequence[str]) -> pa.Schema:
    extra = []
    for r in robots:
        extra += [pa.field(f"feasible_{r}", pa.bool_()), pa.field(f"infeasible_step_{r}", pa.int32()),
                  pa.field(f"infeasible_reason_{r}", pa.string())]
    return pa.schema([*EPISODES_SCHEMA, *extra])


def _placement(spec: Any, where: str) -> RobotPlacement:
    if not isinstance(spec, dict) or "xyz" not in spec:
        raise ValueError(f"{where}: each base needs xyz: [x, y, z] (m, world) and optional yaw_deg, got {spec!r}")
    xyz = [float(v) for v in spec["xyz"]]
    if len(xyz) != 3 or not np.all(np.isfinite(xyz)):
        raise ValueError(f"{where}: xyz must be 3 finite numbers, got {spec['xyz']!r}")
    return RobotPlacement.from_xyz_yaw(xyz, float(spec.get("yaw_deg", 0.0)))


def load_placements(scene_dir: Path, robots: Sequence[str], n_arms: int
                    ) -> tuple[dict[tuple[str, int], RobotPlacement], float | None]:
    """Base placements per (robot model, arm index), and the speed from ``robots.yaml`` if it sets one."""
    path = Path(scene_dir) / ROBOTS_FILE
    cfg: dict[str, Any] = {}
    if path.is_file():
        try:
            cfg = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as e:
            raise ValueError(f"{path}: not valid YAML ({e})") from None
        if not isinstance(cfg, dict):
            raise ValueError(f"{path}: expected a mapping of robot model -> list of bases")
    out: dict[tuple[str, int], RobotPlacement] = {}
    for r in robots:
        bases = cfg.get(r)
        for i in range(n_arms):
            if bases is None:
                out[(r, i)] = default_placement(r, arm=i, n_arms=n_arms)
            else:
                if not isinstance(bases, list) or len(bases) < n_arms:
                    raise ValueError(f"{path}: {r} needs one base per arm ({n_arms}), got {bases!r}")
                out[(r, i)] = _placement(bases[i], f"{path}: {r}[{i}]")
    speed = cfg.get("speed")
    return out, (None if speed is None else float(speed))


def _poses(steps: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
    cols = {c: np.array([s[c] for s in steps], dtype=np.float64) for c in se3.pose_column_names("tcp")}
    t = np.array([s["t_ns"] for s in steps], dtype=np.int64)
    return se3.poses_from_columns("tcp", cols), (t - t[0]) * 1e-9


def unusable_notes(videos: pa.Table, localization: pa.Table | None,
                   calibrations: pa.Table | None) -> dict[str, dict[str, str]]:
    """Why a demo may have no pose (its localization's reason) or no width (its gripper is unknown, or the
    gripper's calibration failed), by video id: the details of a ``no_usable_frames`` rejection."""
    pose = {r["video_id"]: r["reason"] for r in (localization.to_pylist() if localization is not None else [])
            if r["reason"]}
    cal = {r["gripper_id"]: r["reason"] for r in (calibrations.to_pylist() if calibrations is not None else [])
           if r["status"] != "ok" and r["reason"]}
    width: dict[str, str] = {}
    for r in videos.to_pylist():
        if r.get("role") != "demo" or "gripper_id" not in r:
            continue
        if r["gripper_id"] is None:
            width[r["video_id"]] = next((p for p in str(r.get("role_reason") or "").split("; ")
                                         if p.startswith("gripper unknown")), "gripper unknown")
        elif r["gripper_id"] in cal:
            width[r["video_id"]] = f"gripper {r['gripper_id']} has no calibration: {cal[r['gripper_id']]}"
    return {"pose": pose, "width": width}


def filter_scene(scene: str, scene_dir: Path, videos: pa.Table, trajectories: pa.Table, widths: pa.Table,
                 config: FilterConfig | None = None,
                 progress: Callable[[int, int], None] | None = None, *,
                 localization: pa.Table | None = None, calibrations: pa.Table | None = None) -> dict[str, pa.Table]:
    """``episodes``, ``steps`` and ``feasibility`` of one scene (see the module docstring). ``localization``
    and ``calibrations`` (the stages' summary tables), when given, make rejection reasons specific."""
    cfg = config or FilterConfig()
    cut = cut_episodes(scene, videos, trajectories, widths, cfg.cut,
                       notes=unusable_notes(videos, localization, calibrations))
    episodes = cut["episodes"].to_pylist()
    steps = cut["steps"]
    by_ep: dict[str, list[dict[str, Any]]] = {}
    for s in steps.to_pylist():
        by_ep.setdefault(s["episode_id"], []).append(s)
    n_arms = max([e["n_grippers"] for e in episodes], default=1)
    placements, speed = load_placements(scene_dir, cfg.robots, n_arms)
    fcfg = cfg.feasibility if speed is None else replace(cfg.feasibility, speed=speed)
    rows: list[dict[str, Any]] = []
    valid = [e for e in episodes if e["valid"]]
    for k, ep in enumerate(valid):
        ep_steps = by_ep[ep["episode_id"]]
        for robot in cfg.robots:
            verdicts = []
            for i in range(ep["n_grippers"]):
                arm = sorted((s for s in ep_steps if s["robot_idx"] == i), key=lambda s: s["step_idx"])
                T, t_s = _poses(arm)
                place = placements[(robot, i)]
                res = check_trajectory(robot, T, t_s, place, fcfg)
                xyz, yaw = place.xyz_yaw()
                rows.append({"scene": scene, "episode_id": ep["episode_id"], "robot": robot, "robot_idx": i,
                             "base_x": xyz[0], "base_y": xyz[1], "base_z": xyz[2], "base_yaw_deg": yaw,
                             "speed": fcfg.speed, "feasible": res.feasible, "step_idx": res.step,
                             "t_ns": None if res.step is None else int(arm[res.step]["t_ns"]),
                             "reason": res.reason, "peak_joint_speed_fraction": res.max_velocity_fraction})
                verdicts.append((i, res))
            bad = [(i, r) for i, r in verdicts if not r.feasible]
            ep[f"feasible_{robot}"] = not bad
            ep[f"infeasible_step_{robot}"] = bad[0][1].step if bad else None
            ep[f"infeasible_reason_{robot}"] = (
                "; ".join((f"arm {i}: " if ep["n_grippers"] > 1 else "") + str(r.reason) for i, r in bad) or None)
        if progress:
            progress(k + 1, len(valid))
    return {"episodes": pa.Table.from_pylist(episodes, schema=episodes_schema(cfg.robots)), "steps": steps,
            "feasibility": pa.Table.from_pylist(rows, schema=FEASIBILITY_SCHEMA)}

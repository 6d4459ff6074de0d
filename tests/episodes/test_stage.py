"""filter_scene: episodes checked per robot, base placements from robots.yaml, reasons in every table."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from scipy.spatial.transform import Rotation

from umi_ops import se3
from umi_ops.episodes.stage import FilterConfig, filter_scene, load_placements
from umi_ops.kinematics import default_placement

FPS = 30000 / 1001


def _scene(n: int = 150) -> tuple[pa.Table, pa.Table, pa.Table]:
    """One demo: the TCP pitched down over the task area in front of the default base, moving 10 cm."""
    R = Rotation.from_euler("x", -np.pi / 2 - 0.9).as_matrix()  # camera z forward-down towards +y
    rows, widths = [], []
    for k in range(n):
        t = round(k * 1e9 / FPS)
        T = se3.make_T(R, np.array([0.05 + 0.1 * k / n, -0.05, 0.12]))
        rows.append({"video_id": "s/A", "frame_idx": k, "t_ns": t, "state": "tracked",
                     **{c: float(v[0]) for c, v in se3.pose_columns("tcp", T[None]).items()}})
        widths.append({"video_id": "s/A", "frame_idx": k, "t_ns": t, "gripper_width": 0.05, "width_state": "measured"})
    videos = [{"video_id": "s/A", "file_name": "A.MP4", "role": "demo", "status": "ok", "error": None,
               "pair_id": None, "gripper_side": None}]
    return pa.Table.from_pylist(videos), pa.Table.from_pylist(rows), pa.Table.from_pylist(widths)


def test_feasible_in_front_of_the_default_base_and_not_from_far_away(tmp_path: Path) -> None:
    videos, traj, widths = _scene()
    out = filter_scene("s", tmp_path, videos, traj, widths)
    (ep,) = out["episodes"].to_pylist()
    assert ep["valid"] and ep["feasible_ur5e"] and ep["feasible_franka"]
    assert ep["infeasible_reason_ur5e"] is None and ep["infeasible_step_franka"] is None
    feas = out["feasibility"].to_pylist()
    assert {(f["robot"], f["robot_idx"], f["feasible"]) for f in feas} == {("ur5e", 0, True), ("franka", 0, True)}
    assert all(0 < f["peak_joint_speed_fraction"] <= 0.9 for f in feas)
    xyz, yaw = default_placement("ur5e").xyz_yaw()
    assert (feas[0]["base_x"], feas[0]["base_y"], feas[0]["base_yaw_deg"]) == pytest.approx((xyz[0], xyz[1], yaw))
    # The same demo with the UR5e's base 1.5 m away (robots.yaml): out of reach from the first step.
    (tmp_path / "robots.yaml").write_text("ur5e:\n  - {xyz: [0.0, -1.6, 0.0], yaw_deg: 90}\n")
    out = filter_scene("s", tmp_path, videos, traj, widths, FilterConfig(robots=("ur5e",)))
    (ep,) = out["episodes"].to_pylist()
    assert ep["feasible_ur5e"] is False and ep["infeasible_step_ur5e"] == 0
    assert "reach" in ep["infeasible_reason_ur5e"] and "feasible_franka" not in ep
    (f,) = out["feasibility"].to_pylist()
    assert (f["base_x"], f["base_y"], f["base_yaw_deg"]) == pytest.approx((0.0, -1.6, 90.0)) and f["step_idx"] == 0


def test_invalid_episodes_are_not_checked(tmp_path: Path) -> None:
    videos, traj, widths = _scene(20)  # 0.6 s: too short
    out = filter_scene("s", tmp_path, videos, traj, widths)
    (ep,) = out["episodes"].to_pylist()
    assert not ep["valid"] and ep["feasible_ur5e"] is None and out["feasibility"].num_rows == 0


def test_robots_yaml_errors_name_the_file(tmp_path: Path) -> None:
    (tmp_path / "robots.yaml").write_text("ur5e: [{xyz: [0, 1]}]\n")
    with pytest.raises(ValueError, match=r"robots\.yaml: ur5e\[0\]: xyz must be 3 finite numbers"):
        load_placements(tmp_path, ("ur5e",), 1)
    (tmp_path / "robots.yaml").write_text("ur5e: [{xyz: [0, 1, 0]}]\n")
    with pytest.raises(ValueError, match="needs one base per arm"):
        load_placements(tmp_path, ("ur5e",), 2)
    (tmp_path / "robots.yaml").write_text("speed: 0.5\nfranka: [{xyz: [0.1, -0.5, 0.0], yaw_deg: 90}]\n")
    places, speed = load_placements(tmp_path, ("ur5e", "franka"), 1)
    xyz, yaw = places[("franka", 0)].xyz_yaw()
    assert speed == 0.5 and xyz == pytest.approx((0.1, -0.5, 0.0)) and yaw == pytest.approx(90.0)
    assert places[("ur5e", 0)] == default_placement("ur5e")
    with pytest.raises(ValueError, match="unknown robot"):
        FilterConfig(robots=("kuka",))

"""Latency calibration recovers the simulated arm's hidden latencies; the latency file round-trips."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from deploy.latency import CalibrationConfig, LatencyCalibration, calibrate_latency, estimate_lag
from deploy.sim_arm import SimArm, SimArmConfig, SimLatencies


@pytest.mark.parametrize(("robot", "lat"), [
    ("ur5e", SimLatencies(arm_s=0.1, gripper_s=0.09, camera_s=0.135, proprio_s=0.004, seed=0)),
    ("franka", SimLatencies(arm_s=0.12, gripper_s=0.07, camera_s=0.12, proprio_s=0.002, seed=5)),
])
def test_calibration_recovers_the_simulated_latencies(robot: str, lat: SimLatencies, tmp_path: Path) -> None:
    arm = SimArm(SimArmConfig(robot=robot), lat)
    arm.connect()
    cal = calibrate_latency(arm, config=CalibrationConfig(duration_s=3.0))
    for key in ("arm_s", "gripper_s", "camera_s", "proprio_s"):
        assert abs(getattr(cal, key) - getattr(lat, key)) < 0.005, (key, getattr(cal, key), getattr(lat, key))
    assert abs(cal.arm_s - lat.arm_s) < 0.001 and abs(cal.gripper_s - lat.gripper_s) < 0.001
    assert cal.details["xcorr_peak_arm"] > 0.99 and arm.stop_reason is None
    back = LatencyCalibration.read(cal.write(tmp_path / "latency.json"))
    assert back == cal


def test_estimate_lag_is_subsample() -> None:
    t = np.arange(0, 4, 0.001)
    lags = np.arange(0, 0.3, 0.001)
    true = 0.0834
    measured = np.sin(2 * np.pi * (t - true)) + 0.01 * np.random.default_rng(0).standard_normal(len(t))
    lag, peak = estimate_lag(lags, np.sin(2 * np.pi * (t[None] - lags[:, None])), measured)
    assert abs(lag - true) < 2e-4 and peak > 0.99


def test_latency_file_errors_say_what_is_wrong(tmp_path: Path) -> None:
    p = tmp_path / "latency.json"
    p.write_text(json.dumps({"robot": "ur5e", "arm_s": 0.1}))
    with pytest.raises(ValueError, match="lacks"):
        LatencyCalibration.read(p)
    with pytest.raises(ValueError, match="camera_s"):
        LatencyCalibration(robot="ur5e", arm_s=0.1, gripper_s=0.1, camera_s=float("nan"), proprio_s=0.0)


def test_cli_writes_the_latency_file(tmp_path: Path) -> None:
    import typer

    from deploy.cli import calibrate_latency_command

    app = typer.Typer()
    app.command()(calibrate_latency_command)
    out = tmp_path / "lat.json"
    res = CliRunner().invoke(app, ["--robot", "ur5e", "--out", str(out), "--duration", "2.0"])
    assert res.exit_code == 0, res.output
    cal = LatencyCalibration.read(out)
    assert abs(cal.arm_s - SimLatencies().arm_s) < 0.005 and "wrote" in res.output

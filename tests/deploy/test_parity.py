"""Train/deploy parity: the observation a deployed learned policy builds for a robot in the state of a training
sample equals that sample as :class:`umi_ops.policy.data.PolicyDataset` builds it from the same frames and poses,
and the sample's action, turned back into world poses the way the deployment does, is the demonstration's future,
at the demonstration's own times: the deployment's step spacing and horizon are the checkpoint's (its dataset's
fps and ``down_sample_steps``), in the controller, ``run_evaluation``, ``umi deploy`` and ``evaluate_policy``.

Two tiny datasets built from MP4s (:func:`test_learned._build`): one gripper with the mirror swap on at 10 steps/s,
images stored as JPEG (the default), trained with ``down_sample_steps`` 2 (steps 0.2 s apart); two grippers without
the swap at 20 steps/s (0.05 s), images stored losslessly. The
deployed observation is what the latency-matched controller would hand the policy: the raw source frames at the
sample's frame indices, the steps' TCP poses and widths, capture times ``obs_dt`` apart, and the episode start
fixed by the policy's first call at the episode's first step.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import av
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
import typer

from deploy import cli, evaluation
from deploy.arm import ArmState, CameraFrame
from deploy.controller import ActionChunk, LatencyMatchedController, Observation, RobotObs, interpolate_states
from deploy.evaluation import PolicyRunner, RolloutConfig, controller_config, run_evaluation
from deploy.latency import LatencyCalibration, default_latency_path
from deploy.learned import LearnedPolicy, LearnedRunner
from tests.deploy.test_learned import SOURCE, _build, _train
from tests.fixtures.deploy_fakes import calibration
from umi_ops import se3
from umi_ops.policy.checkpoint import read_checkpoint_config
from umi_ops.policy.data import PolicyDataConfig, PolicyDataset

pytestmark = pytest.mark.usefixtures("torch_one_thread")


@dataclass(frozen=True)
class Spec:
    n_robots: int
    fps: int
    mirror_swap: bool
    down_sample_steps: int
    image_codec: Literal["jpeg", "blosc", "none"]


SPECS = {"one_swap_s2_jpeg": Spec(1, 10, True, 2, "jpeg"), "two_plain_20hz": Spec(2, 20, False, 1, "blosc")}


@dataclass
class Case:
    spec: Spec
    checkpoint: Path
    dataset: Path
    steps: pa.Table
    videos: pa.Table


@pytest.fixture(scope="module", params=list(SPECS))
def case(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Case:
    spec = SPECS[request.param]
    root = tmp_path_factory.mktemp(f"parity_{request.param}")
    ds, steps, videos = _build(root, "par", spec.n_robots, fps=spec.fps, mirror_swap=spec.mirror_swap,
                               image_codec=spec.image_codec)
    ckpt = _train(ds, root / "checkpoints" / "par_ckpt", 1, spec.down_sample_steps)
    return Case(spec, ckpt, ds, steps, videos)


def _training_dataset(ckpt: Path) -> PolicyDataset:
    """The samples as training drew them: the data settings the trainer recorded in the checkpoint."""
    d: dict[str, Any] = read_checkpoint_config(ckpt)["data"]
    cfg = PolicyDataConfig(obs_horizon=d["obs_horizon"], action_horizon=d["action_horizon"],
                           down_sample_steps=d["down_sample_steps"], action_repr=d["action_repr"],
                           camera_keys=tuple(d["camera_keys"]), include_wrt_start=d["include_wrt_start"],
                           action_padding=d["action_padding"])
    return PolicyDataset(d["dataset"], cfg)


class Demo:
    """The demonstrations as a robot would have lived them: per replay-buffer step and robot the steps-table
    row (TCP pose, width, frame), and the raw source frames, decoded independently of the dataset code."""

    def __init__(self, case: Case) -> None:
        eps = pq.read_table(case.dataset / "episodes.parquet").to_pylist()
        offset = {e["episode_id"]: int(e["from_index"]) for e in eps}
        self.rows: dict[tuple[int, int], dict[str, Any]] = {}
        for row in case.steps.to_pylist():
            self.rows[(offset[row["episode_id"]] + int(row["step_idx"]), int(row["robot_idx"]))] = row
        self.frames: dict[str, list[np.ndarray]] = {}
        for v in case.videos.to_pylist():
            with av.open(v["path"]) as c:
                self.frames[v["video_id"]] = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
        self.n_robots = case.spec.n_robots

    def pose(self, step: int, robot: int) -> np.ndarray:
        row = self.rows[(step, robot)]
        return se3.poses_from_columns("tcp", {c: np.array([row[c]]) for c in se3.pose_column_names("tcp")})[0]

    def width(self, step: int, robot: int) -> float:
        return float(self.rows[(step, robot)]["gripper_width"])

    def t(self, step: int) -> float:
        return int(self.rows[(step, 0)]["t_ns"]) * 1e-9

    def observation(self, steps: np.ndarray, obs_dt: float, t_now: float) -> Observation:
        """What the controller hands the policy when the robot went through ``steps`` (oldest first), the newest
        captured at ``t_now``: raw frames, capture times ``obs_dt`` apart, the poses and widths at them."""
        t_cap = t_now - obs_dt * np.arange(len(steps))[::-1]
        robots = []
        for r in range(self.n_robots):
            rows = [self.rows[(int(s), r)] for s in steps]
            frames = tuple(CameraFrame(frame_idx=int(row["frame_idx"]), t_receive=float(t) + 0.1,
                                       image=self.frames[row["video_id"]][int(row["frame_idx"])])
                           for row, t in zip(rows, t_cap, strict=True))
            robots.append(RobotObs(frames=frames, t_capture=t_cap,
                                   T_world_tcp=np.stack([self.pose(int(s), r) for s in steps]),
                                   gripper_width=np.array([self.width(int(s), r) for s in steps])))
        return Observation(t=float(t_cap[-1]), t_read=float(t_cap[-1]) + 0.12, robots=tuple(robots))


def test_deployed_observation_is_the_training_sample(case: Case) -> None:
    spec = case.spec
    runner = LearnedRunner(case.checkpoint, num_inference_steps=1)
    ds = _training_dataset(case.checkpoint)
    demo = Demo(case)
    assert runner.n_robots == spec.n_robots and runner.mirror_swap == spec.mirror_swap
    assert runner.wrist_size == SOURCE and ds.image_hw == runner.image_hw
    assert runner.obs_dt == pytest.approx(spec.down_sample_steps / spec.fps)

    starts = [0, *ds.episode_ends[:-1].tolist()]
    ends = ds.episode_ends.tolist()
    picks = [0, 1, 5, starts[1], starts[1] + 4, len(ds) - 1]
    # sample index -> its episode's first sample; the deployment's episode starts there
    first = {i: max(s for s in starts if s <= i) for i in picks}
    checked_padding = checked_history = False
    n_spacings = 0
    for idx in picks:
        obs_i, act_i = ds.step_indices(idx)
        s0 = first[idx]
        # a sample's steps are ``down_sample_steps`` apart, clipped into its episode; the runner's obs_dt (and
        # policy_dt) is the dataset's time between two unclipped ones
        e_end = ends[starts.index(s0)]
        cur, st = int(obs_i[-1]), spec.down_sample_steps
        for seq, ks in ((obs_i, np.arange(1 - len(obs_i), 1)), (act_i, np.arange(len(act_i)))):
            raw = cur + st * ks
            assert np.array_equal(seq, np.clip(raw, s0, e_end - 1))
            inside = (raw[:-1] >= s0) & (raw[1:] < e_end)
            dt = np.diff([demo.t(int(s)) for s in seq])[inside]
            assert np.allclose(dt, runner.obs_dt, rtol=1e-9)
            n_spacings += len(dt)
        checked_padding |= bool(obs_i[0] == obs_i[-1])
        checked_history |= bool(obs_i[0] < obs_i[-1])

        # the episode starts: the policy's first call, at the episode's first step (history padded)
        policy = LearnedPolicy(runner, torch.Generator().manual_seed(0))
        first_obs = demo.observation(ds.step_indices(s0)[0], runner.obs_dt, 20.0)
        policy(first_obs)
        assert policy.T_world_start is not None
        np.testing.assert_allclose(policy.T_world_start, [demo.pose(s0, r) for r in range(spec.n_robots)], atol=1e-12)

        n_later = idx - s0  # the robot got to this sample's step that many steps later
        obs = demo.observation(obs_i, runner.obs_dt, 20.0 + n_later * runner.obs_dt)
        inp = policy.model_input(obs)
        sample = ds[idx]
        assert inp["images"].dtype == sample["images"].dtype == torch.uint8
        assert tuple(inp["images"].shape) == (1, *sample["images"].shape)
        for c in range(sample["images"].shape[0]):
            for k in range(sample["images"].shape[1]):
                same = torch.equal(inp["images"][0, c, k], sample["images"][c, k])
                assert same, f"sample {idx}, camera {c}, observation step {k}: the deployed image differs"
        assert inp["lowdim"].dtype == torch.float32 and tuple(inp["lowdim"].shape) == (1, *sample["lowdim"].shape)
        np.testing.assert_allclose(inp["lowdim"][0].numpy(), sample["lowdim"].numpy(), atol=1e-6, rtol=0,
                                   err_msg=f"sample {idx}: lowdim")

        # the action side: the sample's action, as the deployment turns it into world targets, is the demo's future
        chunk = ActionChunk.from_policy_action(sample["action"].numpy().astype(np.float64), obs, runner.action_repr)
        assert chunk.T_world_tcp.shape == (spec.n_robots, runner.action_horizon, 4, 4)
        for r in range(spec.n_robots):
            want = np.stack([demo.pose(int(s), r) for s in act_i])
            np.testing.assert_allclose(chunk.T_world_tcp[r], want, atol=1e-6, rtol=0, err_msg=f"sample {idx}, robot {r}")
            np.testing.assert_allclose(chunk.width[r], [demo.width(int(s), r) for s in act_i], atol=1e-6, rtol=0)
    assert checked_padding and checked_history and n_spacings > 10


# ------------------------------------------------------------------------------------------ through the controller

class DemoRobot:
    """One arm and its wrist camera going through steps ``s0 ..`` of the demo, step ``g`` at
    ``t0 + (t_ns[g] - t_ns[s0])``, still at the first step before (and at the last after); proprioception at
    500 Hz and camera frames at every step's time, received ``lat.proprio_s`` / ``lat.camera_s`` later."""

    robot = "ur5e"

    def __init__(self, demo: Demo, r: int, s0: int, end: int, t0: float, clock: list[float],
                 lat: LatencyCalibration) -> None:
        self.c, self.lat = clock, lat
        steps = range(s0, end)
        self.knots = t0 + np.array([demo.t(g) - demo.t(s0) for g in steps])
        self.T = np.stack([demo.pose(g, r) for g in steps])
        self.w = np.array([demo.width(g, r) for g in steps])
        dt = float(self.knots[1] - self.knots[0])
        self.frames = [CameraFrame(frame_idx=j, t_receive=t0 + j * dt + lat.camera_s,
                                   image=demo.frames[row["video_id"]][int(row["frame_idx"])])
                       for j in range(-10, len(steps))
                       for row in [demo.rows[(s0 + min(max(j, 0), len(steps) - 1), r)]]]
        self.poses: list[tuple[np.ndarray, np.ndarray]] = []
        self.widths: list[tuple[np.ndarray, np.ndarray]] = []

    def time_of(self, g_minus_s0: int) -> float:
        return float(self.knots[g_minus_s0])

    def _state(self, k: int) -> ArmState:
        t = k / 500.0
        T, w = interpolate_states(np.array([t]), self.knots, self.T, self.w)
        return ArmState(q=np.zeros(6), T_world_tcp=T[0], T_world_base=np.eye(4), gripper_width=float(w[0]),
                        t_receive=t + self.lat.proprio_s)

    def clock(self) -> float:
        return self.c[0]

    def read_state(self) -> ArmState:
        return self._state(int(np.floor((self.c[0] - self.lat.proprio_s) * 500.0 + 1e-9)))

    def state_history(self, window_s: float) -> list[ArmState]:
        k1 = int(np.floor((self.c[0] - self.lat.proprio_s) * 500.0 + 1e-9))
        return [self._state(k) for k in range(k1 - int(window_s * 500.0), k1 + 1)]

    def read_camera(self) -> CameraFrame | None:
        got = [f for f in self.frames if f.t_receive <= self.c[0]]
        return got[-1] if got else None

    def recent_frames(self, n: int) -> list[CameraFrame]:
        return [f for f in self.frames if f.t_receive <= self.c[0]][-n:]

    def schedule_waypoints(self, T_world_tcp: np.ndarray, t: np.ndarray) -> int:
        self.poses.append((np.array(T_world_tcp), np.array(t)))
        return len(t)

    def schedule_gripper(self, width: np.ndarray, t: np.ndarray) -> int:
        self.widths.append((np.array(width), np.array(t)))
        return len(t)

    def stop(self, reason: str) -> None:
        raise AssertionError(f"the controller stopped the arm: {reason}")


def _rollout(n_robots: int, **kw: Any) -> RolloutConfig:
    return RolloutConfig(task="cup_arrangement" if n_robots == 1 else "box_lift", **kw)


def test_controller_observes_the_sample_and_times_its_action(case: Case) -> None:
    """The controller, configured for the runner as every rollout is (:func:`controller_config`), observing an
    arm that replays the demo: its observation is the training sample, and the sample's action goes to the arm
    as the demo's own poses at the demo's own times (steps ``down_sample_steps / fps`` apart)."""
    spec = case.spec
    runner = LearnedRunner(case.checkpoint, num_inference_steps=1)
    ds = _training_dataset(case.checkpoint)
    demo = Demo(case)
    lat = calibration()
    cfg = controller_config(_rollout(spec.n_robots, speed=1.0), runner)
    assert cfg.policy_dt == cfg.obs_dt == pytest.approx(spec.down_sample_steps / spec.fps) and cfg.speed == 1.0
    starts = [0, *ds.episode_ends[:-1].tolist()]
    for e, (s0, end) in enumerate(zip(starts, ds.episode_ends.tolist(), strict=True)):
        clock = [0.0]
        t0 = 30.0 + 100.0 * e
        robots = [DemoRobot(demo, r, s0, end, t0, clock, lat) for r in range(spec.n_robots)]
        ctl = LatencyMatchedController(robots, robots, [lat] * spec.n_robots, cfg)
        policy = LearnedPolicy(runner, torch.Generator().manual_seed(0))
        for idx in (s0, s0 + 1, s0 + 5, end - 3):
            obs_i, act_i = ds.step_indices(idx)
            cur = int(obs_i[-1])
            clock[0] = robots[0].time_of(cur - s0) + lat.camera_s + 1e-4  # the frame of step cur just came in
            obs = ctl.get_obs()
            assert obs.t == pytest.approx(robots[0].time_of(cur - s0), abs=1e-9)
            if idx == s0:
                policy(obs)  # the episode's first inference fixes its start pose
            inp = policy.model_input(obs)
            sample = ds[idx]
            assert torch.equal(inp["images"][0], sample["images"]), f"sample {idx}: images"
            np.testing.assert_allclose(inp["lowdim"][0].numpy(), sample["lowdim"].numpy(), atol=1e-6, rtol=0,
                                       err_msg=f"sample {idx}: lowdim")

            chunk = ActionChunk.from_policy_action(sample["action"].numpy().astype(np.float64), obs, runner.action_repr)
            reports = ctl.act(chunk, obs)
            assert not [ev for ev in ctl.events if ev.action != "dropped"]
            raw = cur + spec.down_sample_steps * np.arange(len(act_i))  # unclipped action steps
            for r, (robot, rep) in enumerate(zip(robots, reports, strict=True)):
                T, t_send = robot.poses[-1]
                kept = np.arange(len(act_i))[len(act_i) - len(t_send):]  # the steps already past were dropped
                assert len(kept) >= 2 and np.array_equal(t_send, rep.pose_times)
                np.testing.assert_allclose(T, [demo.pose(int(act_i[k]), r) for k in kept], atol=1e-6, rtol=0)
                inside = raw[kept] < end
                want_t = [robot.time_of(int(g) - s0) for g in raw[kept][inside]]
                np.testing.assert_allclose(t_send[inside] + lat.arm_s, want_t, atol=1e-9, rtol=0,
                                           err_msg=f"sample {idx}, robot {r}: pose target times")
                w, tw = robot.widths[-1]
                kept_w = np.arange(len(act_i))[len(act_i) - len(tw):]
                np.testing.assert_allclose(w, [demo.width(int(act_i[k]), r) for k in kept_w], atol=1e-6, rtol=0)
                inside_w = raw[kept_w] < end
                np.testing.assert_allclose(tw[inside_w] + lat.gripper_s,
                                           [robot.time_of(int(g) - s0) for g in raw[kept_w][inside_w]], atol=1e-9)


# ----------------------------------------------------------------------------------- timing of the rollout paths

def test_rollout_timing_is_the_checkpoints(case: Case) -> None:
    spec = case.spec
    runner = LearnedRunner(case.checkpoint)
    dt = spec.down_sample_steps / spec.fps
    assert runner.policy_dt == pytest.approx(dt) and runner.obs_dt == runner.policy_dt
    assert (runner.action_horizon, runner.steps_per_inference) == (8, 6)  # the checkpoint's Ta, n_action_steps
    assert runner.steps_for(_rollout(spec.n_robots)) == 6
    assert runner.steps_for(_rollout(spec.n_robots, steps_per_inference=8)) == 8
    cfg = _rollout(spec.n_robots, speed=0.5)
    ctl_cfg = controller_config(cfg, runner)
    assert (ctl_cfg.policy_dt, ctl_cfg.obs_dt, ctl_cfg.speed) == (pytest.approx(dt), pytest.approx(dt), 0.5)
    # more steps per inference than the checkpoint predicts is an error, before any episode runs
    too_many = _rollout(spec.n_robots, steps_per_inference=9)
    with pytest.raises(ValueError, match=r"steps_per_inference 9 must be in 1\.\.8"):
        runner.steps_for(too_many)
    with pytest.raises(ValueError, match=r"steps_per_inference 9 must be in 1\.\.8"):
        run_evaluation(too_many, 1, [calibration()] * spec.n_robots, runner)
    # the scripted runner keeps its own timing
    scripted = evaluation.ScriptedRunner()
    assert (scripted.policy_dt, scripted.action_horizon, scripted.steps_for(cfg)) == (0.1, 16, 6)


def test_setup_episode_spaces_chunks_by_the_checkpoints_dt(case: Case) -> None:
    runner = LearnedRunner(case.checkpoint)
    n = case.spec.n_robots
    world, ctl = evaluation.setup_episode(_rollout(n, speed=1.0), 0, [calibration()] * n, runner)
    try:
        assert ctl.config.policy_dt == ctl.config.obs_dt == pytest.approx(runner.policy_dt)
        world.sleep(0.6)  # the camera has frames from obs_dt before its newest one
        obs = ctl.get_obs()
        for r in obs.robots:
            assert np.diff(r.t_capture) == pytest.approx(runner.obs_dt, abs=0.02)  # nearest 60 Hz frames
        T = np.repeat(obs.T_world_current[:, None], runner.action_horizon, axis=1)
        chunk = ActionChunk(T_world_tcp=T, width=np.full((n, runner.action_horizon), 0.05))
        for rep in ctl.act(chunk, obs):
            assert rep.rejected is None and len(rep.pose_times) >= 2
            np.testing.assert_allclose(np.diff(rep.pose_times), runner.policy_dt, atol=1e-9)
    finally:
        world.close()


def test_episodes_start_with_the_demonstrations_finger_width(case: Case) -> None:
    """The first wrist image shows the fingers where the demos' first frames do: the task's start width (not the
    gripper fully open), or a given start's own (a replayed demo's first width)."""
    runner = LearnedRunner(case.checkpoint)
    n = case.spec.n_robots
    cfg = _rollout(n, speed=1.0)
    task = cfg.task_def
    for start, want in ((None, [task.start_width(i) for i in range(n)]), ("given", [0.061 + 0.004 * i for i in range(n)])):
        given = None
        if start is not None:
            world, _ = evaluation.setup_episode(cfg, 0, [calibration()] * n, runner)
            objects = world.object_poses()
            world.close()
            given = evaluation.EpisodeStart(objects=objects, start_widths=tuple(want))
        world, ctl = evaluation.setup_episode(cfg, 0, [calibration()] * n, runner, start=given)
        try:
            world.sleep(0.3)
            obs = ctl.get_obs()
            assert [r.gripper_width[-1] for r in obs.robots] == pytest.approx(want, abs=1e-6)
        finally:
            world.close()
    assert task.start_width(0) < 0.08  # the demos start with the fingers part closed


def _capture(monkeypatch: pytest.MonkeyPatch) -> list[tuple[RolloutConfig, PolicyRunner]]:
    """Replace run_evaluation by a recorder of what it is given (no episode runs)."""
    calls: list[tuple[RolloutConfig, PolicyRunner]] = []

    def fake(cfg: RolloutConfig, episodes: int, calibrations: list[LatencyCalibration], runner: PolicyRunner,
             **kw: Any) -> list[evaluation.EpisodeResult]:
        calls.append((cfg, runner))
        return [evaluation._error_result(cfg, 0, runner, RuntimeError("not run"))]

    monkeypatch.setattr(evaluation, "run_evaluation", fake)
    monkeypatch.setattr("deploy.pictures.joint_velocity_plot", lambda *a, **k: Path("plot.png"))
    return calls


def test_cli_and_evaluate_policy_use_the_checkpoints_timing(case: Case, tmp_path: Path,
                                                              monkeypatch: pytest.MonkeyPatch,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    spec = case.spec
    task = _rollout(spec.n_robots).task
    dt = spec.down_sample_steps / spec.fps
    lat_file = calibration().write(default_latency_path("ur5e", tmp_path))
    calls = _capture(monkeypatch)

    def deploy(steps: int | None) -> None:
        cli.deploy_command(policy=str(case.checkpoint), robot="ur5e", task=task, episodes=1,
                           no_latency_matching=False, speed=None, out=None, latency=lat_file, seed=0, videos=0,
                           steps_per_inference=steps, inference_s=0.0, base_move=None, root=tmp_path, start_sim=False)

    deploy(None)
    deploy(3)
    evaluation.evaluate_policy(str(case.checkpoint), ["ur5e"], task, 1, tmp_path / "eval", root=tmp_path, videos=0)
    assert len(calls) == 3
    for (cfg, runner), steps in zip(calls, (6, 3, 6), strict=True):
        assert isinstance(runner, LearnedRunner) and runner.checkpoint_dir == case.checkpoint
        assert runner.steps_for(cfg) == steps
        ctl_cfg = controller_config(cfg, runner)
        assert ctl_cfg.policy_dt == ctl_cfg.obs_dt == pytest.approx(dt)
    # more steps than the checkpoint predicts: a clear error, exit 2, nothing run
    with pytest.raises(typer.Exit) as exc:
        deploy(9)
    assert exc.value.exit_code == 2 and len(calls) == 3
    assert "steps_per_inference 9 must be in 1..8" in capsys.readouterr().err


def test_deploy_and_evaluate_treat_a_missing_latency_file_alike(case: Case, tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    """``umi deploy`` and ``evaluate_policy`` (the policy_evaluation asset, ``umi evaluate``) are one code path: with
    no latency file in the data root both have the simulated arm measured (latency_for, calibrate_missing); an
    explicit ``--latency`` that does not exist is an error naming it, and nothing runs."""
    task = _rollout(case.spec.n_robots).task
    calls = _capture(monkeypatch)
    seen: list[tuple[str, Path, bool]] = []

    def measured(robot: str, root: Path, calibrate_missing: bool = True, log_fn: Any = None) -> LatencyCalibration:
        seen.append((robot, Path(root), calibrate_missing))
        return calibration()

    monkeypatch.setattr(evaluation, "latency_for", measured)

    def deploy(latency: Path | None) -> None:
        cli.deploy_command(policy=str(case.checkpoint), robot="ur5e", task=task, episodes=1,
                           no_latency_matching=False, speed=None, out=None, latency=latency, seed=0, videos=0,
                           steps_per_inference=None, inference_s=0.0, base_move=None, root=tmp_path, start_sim=False)

    deploy(None)
    evaluation.evaluate_policy(str(case.checkpoint), ["ur5e"], task, 1, None, root=tmp_path, videos=0)
    assert seen == [("ur5e", tmp_path, True)] * 2 and len(calls) == 2
    with pytest.raises(typer.Exit) as exc:
        deploy(tmp_path / "nope.json")
    assert exc.value.exit_code == 2 and len(calls) == 2
    assert "nope.json: no such latency file" in capsys.readouterr().err

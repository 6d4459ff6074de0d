"""Closed-loop evaluation: seeded episodes of a task on simulated arms through the latency-matched controller.

One episode: a :class:`deploy.sim_world.SimWorld` with the task's objects at a seeded initial state, the
arm(s) put at the task's start pose, then UMI's loop: observe, infer, send (every ``steps_per_inference``
policy steps), with an optional simulated inference time between observing and sending. After the policy
is done (its plan, or the task's time limit) the world settles and the task's check says success.
Rows of :data:`RESULT_COLUMNS` go to ``results.parquet``; optional rollout videos (third-person view beside
the wrist fisheye) and the joint velocities for the plots.
"""

from __future__ import annotations

import logging
import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, cast

import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from deploy.controller import ControllerConfig, LatencyMatchedController, Observation, Policy, SafetyStop
from deploy.latency import LatencyCalibration
from deploy.scripted import ScriptedPolicy
from deploy.sim_arm import SimArmConfig, SimLatencies
from deploy.sim_world import SimWorld
from deploy.tasks import DeployTask, get_deploy_task
from umi_ops import se3
from umi_ops.kinematics.feasibility import RobotPlacement

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]

RESULT_COLUMNS = ("episode", "robot", "task", "policy", "latency_matching", "speed", "success", "objects_total",
                  "objects_success", "seed", "detail", "stop_reason", "safety_events", "duration_s")


@dataclass(frozen=True)
class RolloutConfig:
    """One evaluation run (every episode shares it but its seed).

    policy: "scripted" or a checkpoint directory. speed: execution speed factor (None: the task's).
    steps_per_inference: policy steps executed between inferences (None: the runner's,
    :attr:`PolicyRunner.steps_per_inference`; at most its action horizon). The spacing of the steps and the
    horizon are the runner's (:attr:`PolicyRunner.policy_dt`, :attr:`PolicyRunner.action_horizon`, a checkpoint's
    own), not the rollout's. inference_s: simulated seconds
    between observing and sending (the inference time a real loop spends). base_move: (time from the
    episode start in s, dx, dy in m) moves the true robot base unannounced. anchor: the scripted policy's
    "each" (relative, re-perceived) or "first" (absolute-like) table anchor.
    """

    task: str = "cup_arrangement"
    robot: str = "ur5e"
    policy: str = "scripted"
    latency_matching: bool = True
    speed: float | None = None
    steps_per_inference: int | None = None
    inference_s: float = 0.0
    control_hz: float = 500.0
    latencies: SimLatencies = field(default_factory=SimLatencies)
    base_move: tuple[float, float, float] | None = None
    anchor: Literal["each", "first"] = "each"
    seed: int = 0
    scene_seed: int | None = None  # the simulated room (None: the policy's, PolicyRunner.scene_seed, else seed)
    wrist_size: tuple[int, int] = (320, 240)
    video_fps: float = 10.0
    settle_s: float = 1.0
    backend: str = "sim"  # "sim" (SimWorld) or "franky:HOST[:PORT]" (deploy.franky_backend, robot "franka")

    def __post_init__(self) -> None:
        get_deploy_task(self.task)
        if self.backend != "sim" and not self.backend.startswith("franky:"):
            raise ValueError(f"backend must be 'sim' or 'franky:HOST[:PORT]', got {self.backend!r}")
        if self.steps_per_inference is not None and self.steps_per_inference < 1:
            raise ValueError(f"steps_per_inference must be >= 1 (or None: the policy's), got {self.steps_per_inference}")
        if self.speed is not None and not (math.isfinite(self.speed) and self.speed > 0):
            raise ValueError(f"speed must be > 0, got {self.speed}")
        if self.inference_s < 0:
            raise ValueError(f"inference_s must be >= 0, got {self.inference_s}")

    @property
    def task_def(self) -> DeployTask:
        return get_deploy_task(self.task)

    @property
    def run_speed(self) -> float:
        return self.speed if self.speed is not None else self.task_def.speed


@dataclass
class EpisodeResult:
    row: dict[str, Any]
    t: FloatArray  # (N,) s, every control tick
    qd: FloatArray  # (N, n_joints) rad/s, arm 0
    qd_max: FloatArray  # (n_joints,) rad/s limits
    events: list[tuple[float, str]]


@dataclass(frozen=True)
class EpisodeStart:
    """A given start of an episode instead of the task's seeded draw (the open-loop replay of a recorded demo,
    :mod:`deploy.replay`): the objects' world poses, per arm the TCP start pose, the finger width and the base
    placement (None: the task's), and the task time (at speed 1) the episode may take (None: the task's
    ``max_duration_s``)."""

    objects: dict[str, FloatArray]
    start_poses: tuple[FloatArray, ...] | None = None
    placements: tuple[RobotPlacement, ...] | None = None
    max_duration_s: float | None = None
    start_widths: tuple[float, ...] | None = None


class PolicyRunner(ABC):
    """What an episode needs of a policy: a fresh per-episode callable and how long to run it, and its timing:
    ``policy_dt`` seconds (at speed 1) between the steps of its action chunks and between its observation
    steps, ``action_horizon`` steps per chunk, ``steps_per_inference`` executed between inferences unless the
    rollout says otherwise. A learned runner takes them from its checkpoint."""

    name: str
    needs_images: bool
    obs_horizon: int
    policy_dt: float = 0.1
    action_horizon: int = 16
    steps_per_inference: int = 6
    wrist_size: tuple[int, int] | None = None  # (width, height) the policy's images come from; None: the config's
    scene_seed: int | None = None  # the simulated room the policy was taught in (None: the run's seed)

    @property
    def obs_dt(self) -> float:
        """Seconds between observation steps: the action steps' spacing, as the training samples have them."""
        return self.policy_dt

    def steps_for(self, cfg: RolloutConfig) -> int:
        """Policy steps executed between inferences in rollout ``cfg``: its ``steps_per_inference``, else the
        runner's; ValueError when that is more than the runner's action horizon."""
        n = cfg.steps_per_inference if cfg.steps_per_inference is not None else self.steps_per_inference
        if not 1 <= n <= self.action_horizon:
            raise ValueError(f"{self.name}: steps_per_inference {n} must be in 1..{self.action_horizon}, the policy's "
                             "action horizon (steps per predicted chunk)")
        return n

    @abstractmethod
    def make(self, task: DeployTask, world: SimWorld, cfg: RolloutConfig) -> tuple[Policy, Callable[[], float]]:
        """(policy, duration_s()) for one episode; duration_s is read after each inference."""


class ScriptedRunner(PolicyRunner):
    name = "scripted"
    needs_images = False
    obs_horizon = 2

    def make(self, task: DeployTask, world: SimWorld, cfg: RolloutConfig) -> tuple[Policy, Callable[[], float]]:
        p = ScriptedPolicy(task, world.T_cam_tcp, self.policy_dt, self.action_horizon, cfg.run_speed, anchor=cfg.anchor)
        return p, lambda: p.duration_s


def controller_config(cfg: RolloutConfig, runner: PolicyRunner) -> ControllerConfig:
    """The controller settings of an episode of ``runner`` in rollout ``cfg``: the runner's step spacing and
    observation steps, the rollout's speed and latency matching, the task's safety limits."""
    return ControllerConfig(policy_dt=runner.policy_dt, speed=cfg.run_speed, obs_horizon=runner.obs_horizon,
                            obs_dt=runner.obs_dt, latency_matching=cfg.latency_matching, safety=cfg.task_def.safety)


def world_seed(cfg: RolloutConfig, runner: PolicyRunner) -> int:
    """The seed of the simulated room: the config's ``scene_seed``, else the room the policy was taught in
    (a learned policy's demonstrations), else the run's ``seed``."""
    if cfg.scene_seed is not None:
        return cfg.scene_seed
    return runner.scene_seed if runner.scene_seed is not None else cfg.seed


def episode_seed(seed: int, episode: int) -> int:
    return int(np.random.SeedSequence([seed, episode]).generate_state(1)[0])


def setup_episode(cfg: RolloutConfig, episode: int, calibrations: list[LatencyCalibration], runner: PolicyRunner,
                  render: bool = False, start: EpisodeStart | None = None) -> tuple[SimWorld, LatencyMatchedController]:
    """The episode's world (objects at their seeded initial state, arms at the start pose, or what ``start``
    gives) and its controller."""
    task = cfg.task_def
    s = episode_seed(cfg.seed, episode)
    rng = np.random.default_rng(s)
    if cfg.backend != "sim":
        if start is not None:
            raise ValueError(f"a given episode start runs on the simulated arms only, not on {cfg.backend}")
        return _franky_setup(cfg, task, rng, calibrations, runner)
    placements = start.placements if start is not None else None
    poses = start.start_poses if start is not None else None
    widths = start.start_widths if start is not None else None
    for what, given in (("start poses", poses), ("placements", placements), ("start widths", widths)):
        if given is not None and len(given) != task.n_arms:
            raise ValueError(f"{task.name} has {task.n_arms} arm(s), the episode start gives {len(given)} {what}")
    arm_cfgs = [SimArmConfig(robot=cfg.robot, control_hz=cfg.control_hz,
                             placement=placements[i] if placements is not None else task.placement(cfg.robot, i),
                             gripper_init=float(np.clip(widths[i] if widths is not None else task.start_width(i),
                                                        0.0, SimArmConfig.gripper_max_width)))
                for i in range(task.n_arms)]
    lats = [replace(cfg.latencies, seed=s + i) for i in range(task.n_arms)]
    wrist = runner.wrist_size or cfg.wrist_size
    world = SimWorld(task.sim_task, task.grippables, arm_cfgs, lats, seed=world_seed(cfg, runner),
                     wrist_size=wrist if (runner.needs_images or render) else None)
    try:
        for i, arm in enumerate(world.arms):
            arm.teleport(poses[i] if poses is not None else task.start_pose(i))
        world.reset(start.objects if start is not None else task.sample_objects(rng))
    except Exception:
        world.close()
        raise
    ctl = LatencyMatchedController(world.arms, world.arms, calibrations, controller_config(cfg, runner))
    return world, ctl


def _franky_setup(cfg: RolloutConfig, task: DeployTask, rng: np.random.Generator,
                  calibrations: list[LatencyCalibration], runner: PolicyRunner
                  ) -> tuple[SimWorld, LatencyMatchedController]:
    """The episode on a franky arm: the same seeded objects, the arm moved to the start pose through franky."""
    from deploy.franky_backend import franky_episode

    if task.n_arms != 1 or cfg.robot != "franka" or cfg.base_move is not None:
        raise ValueError(f"the franky backend runs one-arm tasks on robot 'franka' without base moves, got "
                         f"{task.name} ({task.n_arms} arms) on {cfg.robot!r}, base_move={cfg.base_move}")
    world = franky_episode(cfg.backend, task, task.sample_objects(rng))
    ctl = LatencyMatchedController(world.arms, world.cameras, calibrations, controller_config(cfg, runner))
    # FrankyWorld has the part of SimWorld that run_episode and the tasks' success checks use
    return cast(SimWorld, world), ctl


def run_episode(cfg: RolloutConfig, episode: int, calibrations: list[LatencyCalibration], runner: PolicyRunner,
                video: Path | None = None, start: EpisodeStart | None = None) -> EpisodeResult:
    """Run episode ``episode`` (seeded from ``cfg.seed``, or from the given ``start``) and check it."""
    task = cfg.task_def
    s = episode_seed(cfg.seed, episode)
    speed = cfg.run_speed
    steps = runner.steps_for(cfg)  # a bad value raises before the world is built
    world, ctl = setup_episode(cfg, episode, calibrations, runner, render=video is not None, start=start)
    try:
        policy, duration = runner.make(task, world, cfg)
        writer = _VideoWriter(video, cfg.video_fps) if video is not None else None
        world.sleep(0.3)  # the first frames arrive
        t_start = world.clock()
        max_s = task.max_duration_s if start is None or start.max_duration_s is None else start.max_duration_s
        t_limit = t_start + max_s / speed
        cycle = steps * runner.policy_dt / speed
        next_infer, next_frame = t_start, t_start
        moved = cfg.base_move is None
        stop_reason = ""
        t_first: float | None = None
        while True:
            now = world.clock()
            if writer is not None and now >= next_frame - 1e-9:
                writer.add(world)
                next_frame += 1.0 / cfg.video_fps
            if not moved and cfg.base_move is not None and now - t_start >= cfg.base_move[0]:
                world.move_base(0, se3.translation(cfg.base_move[1], cfg.base_move[2], 0.0))
                moved = True
            if now >= next_infer - 1e-9:
                try:
                    obs: Observation = ctl.get_obs()
                except SafetyStop as e:
                    stop_reason = str(e)
                    break
                t_first = obs.t if t_first is None else t_first
                chunk = policy(obs)
                if cfg.inference_s > 0:
                    world.sleep(cfg.inference_s)
                ctl.act(chunk, obs)
                if ctl.stop_reason is not None:
                    stop_reason = ctl.stop_reason
                    break
                next_infer = now + cycle
                if obs.t - t_first > duration() + 0.3 or now > t_limit:
                    break
            dt = min(next_infer, next_frame if writer is not None else math.inf) - world.clock()
            world.sleep(max(dt, world.dt))
        t_settle = world.clock() + cfg.settle_s
        while world.clock() < t_settle:
            if writer is not None:
                writer.add(world)
            world.sleep(1.0 / cfg.video_fps)
        outcome = task.evaluate(world)
        if writer is not None:
            writer.close()
        t, _, _, q = world.arms[0].truth()
        qd = np.diff(q, axis=0) * cfg.control_hz
        row = {
            "episode": episode, "robot": cfg.robot, "task": cfg.task, "policy": runner.name,
            "latency_matching": cfg.latency_matching, "speed": speed, "success": outcome.success,
            "objects_total": outcome.objects_total, "objects_success": outcome.objects_success, "seed": s,
            "detail": outcome.detail, "stop_reason": stop_reason,
            "safety_events": len([e for e in ctl.events if e.action != "dropped"]),
            "duration_s": float(world.clock() - t_start),
        }
        return EpisodeResult(row=row, t=t[1:] - t_start, qd=qd, qd_max=np.array(world.arms[0].spec.v_max),
                             events=list(world.events))
    finally:
        world.close()


def _error_result(cfg: RolloutConfig, episode: int, runner: PolicyRunner, exc: Exception) -> EpisodeResult:
    row = {"episode": episode, "robot": cfg.robot, "task": cfg.task, "policy": runner.name,
           "latency_matching": cfg.latency_matching, "speed": cfg.run_speed, "success": False, "objects_total": 0,
           "objects_success": 0, "seed": episode_seed(cfg.seed, episode), "detail": "the episode did not run",
           "stop_reason": f"error: {type(exc).__name__}: {exc}", "safety_events": 0, "duration_s": 0.0}
    z = np.zeros(0)
    return EpisodeResult(row=row, t=z, qd=np.zeros((0, 1)), qd_max=np.ones(1), events=[])


def results_table(rows: list[dict[str, Any]]) -> pa.Table:
    schema = pa.schema([("episode", pa.int32()), ("robot", pa.string()), ("task", pa.string()),
                        ("policy", pa.string()), ("latency_matching", pa.bool_()), ("speed", pa.float64()),
                        ("success", pa.bool_()), ("objects_total", pa.int32()), ("objects_success", pa.int32()),
                        ("seed", pa.int64()), ("detail", pa.string()), ("stop_reason", pa.string()),
                        ("safety_events", pa.int32()), ("duration_s", pa.float64())])
    return pa.Table.from_pylist([{k: r[k] for k in RESULT_COLUMNS} for r in rows], schema=schema)


def success_rows(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per (robot, task, policy, latency matching, speed): success first (percent, count, episodes),
    objects (percent), then the settings (so a narrow table shows the outcome)."""
    groups: dict[tuple[Any, ...], list[dict[str, Any]]] = {}
    for r in rows:
        groups.setdefault((r["robot"], r["task"], r["policy"], r["latency_matching"], r["speed"]), []).append(r)
    out = []
    for (robot, task, policy, lm, speed), rs in groups.items():
        ot, os_ = sum(r["objects_total"] for r in rs), sum(r["objects_success"] for r in rs)
        n_ok = sum(bool(r["success"]) for r in rs)
        out.append({"robot": robot, "success_pct": round(100.0 * n_ok / len(rs), 1), "successes": n_ok,
                    "episodes": len(rs), "objects_pct": round(100.0 * os_ / max(ot, 1), 1),
                    "latency_matching": bool(lm), "speed": float(speed), "task": task, "policy": policy})
    return out


def success_table(rows: list[dict[str, Any]]) -> str:
    """A plain-text table of :func:`success_rows`."""
    head = f"{'robot':8s} {'task':16s} {'policy':22s} {'latency':8s} {'speed':>5s} {'episodes':>8s} " \
           f"{'success':>8s} {'objects':>9s}"
    lines = [head, "-" * len(head)]
    for g in success_rows(rows):
        pol = g["policy"] if len(g["policy"]) <= 22 else "..." + g["policy"][-19:]
        lines.append(f"{g['robot']:8s} {g['task']:16s} {pol:22s} {'on' if g['latency_matching'] else 'off':8s} "
                     f"{g['speed']:5.2f} {g['episodes']:8d} {g['success_pct']:7.1f}% {g['objects_pct']:8.1f}%")
    return "\n".join(lines)


class _VideoWriter:
    """H.264 MP4 of the third-person view beside the wrist fisheye (both 480 x 360)."""

    def __init__(self, path: Path, fps: float) -> None:
        import av

        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(f".{self.path.name}.part")
        self._c = av.open(str(self._tmp), mode="w", format="mp4")
        self._s = self._c.add_stream("libx264", rate=round(fps))
        self._s.width, self._s.height, self._s.pix_fmt = 960, 360, "yuv420p"
        self._s.options = {"crf": "28", "preset": "veryfast"}
        self._av = av

    def add(self, world: SimWorld) -> None:
        import cv2

        ov = cv2.resize(world.render_overview(), (480, 360))
        wr = cv2.resize(world.render_wrist(0), (480, 360))
        frame = self._av.VideoFrame.from_ndarray(np.ascontiguousarray(np.hstack([ov, wr]), dtype=np.uint8), format="rgb24")
        for p in self._s.encode(frame):
            self._c.mux(p)

    def close(self) -> None:
        for p in self._s.encode():
            self._c.mux(p)
        self._c.close()
        self._tmp.replace(self.path)


def run_evaluation(cfg: RolloutConfig, episodes: int, calibrations: list[LatencyCalibration], runner: PolicyRunner,
                   out: Path | None = None, videos: int = 1,
                   progress: Callable[[int, dict[str, Any]], None] | None = None) -> list[EpisodeResult]:
    """``episodes`` seeded episodes; with ``out``, rollout videos of the first ``videos`` under ``out/videos``.
    A ``steps_per_inference`` beyond the runner's action horizon raises ValueError before any episode runs."""
    runner.steps_for(cfg)
    results = []
    for e in range(episodes):
        video = None
        if out is not None and e < videos and cfg.backend == "sim":  # a franky arm films nothing
            lm = "matched" if cfg.latency_matching else "unmatched"
            video = Path(out) / "videos" / f"{cfg.task}_{cfg.robot}_{runner.name}_{lm}_ep{e:03d}.mp4"
        try:
            r = run_episode(cfg, e, calibrations, runner, video)
        except Exception as exc:  # one broken episode is a failed row with its reason; the rest go on
            log.exception("%s on %s, episode %d failed to run", cfg.task, cfg.robot, e)
            r = _error_result(cfg, e, runner, exc)
        results.append(r)
        if progress is not None:
            progress(e, r.row)
    return results


def latency_for(robot: str, root: str | Path | None = None, calibrate_missing: bool = True,
                log_fn: Callable[[str], None] = log.info) -> LatencyCalibration:
    """The robot's latency file ($UMI_DATA/calibration/latency_<robot>.json); with ``calibrate_missing``, a
    missing one is measured on the simulated arm first (:func:`deploy.latency.calibrate_latency`) and written."""
    from deploy.latency import calibrate_latency, default_latency_path
    from deploy.sim_arm import SimArm

    path = default_latency_path(robot, root)
    if path.exists():
        return LatencyCalibration.read(path)
    if not calibrate_missing:
        which = "franky:HOST" if robot == "franky" else robot
        raise FileNotFoundError(f"{path}: no latency file; measure the arm first with `umi calibrate-latency --robot "
                                f"{which}`")
    arm = SimArm(SimArmConfig(robot=robot), SimLatencies())
    arm.connect()
    try:
        cal = calibrate_latency(arm)
    finally:
        arm.close()
    cal.write(path)
    log_fn(f"measured the {robot} latencies (no {path} yet): arm {cal.arm_s * 1000:.1f} ms, gripper "
           f"{cal.gripper_s * 1000:.1f} ms, camera {cal.camera_s * 1000:.1f} ms -> {path}")
    return cal


def policy_runner(policy: str) -> PolicyRunner:
    """The runner of ``policy``: "scripted", or a checkpoint directory (``umi train``)."""
    if policy == "scripted":
        return ScriptedRunner()
    if not Path(policy).is_dir():
        raise ValueError(f"policy {policy!r} is neither 'scripted' nor a checkpoint directory")
    from deploy.learned import LearnedRunner

    return LearnedRunner(policy)


def evaluate_policy(policy: str, robots: list[str], task: str, episodes: int, out: Path | None,
                    root: str | Path | None = None, latency_matching: bool = True, speed: float | None = None,
                    seed: int = 0, videos: int = 1,
                    progress: Callable[[str, int, dict[str, Any]], None] | None = None, *,
                    steps_per_inference: int | None = None, inference_s: float = 0.0,
                    base_move: tuple[float, float, float] | None = None, backend: str = "sim",
                    latency_file: Path | None = None, log_fn: Callable[[str], None] = log.info) -> list[EpisodeResult]:
    """``episodes`` episodes of ``task`` per robot with one policy ("scripted" or a checkpoint directory): what
    ``umi deploy`` and the ``policy_evaluation`` asset (``umi evaluate``) both run. With ``out``, writes
    ``out/results.parquet``, the first ``videos`` rollout videos and ``out/joint_velocity_<robot>.png``.

    Latencies: ``latency_file`` when given (missing: FileNotFoundError), else the robot's file in the data root; a
    simulated arm without one is measured first (:func:`latency_for`, announced through ``log_fn``), a franky arm
    must have been measured (``umi calibrate-latency --robot franky:HOST``). Bad settings (an unknown task, more
    steps per inference than the policy predicts) raise ValueError before any episode runs."""
    from deploy.pictures import joint_velocity_plot
    from umi_ops.artifacts import write_table_atomic

    runner = policy_runner(policy)
    n_arms = get_deploy_task(task).n_arms
    if backend != "sim" and (n_arms != 1 or base_move is not None):
        raise ValueError(f"{backend} runs one-arm tasks without a base move (the arm is bolted down)")
    configs = [RolloutConfig(task=task, robot=robot, policy=policy, latency_matching=latency_matching, speed=speed,
                             steps_per_inference=steps_per_inference, inference_s=inference_s, base_move=base_move,
                             seed=seed, backend=backend) for robot in robots]
    for cfg in configs:
        runner.steps_for(cfg)
    results: list[EpisodeResult] = []
    for cfg in configs:
        if latency_file is not None:
            if not Path(latency_file).exists():
                raise FileNotFoundError(f"{latency_file}: no such latency file")
            cal = LatencyCalibration.read(Path(latency_file))
        else:
            sim = backend == "sim"
            cal = latency_for(cfg.robot if sim else "franky", root, calibrate_missing=sim, log_fn=log_fn)

        def each(e: int, row: dict[str, Any], robot: str = cfg.robot) -> None:
            if progress is not None:
                progress(robot, e, row)

        res = run_evaluation(cfg, episodes, [cal] * n_arms, runner, out=out, videos=videos, progress=each)
        if out is not None and res:
            lm = "latency matching" if latency_matching else "no latency matching"
            joint_velocity_plot([(f"{task}, {cfg.robot}, {runner.name}, {lm}, episode 0", res[0].t, res[0].qd,
                                  res[0].qd_max)], Path(out) / f"joint_velocity_{cfg.robot}.png")
        results += res
    if out is not None:
        write_table_atomic(results_table([r.row for r in results]), Path(out) / "results.parquet")
    return results

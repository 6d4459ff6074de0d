"""Open-loop replay of a scene's own demonstration episodes on a simulated robot arm (``umi replay``).

Is the data (the SLAM trajectory and the gripper widths of each episode) good enough to do the task? Each
valid episode that is kinematically feasible for the robot (``feasible_<robot>``) is executed open loop:

- data: the Parquet artifacts of the ``filtered_episodes`` asset,
  ``$UMI_DATA/artifacts/filtered_episodes/<scene>/episodes.parquet`` and ``steps.parquet``
  (:data:`umi_ops.episodes.cut.EPISODES_SCHEMA` / :data:`~umi_ops.episodes.cut.STEPS_SCHEMA` plus the
  feasibility columns), read directly rather than through the DuckDB catalog, whose ``episodes`` and
  ``steps`` views are these same files; ``umi run SCENE`` makes them;
- task: the virtual session's manifest ``sessions/<scene>/ground_truth/session.json`` (``task``), mapped to
  the deploy task of that name (:func:`deploy.tasks.get_deploy_task`), whose own check says success. Only a
  virtual session records the objects' true poses: a real one cannot be replayed;
- initial objects: their true poses at the episode's first step, from
  ``sessions/<scene>/ground_truth/<video stem>.parquet`` at that step's ``frame_idx``;
- robot bases: where the feasibility check put them (:func:`umi_ops.episodes.stage.load_placements`:
  ``sessions/<scene>/robots.yaml`` or the default placement);
- the arm is put at the episode's first TCP pose, the world reset to the initial objects, and
  :class:`ReplayPolicy` returns, at each inference, the next ``horizon`` steps of the recorded trajectory
  from the plan time ``tau = (obs.t - t0) * speed`` (steps at 10 Hz, pose and width interpolated), as
  ``T_world_robot_start @ inv(T_demo_step0) @ T_demo(tau)``: relative to the robot's start pose. They go
  through the latency-matched controller with the robot's latency file, in
  :func:`deploy.evaluation.run_episode` (given an :class:`deploy.evaluation.EpisodeStart`).

Rows of :data:`REPLAY_COLUMNS`; an episode that fails to run is a failed row with the error.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from numpy.typing import NDArray

from deploy.controller import ActionChunk, Observation, interpolate_states
from deploy.evaluation import EpisodeStart, PolicyRunner, RolloutConfig, latency_for, run_episode
from deploy.sim_world import SimWorld
from deploy.tasks import DeployTask, get_deploy_task
from umi_ops import se3
from umi_ops.artifacts import artifact_path, data_root
from umi_ops.names import FILTERED_EPISODES

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]

ASSET = FILTERED_EPISODES
REPLAY_COLUMNS = ("scene", "episode_id", "robot", "speed", "success", "detail", "stop_reason", "safety_events",
                  "duration_s", "n_steps")
REPLAY_SCHEMA = pa.schema([("scene", pa.string()), ("episode_id", pa.string()), ("robot", pa.string()),
                           ("speed", pa.float64()), ("success", pa.bool_()), ("detail", pa.string()),
                           ("stop_reason", pa.string()), ("safety_events", pa.int32()), ("duration_s", pa.float64()),
                           ("n_steps", pa.int32())])


class ReplayError(ValueError):
    """A replay that cannot start (missing data, a real session, an unknown episode); the message says why."""


@dataclass(frozen=True)
class DemoEpisode:
    """One recorded episode: per arm (robot_idx) the TCP poses (world = table tag frame) and widths at its steps.

    t: (N,) s since the first step; T_world_tcp: (n_arms, N, 4, 4); width: (n_arms, N) m; video_ids and
    frame_idx: per arm, the video and the frame of the first step."""

    episode_id: str
    t: FloatArray
    T_world_tcp: FloatArray
    width: FloatArray
    video_ids: tuple[str, ...]
    frame_idx: tuple[int, ...]

    @property
    def n_steps(self) -> int:
        return len(self.t)

    @property
    def duration_s(self) -> float:
        return float(self.t[-1])


def demo_episode(steps: pa.Table, episode_id: str) -> DemoEpisode:
    """The episode's steps (a ``steps`` table, :data:`umi_ops.episodes.cut.STEPS_SCHEMA`) as arrays."""
    rows = steps.filter(pc.equal(steps["episode_id"], episode_id)).sort_by([("robot_idx", "ascending"),
                                                                           ("step_idx", "ascending")])
    if rows.num_rows == 0:
        raise ReplayError(f"episode {episode_id!r} has no steps")
    robot_idx = rows["robot_idx"].to_numpy()
    arms = sorted({int(r) for r in robot_idx})
    if arms != list(range(len(arms))):
        raise ReplayError(f"episode {episode_id!r}: steps of robot_idx {arms}, expected 0..{len(arms) - 1}")
    cols = {c: rows[c].to_numpy().astype(np.float64) for c in se3.pose_column_names("tcp")}
    T_all = se3.poses_from_columns("tcp", cols)
    width_all = rows["gripper_width"].to_numpy().astype(np.float64)
    t_ns = rows["t_ns"].to_numpy()
    step_idx = rows["step_idx"].to_numpy()
    frame = rows["frame_idx"].to_numpy()
    video = rows["video_id"].to_pylist()
    masks = [robot_idx == i for i in arms]
    if len({int(m.sum()) for m in masks}) != 1 or any(not np.array_equal(step_idx[m], step_idx[masks[0]])
                                                      for m in masks):
        raise ReplayError(f"episode {episode_id!r}: the arms' steps differ")
    m0 = masks[0]
    t = (t_ns[m0] - t_ns[m0][0]) * 1e-9
    if len(t) < 2 or np.any(np.diff(t) <= 0):
        raise ReplayError(f"episode {episode_id!r}: needs at least 2 steps at increasing times, got {len(t)}")
    first = [int(np.flatnonzero(m)[0]) for m in masks]
    return DemoEpisode(episode_id=episode_id, t=t, T_world_tcp=np.stack([T_all[m] for m in masks]),
                       width=np.stack([width_all[m] for m in masks]), video_ids=tuple(str(video[k]) for k in first),
                       frame_idx=tuple(int(frame[k]) for k in first))


def ground_truth_path(scene_dir: Path, video_id: str) -> Path:
    """``sessions/<scene>/ground_truth/<video stem>.parquet`` of a video id (``scene/stem`` or ``scene/file``)."""
    return Path(scene_dir) / "ground_truth" / f"{Path(video_id.split('/', 1)[-1]).stem}.parquet"


def initial_objects(scene_dir: Path, video_id: str, frame_idx: int, object_names: Sequence[str]
                    ) -> dict[str, FloatArray]:
    """The objects' true world poses at frame ``frame_idx`` of the video, from the session's ground truth."""
    path = ground_truth_path(scene_dir, video_id)
    if not path.is_file():
        raise ReplayError(f"{path} does not exist: no ground truth of video {video_id}")
    names = [c for n in object_names for c in se3.pose_column_names(n)]
    have = set(pq.read_schema(path).names)
    missing = [c for c in ["frame_idx", *names] if c not in have]
    if missing:
        raise ReplayError(f"{path}: no column(s) {', '.join(missing)} (the task's objects: {', '.join(object_names)})")
    gt = pq.read_table(path, columns=["frame_idx", *names])
    hit = np.flatnonzero(gt["frame_idx"].to_numpy() == frame_idx)
    if len(hit) == 0:
        raise ReplayError(f"{path}: no frame {frame_idx}")
    row = {c: gt[c].to_numpy()[hit[:1]].astype(np.float64) for c in names}
    out = {n: se3.poses_from_columns(n, row)[0] for n in object_names}
    bad = [n for n, T in out.items() if not np.all(np.isfinite(T))]
    if bad:
        raise ReplayError(f"{path}: no pose of {', '.join(bad)} at frame {frame_idx}")
    return out


def session_task(scene_dir: Path) -> DeployTask:
    """The deploy task of a virtual session (its manifest's ``task``); a real session is a :class:`ReplayError`."""
    manifest = Path(scene_dir) / "ground_truth" / "session.json"
    if not manifest.is_file():
        raise ReplayError(f"{Path(scene_dir).name}: no {manifest}, so not a virtual session: replay needs the "
                          "recorded object poses of a virtual session (umi synth) to set up the objects")
    try:
        name = json.loads(manifest.read_text()).get("task")
    except (json.JSONDecodeError, AttributeError) as e:
        raise ReplayError(f"{manifest}: not a session manifest ({e})") from None
    if not name:
        raise ReplayError(f"{manifest}: names no task")
    try:
        return get_deploy_task(str(name))
    except ValueError as e:
        raise ReplayError(f"{manifest}: task {name!r}: {e}") from None


def load_filtered_episodes(root: Path, scene: str) -> tuple[pa.Table, pa.Table]:
    """The scene's ``episodes`` and ``steps`` tables from the ``filtered_episodes`` artifacts."""
    out = []
    for table in ("episodes", "steps"):
        path = artifact_path(root, ASSET, scene, table)
        if not path.is_file():
            raise ReplayError(f"{path} does not exist: make the scene's episodes first with `umi run {scene}`")
        out.append(pq.read_table(path))
    return out[0], out[1]


class ReplayPolicy:
    """Follows a recorded episode open loop: at each call the next ``horizon`` steps from the plan time
    ``(obs.t - t0) * speed``, ``policy_dt`` plan seconds apart, each arm's as
    ``T_world_start @ inv(T_demo_step0) @ T_demo(tau)`` (``T_world_start``: the arm's pose at the first call)."""

    def __init__(self, demo: DemoEpisode, policy_dt: float = 0.1, horizon: int = 16, speed: float = 1.0) -> None:
        self.demo, self.policy_dt, self.horizon, self.speed = demo, policy_dt, horizon, speed
        self._t0: float | None = None
        self._offsets: list[FloatArray] = []

    @property
    def duration_s(self) -> float:
        """Controller seconds the episode takes."""
        return self.demo.duration_s / self.speed

    def __call__(self, obs: Observation) -> ActionChunk:
        d = self.demo
        if len(obs.robots) != len(d.T_world_tcp):
            raise ValueError(f"episode {d.episode_id} has {len(d.T_world_tcp)} arm(s), the observation "
                             f"{len(obs.robots)}")
        if self._t0 is None:
            self._t0 = obs.t
            self._offsets = [T @ se3.inv(d.T_world_tcp[i, 0]) for i, T in enumerate(obs.T_world_current)]
        tau = (obs.t - self._t0) * self.speed + self.policy_dt * np.arange(self.horizon, dtype=np.float64)
        Ts, ws = [], []
        for i, off in enumerate(self._offsets):
            T, w = interpolate_states(tau, d.t, d.T_world_tcp[i], d.width[i])
            Ts.append(off @ T)
            ws.append(w)
        return ActionChunk(T_world_tcp=np.stack(Ts), width=np.stack(ws))


class ReplayRunner(PolicyRunner):
    """The :class:`PolicyRunner` of one recorded episode: chunks of ``action_horizon`` steps ``policy_dt`` apart
    (the episodes' own 10 Hz), ``steps_per_inference`` of them executed between inferences, as UMI's policy."""

    name = "replay"
    needs_images = False
    obs_horizon = 2
    policy_dt = 0.1
    action_horizon = 16
    steps_per_inference = 6

    def __init__(self, demo: DemoEpisode) -> None:
        self.demo = demo

    def make(self, task: DeployTask, world: SimWorld, cfg: RolloutConfig) -> tuple[ReplayPolicy, Callable[[], float]]:
        p = ReplayPolicy(self.demo, self.policy_dt, self.action_horizon, cfg.run_speed)
        return p, lambda: p.duration_s


def replay_episode(cfg: RolloutConfig, index: int, demo: DemoEpisode, objects: dict[str, FloatArray],
                   placements: Sequence[Any], calibrations: Sequence[Any], scene: str = "") -> dict[str, Any]:
    """Replay one episode (``index`` seeds the simulated latencies' jitter); a row of :data:`REPLAY_COLUMNS`."""
    task = cfg.task_def
    if len(demo.T_world_tcp) != task.n_arms:
        raise ReplayError(f"episode {demo.episode_id} has {len(demo.T_world_tcp)} gripper(s), task {task.name} "
                          f"{task.n_arms} arm(s)")
    start = EpisodeStart(objects=objects, start_poses=tuple(demo.T_world_tcp[:, 0]), placements=tuple(placements),
                         max_duration_s=demo.duration_s + 1.0, start_widths=tuple(float(w) for w in demo.width[:, 0]))
    res = run_episode(cfg, index, list(calibrations), ReplayRunner(demo), start=start)
    r = res.row
    return {"scene": scene, "episode_id": demo.episode_id, "robot": cfg.robot, "speed": r["speed"],
            "success": bool(r["success"]), "detail": r["detail"], "stop_reason": r["stop_reason"],
            "safety_events": int(r["safety_events"]), "duration_s": float(r["duration_s"]), "n_steps": demo.n_steps}


@dataclass
class ReplayReport:
    """rows: one per replayed episode; skipped: (episode id, why) of the selected episodes not run;
    n_infeasible: how many of those the robot cannot follow."""

    scene: str
    robot: str
    task: str
    speed: float
    rows: list[dict[str, Any]] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)
    n_infeasible: int = 0

    @property
    def n_success(self) -> int:
        return sum(bool(r["success"]) for r in self.rows)

    def summary(self) -> str:
        n = len(self.rows)
        pct = 100.0 * self.n_success / n if n else 0.0
        return f"{self.robot}: {self.n_success}/{n} feasible episodes succeeded ({pct:.1f} %)"


def select_episodes(episodes: pa.Table, robot: str, episode_ids: Sequence[str] | None = None
                    ) -> tuple[list[str], list[tuple[str, str]], int]:
    """(episode ids to run, (id, why) of those not run, how many of them are infeasible for ``robot``):
    every valid episode feasible for ``robot``, or of ``episode_ids``."""
    col = f"feasible_{robot}"
    if col not in episodes.column_names:
        raise ReplayError(f"the episodes were not checked for robot {robot!r} (no column {col}); add it to the "
                          f"filtered_episodes robots and run `umi run SCENE` again")
    rows = episodes.to_pylist()
    by_id = {r["episode_id"]: r for r in rows}
    if episode_ids:
        unknown = [e for e in episode_ids if e not in by_id]
        if unknown:
            raise ReplayError(f"unknown episode(s) {', '.join(unknown)}; the scene has "
                              f"{', '.join(sorted(by_id)) or 'none'}")
        chosen = [by_id[e] for e in dict.fromkeys(episode_ids)]
    else:
        chosen = [r for r in rows if r["valid"]]
    run, skipped, n_inf = [], [], 0
    for r in chosen:
        if not r["valid"]:
            skipped.append((r["episode_id"], f"not valid: {r['reject_reason']}"))
        elif not r[col]:
            n_inf += 1
            why = r.get(f"infeasible_reason_{robot}") or "not feasible"
            step = r.get(f"infeasible_step_{robot}")
            skipped.append((r["episode_id"], f"infeasible for {robot}" + (f" at step {step}" if step is not None else "")
                            + f": {why}"))
        else:
            run.append(str(r["episode_id"]))
    return run, skipped, n_inf


def replay_scene(scene: str, robot: str, root: str | Path | None = None, speed: float | None = None,
                 episode_ids: Sequence[str] | None = None,
                 progress: Callable[[int, int, dict[str, Any]], None] | None = None,
                 on_plan: Callable[[ReplayReport, int], None] | None = None,
                 log_fn: Callable[[str], None] = log.info) -> ReplayReport:
    """Replay ``scene``'s valid episodes feasible for ``robot`` (or ``episode_ids``) open loop, each checked by
    the session's task. ``on_plan(report, n_to_run)`` is called before the first episode runs,
    ``progress(done, total, row)`` after each."""
    from umi_ops.episodes.stage import load_placements
    from umi_ops.kinematics.robots import ROBOT_NAMES

    if robot not in ROBOT_NAMES:
        raise ReplayError(f"unknown robot {robot!r}; known: {', '.join(ROBOT_NAMES)}")
    r = data_root(root)
    scene_dir = r / "sessions" / scene
    if not scene_dir.is_dir():
        raise ReplayError(f"{scene_dir} does not exist")
    task = session_task(scene_dir)
    episodes, steps = load_filtered_episodes(r, scene)
    run, skipped, n_inf = select_episodes(episodes, robot, episode_ids)
    placements, _ = load_placements(scene_dir, [robot], task.n_arms)
    place = [placements[(robot, i)] for i in range(task.n_arms)]
    cfg = RolloutConfig(task=task.name, robot=robot, policy="replay", speed=speed)
    report = ReplayReport(scene=scene, robot=robot, task=task.name, speed=cfg.run_speed, skipped=skipped,
                          n_infeasible=n_inf)
    if on_plan is not None:
        on_plan(report, len(run))
    if not run:
        return report
    cal = latency_for(robot, r, log_fn=log_fn)
    for k, eid in enumerate(run):
        n_steps = 0
        try:
            demo = demo_episode(steps, eid)
            n_steps = demo.n_steps
            objects = initial_objects(scene_dir, demo.video_ids[0], demo.frame_idx[0], task.sim_task.object_names)
            row = replay_episode(cfg, k, demo, objects, place, [cal] * task.n_arms, scene=scene)
        except Exception as exc:  # one broken episode is a failed row with its reason; the rest go on
            log.exception("replay of %s on %s failed to run", eid, robot)
            row = {"scene": scene, "episode_id": eid, "robot": robot, "speed": cfg.run_speed, "success": False,
                   "detail": "the episode did not run", "stop_reason": f"error: {type(exc).__name__}: {exc}",
                   "safety_events": 0, "duration_s": 0.0, "n_steps": n_steps}
        report.rows.append(row)
        if progress is not None:
            progress(k + 1, len(run), row)
    return report


def replay_table(rows: Sequence[dict[str, Any]]) -> pa.Table:
    """``results.parquet``: one row per replayed episode, :data:`REPLAY_COLUMNS`."""
    return pa.Table.from_pylist([{k: r[k] for k in REPLAY_COLUMNS} for r in rows], schema=REPLAY_SCHEMA)


def format_report(report: ReplayReport) -> str:
    """Per episode its id, success and reason, the episodes not run, then the summary line."""
    rows = report.rows
    w = max([len("episode"), *(len(r["episode_id"]) for r in rows), *(len(e) for e, _ in report.skipped)])
    head = f"{'episode':{w}s}  {'success':7s}  reason"
    lines = [f"{report.scene}: {report.task} replayed open loop on {report.robot} at {report.speed:g}x speed", head,
             "-" * len(head)]
    for r in rows:
        why = r["detail"] + (f" (stopped: {r['stop_reason']})" if r["stop_reason"] else "")
        lines.append(f"{r['episode_id']:{w}s}  {'yes' if r['success'] else 'no':7s}  {why}")
    for eid, why in report.skipped:
        lines.append(f"{eid:{w}s}  {'not run':7s}  {why}")
    if report.n_infeasible:
        lines.append(f"{report.n_infeasible} infeasible episode(s) for {report.robot} not run")
    lines.append(report.summary())
    return "\n".join(lines)


__all__ = ["REPLAY_COLUMNS", "DemoEpisode", "ReplayError", "ReplayPolicy", "ReplayReport", "ReplayRunner",
           "demo_episode", "format_report", "initial_objects", "load_filtered_episodes", "replay_episode",
           "replay_scene", "replay_table", "select_episodes", "session_task"]

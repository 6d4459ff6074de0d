"""Synthesize a whole virtual UMI session: the MP4s a person would copy off the cameras,
plus the ground truth beside them (docs/DESIGN.md sections 3 and 6).

Layout written under ``<data_root>/sessions/<scene>/``::

    raw_videos/GH01xxxx.MP4          per camera: mapping, gripper calibration, demos
    camera_intrinsics.json           UMI's JSON layout (the virtual lens)
    masks/mask_mirror.png, ...       the mirror and lens regions, UMI's mask layout
    ground_truth/<stem>.parquet      per video: frame poses, width, object poses (and ``unusable``)
    ground_truth/<stem>_imu.parquet  per video: true IMU samples and biases
    ground_truth/session.json        cameras, roles, clock offsets, task facts per demo

The session is assembled in ``<data_root>/tmp/`` and renamed into place when complete, so
an interrupted run leaves no half-written scene (and every MP4 is itself written under a
temporary name and renamed).
"""

from __future__ import annotations

import atexit
import json
import os
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from umi_ops import se3
from umi_ops.artifacts import write_table_atomic, write_text_atomic
from umi_ops.camera.fisheye import UMI_HERO9_2_7K, FisheyeIntrinsics
from umi_ops.config import GripperGeometry, TagConfig, UmiHardware
from umi_ops.sim.gripper import GripperModel
from umi_ops.sim.imu import ImuNoise, simulate_imu
from umi_ops.sim.motion import (
    DenseTrajectory,
    Keyframe,
    append_excursion,
    cam_to_tcp,
    keyframe_motion,
    spline_motion,
)
from umi_ops.sim.shutter import HERO9_READOUT_S
from umi_ops.sim.tasks import DemoPlan, get_task
from umi_ops.sim.tasks.base import Task

ROLES = ("mapping", "gripper_calibration", "demo")
_ROLE_CODE = {"mapping": 1, "gripper_calibration": 2, "demo": 3}
# Where a reach-out demo goes (world, m): above the far edge of the table, over 1.2 m from a robot
# standing at the demonstrator's side.
REACH_OUT_TARGET = np.array([0.0, 0.75, 0.40])


#: ``umi synth --camera``: the settings each virtual camera records with. ``default`` is the small, fast
#: camera every test and ``make demo`` use; ``hero9`` is a UMI user's GoPro HERO9 + Max Lens Mod at its
#: recording mode (2.7K 4:3, 59.94 fps, ~60 Mbit/s H.264, rolling shutter), rendered at half resolution
#: and warped per row (:mod:`umi_ops.sim.shutter`).
CAMERAS: dict[str, dict[str, Any]] = {
    "default": {"width": 640, "height": 480, "fps": Fraction(30000, 1001)},
    "hero9": {"width": 2704, "height": 2028, "fps": Fraction(60000, 1001), "bitrate": 60_000_000,
              "readout_s": HERO9_READOUT_S, "render_scale": 0.5},
}


def camera_settings(name: str) -> dict[str, Any]:
    """The :data:`CAMERAS` entry ``name`` (a copy); :class:`SynthError` naming the choices otherwise."""
    if name not in CAMERAS:
        raise SynthError(f"--camera must be one of {', '.join(CAMERAS)}, got {name!r}")
    return dict(CAMERAS[name])


class SynthError(RuntimeError):
    """A synthesis request that cannot be carried out (bad option, unwritable folder, existing scene)."""


@dataclass(frozen=True)
class SynthConfig:
    task: str = "cup_arrangement"
    scene: str = "demo_cup"
    demos: int = 8
    seed: int = 0
    grippers: int = 1
    data_root: Path = Path("umi_data")
    width: int = 640
    height: int = 480
    fps: Fraction = Fraction(30000, 1001)
    fov_deg: float = 155.0
    mirrors: bool = True
    mapping_s: float = 20.0
    calibration_cycles: int = 6
    crf: int = 18
    # Video bitrate in bit/s (None: constant quality ``crf``); the hero9 camera writes GoPro's ~60 Mbit/s.
    bitrate: int | None = None
    # Rolling shutter: seconds the sensor takes to read its rows top to bottom (0: a global shutter).
    readout_s: float = 0.0
    # Render at this fraction of the output resolution, then warp (rolling shutter) and resize up.
    render_scale: float = 1.0
    # Split recordings longer than this (s) into chapter files GH01nnnn, GH02nnnn, ... as a GoPro does at
    # 4 GB (0: never).
    chapter_s: float = 0.0
    exposure_s: float = 1 / 120  # shutter time; fast motion is blurred over it (0: no motion blur)
    workers: int = 2
    overwrite: bool = False
    camera_model: str = "HERO9 Black"
    # An unusable stretch (umi_ops.sim.unusable) of this many seconds in each demo of
    # ``unusable_demos`` (None: every demo); 0 = off. The true motion, ground truth and IMU go on.
    unusable_s: float = 0.0
    unusable_kind: str = "blank"  # "blank" (a blank surface fills the view) or "blur" (extreme motion blur)
    unusable_demos: tuple[int, ...] | None = None
    # Demos that end with a reach to REACH_OUT_TARGET (far end of the table, out of a robot's reach).
    reach_out_demos: tuple[int, ...] = ()
    # The tags physically on this session's grippers and table (None: UMI's, as the pipeline expects).
    # Hostile cases: a gripper built with other finger tags, a table tag of the wrong id.
    tags: TagConfig | None = None

    def __post_init__(self) -> None:
        if self.demos < 0:
            raise SynthError(f"--demos must be >= 0, got {self.demos}")
        if self.grippers not in (1, 2):
            raise SynthError(f"--grippers must be 1 or 2, got {self.grippers}")
        if self.width <= 0 or self.height <= 0 or self.width * 3 != self.height * 4:
            raise SynthError(f"resolution must be 4:3 like a GoPro's 2.7K, got {self.width}x{self.height}")
        if self.fps <= 0:
            raise SynthError(f"fps must be > 0, got {self.fps}")
        if not 60.0 <= self.fov_deg <= 200.0:
            raise SynthError(f"fov_deg must be in [60, 200], got {self.fov_deg}")
        if not self.scene or "/" in self.scene or self.scene.startswith("."):
            raise SynthError(f"scene name must be a plain folder name, got {self.scene!r}")
        if not 0 <= self.readout_s < 1 / float(self.fps):
            raise SynthError(f"readout_s must be in [0, 1/fps), got {self.readout_s}")
        if not (self.chapter_s == 0 or self.chapter_s * float(self.fps) >= 2):
            raise SynthError(f"chapter_s must be 0 (no chapters) or at least 2 frames long, got {self.chapter_s}")
        if not 0.05 <= self.render_scale <= 1.0:
            raise SynthError(f"render_scale must be in [0.05, 1], got {self.render_scale}")
        if self.bitrate is not None and self.bitrate < 100_000:
            raise SynthError(f"bitrate must be >= 100 kbit/s, got {self.bitrate}")
        if not 0 <= self.exposure_s < 1 / float(self.fps):
            raise SynthError(f"exposure_s must be in [0, 1/fps), got {self.exposure_s}")
        if self.calibration_cycles < 5 and self.calibration_cycles != 0:
            raise SynthError(f"calibration_cycles must be >= 5 (UMI's protocol), or 0 (the fingers never open), "
                             f"got {self.calibration_cycles}")
        try:
            task = get_task(self.task)
        except ValueError as e:
            raise SynthError(str(e)) from None
        if self.grippers not in task.gripper_counts:
            counts = " or ".join(str(c) for c in task.gripper_counts)
            raise SynthError(f"task {self.task!r} needs {counts} gripper(s), got --grippers {self.grippers}")
        self._check_unusable()
        bad = [d for d in self.reach_out_demos if not 0 <= d < self.demos]
        if bad:
            raise SynthError(f"--reach-out-demos must be in [0, {self.demos}) (there are {self.demos} demos), got {bad}")
        object.__setattr__(self, "reach_out_demos", tuple(sorted({int(d) for d in self.reach_out_demos})))

    def _check_unusable(self) -> None:
        from umi_ops.sim.unusable import UNUSABLE_KINDS

        if not (np.isfinite(self.unusable_s) and 0.0 <= self.unusable_s <= 5.0):
            raise SynthError(f"--unusable-s must be in [0, 5] seconds, got {self.unusable_s}")
        if self.unusable_kind not in UNUSABLE_KINDS:
            kinds = ", ".join(UNUSABLE_KINDS)
            raise SynthError(f"--unusable-kind must be one of {kinds}, got {self.unusable_kind!r}")
        if self.unusable_demos is None:
            return
        try:
            demos = tuple(int(d) for d in self.unusable_demos)
        except (TypeError, ValueError):
            raise SynthError(f"--unusable-demos must be demo indices, got {self.unusable_demos!r}") from None
        if self.unusable_s <= 0:
            raise SynthError("--unusable-demos needs --unusable-s > 0")
        bad = [d for d in demos if not 0 <= d < self.demos]
        if bad:
            raise SynthError(f"--unusable-demos must be in [0, {self.demos}) (there are {self.demos} demos), got {bad}")
        object.__setattr__(self, "unusable_demos", tuple(sorted(set(demos))))

    @property
    def intrinsics(self) -> FisheyeIntrinsics:
        """UMI's HERO9 + Max Lens Mod calibration, scaled to this resolution."""
        from dataclasses import replace

        return replace(UMI_HERO9_2_7K.scaled(self.width, self.height), fps=float(self.fps))

    @property
    def render_intrinsics(self) -> FisheyeIntrinsics:
        """The lens at the resolution frames are rendered at (``render_scale`` of the output, 4:3 kept)."""
        if self.render_scale >= 1.0:
            return self.intrinsics
        h = max(3, round(self.height * self.render_scale / 3) * 3)
        return self.intrinsics.scaled(h * 4 // 3, h)

    @property
    def warped(self) -> bool:
        """Frames go through :class:`~umi_ops.sim.shutter.RollingShutter` (a rolling shutter, or a resize up)."""
        return self.readout_s > 0 or self.render_intrinsics.width != self.width

    @property
    def face_size(self) -> int:
        """Cube-face render size: about one face pixel per fisheye pixel (at the render resolution) at the
        image centre."""
        return int(np.ceil(2.1 * self.render_intrinsics.fx / 8) * 8)


@dataclass(frozen=True)
class VideoJob:
    """One MP4 to render: camera ``camera`` records plan ``role``/``index``."""

    file_name: str
    role: str
    index: int  # demo index (0 for mapping / calibration)
    camera: int
    serial: str
    start_time_ns: int  # first frame on this camera's clock (ns since the Unix epoch)
    t0: float  # first frame's time in the rollout (s)
    n_frames: int
    pair_id: str | None = None


@dataclass
class SessionSummary:
    scene_dir: Path
    videos: list[dict[str, Any]] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def n_frames(self) -> int:
        return sum(int(v["n_frames"]) for v in self.videos)


# ----------------------------------------------------------------------------- plans
def _rng(cfg: SynthConfig, *key: int) -> np.random.Generator:
    return np.random.default_rng([cfg.seed, *key])


def plan_for(cfg: SynthConfig, task: Task, role: str, index: int, camera: int, T_cam_tcp: np.ndarray) -> DemoPlan:
    """The deterministic plan of a recording (the same for both cameras of a bimanual demo)."""
    if role == "demo":
        plan = task.plan_demo(_rng(cfg, 3, index), index, cfg.grippers, T_cam_tcp)
        if index in cfg.reach_out_demos:
            plan.trajectories = [append_excursion(tr, REACH_OUT_TARGET + [0.1 * k, 0, 0])
                                 for k, tr in enumerate(plan.trajectories)]
            plan.info["reach_out_target"] = REACH_OUT_TARGET.tolist()
        return plan
    rng = _rng(cfg, _ROLE_CODE[role], camera)
    traj = _mapping_motion(cfg, rng, T_cam_tcp) if role == "mapping" else _calibration_motion(cfg, rng)
    trajs: list[DenseTrajectory] = [traj]
    if camera == 1:  # gripper 1 records; gripper 0 stays parked (its trajectory slot is unused)
        trajs = [_parked(traj), traj]
    return DemoPlan(trajectories=trajs, initial_objects=task.rest_poses())


def _parked(like: DenseTrajectory) -> DenseTrajectory:
    n = len(like.t)
    return DenseTrajectory(
        t=like.t, p_tcp=np.tile([0.0, 0.0, -3.0], (n, 1)), R=np.tile(np.eye(3), (n, 1, 1)), width=np.zeros(n)
    )


def _mapping_motion(cfg: SynthConfig, rng: np.random.Generator, T_cam_tcp: np.ndarray) -> DenseTrajectory:
    """A slow scan around the table from the demonstrator's side, the table tag in view most of the time."""
    n_way = 9
    az = np.linspace(-1.1, 1.1, n_way) * rng.choice([-1, 1]) + rng.normal(0, 0.05, n_way)
    radius = rng.uniform(0.45, 0.6) + 0.12 * np.sin(np.linspace(0, 2 * np.pi, n_way)) + rng.normal(0, 0.02, n_way)
    height = rng.uniform(0.3, 0.42) + 0.1 * np.cos(np.linspace(0, 3 * np.pi, n_way))
    eye = np.stack([radius * np.sin(az), 0.05 - radius * np.cos(az), height], axis=1)
    target = np.stack([rng.normal(0, 0.08, n_way), rng.normal(0.12, 0.08, n_way), np.zeros(n_way)], axis=1)
    # Two glances past the table at the room (tag out of view), as a person looks around.
    for k in (3, 6):
        target[k] = eye[k] + 2.0 * (np.array([target[k][0], 0.9, 0.25]) - eye[k])
    t_way = np.linspace(0, cfg.mapping_s, n_way)
    t_way[1:-1] += rng.uniform(-0.15, 0.15, n_way - 2) * (cfg.mapping_s / (n_way - 1))  # uneven pace
    scan = spline_motion(t_way, eye, target, width=float(rng.uniform(0.05, 0.078)), rng=rng)
    return cam_to_tcp(scan, T_cam_tcp)


def _calibration_motion(cfg: SynthConfig, rng: np.random.Generator) -> DenseTrajectory:
    """The gripper held still-ish over the table while the fingers open and close fully."""
    p = (rng.uniform(-0.05, 0.05), rng.uniform(-0.12, -0.05), rng.uniform(0.1, 0.15))
    yaw, pitch = rng.uniform(-0.2, 0.2), rng.uniform(0.5, 0.8)
    if not cfg.calibration_cycles:  # the person held the gripper up to the camera but never worked it
        return keyframe_motion([Keyframe(p, yaw, pitch, 0.0, 0.0, hold=3.0),
                                Keyframe(p, yaw, pitch, 0.0, 0.0, duration=1.0, hold=3.0)], rng)
    kf = [Keyframe(p, yaw, pitch, 0.0, 0.078, hold=0.8)]
    for _ in range(cfg.calibration_cycles):
        kf.append(Keyframe(p, yaw, pitch, 0.0, 0.0, duration=rng.uniform(0.6, 0.9),  # fully closed
                           hold=rng.uniform(0.1, 0.3)))
        kf.append(Keyframe(p, yaw, pitch, 0.0, GripperGeometry.max_width, duration=rng.uniform(0.6, 0.9),  # fully open
                           hold=rng.uniform(0.1, 0.3)))
    kf[-1] = Keyframe(p, yaw, pitch, 0.0, kf[-1].width, duration=kf[-1].duration, hold=0.8)
    return keyframe_motion(kf, rng)


# ----------------------------------------------------------------------------- schedule
def _serial(cfg: SynthConfig, camera: int) -> str:
    digits = _rng(cfg, 99, camera).integers(0, 10, 9)
    return "C3441" + "".join(str(int(d)) for d in digits)  # HERO9 Black serials start with C3441


def hardware(cfg: SynthConfig) -> UmiHardware:
    """The virtual UMI hardware of a session: UMI's, with ``cfg.tags`` on it when given."""
    return UmiHardware() if cfg.tags is None else UmiHardware(tags=cfg.tags)


def snap_to_timecode(t_ns: int, fps: Fraction) -> int:
    """The first time at or after ``t_ns`` that a frame-accurate timecode (HH:MM:SS:FF) can state."""
    ns = 1_000_000_000
    sec, frac = divmod(int(t_ns), ns)
    ff = -(-frac * fps.numerator // (ns * fps.denominator))  # ceil
    snapped = sec * ns + ff * ns * fps.denominator // fps.numerator
    if ff * fps.denominator >= fps.numerator or snapped < t_ns:  # no such frame left in this second
        return (sec + 1) * ns
    return snapped


def schedule(cfg: SynthConfig) -> list[VideoJob]:
    """Every recording of the session, in the order a person makes them, with clocks and file names."""
    task = get_task(cfg.task)
    hw = hardware(cfg)
    T_cam_tcp = hw.gripper.T_cam_tcp
    rng = _rng(cfg, 7)
    fps = float(cfg.fps)
    epoch = int(1_780_000_000 + rng.integers(0, 86_400 * 30)) * 1_000_000_000  # mid 2026, UTC
    # Cameras are synced (GoPro Labs QR): what remains is at most 1/60 s between any two.
    offsets = rng.uniform(-1 / 120, 1 / 120, cfg.grippers)
    counters = [1 + 500 * c for c in range(cfg.grippers)]
    jobs: list[VideoJob] = []
    wall = 0.0

    def add(role: str, index: int, cams: list[int], duration: float) -> None:
        nonlocal wall
        pair = f"demo{index:03d}" if role == "demo" and len(cams) > 1 else None
        for c in cams:
            t0 = float(rng.uniform(0.0, 0.25)) if len(cams) > 1 else 0.0  # the two record buttons
            wanted = epoch + round((wall + t0 + offsets[c]) * 1e9)
            start = snap_to_timecode(wanted, cfg.fps)  # a GoPro starts on a timecode frame
            t0 += (start - wanted) / 1e9
            n = int(np.floor((duration - t0 - 0.05) * fps))
            jobs.append(VideoJob(f"GH01{counters[c]:04d}.MP4", role, index, c, _serial(cfg, c), start, t0, n, pair))
            counters[c] += 1
        wall += duration + float(rng.uniform(4.0, 15.0))

    for c in range(cfg.grippers):
        for role in ("mapping", "gripper_calibration"):
            add(role, 0, [c], plan_for(cfg, task, role, 0, c, T_cam_tcp).duration)
    for d in range(cfg.demos):
        add("demo", d, list(range(cfg.grippers)), plan_for(cfg, task, "demo", d, 0, T_cam_tcp).duration)
    return jobs


def unusable_frames(cfg: SynthConfig, job: VideoJob) -> tuple[int, int] | None:
    """Frames ``[start, end)`` of ``job``'s unusable stretch (deterministic from the seed), or None.

    Raises :class:`SynthError` when a demo that should get one is too short for it.
    """
    from umi_ops.sim.unusable import UNUSABLE_MARGIN_S, unusable_span

    if cfg.unusable_s <= 0 or job.role != "demo":
        return None
    if cfg.unusable_demos is not None and job.index not in cfg.unusable_demos:
        return None
    u = float(_rng(cfg, 60, job.index, job.camera).uniform())
    span = unusable_span(job.n_frames, float(cfg.fps), cfg.unusable_s, u)
    if span is None:
        raise SynthError(
            f"demo {job.index} ({job.file_name}) is {job.n_frames / float(cfg.fps):.1f} s long: too short for a "
            f"{cfg.unusable_s} s unusable stretch {UNUSABLE_MARGIN_S:g} s away from both ends"
        )
    return span


def _obscurer(cfg: SynthConfig, job: VideoJob, world: Any, renderer: Any) -> Any:
    from umi_ops.sim.scene import finger_body_name
    from umi_ops.sim.unusable import Obscurer

    m = world.model
    bodies = [m.body(f"gripper{job.camera}").id] + [m.body(finger_body_name(job.camera, s)).id for s in (-1, 1)]
    maps = renderer.maps
    mirror = np.isin(maps.source, [i for i, v in enumerate(maps.views) if v.startswith("mirror")])
    return Obscurer(kind=cfg.unusable_kind, lens=maps.source >= 0, mirror=mirror, vignette=maps.vignette,
                    own_geoms=np.isin(m.geom_bodyid, bodies), rng=_rng(cfg, 61, job.index, job.camera))


# ----------------------------------------------------------------------------- rendering
_WORLD_CACHE: dict[tuple[Any, ...], Any] = {}


def _world_and_renderer(cfg: SynthConfig, camera: int) -> tuple[Any, Any]:
    from umi_ops.sim.render import FisheyeRenderer
    from umi_ops.sim.world import VirtualWorld

    key = (cfg.task, cfg.grippers, cfg.seed, cfg.width, cfg.height, cfg.render_scale, cfg.mirrors, cfg.fov_deg,
           cfg.tags, camera)
    if key not in _WORLD_CACHE:
        hw = hardware(cfg)
        gm = GripperModel(geometry=hw.gripper, mirrors_enabled=cfg.mirrors)
        world = VirtualWorld(get_task(cfg.task), cfg.grippers, hw.tags, gm, cfg.seed, cfg.face_size)
        renderer = FisheyeRenderer(world.model, camera, cfg.render_intrinsics, gm, cfg.face_size, np.radians(cfg.fov_deg / 2))
        atexit.register(renderer.close)  # free the GL context before the interpreter tears down
        _WORLD_CACHE[key] = (world, renderer)
    return _WORLD_CACHE[key]


def blur_subframes(traj: DenseTrajectory, frame_times: np.ndarray, exposure_s: float, focal_px: float,
                   max_sub: int = 4, px_per_sub: float = 1.5) -> np.ndarray:
    """Renders to average per frame (1 = sharp): enough that each step moves the image < ~1.5 px.

    Image motion over the exposure is estimated from the camera's rotation (focal * angle) and
    translation (focal * distance / 0.3 m, a typical depth on a table top).
    """
    if exposure_s <= 0:
        return np.ones(len(frame_times), dtype=np.int64)
    i0 = traj.index(frame_times - exposure_s / 2)
    i1 = traj.index(frame_times + exposure_s / 2)
    ang = se3.rotation_angle(traj.R[i0], traj.R[i1])
    dist = np.linalg.norm(traj.p_tcp[i1] - traj.p_tcp[i0], axis=1)
    blur_px = focal_px * (ang + dist / 0.3)
    return np.clip(np.ceil(blur_px / px_per_sub), 1, max_sub).astype(np.int64)


def ground_truth_table(states: list[Any], camera: int, start_time_ns: int, t0: float, fps: float,
                       T_cam_tcp: np.ndarray, object_names: tuple[str, ...],
                       unusable: np.ndarray | None = None) -> pa.Table:
    """Per-frame ground truth (docs/DESIGN.md section 6) of camera ``camera``'s video; ``unusable``
    (per-frame bools) adds an ``unusable`` column at the end when given."""
    n = len(states)
    T_cam = np.stack([s.T_world_cam[camera] for s in states]) if n else np.zeros((0, 4, 4))
    cols: dict[str, Any] = {
        "frame_idx": np.arange(n, dtype=np.int32),
        "t_ns": start_time_ns + np.rint(np.arange(n) / fps * 1e9).astype(np.int64),
        "t_true_s": np.array([s.t - t0 for s in states]),
    }
    cols.update(se3.pose_columns("tcp", T_cam @ T_cam_tcp))
    cols.update(se3.pose_columns("cam", T_cam))
    cols["gripper_width"] = np.array([s.width[camera] for s in states])
    for name in object_names:
        cols.update(se3.pose_columns(name, np.stack([s.objects[name] for s in states]) if n else np.zeros((0, 4, 4))))
    if unusable is not None:
        cols["unusable"] = np.asarray(unusable, dtype=bool)
    return pa.table(cols)


def render_video(cfg: SynthConfig, job: VideoJob, scene_dir: Path, progress: Any = None) -> dict[str, Any]:
    """Render one recording into ``scene_dir``: the MP4, its ground truth and its true IMU."""
    from umi_ops.sim.world import rollout

    task = get_task(cfg.task)
    hw = hardware(cfg)
    T_cam_tcp = hw.gripper.T_cam_tcp
    plan = plan_for(cfg, task, job.role, job.index, job.camera, T_cam_tcp)
    world, renderer = _world_and_renderer(cfg, job.camera)
    fps = float(cfg.fps)
    frame_times = job.t0 + np.arange(job.n_frames) / fps
    traj = plan.trajectories[job.camera]
    p_cam, R_cam = traj.camera_arrays(T_cam_tcp)
    imu = simulate_imu(traj.t, p_cam, R_cam, job.t0, job.t0 + job.n_frames / fps, ImuNoise(),
                       _rng(cfg, 50 + _ROLE_CODE[job.role], job.index, job.camera))
    t_ns = np.rint(imu.t * 1e9).astype(np.int64)
    states: list[Any] = []

    blur = blur_subframes(traj, frame_times, cfg.exposure_s, cfg.intrinsics.fx)
    span = unusable_frames(cfg, job)
    obscurer = _obscurer(cfg, job, world, renderer) if span is not None else None

    def render_frame(k: int, st: Any) -> np.ndarray:
        n_sub = int(blur[k])
        if n_sub <= 1:
            return renderer.render(world.data)  # type: ignore[no-any-return]
        # Motion blur: average renders spread over the exposure, centred on the frame time.
        ri = cfg.render_intrinsics
        acc = np.zeros((ri.height, ri.width, 3), np.float32)
        for dt in (np.arange(n_sub) + 0.5) / n_sub * cfg.exposure_s - cfg.exposure_s / 2:
            st.repose(st.t + float(dt))
            acc += renderer.render(world.data)
        st.repose(st.t)
        return (acc / n_sub + 0.5).astype(np.uint8)

    shutter = None
    if cfg.warped:
        from umi_ops.sim.motion import DENSE_RATE_HZ
        from umi_ops.sim.shutter import RollingShutter, interpolate_poses

        shutter = RollingShutter(cfg.intrinsics, cfg.render_intrinsics, cfg.readout_s, world.model,
                                 lens=renderer.maps.source >= 0)

        def pose_at(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return interpolate_poses(traj.t, p_cam, R_cam, DENSE_RATE_HZ, q)

    def frames() -> Iterator[np.ndarray]:
        from umi_ops.sim.unusable import image_motion_dir

        for k, st in enumerate(rollout(world, plan.trajectories, plan.initial_objects, plan.attachments,
                                       frame_times, T_cam_tcp)):
            states.append(st)
            img = render_frame(k, st)
            if obscurer is not None and span is not None and span[0] <= k < span[1]:
                i0, i1 = traj.index(st.t - 0.5 / fps), traj.index(st.t + 0.5 / fps)
                motion = image_motion_dir(R_cam[i0], R_cam[i1], p_cam[i0], p_cam[i1])
                img = obscurer.apply(img, renderer.render_geom_ids(world.data), motion)
            if shutter is not None:
                img = shutter.warp(img, world.data, pose_at, st.t)
            yield img

    chapters = _write_chapters(cfg, job, scene_dir, frames(), t_ns, imu.accel_meas, imu.gyro_meas, progress)
    stem = Path(job.file_name).stem
    flags = None
    if cfg.unusable_s > 0:  # the column (and the manifest entry) exist only when the option is on
        flags = np.zeros(len(states), dtype=bool)
        if span is not None:
            flags[span[0]:span[1]] = True
    gt = ground_truth_table(states, job.camera, job.start_time_ns, job.t0, fps, T_cam_tcp, task.object_names,
                            unusable=flags)
    write_table_atomic(gt, scene_dir / "ground_truth" / f"{stem}.parquet")
    imu_gt = pa.table({
        "t_ns": job.start_time_ns + t_ns,
        **{f"a{a}_true": imu.accel_true[:, i] for i, a in enumerate("xyz")},
        **{f"g{a}_true": imu.gyro_true[:, i] for i, a in enumerate("xyz")},
        **{f"a{a}_bias": imu.accel_bias[:, i] for i, a in enumerate("xyz")},
        **{f"g{a}_bias": imu.gyro_bias[:, i] for i, a in enumerate("xyz")},
    })
    write_table_atomic(imu_gt, scene_dir / "ground_truth" / f"{stem}_imu.parquet")
    result = {
        **asdict(job),
        "gripper_id": job.camera,
        "finger_tag_ids": list(hw.tags.finger_tag_ids[job.camera]),
        "duration_s": job.n_frames / fps,
        "n_imu_samples": len(t_ns),
        "task_info": plan.info if job.role == "demo" else {},
    }
    if cfg.unusable_s > 0:
        result["unusable"] = list(span) if span is not None else None  # [start_frame, end_frame)
    if len(chapters) > 1:
        result["chapters"] = chapters
    return result


def _write_chapters(cfg: SynthConfig, job: VideoJob, scene_dir: Path, frames: Iterator[np.ndarray],
                    t_ns: np.ndarray, accel: np.ndarray, gyro: np.ndarray, progress: Any) -> list[str]:
    """Write the recording as one MP4, or as chapter files of ``cfg.chapter_s`` each (GoPro's names, each
    with its own start time on a timecode frame and the IMU samples of its span); the file names."""
    from itertools import islice

    from umi_ops.gopro.writer import ImuSeries, write_gopro_mp4
    from umi_ops.ingest.videos import chapter_name, chapter_of

    fps = cfg.fps
    per = int(cfg.chapter_s * float(fps)) if cfg.chapter_s > 0 else job.n_frames
    starts = list(range(0, job.n_frames, max(per, 1)))
    c = chapter_of(job.file_name)
    names = [job.file_name] if len(starts) == 1 or c is None else [chapter_name(c[0], c[1], k + 1)
                                                                   for k in range(len(starts))]
    if c is None:
        starts = [0]
    for k, (name, a) in enumerate(zip(names, starts, strict=True)):
        b = starts[k + 1] if k + 1 < len(starts) else job.n_frames
        off = a * 1_000_000_000 * fps.denominator // fps.numerator
        end = b * 1_000_000_000 * fps.denominator // fps.numerator
        sel = (t_ns >= off) & ((t_ns < end) if k + 1 < len(starts) else np.ones(len(t_ns), bool))
        start = job.start_time_ns if k == 0 else snap_to_timecode(job.start_time_ns + off, fps)
        write_gopro_mp4(
            scene_dir / "raw_videos" / name, islice(frames, b - a), fps=fps, width=cfg.width, height=cfg.height,
            accl=ImuSeries(t_ns=t_ns[sel] - off, xyz=accel[sel]), gyro=ImuSeries(t_ns=t_ns[sel] - off, xyz=gyro[sel]),
            serial=job.serial, model=cfg.camera_model, start_time_ns=start, crf=cfg.crf,
            bitrate=cfg.bitrate, readout_s=cfg.readout_s, on_frame=progress,
        )
    return names


# Worker-process entry points (top level so they pickle under the spawn start method).
_PROGRESS_QUEUE: Any = None


def _init_worker(queue: Any) -> None:
    global _PROGRESS_QUEUE
    _PROGRESS_QUEUE = queue


def _worker(cfg: SynthConfig, job: VideoJob, scene_dir: Path) -> dict[str, Any]:
    q = _PROGRESS_QUEUE
    return render_video(cfg, job, scene_dir, progress=(lambda *_: q.put(1)) if q is not None else None)


# ----------------------------------------------------------------------------- session
def check_output(cfg: SynthConfig) -> Path:
    """The final scene folder; raise :class:`SynthError` when it exists or cannot be written."""
    root = Path(cfg.data_root)
    if root.exists() and not root.is_dir():
        raise SynthError(f"data root {root} is not a folder")
    try:
        (root / "sessions").mkdir(parents=True, exist_ok=True)
        (root / "tmp").mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=root / "tmp"):
            pass
    except OSError as e:
        raise SynthError(f"cannot write under {root}: {e.strerror or e}") from None
    final = root / "sessions" / cfg.scene
    if final.exists() and not cfg.overwrite:
        raise SynthError(f"scene folder {final} already exists (use --overwrite to replace it)")
    return final


def synthesize(
    cfg: SynthConfig,
    on_progress: Callable[[int, int], None] | None = None,
) -> SessionSummary:
    """Render the whole session; ``on_progress(done_frames, total_frames)`` is called as frames land."""
    t_start = time.perf_counter()
    final = check_output(cfg)
    jobs = schedule(cfg)
    for j in jobs:  # a demo too short for its unusable stretch fails now, not after an hour of rendering
        unusable_frames(cfg, j)
    total = sum(j.n_frames for j in jobs)
    staging = Path(tempfile.mkdtemp(prefix=f"synth-{cfg.scene}-", dir=Path(cfg.data_root) / "tmp"))
    try:
        (staging / "raw_videos").mkdir()
        results = _run_jobs(cfg, jobs, staging, total, on_progress)
        results.sort(key=lambda r: r["start_time_ns"])
        _write_side_files(cfg, staging, results)
        if final.exists():
            trash = final.with_name(f".{final.name}.old-{os.getpid()}")
            os.replace(final, trash)
            os.replace(staging, final)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.replace(staging, final)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return SessionSummary(scene_dir=final, videos=results, seconds=time.perf_counter() - t_start)


def _run_jobs(cfg: SynthConfig, jobs: list[VideoJob], staging: Path, total: int,
              on_progress: Callable[[int, int], None] | None) -> list[dict[str, Any]]:
    done = 0

    def tick(*_: object) -> None:
        nonlocal done
        done += 1
        if on_progress is not None:
            on_progress(done, total)

    if cfg.workers <= 1 or len(jobs) <= 1:
        return [render_video(cfg, j, staging, progress=tick) for j in jobs]
    import multiprocessing as mp
    import queue as queue_mod

    ctx = mp.get_context("spawn")
    manager = ctx.Manager()
    q = manager.Queue()
    results: list[dict[str, Any]] = []
    # Longest jobs first keeps both cores busy to the end.
    order = sorted(jobs, key=lambda j: -j.n_frames)
    ex = ProcessPoolExecutor(max_workers=cfg.workers, mp_context=ctx, initializer=_init_worker, initargs=(q,))
    try:
        pending = {ex.submit(_worker, cfg, j, staging) for j in order}
        while pending:
            try:
                while True:
                    q.get(timeout=0.2)
                    tick()
            except queue_mod.Empty:
                pass
            for f in [f for f in pending if f.done()]:
                pending.discard(f)
                results.append(f.result())
    except BaseException:  # a failed video or Ctrl-C: stop the other renders now
        for p in list(getattr(ex, "_processes", {}).values()):
            p.terminate()
        ex.shutdown(wait=False, cancel_futures=True)
        manager.shutdown()
        raise
    ex.shutdown()
    while not q.empty():
        q.get()
        tick()
    manager.shutdown()
    return results


def _write_side_files(cfg: SynthConfig, scene_dir: Path, videos: list[dict[str, Any]]) -> None:
    import cv2

    from umi_ops.sim.render import build_maps, region_masks

    hw = hardware(cfg)
    intr = cfg.intrinsics
    intr.save(scene_dir / "camera_intrinsics.json", extra={"virtual_camera": True, "fov_deg": cfg.fov_deg})
    gm = GripperModel(geometry=hw.gripper, mirrors_enabled=cfg.mirrors)
    maps = build_maps(intr, gm, cfg.face_size, np.radians(cfg.fov_deg / 2))
    masks = region_masks(maps)
    masks.update(gripper_masks(cfg, gm, masks["mirror"]))
    (scene_dir / "masks").mkdir(exist_ok=True)
    for name, mask in masks.items():
        cv2.imwrite(str(scene_dir / "masks" / f"mask_{name}.png"), mask)
    cameras = sorted({(v["camera"], v["serial"]) for v in videos})
    manifest = {
        "format": "umi-virtual-session/1",
        "task": cfg.task,
        "scene": cfg.scene,
        "seed": cfg.seed,
        "grippers": cfg.grippers,
        "fps": [cfg.fps.numerator, cfg.fps.denominator],
        "resolution": [cfg.width, cfg.height],
        "fov_deg": cfg.fov_deg,
        "mirrors": cfg.mirrors,
        **({"unusable_s": cfg.unusable_s, "unusable_kind": cfg.unusable_kind} if cfg.unusable_s > 0 else {}),
        "T_cam_tcp_translation": list(hw.gripper.cam_tcp_translation),
        "tags": asdict(hw.tags),
        "imu_noise": asdict(ImuNoise()),
        "cameras": [{"camera": c, "serial": s, "model": cfg.camera_model, "gripper_id": c,
                     "finger_tag_ids": list(hw.tags.finger_tag_ids[c])} for c, s in cameras],
        "videos": videos,
    }
    write_text_atomic(scene_dir / "ground_truth" / "session.json", json.dumps(manifest, indent=2, default=_json) + "\n")
    from umi_ops.scenes import MARKER

    (scene_dir / MARKER).write_text("written by umi synth: the scene folder is complete\n")


def gripper_masks(cfg: SynthConfig, gm: GripperModel, mirror: np.ndarray) -> dict[str, np.ndarray]:
    """UMI's mask layout for the virtual camera (255 = masked): ``finger_only`` (fingers and finger
    tags over the whole stroke), ``gripper_only`` (fingers plus housing and mirror frames) and
    ``slam_mask`` (gripper plus mirror regions: what SLAM must not track)."""
    import mujoco

    from umi_ops.sim.gripper import GROUP_FINGERS, GROUP_HOUSING, GROUP_MIRROR
    from umi_ops.sim.render import FisheyeRenderer
    from umi_ops.sim.world import VirtualWorld

    hw = hardware(cfg)
    task = get_task(cfg.task)
    world = VirtualWorld(task, cfg.grippers, hw.tags, gm, cfg.seed, cfg.face_size)
    world.reset(task.rest_poses())
    groups = world.model.geom_group
    fingers = np.zeros(mirror.shape, bool)
    gripper = np.zeros(mirror.shape, bool)
    # Camera high in the room looking along +y: nothing but the gripper within a metre of the lens.
    T = se3.look_at(np.array([0.0, -0.5, 1.0]), np.array([0.0, 1.0, 1.0]))
    with FisheyeRenderer(world.model, 0, cfg.intrinsics, gm, cfg.face_size, np.radians(cfg.fov_deg / 2)) as r:
        for width in np.linspace(0.0, hw.gripper.max_width, 9):
            world.set_gripper(0, T, float(width))
            mujoco.mj_forward(world.model, world.data)
            ids = r.render_geom_ids(world.data)
            g = np.where(ids >= 0, groups[np.clip(ids, 0, None)], -1)
            fingers |= g == GROUP_FINGERS
            gripper |= np.isin(g, [GROUP_FINGERS, GROUP_HOUSING, GROUP_MIRROR])
    gripper &= mirror == 0
    slam = gripper | (mirror > 0)
    return {k: (m * 255).astype(np.uint8) for k, m in
            (("finger_only", fingers), ("gripper_only", gripper), ("slam_mask", slam))}


def _json(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serializable: {type(o)}")

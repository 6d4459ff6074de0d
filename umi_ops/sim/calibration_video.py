"""The virtual gripper records a camera-calibration video of a ChArUco board.

A small dedicated MuJoCo scene (a printed ChArUco board lying on a wooden table, and the
gripper's fisheye camera rig as one mocap body) is filmed along a hand-held motion that
sweeps the board over the whole image at varied distances, tilts and rolls. Frames are
rendered through :class:`~umi_ops.sim.render.FisheyeRenderer` with known intrinsics; the IMU
is simulated along the same motion (:func:`~umi_ops.sim.imu.simulate_imu`) and written, with
a known IMU-to-camera rotation and a known time offset, into a GoPro-like MP4
(:func:`~umi_ops.gopro.writer.write_gopro_mp4`). The ground truth comes back and is written
beside the video as ``<stem>_truth.json``.

Frames. World = the board's centre on the table, z up, x along the board's columns, y from
its bottom row to its top row (the printed image's up). ``R_cam_imu`` maps vectors in the
IMU's own (stored GPMF channel) axes to the OpenCV camera frame: ``w_cam = R_cam_imu @ w_imu``;
it is the model's nominal mapping (``camera_from_stored(ORIN)``) times a small misalignment.
Time: ``t_imu = t_cam + time_offset_s`` (an event at camera time t is stamped t + offset in
the IMU stream).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field, replace
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, RotationSpline

from umi_ops import se3
from umi_ops.artifacts import write_text_atomic
from umi_ops.camera.calibrate import CharucoSpec
from umi_ops.camera.fisheye import UMI_HERO9_2_7K, FisheyeIntrinsics
from umi_ops.sim.imu import ImuNoise
from umi_ops.sim.motion import DENSE_RATE_HZ

FloatArray = NDArray[np.float64]

__all__ = ["CalibrationVideoConfig", "CalibrationVideoTruth", "calibration_scene_xml", "record_calibration_video"]


def _default_board() -> CharucoSpec:
    return CharucoSpec(cols=7, rows=5, square_size=0.03, marker_size=0.022, dictionary="DICT_4X4_50")


@dataclass(frozen=True)
class CalibrationVideoConfig:
    """What to record. Distances are in board widths (``cols * square_size``), so a coarser
    board for a small test video gives the same framing."""

    width: int = 640
    height: int = 480
    fps: Fraction = Fraction(30000, 1001)
    duration_s: float = 12.0
    fov_deg: float = 155.0
    board: CharucoSpec = field(default_factory=_default_board)
    px_per_square: int = 120  # board texture resolution
    segment_s: float = 1.0  # time between motion waypoints
    distance_range: tuple[float, float] = (0.7, 1.3)  # camera to board centre, in board widths
    max_field_angle_deg: float = 52.0  # farthest the board centre is placed from the optical axis
    max_tilt_deg: float = 50.0  # largest angle between the board normal and the line of sight
    time_offset_s: float = 0.005
    imu_misalignment_rotvec: tuple[float, float, float] = (0.012, -0.018, 0.008)  # rad, about the nominal axes
    seed: int = 0
    crf: int = 16
    camera_model: str = "HERO9 Black"
    serial: str = "C3441CA11B01"
    start_time_ns: int = 1_700_000_000_000_000_000

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0 or self.width * 3 != self.height * 4:
            raise ValueError(f"resolution must be 4:3 like a GoPro's 2.7K, got {self.width}x{self.height}")
        if self.fps <= 0:
            raise ValueError(f"fps must be > 0, got {self.fps}")
        if self.duration_s < 2 * self.segment_s:
            raise ValueError(f"duration_s must be >= 2 segments ({2 * self.segment_s} s), got {self.duration_s}")
        if not 60.0 <= self.fov_deg <= 200.0:
            raise ValueError(f"fov_deg must be in [60, 200], got {self.fov_deg}")
        lo, hi = self.distance_range
        if not 0 < lo <= hi:
            raise ValueError(f"distance_range must be 0 < near <= far, got {self.distance_range}")
        if abs(self.time_offset_s) > 0.2:
            raise ValueError(f"time_offset_s must be within +-0.2 s, got {self.time_offset_s}")

    @property
    def intrinsics(self) -> FisheyeIntrinsics:
        """UMI's HERO9 + Max Lens Mod calibration, scaled to this resolution."""
        return replace(UMI_HERO9_2_7K.scaled(self.width, self.height), fps=float(self.fps))

    @property
    def face_size(self) -> int:
        """Cube-face render size: a little over one face pixel per fisheye pixel at the centre."""
        return int(np.ceil(2.4 * self.intrinsics.fx / 8) * 8)

    @property
    def n_frames(self) -> int:
        return int(np.floor(self.duration_s * float(self.fps)))


@dataclass(frozen=True)
class CalibrationVideoTruth:
    """What the virtual camera really was."""

    path: Path
    intrinsics: FisheyeIntrinsics
    R_cam_imu: FloatArray  # (3, 3) w_cam = R_cam_imu @ w_imu (IMU stored axes)
    R_cam_imu_nominal: FloatArray  # (3, 3) the camera model's documented mapping
    time_offset_s: float  # t_imu = t_cam + offset
    board: CharucoSpec
    T_board_cam: FloatArray  # (n_frames, 4, 4) camera pose per frame in the board (world) frame
    n_frames: int

    def to_json(self) -> dict[str, Any]:
        return {
            "video": self.path.name,
            "intrinsics": self.intrinsics.to_umi_json(),
            "R_cam_imu": self.R_cam_imu.tolist(),
            "R_cam_imu_nominal": self.R_cam_imu_nominal.tolist(),
            "time_offset_s": self.time_offset_s,
            "board": self.board.describe(),
            "n_frames": self.n_frames,
        }


# ----------------------------------------------------------------------------- scene
def calibration_scene_xml(cfg: CalibrationVideoConfig) -> tuple[str, dict[str, bytes]]:
    """MJCF text and in-memory assets: the board on a table, lights, camera rig ``gripper0``."""
    from umi_ops.sim import textures
    from umi_ops.sim.scene import _CV_TO_MJ_CAM, FACE_FOVY_DEG, FACES, SceneAssets, face_camera_name, mj_quat

    b = cfg.board
    margin_sq = 0.5  # white paper around the squares, in squares
    px = cfg.px_per_square
    gray = b.image(px, margin_px=round(margin_sq * px))
    board_img = np.ascontiguousarray(np.repeat(gray[..., None], 3, axis=2))
    assets = SceneAssets()
    assets.texture("board", board_img)
    rng = np.random.default_rng([cfg.seed, 7])
    assets.texture("table", textures.wood_texture(int(rng.integers(1 << 30)), 1024))
    hx = (b.cols + 2 * margin_sq) * b.square_size / 2
    hy = (b.rows + 2 * margin_sq) * b.square_size / 2
    cams = "\n".join(
        f'    <camera name="{face_camera_name(0, f)}" pos="0 0 0" quat="{mj_quat(R @ _CV_TO_MJ_CAM)}" '
        f'fovy="{FACE_FOVY_DEG}"/>'
        for f, R in FACES.items()
    )
    xml = f"""<mujoco model="umi_calibration_board">
  <compiler angle="radian"/>
  <visual>
    <headlight diffuse="0 0 0" specular="0 0 0" ambient="0.5 0.5 0.5"/>
    <map znear="0.004" zfar="8"/>
    <quality shadowsize="0" offsamples="0"/>
    <global offwidth="{cfg.face_size}" offheight="{cfg.face_size}"/>
  </visual>
  <asset>
{assets.xml()}
  </asset>
  <worldbody>
    <light name="sun" directional="true" pos="0 0 3" dir="0.2 0.3 -1" diffuse="0.45 0.45 0.43" specular="0 0 0" castshadow="false"/>
    <geom name="table" type="plane" size="1.5 1.5 0.05" pos="0 0 -0.001" material="table"/>
    <geom name="board" type="plane" size="{hx:.6f} {hy:.6f} 0.01" pos="0 0 0" material="board"/>
    <body name="gripper0" mocap="true">
{cams}
    </body>
  </worldbody>
</mujoco>
"""
    return xml, assets.files


def board_points_world(board: CharucoSpec) -> FloatArray:
    """(n_corners, 3) ChArUco corners by id in the world frame (board centre, z up, y to the top row)."""
    obj = board.object_points()
    w, h = board.cols * board.square_size, board.rows * board.square_size
    return np.column_stack([obj[:, 0] - w / 2, h / 2 - obj[:, 1], np.zeros(len(obj))])


def _t_world_board(board: CharucoSpec) -> FloatArray:
    """``T_world_board``: OpenCV's board frame (origin at the top-left outer corner, z into the board)."""
    w, h = board.cols * board.square_size, board.rows * board.square_size
    return se3.make_T(np.diag([1.0, -1.0, -1.0]), np.array([-w / 2, h / 2, 0.0]))


# ----------------------------------------------------------------------------- motion
@dataclass(frozen=True)
class CameraMotion:
    """A smooth hand-held camera motion: ``pose(t)`` -> positions (N, 3) and R_world_cam (N, 3, 3)."""

    t_way: FloatArray  # (K,) s
    pos: CubicSpline
    rot: RotationSpline
    noise_f: FloatArray  # (J, 6) Hz
    noise_a: FloatArray  # (J, 6) m or rad
    noise_ph: FloatArray  # (J, 6) rad

    def pose(self, t: FloatArray) -> tuple[FloatArray, FloatArray]:
        t = np.clip(np.asarray(t, dtype=np.float64), self.t_way[0], self.t_way[-1])
        arg = 2 * np.pi * self.noise_f[None] * t[:, None, None] + self.noise_ph[None]
        n = np.sum(self.noise_a[None] * np.sin(arg), axis=1)  # (N, 6)
        p = np.asarray(self.pos(t)) + n[:, :3]
        R = self.rot(t).as_matrix() @ Rotation.from_rotvec(n[:, 3:]).as_matrix()
        return p, R


def _rotation_taking(a: FloatArray, b: FloatArray) -> FloatArray:
    """The smallest rotation taking unit vector ``a`` onto unit vector ``b``."""
    axis = np.cross(a, b)
    s, c = float(np.linalg.norm(axis)), float(np.dot(a, b))
    if s < 1e-12:
        return np.eye(3)
    return np.asarray(Rotation.from_rotvec(axis / s * np.arctan2(s, c)).as_matrix())


def calibration_motion(cfg: CalibrationVideoConfig, rng: np.random.Generator) -> CameraMotion:
    """Waypoints every ``segment_s``: the board centre at a chosen image position (field angle and
    direction spread over the image, golden-angle order), seen from a chosen distance and tilt,
    with a chosen roll; C2 splines join them, and a faint hand noise is added."""
    b = cfg.board
    width_m = b.cols * b.square_size
    n_way = int(np.ceil(cfg.duration_s / cfg.segment_s)) + 2
    t_way = np.arange(n_way) * cfg.segment_s - cfg.segment_s  # one waypoint before the first frame
    alpha_max = np.radians(cfg.max_field_angle_deg)
    levels = np.array([0.0, 0.55, 0.8, 1.0, 0.9, 0.35])
    golden = np.pi * (3 - np.sqrt(5))
    Rs, ps = [], []
    for k in range(n_way):
        alpha = alpha_max * levels[k % len(levels)] * rng.uniform(0.9, 1.0)
        phi = k * golden * 2 + rng.uniform(-0.3, 0.3)
        ray_c = np.array([np.sin(alpha) * np.cos(phi), np.sin(alpha) * np.sin(phi), np.cos(alpha)])
        dist = width_m * rng.uniform(*cfg.distance_range)
        tilt = np.radians(cfg.max_tilt_deg) * np.sqrt(rng.uniform(0.05, 1.0))
        az = rng.uniform(-np.pi, np.pi)
        eye = dist * np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)])
        R0 = se3.look_at(eye, np.zeros(3), up=np.array([0.0, 1.0, 0.0]))[:3, :3]
        roll = rng.uniform(-0.9, 0.9)
        Rz = Rotation.from_euler("z", roll).as_matrix()
        R = R0 @ Rz @ _rotation_taking(ray_c, np.array([0.0, 0.0, 1.0]))
        Rs.append(R)
        ps.append(eye)
    rot = RotationSpline(t_way, Rotation.from_matrix(np.stack(Rs)))
    pos = CubicSpline(t_way, np.stack(ps), bc_type="clamped")
    J = 4
    noise_f = rng.uniform(0.3, 2.0, (J, 6))
    noise_a = np.concatenate([rng.normal(0, 0.0015, (J, 3)), rng.normal(0, 0.004, (J, 3))], axis=1)
    noise_ph = rng.uniform(0, 2 * np.pi, (J, 6))
    return CameraMotion(t_way.astype(np.float64), pos, rot, noise_f, noise_a, noise_ph)


# ----------------------------------------------------------------------------- recording
def record_calibration_video(
    path: str | os.PathLike[str],
    cfg: CalibrationVideoConfig | None = None,
    on_frame: Callable[[int], None] | None = None,
) -> CalibrationVideoTruth:
    """Render the calibration video into ``path`` (an MP4 with GPMF IMU) and ``<stem>_truth.json``."""
    os.environ.setdefault("MUJOCO_GL", "osmesa")  # before mujoco loads: headless rendering
    import mujoco

    from umi_ops.gopro.reader import camera_from_stored
    from umi_ops.gopro.writer import HERO9_ORIN, ImuSeries, write_gopro_mp4
    from umi_ops.sim.gripper import GripperModel
    from umi_ops.sim.imu import simulate_imu
    from umi_ops.sim.render import FisheyeRenderer

    cfg = cfg or CalibrationVideoConfig()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng([cfg.seed, 11])
    motion = calibration_motion(cfg, rng)
    fps = float(cfg.fps)
    n = cfg.n_frames
    t0 = 0.0  # the first frame's time on the motion's clock
    frame_t = t0 + np.arange(n) / fps
    p_f, R_f = motion.pose(frame_t)
    T_world_cam = se3.make_T(R_f, p_f)

    # IMU along the dense motion; stamp s measures the motion at s - offset (t_imu = t_cam + offset).
    t_dense = np.arange(motion.t_way[0], motion.t_way[-1], 1.0 / DENSE_RATE_HZ)
    p_d, R_d = motion.pose(t_dense)
    off = cfg.time_offset_s
    imu = simulate_imu(t_dense, p_d, R_d, t0 - off, t0 - off + n / fps, ImuNoise(),
                       np.random.default_rng([cfg.seed, 12]))
    M = camera_from_stored(HERO9_ORIN)
    R_cam_imu = M @ Rotation.from_rotvec(np.asarray(cfg.imu_misalignment_rotvec)).as_matrix()
    # The writer stores M^-1 @ xyz; hand it M @ (R_cam_imu^T @ v_cam) so the file holds the IMU's own axes.
    to_writer = M @ R_cam_imu.T
    t_ns = np.rint(imu.t * 1e9).astype(np.int64)
    accl = ImuSeries(t_ns=t_ns, xyz=imu.accel_meas @ to_writer.T)
    gyro = ImuSeries(t_ns=t_ns, xyz=imu.gyro_meas @ to_writer.T)

    xml, assets = calibration_scene_xml(cfg)
    model = mujoco.MjModel.from_xml_string(xml, assets)
    data = mujoco.MjData(model)
    mocap = int(model.body("gripper0").mocapid[0])
    intr = cfg.intrinsics
    renderer = FisheyeRenderer(model, 0, intr, GripperModel(mirrors_enabled=False), cfg.face_size,
                               np.radians(cfg.fov_deg / 2))

    def frames() -> Iterator[NDArray[np.uint8]]:
        for k in range(n):
            data.mocap_pos[mocap] = p_f[k]
            data.mocap_quat[mocap] = Rotation.from_matrix(R_f[k]).as_quat(scalar_first=True)
            mujoco.mj_forward(model, data)
            yield renderer.render(data)

    from umi_ops.sim.session import snap_to_timecode

    try:
        write_gopro_mp4(
            out, frames(), fps=cfg.fps, width=cfg.width, height=cfg.height, accl=accl, gyro=gyro,
            serial=cfg.serial, model=cfg.camera_model, start_time_ns=snap_to_timecode(cfg.start_time_ns, cfg.fps),
            crf=cfg.crf, on_frame=on_frame,
        )
    finally:
        renderer.close()
    truth = CalibrationVideoTruth(
        path=out, intrinsics=intr, R_cam_imu=R_cam_imu, R_cam_imu_nominal=M, time_offset_s=off, board=cfg.board,
        T_board_cam=se3.inv(_t_world_board(cfg.board)) @ T_world_cam, n_frames=n,
    )
    write_text_atomic(out.with_name(f"{out.stem}_truth.json"), json.dumps(truth.to_json(), indent=2) + "\n")
    return truth

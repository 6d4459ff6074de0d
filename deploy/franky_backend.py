"""A Franka FR3 behind :class:`deploy.arm.Arm`, driven through ``franky-control`` (the libfranka client).

:class:`FrankyArm` talks to a real FR3 or to the franky-sim protocol simulator
(:mod:`deploy.franky_server`) the same way; only the address differs. Through franky only:

- state: a thread polls ``Robot.state`` (1 kHz) into a ring buffer; the TCP is the flange
  (``O_T_EE * F_T_EE^-1``) times the tool mount (:data:`HAND_MOUNT`, ``T_flange_tcp`` of the Franka
  hand's fingertip midpoint in UMI's TCP axes), in the world through the configured base placement.
  ``t_receive`` is the host's monotonic clock at the poll. The robot's own timestamps are on its clock,
  not the controller's, so states carry no ``t_measured``: the proprioception latency is the given
  libfranka state period (:attr:`FrankyArmConfig.proprio_s`), recorded as given by the calibration.
- TCP waypoints: :meth:`FrankyArm.schedule_waypoints` edits a :class:`deploy.trajectory.PoseTrajectory`;
  a streaming thread samples it at ``stream_hz`` and sets the target (with the trajectory's own twist as
  feed-forward) of franky's ``CartesianImpedanceTracker``, a torque-level Cartesian impedance controller
  running in libfranka's 1 kHz loop.
- gripper widths: a thread samples the width trajectory and sends ``Gripper.move_async`` whenever the
  previous move has finished (libfranka's gripper runs one command at a time) and the target moved more
  than ``gripper_deadband``; it reads ``Gripper.width`` for the state.
- episode set-up moves (:meth:`FrankyArm.move_to`) are franky ``JointMotion``s (Ruckig) to an IK solution of
  the start pose near the home posture (:meth:`FrankyArm.ik`).

:class:`FrankyCamera` and :class:`SceneClient` talk to the simulator's publisher (frames, episode reset,
success check); a real arm has neither (its wrist camera is a capture device, its success a person's call).
``franky`` is imported lazily: the rest of ``deploy`` works without ``franky-control`` installed.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from multiprocessing.connection import Client, Connection
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from deploy.arm import ArmState, CameraFrame, FloatArray, StateHistory, schedule_poses, schedule_widths
from deploy.trajectory import PoseTrajectory, ScalarTrajectory
from umi_ops import se3
from umi_ops.config import GripperGeometry
from umi_ops.kinematics.feasibility import RobotPlacement
from umi_ops.kinematics.robots import ToolMount, robot_spec

log = logging.getLogger(__name__)

AUTHKEY = b"umi-franky-scene"  # the loopback publisher's handshake key (not a secret: it keeps strays out)
DEFAULT_SCENE_PORT = 1339  # the publisher, beside franky-sim's 1337 (robot) and 1338 (gripper)
# Franka hand: the fingertip midpoint sits 0.1034 m out along the flange z (franky-sim's and Franka's
# default EE frame, turned -45 deg about z); UMI's TCP x runs along the finger stroke (the hand's y), so the
# TCP frame is the hand frame turned +90 deg: Rz(-45) Rz(90) = Rz(45), the project's FRANKA_MOUNT turn.
HAND_MOUNT = ToolMount(translation=(0.0, 0.0, 0.1034), quat_wxyz=(math.cos(math.pi / 8), 0.0, 0.0, math.sin(math.pi / 8)))

# Where the arm stands for the franky backend (world = table tag frame): in front of the task area, facing it.
# G's default corner (RobotPlacement()) leaves the far cup positions out of reach with the Franka hand, whose
# TCP sits 0.13 m nearer the flange than the UMI gripper's (HAND_MOUNT vs FRANKA_MOUNT).
FRANKY_PLACEMENT = RobotPlacement(x=0.0, y=-0.53, z=0.0, yaw=math.pi / 2)


def import_franky() -> Any:
    """The ``franky`` module, or an ImportError that says how to install it."""
    try:
        import franky
    except ImportError as e:
        raise ImportError("the franky arm backend needs franky-control: pip install franky-control==2.0.0") from e
    return franky


@contextlib.contextmanager
def keep_scheduling() -> Iterator[None]:
    """Restore the calling thread's scheduling policy on exit. libfranka makes the thread that constructs a
    ``Robot`` SCHED_FIFO 99 whenever it may (as root), even with ``RealtimeConfig.Ignore``; a Python thread
    left so would starve the machine (and every process it spawns inherits it). franky's own control loop
    thread keeps whatever libfranka gives it."""
    policy, param = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        yield
    finally:
        if os.sched_getscheduler(0) != policy or os.sched_getparam(0).sched_priority != param.sched_priority:
            os.sched_setscheduler(0, policy, param)


def parse_address(address: str) -> tuple[str, int]:
    """``franky:HOST`` or ``franky:HOST:PORT`` (PORT: the simulator's scene publisher) -> (host, port)."""
    parts = address.split(":")
    if parts[0] != "franky" or len(parts) not in (2, 3) or not parts[1]:
        raise ValueError(f"a franky robot address is franky:HOST or franky:HOST:PORT, got {address!r}")
    return parts[1], int(parts[2]) if len(parts) == 3 else DEFAULT_SCENE_PORT


@dataclass(frozen=True)
class FrankyArmConfig:
    """host: the robot's (FCI) address. placement: where the base stands in the world (calibrated or
    configured). stream_hz: impedance-target rate; stiffness: N/m and Nm/rad (posture: per joint, in the
    Cartesian task's nullspace, as the simulated arm's nullspace pull). setup_dynamics: franky's
    relative dynamics factor for set-up motions. gripper_speed: m/s (the Franka hand's limit is 0.05).
    realtime: require a realtime kernel (``RealtimeConfig.Enforce``; a real FR3 wants it)."""

    host: str = "127.0.0.1"
    placement: RobotPlacement = FRANKY_PLACEMENT
    mount: ToolMount = HAND_MOUNT
    stream_hz: float = 200.0
    translational_stiffness: float = 2000.0
    rotational_stiffness: float = 150.0
    posture_stiffness: float = 10.0  # Nm/rad, nullspace pull towards RobotSpec.home; 0: off
    setup_dynamics: float = 0.15
    gripper_speed: float = 0.05
    gripper_max_width: float = GripperGeometry.max_width
    gripper_deadband: float = 0.001
    proprio_s: float = 0.001  # libfranka's state period: the age of the newest state, given
    history_s: float = 2.0
    truth_log_s: float = 120.0
    realtime: bool = False

    def __post_init__(self) -> None:
        if not (math.isfinite(self.posture_stiffness) and self.posture_stiffness >= 0):
            raise ValueError(f"posture_stiffness must be >= 0, got {self.posture_stiffness}")
        for name in ("stream_hz", "translational_stiffness", "rotational_stiffness", "setup_dynamics",
                     "gripper_speed", "gripper_max_width", "history_s", "truth_log_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v}")
        if not 0 < self.setup_dynamics <= 1:
            raise ValueError(f"setup_dynamics must be in (0, 1], got {self.setup_dynamics}")


def _twist(T0: FloatArray, T1: FloatArray, h: float) -> tuple[FloatArray, FloatArray]:
    """Linear and angular velocity (base frame) that take ``T0`` to ``T1`` in ``h`` seconds."""
    v = (T1[:3, 3] - T0[:3, 3]) / h
    w = Rotation.from_matrix(T1[:3, :3] @ T0[:3, :3].T).as_rotvec() / h
    return v, w


class FrankyArm(StateHistory):
    """A Franka FR3 with its hand through franky (implements :class:`deploy.arm.Arm`); controller clock:
    ``time.monotonic()``. ``commands`` counts what went to the robot: impedance targets, gripper moves,
    set-up motions."""

    robot = "franka"

    def __init__(self, config: FrankyArmConfig | None = None) -> None:
        self.config = config or FrankyArmConfig()
        self.spec = robot_spec(self.robot)
        self.T_world_base = self.config.placement.T_world_base(self.spec)
        self._T_base_world = se3.inv(self.T_world_base)
        self.T_flange_tcp = self.config.mount.T_flange_tcp
        self._connected = False
        self._stop_reason: str | None = None
        self._lock = threading.Lock()
        self._ik_cache: dict[tuple[float, ...], FloatArray] = {}
        # robot_moves: libfranka Move commands, one per control session franky starts (a set-up motion, an
        # impedance tracker; the tracker's torque stop continues its session); impedance_targets: streamed
        # targets; gripper_moves: gripper Move commands
        self.commands: dict[str, int] = {"robot_moves": 0, "impedance_targets": 0, "gripper_moves": 0}
        self.loop_dt: deque[float] = deque(maxlen=200_000)  # streaming loop periods, s

    # --- Arm protocol -----------------------------------------------------------------------------------
    def connect(self) -> None:
        if self._connected:
            return
        with keep_scheduling():
            self._connect()

    def _connect(self) -> None:
        franky = import_franky()
        self._franky = franky
        cfg = self.config
        rt = franky.RealtimeConfig.Enforce if cfg.realtime else franky.RealtimeConfig.Ignore
        with keep_scheduling():  # before any thread starts here: threads inherit their creator's policy
            self._robot = franky.Robot(cfg.host, realtime_config=rt)
            self._robot.recover_from_errors()
            self._robot.relative_dynamics_factor = cfg.setup_dynamics
            self._gripper = franky.Gripper(cfg.host)
        st = self._robot.state
        self._F_T_EE = np.asarray(st.F_T_EE.matrix, dtype=np.float64)
        self._EE_T_tcp = se3.inv(self._F_T_EE) @ self.T_flange_tcp
        self._tcp_T_EE = se3.inv(self._EE_T_tcp)
        self._width = float(self._gripper.width)
        n_hist = math.ceil(cfg.history_s * 1000) + 1
        self._states: deque[ArmState] = deque(maxlen=n_hist)
        self._truth: deque[NDArray[np.float64]] = deque(maxlen=math.ceil(cfg.truth_log_s * 1000))
        self._threads_stop = threading.Event()
        self._last_time = -1.0
        self._poll_once()
        now = self.clock()
        self._pose_traj = PoseTrajectory(self._states[-1].T_world_tcp, now - 10.0)
        self._width_traj = ScalarTrajectory(self._width, now - 10.0)
        self._streaming = threading.Event()
        self._tracker: Any = None
        self._grip_future: Any = None
        self._last_sent_width = self._width
        self._connected = True
        self._threads = [threading.Thread(target=self._poll_loop, daemon=True, name="franky-state"),
                         threading.Thread(target=self._stream_loop, daemon=True, name="franky-stream"),
                         threading.Thread(target=self._gripper_loop, daemon=True, name="franky-gripper")]
        for t in self._threads:
            t.start()
        self._start_tracking()

    def close(self) -> None:
        if not self._connected:
            return
        with keep_scheduling():
            self._stop_tracking()
        self._threads_stop.set()
        for t in self._threads:
            t.join(2.0)
        if self._grip_future is not None:
            self._grip_future.wait(2.0)
        self._connected = False

    def clock(self) -> float:
        return time.monotonic()

    def sleep(self, dt: float) -> None:
        time.sleep(max(0.0, dt))

    def schedule_waypoints(self, T_world_tcp: FloatArray, t: FloatArray) -> int:
        self._require()
        with self._lock:
            return schedule_poses(self._pose_traj, T_world_tcp, t, self.clock(), self._stop_reason is not None)

    def schedule_gripper(self, width: FloatArray, t: FloatArray) -> int:
        self._require()
        with self._lock:
            return schedule_widths(self._width_traj, width, t, self.clock(), self._stop_reason is not None,
                                   self.config.gripper_max_width)

    def stop(self, reason: str) -> None:
        self._require()
        if self._stop_reason is None:
            log.warning("franky arm stopped at t=%.3f s: %s", self.clock(), reason)
            self._stop_reason = reason
        self._hold()

    @property
    def stop_reason(self) -> str | None:
        return self._stop_reason

    # --- set-up (between episodes; through franky motions) ------------------------------------------
    def ik(self, T_world_tcp: FloatArray, iters: int = 200) -> FloatArray:
        """Joints (7,) rad that put the TCP at ``T_world_tcp`` with the most room to every joint limit.

        mink IK on the project's FR3 model (:func:`umi_ops.kinematics.robots.build_model`, this arm's placement
        and tool mount) from the home posture with the wrist roll turned by -90, 0 and +90 deg (the hand's
        camera side decides which roll suits a pose), each first pulled towards its seed by a posture task,
        then the pose alone. Raises ValueError when no seed reaches it within 1 mm / 0.5 deg."""
        import mink
        import mujoco

        from umi_ops.kinematics.robots import TCP_SITE, build_model

        T = np.asarray(T_world_tcp, dtype=np.float64)
        key = tuple(np.round(T, 6).ravel())
        if key in self._ik_cache:
            return self._ik_cache[key]
        model = build_model(self.robot, self.T_world_base, mount=self.config.mount)
        site = model.site(TCP_SITE).id
        lo, hi = np.array(self.spec.q_min), np.array(self.spec.q_max)
        best: tuple[float, FloatArray] | None = None
        for turn in (-math.pi / 2, 0.0, math.pi / 2):
            seed = np.asarray(self.spec.home, dtype=np.float64).copy()
            seed[-1] += turn
            conf = mink.Configuration(model)
            conf.update(seed)
            frame = mink.FrameTask(TCP_SITE, "site", position_cost=1.0, orientation_cost=0.5, lm_damping=1e-3)
            frame.set_target(mink.SE3.from_matrix(T))
            posture = mink.PostureTask(model, cost=0.3)
            posture.set_target(seed)
            limits = [mink.ConfigurationLimit(model, gain=0.5)]
            for k in range(iters):
                tasks = [frame, posture] if k < iters // 2 else [frame]
                conf.integrate_inplace(mink.solve_ik(conf, tasks, 0.1, "daqp", damping=1e-3, limits=limits), 0.1)
            d = conf.data
            mujoco.mj_kinematics(model, d)
            dp = float(np.linalg.norm(d.site_xpos[site] - T[:3, 3]))
            R = d.site_xmat[site].reshape(3, 3)
            dr = math.degrees(math.acos(float(np.clip(0.5 * (np.trace(R.T @ T[:3, :3]) - 1.0), -1.0, 1.0))))
            q = np.asarray(conf.q, dtype=np.float64).copy()
            margin = float(np.min(np.minimum(q - lo, hi - q)))
            if dp <= 1e-3 and dr <= 0.5 and (best is None or margin > best[0]):
                best = (margin, q)
        if best is None:
            raise ValueError(f"franky arm: IK does not reach {np.round(T[:3, 3], 3).tolist()} from any seed")
        self._ik_cache[key] = best[1]
        return best[1]

    def move_to(self, T_world_tcp: FloatArray, width: float | None = None, timeout_s: float = 20.0) -> float:
        """Move to the joints that reach ``T_world_tcp`` (:meth:`ik`) with a franky ``JointMotion`` (and the
        gripper to ``width``), then resume streaming from there; clears a stop. A joint motion, not a Cartesian
        one, so that every episode starts from the same posture (the impedance controller lets the redundant
        arm's elbow drift). Returns the remaining TCP position error (m)."""
        self._require()
        with keep_scheduling():
            return self._move_to(T_world_tcp, width, timeout_s)

    def _move_to(self, T_world_tcp: FloatArray, width: float | None, timeout_s: float) -> float:
        fr = self._franky
        q = self.ik(T_world_tcp)
        self._stop_tracking()
        if width is not None:
            self.commands["gripper_moves"] += 1
            self._gripper.move(float(np.clip(width, 0.0, self.config.gripper_max_width)), self.config.gripper_speed)
        self.commands["robot_moves"] += 1
        self._robot.move(fr.JointMotion(q.tolist()), asynchronous=True)
        if not self._robot.join_motion(timeout_s):
            self._robot.stop()
            raise TimeoutError(f"franky set-up motion did not finish within {timeout_s:g} s")
        self._stop_reason = None
        self._hold()
        self._start_tracking()
        return float(np.linalg.norm(self.read_state().T_world_tcp[:3, 3] - np.asarray(T_world_tcp)[:3, 3]))

    def truth(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """The measured trajectory resampled at 500 Hz (a real arm's truth is what it measures): times (N,) s,
        T_world_tcp (N, 4, 4), width (N,) m, q (N, 7)."""
        rows = np.array(list(self._truth))
        t = rows[:, 0]
        grid = np.arange(t[0], t[-1], 1.0 / 500.0)
        q = np.stack([np.interp(grid, t, rows[:, 1 + j]) for j in range(7)], axis=1)
        w = np.interp(grid, t, rows[:, 8])
        idx = np.clip(np.searchsorted(t, grid), 0, len(t) - 1)
        T = rows[idx, 9:25].reshape(-1, 4, 4)
        return grid, T, w, q

    # --- internals ----------------------------------------------------------------------------------------
    def _require(self) -> None:
        if not self._connected:
            raise RuntimeError("franky arm: call connect() first")

    def _hold(self) -> None:
        now = self.clock()
        s = self._states[-1]
        with self._lock:
            self._pose_traj = PoseTrajectory(s.T_world_tcp, now - 10.0)
            self._width_traj = ScalarTrajectory(s.gripper_width, now - 10.0)

    def _start_tracking(self) -> None:
        cfg = self.config
        fr = self._franky
        posture = None
        if cfg.posture_stiffness > 0:  # the redundant elbow is pulled towards the home posture (as SimArm's)
            posture = fr.PostureTask(np.asarray(self.spec.home, dtype=np.float64), cfg.posture_stiffness)
        self._tracker = fr.CartesianImpedanceTracker(
            self._robot, translational_stiffness=cfg.translational_stiffness,
            rotational_stiffness=cfg.rotational_stiffness, posture_task=posture)
        self.commands["robot_moves"] += 1
        self._streaming.set()

    def _stop_tracking(self) -> None:
        self._streaming.clear()
        time.sleep(2.0 / self.config.stream_hz)  # the streaming thread finishes its cycle
        if self._tracker is not None:
            try:
                self._tracker.stop()
            except Exception as e:  # noqa: BLE001 - a faulted controller: recover so that the next motion can run
                log.warning("franky tracker stop: %s; recovering", e)
                self._robot.recover_from_errors()
            self._tracker = None

    def _poll_once(self) -> None:
        st = self._robot.state
        t_robot = float(st.time.to_sec())
        if t_robot == self._last_time:
            return
        self._last_time = t_robot
        now = self.clock()
        T_base_EE = np.asarray(st.O_T_EE.matrix, dtype=np.float64)
        T_world_tcp = self.T_world_base @ T_base_EE @ self._EE_T_tcp
        q = np.asarray(st.q, dtype=np.float64)
        s = ArmState(q=q, T_world_tcp=T_world_tcp, T_world_base=self.T_world_base, gripper_width=self._width,
                     t_receive=now)
        self._states.append(s)
        self._truth.append(np.concatenate([[now], q, [self._width], T_world_tcp.reshape(16)]))

    def _poll_loop(self) -> None:
        while not self._threads_stop.is_set():
            try:
                self._poll_once()
            except Exception as e:  # noqa: BLE001 - connection gone: the controller's stale-state check stops it
                log.error("franky state poll failed: %s", e)
                time.sleep(0.1)
            time.sleep(0.0008)

    def _stream_loop(self) -> None:
        fr = self._franky
        period = 1.0 / self.config.stream_hz
        t_next = time.monotonic()
        t_prev = t_next
        while not self._threads_stop.is_set():
            t_next += period
            wait = t_next - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            elif wait < -0.1:
                t_next = time.monotonic()
            if not self._streaming.is_set():
                continue
            now = time.monotonic()
            self.loop_dt.append(now - t_prev)
            t_prev = now
            tracker = self._tracker
            if tracker is None:
                continue
            if not self._robot.is_in_control:
                if self._streaming.is_set() and self._stop_reason is None:
                    self._stop_reason = "franky: the robot left control (a reflex or an error)"
                    log.error(self._stop_reason)
                continue
            with self._lock:
                T0 = self._pose_traj.sample(now)
                T1 = self._pose_traj.sample(now + period)
            E0 = self._T_base_world @ T0 @ self._tcp_T_EE
            E1 = self._T_base_world @ T1 @ self._tcp_T_EE
            v, w = _twist(E0, E1, period)
            try:
                tracker.set_target(fr.Affine(E0), fr.Twist(v, w))
                self.commands["impedance_targets"] += 1
            except Exception as e:  # noqa: BLE001 - the thread goes on; the stale state stops the controller
                log.error("franky set_target failed: %s", e)

    def _gripper_loop(self) -> None:
        while not self._threads_stop.is_set():
            time.sleep(0.01)
            try:
                self._width = float(self._gripper.width)
            except Exception as e:  # noqa: BLE001 - the thread goes on; the width just stays old
                log.error("franky gripper read failed: %s", e)
                continue
            f = self._grip_future
            if f is not None and not f.wait(0.0):
                continue
            self._grip_future = None
            with self._lock:
                target = float(self._width_traj.sample(self.clock()))
            if abs(target - self._last_sent_width) > self.config.gripper_deadband:
                self._grip_future = self._gripper.move_async(target, self.config.gripper_speed)
                self._last_sent_width = target
                self.commands["gripper_moves"] += 1


class FrankyCamera:
    """The simulator's wrist camera (implements :class:`deploy.arm.Camera`): frames pushed by the scene
    publisher, stamped with the host's monotonic clock on receipt."""

    def __init__(self, host: str, port: int = DEFAULT_SCENE_PORT, history_s: float = 2.0, fps: float = 30.0) -> None:
        self._conn: Connection = Client((host, port), authkey=AUTHKEY)
        self._conn.send("frames")
        self._frames: deque[CameraFrame] = deque(maxlen=math.ceil(history_s * fps * 2) + 1)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._recv_loop, daemon=True, name="franky-camera")
        self._thread.start()

    def _recv_loop(self) -> None:
        while not self._stop.is_set():
            try:
                if not self._conn.poll(0.1):
                    continue
                k, t_disp, scene, image = self._conn.recv()
            except (EOFError, OSError):
                return
            self._frames.append(CameraFrame(frame_idx=int(k), t_receive=time.monotonic(), image=image,
                                            displayed_time=float(t_disp), scene=scene))

    def read_camera(self) -> CameraFrame | None:
        return self._frames[-1] if self._frames else None

    def recent_frames(self, n: int) -> list[CameraFrame]:
        return list(self._frames)[-n:] if n > 0 else []

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self._conn.close()


class SceneClient:
    """Requests to the simulator's scene publisher: ``reset`` the objects, read the ``world`` for the success
    check, ``stats`` (command counts, loop timing)."""

    def __init__(self, host: str, port: int = DEFAULT_SCENE_PORT) -> None:
        self._conn: Connection = Client((host, port), authkey=AUTHKEY)
        self._conn.send("control")
        self._lock = threading.Lock()

    def request(self, op: str, *args: Any) -> Any:
        with self._lock:
            self._conn.send((op, args))
            status, value = self._conn.recv()
        if status != "ok":
            raise RuntimeError(f"franky scene server: {op} failed: {value}")
        return value

    def close(self) -> None:
        self._conn.close()


class FrankyCell:
    """A franky arm, its wrist camera and the simulator's scene, connected once per address."""

    _open: ClassVar[dict[str, FrankyCell]] = {}

    def __init__(self, address: str, placement: RobotPlacement) -> None:
        host, port = parse_address(address)
        self.address = address
        self.scene = SceneClient(host, port)
        self.camera = FrankyCamera(host, port)
        self.arm = FrankyArm(FrankyArmConfig(host=host, placement=placement))
        self.arm.connect()

    @classmethod
    def get(cls, address: str, placement: RobotPlacement) -> FrankyCell:
        cell = cls._open.get(address)
        if cell is None:
            cell = cls(address, placement)
            cls._open[address] = cell
        return cell

    @classmethod
    def close_all(cls) -> None:
        for cell in list(cls._open.values()):
            cell.close()
        cls._open.clear()

    def close(self) -> None:
        self.arm.close()
        self.camera.close()
        self.scene.close()
        self._open.pop(self.address, None)


class FrankyWorld:
    """One episode on a :class:`FrankyCell`: the part of :class:`deploy.sim_world.SimWorld` that
    :func:`deploy.evaluation.run_episode` and the tasks' success checks use."""

    def __init__(self, cell: FrankyCell, initial_objects: dict[str, FloatArray]) -> None:
        from umi_ops.config import UmiHardware

        self.cell = cell
        self.arms = [cell.arm]
        self.cameras = [cell.camera]
        self.T_cam_tcp = UmiHardware().gripper.T_cam_tcp
        self.initial_objects = initial_objects
        self.dt = 0.002
        self._world: dict[str, Any] | None = None

    @property
    def events(self) -> list[tuple[float, str]]:
        return [(float(t), str(e)) for t, e in self._read()["events"]]

    @property
    def gripped(self) -> dict[str, set[int]]:
        return {n: set(v) for n, v in self._read()["gripped"].items()}

    def _read(self) -> dict[str, Any]:
        self._world = self.cell.scene.request("world")
        return self._world

    def clock(self) -> float:
        return self.cell.arm.clock()

    def sleep(self, dt: float) -> None:
        self.cell.arm.sleep(dt)

    def object_poses(self) -> dict[str, FloatArray]:
        return {n: np.asarray(T) for n, T in self._read()["objects"].items()}

    def held(self) -> dict[str, int]:
        return dict(self._read()["held"])

    def move_base(self, i: int, T_delta: FloatArray) -> None:
        raise NotImplementedError("the franky backend cannot move a robot base (it is bolted to the table)")

    def close(self) -> None:
        """The episode ends; the cell stays connected for the next one (:meth:`FrankyCell.close_all`)."""


def franky_episode(address: str, task: Any, objects: dict[str, FloatArray], wait_s: float = 5.0) -> FrankyWorld:
    """Set up one episode: the arm to the task's start pose (franky motion, gripper open), then the objects
    placed (the scene server's reset, as a person resets a table); returns the episode's world."""
    cell = FrankyCell.get(address, FRANKY_PLACEMENT)
    err = cell.arm.move_to(task.start_pose(0), width=0.078)
    if err > 0.01:
        log.warning("franky: the start pose was reached within %.1f mm only", err * 1000)
    cell.scene.request("reset", objects)
    t_end = time.monotonic() + wait_s
    while cell.camera.read_camera() is None:
        if time.monotonic() > t_end:
            raise TimeoutError(f"no camera frame from {address} within {wait_s:g} s")
        time.sleep(0.02)
    return FrankyWorld(cell, {n: np.asarray(T, dtype=np.float64) for n, T in objects.items()})


def calibrate_franky(address: str, task_name: str = "cup_arrangement", duration_s: float = 6.0) -> Any:
    """:func:`deploy.latency.calibrate_latency` through franky at the task's start pose. The gripper's
    sinusoid is slower and smaller than the default (the Franka hand moves at most 0.05 m/s)."""
    from deploy.latency import CalibrationConfig, calibrate_latency
    from deploy.tasks import get_deploy_task

    task = get_deploy_task(task_name)
    cell = FrankyCell.get(address, FRANKY_PLACEMENT)
    cell.arm.move_to(task.start_pose(0), width=0.05)
    cfg = CalibrationConfig(duration_s=duration_s, width_center_m=0.05, width_amplitude_m=0.01,
                            gripper_frequency_hz=0.5)
    cal = calibrate_latency(cell.arm, cell.camera, cfg, proprio_s=cell.arm.config.proprio_s)
    cell.arm.move_to(task.start_pose(0))
    return cal


with contextlib.suppress(Exception):  # close the connections at interpreter exit
    import atexit

    atexit.register(FrankyCell.close_all)

"""A simulated arm with a UMI gripper and wrist camera behind :class:`deploy.arm.Arm` and :class:`deploy.arm.Camera`.

The arm is a MuJoCo model from :mod:`umi_ops.kinematics.robots` (UR5e or Franka FR3 with the UMI gripper),
stepped kinematically in simulated time at ``control_hz``: each tick the backend's trajectory of scheduled
targets is sampled, a damped-least-squares IK step on the MuJoCo model turns the TCP target into a joint
target, and the joints move towards it within their position, velocity and acceleration limits.
Deterministic: no wall clock anywhere; time passes only through :meth:`SimArm.sleep` / :meth:`SimArm.step`.

Latencies the controller does not know (:class:`SimLatencies`, seeded jitter):

- execution: a scheduled target takes effect ``arm_s`` (gripper: ``gripper_s``) after its time stamp
  (the arm tracks its trajectory sampled at ``t - arm_s``);
- proprioception: a state measured at tick time ``t`` is received at ``t + proprio_s``;
- camera: frame ``k`` is captured at ``k / fps`` and received ``camera_s`` plus an AR(1) jitter later
  (in capture order, as a capture card delivers them). A frame shows a time display (the simulated
  analogue of UMI's rolling QR code): ``displayed_time`` is its capture time. The true capture time is
  kept by the simulator (:meth:`SimArm.true_capture_time`, for evaluation only).

Alone, a SimArm has no scene: frames carry ``image=None`` unless a ``renderer`` is given. Inside a
:class:`deploy.sim_world.SimWorld` (task objects under physics, the wrist fisheye camera, a second arm)
the world steps every arm together and supplies each frame's renderer and perception (``frame_source``).
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np
from numpy.typing import NDArray

from deploy.arm import ArmState, CameraFrame, FloatArray, StateHistory, schedule_poses, schedule_widths
from deploy.trajectory import PoseTrajectory, ScalarTrajectory
from umi_ops import se3
from umi_ops.config import GripperGeometry
from umi_ops.kinematics.feasibility import RobotPlacement, default_placement
from umi_ops.kinematics.robots import TCP_SITE, UmiGripperModel, build_model, robot_spec

log = logging.getLogger(__name__)

Renderer = Callable[[mujoco.MjModel, mujoco.MjData], NDArray[np.uint8]]
# called at each frame capture with (frame index, capture time): (a renderer of that frame or None, what a
# perfect detector sees then: name -> T_cam_obj, or None)
FrameSource = Callable[[int, float], tuple[Callable[[], NDArray[np.uint8]] | None, dict[str, FloatArray] | None]]


@dataclass(frozen=True)
class SimLatencies:
    """The simulated hardware's latencies (seconds), hidden from the controller.

    camera latency of frame k: ``camera_s + j_k``, ``j`` an AR(1) process (per frame correlation
    ``camera_jitter_corr``, standard deviation ``camera_jitter_s``) clipped to ``+-camera_jitter_max_s``;
    the defaults span about 100-170 ms.
    """

    proprio_s: float = 0.004
    arm_s: float = 0.1
    gripper_s: float = 0.09
    camera_s: float = 0.135
    camera_jitter_s: float = 0.012
    camera_jitter_corr: float = 0.9
    camera_jitter_max_s: float = 0.035
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("proprio_s", "arm_s", "gripper_s", "camera_s", "camera_jitter_s", "camera_jitter_max_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite latency >= 0 s, got {v}")
        if not 0 <= self.camera_jitter_corr < 1:
            raise ValueError(f"camera_jitter_corr must be in [0, 1), got {self.camera_jitter_corr}")
        if self.camera_jitter_max_s > self.camera_s:
            raise ValueError(f"camera_jitter_max_s ({self.camera_jitter_max_s}) must not exceed camera_s "
                             f"({self.camera_s}): a frame cannot arrive before it is captured")


@dataclass(frozen=True)
class SimArmConfig:
    """The simulated arm: robot model, placement in the world, rates and actuator limits.

    control_hz: kinematic tick rate (states are measured every tick); camera_fps: wrist camera rate.
    velocity_fraction / acceleration_fraction: the fraction of the maker's joint limits the arm uses.
    gripper_speed: m/s; gripper_max_width: m. history_s: length of the state and frame ring buffers.
    truth_log_s: how much of the true trajectory (every tick) is kept for evaluation.
    """

    robot: str = "ur5e"
    placement: RobotPlacement | None = None  # None: default_placement(robot)
    q0: tuple[float, ...] | None = None  # initial joints, rad; None: the robot's home
    control_hz: float = 500.0
    camera_fps: float = 60.0
    velocity_fraction: float = 1.0
    acceleration_fraction: float = 1.0
    gripper_speed: float = 0.4
    gripper_max_width: float = GripperGeometry.max_width
    gripper_init: float = GripperGeometry.max_width
    ik_damping: float = 1e-4
    ik_iters: int = 2
    nullspace_gain: float = 0.05  # redundant arms: pull towards the start configuration in the null space, per tick
    history_s: float = 2.0
    truth_log_s: float = 120.0
    gripper: UmiGripperModel = field(default_factory=UmiGripperModel)

    def __post_init__(self) -> None:
        robot_spec(self.robot)  # validates the name
        for name in ("control_hz", "camera_fps", "velocity_fraction", "acceleration_fraction", "gripper_speed",
                     "gripper_max_width", "history_s", "truth_log_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be > 0, got {v}")
        if not 0 <= self.gripper_init <= self.gripper_max_width:
            raise ValueError(f"gripper_init must be in [0, {self.gripper_max_width}] m, got {self.gripper_init}")
        if self.ik_iters < 1:
            raise ValueError(f"ik_iters must be >= 1, got {self.ik_iters}")


class SimClock:
    """Simulated controller clock: an integer tick count at ``hz``; only its owner advances it."""

    def __init__(self, hz: float) -> None:
        self.hz = float(hz)
        self.ticks = 0

    def now(self) -> float:
        return self.ticks / self.hz

    def advance(self, n_ticks: int = 1) -> None:
        self.ticks += n_ticks


class SimArm(StateHistory):
    """A simulated arm + gripper + wrist camera (implements :class:`deploy.arm.Arm` and :class:`deploy.arm.Camera`).

    Time advances only through :meth:`sleep` (alias :meth:`step`), in whole ticks of ``1 / control_hz``.
    """

    def __init__(self, config: SimArmConfig | None = None, latencies: SimLatencies | None = None,
                 renderer: Renderer | None = None) -> None:
        self.config = config or SimArmConfig()
        self.latencies = latencies or SimLatencies()
        self.robot = self.config.robot
        self.renderer = renderer
        self._clock = SimClock(self.config.control_hz)
        self._connected = False
        self._stop_reason: str | None = None
        self.frame_source: FrameSource | None = None
        self.stepper: Callable[[int], None] | None = None  # set by a SimWorld: steps the whole world n ticks

    # --- Arm protocol -----------------------------------------------------------------------------------
    def connect(self) -> None:
        if self._connected:
            return
        cfg = self.config
        spec = robot_spec(cfg.robot)
        self.spec = spec
        self.placement = cfg.placement or default_placement(cfg.robot)
        self.T_world_base = self.placement.T_world_base(spec)
        self.model = build_model(cfg.robot, self.T_world_base, gripper=cfg.gripper, visuals=self.renderer is not None)
        self.data = mujoco.MjData(self.model)
        self._ik = mujoco.MjData(self.model)
        m = self.model
        self._qadr = np.array([m.joint(j).qposadr[0] for j in spec.joint_names])
        self._dofadr = np.array([m.joint(j).dofadr[0] for j in spec.joint_names])
        self._site = m.site(TCP_SITE).id
        self._q_min, self._q_max = np.array(spec.q_min), np.array(spec.q_max)
        self._v_max = cfg.velocity_fraction * np.array(spec.v_max)
        self._a_max = cfg.acceleration_fraction * np.array(spec.a_max)
        self._q_rest = np.array(cfg.q0 if cfg.q0 is not None else spec.home, dtype=np.float64)
        if self._q_rest.shape != (spec.n_joints,):
            raise ValueError(f"q0 must have {spec.n_joints} joints for {cfg.robot}, got {self._q_rest.shape}")
        self.q = self._q_rest.copy()
        self._q_posture = self._q_rest.copy()  # where a redundant arm's null space is pulled (teleport: its start)
        self.v = np.zeros(spec.n_joints)
        self._q_des_prev = self.q.copy()
        self.width = float(cfg.gripper_init)
        self._set_q(self.data, self.q)
        now = self._clock.now()
        self._pose_traj = PoseTrajectory(self._tcp(self.data), now - 10.0)
        self._width_traj = ScalarTrajectory(self.width, now - 10.0)
        n_hist = math.ceil(cfg.history_s * cfg.control_hz) + 1
        self._in_flight: deque[ArmState] = deque()
        self._states: deque[ArmState] = deque(maxlen=n_hist)
        self._frames_in_flight: deque[CameraFrame] = deque()
        self._frames: deque[CameraFrame] = deque(maxlen=math.ceil(cfg.history_s * cfg.camera_fps) + 1)
        self._capture_t: dict[int, float] = {}
        self._next_frame = math.ceil(now * cfg.camera_fps - 1e-9)
        self._jitter = 0.0
        self._rng = np.random.default_rng(self.latencies.seed)
        self._stall: tuple[float, float] | None = None
        n_truth = math.ceil(cfg.truth_log_s * cfg.control_hz)
        self._truth: deque[tuple[float, FloatArray, float, FloatArray]] = deque(maxlen=n_truth)
        self._connected = True
        self._measure(now)
        # the first sample is there at connect (a real client waits for it)
        self._states.append(self._in_flight.popleft())

    def close(self) -> None:
        self._connected = False

    def clock(self) -> float:
        return self._clock.now()

    def sleep(self, dt: float) -> None:
        self._require()
        n = max(1, round(dt * self.config.control_hz))
        if self.stepper is not None:
            self.stepper(n)
            return
        for _ in range(n):
            self._tick()

    step = sleep

    def schedule_waypoints(self, T_world_tcp: FloatArray, t: FloatArray) -> int:
        self._require()
        return schedule_poses(self._pose_traj, T_world_tcp, t, self.clock(), self._stop_reason is not None)

    def schedule_gripper(self, width: FloatArray, t: FloatArray) -> int:
        self._require()
        return schedule_widths(self._width_traj, width, t, self.clock(), self._stop_reason is not None,
                               self.config.gripper_max_width)

    def stop(self, reason: str) -> None:
        self._require()
        if self._stop_reason is None:
            log.warning("%s arm stopped at t=%.3f s: %s", self.robot, self.clock(), reason)
            self._stop_reason = reason
        self.v[:] = 0.0
        self._q_des_prev = self.q.copy()
        now = self.clock()
        self._pose_traj = PoseTrajectory(self._tcp(self.data), now - 10.0)
        self._width_traj = ScalarTrajectory(self.width, now - 10.0)

    @property
    def stop_reason(self) -> str | None:
        return self._stop_reason

    # --- Camera protocol --------------------------------------------------------------------------------
    def read_camera(self) -> CameraFrame | None:
        self._require()
        return self._frames[-1] if self._frames else None

    def recent_frames(self, n: int) -> list[CameraFrame]:
        self._require()
        return list(self._frames)[-n:] if n > 0 else []

    # --- simulator only: fault injection and ground truth (never used by the controller) ----------------
    def teleport(self, T_world_tcp: FloatArray, iters: int = 300, tol: float = 1e-4) -> float:
        """Put the arm at rest at the joints that reach ``T_world_tcp`` (IK from the rest pose, then from the
        robot's further IK seeds until one converges); the set-up before an episode. Returns the remaining
        position error (m); raises ValueError if above 1 mm."""
        self._require()
        T = np.asarray(T_world_tcp, dtype=np.float64)
        self._q_posture = self._q_rest.copy()
        best: tuple[float, FloatArray] | None = None
        for seed in (self._q_rest, *(np.array(s, dtype=np.float64) for s in self.spec.ik_seeds)):
            q = seed.copy()
            for _ in range(iters):
                self.q = q
                q = self._solve_ik(T)
                self._set_q(self._ik, q)
                e = float(np.linalg.norm(self._tcp(self._ik)[:3, 3] - T[:3, 3]))
                if e < tol:
                    break
            if best is None or e < best[0]:
                best = (e, q.copy())
            if e < tol:
                break
        assert best is not None
        q = best[1]
        # the same pose with every joint as near its rest angle as a whole turn allows (IK drifts by turns)
        turns = np.round((q - self._q_rest) / (2 * np.pi))
        q_near = q - 2 * np.pi * turns
        ok = (q_near >= self._q_min) & (q_near <= self._q_max)
        q = np.where(ok, q_near, q)
        # from here on the null space is pulled towards this start configuration, not towards home: the arm stays on
        # the IK branch it starts on, as the feasibility check's posture task keeps it, and does not begin an
        # episode by sliding along its null space (at a start pose near the base the pull towards home drove the
        # FR3's elbow into its limit and the TCP 36 mm off within half a second)
        self._q_posture = q.copy()
        self.q, self.v, self._q_des_prev = q.copy(), np.zeros_like(q), q.copy()
        self._set_q(self.data, self.q)
        err = float(np.linalg.norm(self._tcp(self.data)[:3, 3] - T[:3, 3]))
        if err > 1e-3:
            raise ValueError(f"{self.robot}: cannot reach the start pose {np.round(T[:3, 3], 3).tolist()} "
                             f"(IK error {err * 1000:.1f} mm)")
        now = self.clock()
        self._pose_traj = PoseTrajectory(self._tcp(self.data), now - 10.0)
        self._in_flight.clear()
        self._states.clear()
        self._truth.clear()
        self._measure(now)
        self._states.append(self._in_flight.popleft())
        return err

    def stall_camera(self, t_start: float, t_end: float = math.inf) -> None:
        """Frames captured in ``[t_start, t_end)`` are never delivered (a camera or capture-card stall)."""
        self._stall = (t_start, t_end)

    def true_capture_time(self, frame_idx: int) -> float:
        return self._capture_t[frame_idx]

    def truth(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """The true trajectory, every tick: times (N,) s, T_world_tcp (N, 4, 4), width (N,) m, q (N, n_joints)."""
        t = np.array([x[0] for x in self._truth])
        T = np.stack([x[1] for x in self._truth])
        w = np.array([x[2] for x in self._truth])
        q = np.stack([x[3] for x in self._truth])
        return t, T, w, q

    # --- internals ----------------------------------------------------------------------------------------
    def _require(self) -> None:
        if not self._connected:
            raise RuntimeError(f"{self.robot} sim arm: call connect() first")

    def _set_q(self, d: mujoco.MjData, q: FloatArray) -> None:
        d.qpos[self._qadr] = q
        mujoco.mj_kinematics(self.model, d)

    def tcp_pose(self) -> FloatArray:
        """The TCP pose (4x4) now, in the frame the arm believes its base stands in (simulator side)."""
        return self._tcp(self.data)

    def _tcp(self, d: mujoco.MjData) -> FloatArray:
        return se3.make_T(d.site_xmat[self._site].reshape(3, 3).copy(), d.site_xpos[self._site].copy())

    def _solve_ik(self, T_target: FloatArray) -> FloatArray:
        """Joint target for ``T_target`` (world): ``ik_iters`` damped-least-squares steps from the current q."""
        m, d, cfg = self.model, self._ik, self.config
        q = self.q.copy()
        n = len(q)
        q_target = np.empty(4)
        mujoco.mju_mat2Quat(q_target, T_target[:3, :3].flatten())
        jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        q_site, dq_local = np.empty(4), np.empty(3)
        for _ in range(cfg.ik_iters):
            d.qpos[self._qadr] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            R = d.site_xmat[self._site].reshape(3, 3)
            mujoco.mju_mat2Quat(q_site, d.site_xmat[self._site])
            mujoco.mju_subQuat(dq_local, q_target, q_site)  # rotation from the site to the target, site frame
            err = np.concatenate([T_target[:3, 3] - d.site_xpos[self._site], R @ dq_local])
            mujoco.mj_jacSite(m, d, jacp, jacr, self._site)
            J = np.vstack([jacp[:, self._dofadr], jacr[:, self._dofadr]])  # (6, n)
            JJt = J @ J.T + cfg.ik_damping * np.eye(6)
            dq = J.T @ np.linalg.solve(JJt, err)
            if n > 6 and cfg.nullspace_gain > 0:
                N = np.eye(n) - J.T @ np.linalg.solve(JJt, J)
                dq += N @ (cfg.nullspace_gain * (self._q_posture - q))
            q = np.clip(q + dq, self._q_min, self._q_max)
        return q

    def _tick(self) -> None:
        self.advance()
        self.sense()

    def advance(self) -> None:
        """One tick of the arm's own motion (a world calls this for every arm, then steps physics, then sense)."""
        cfg, lat = self.config, self.latencies
        dt = 1.0 / cfg.control_hz
        self._clock.advance()
        now = self._clock.now()
        if self._stop_reason is None:
            q_des = self._solve_ik(self._pose_traj.sample(now - lat.arm_s))
            # feedforward of the target's own motion, plus the fastest closing of the error left from the
            # previous tick that still stops on the target under the acceleration limit
            v_ff = (q_des - self._q_des_prev) / dt
            e = self._q_des_prev - self.q
            self._q_des_prev = q_des
            v_des = v_ff + np.sign(e) * np.minimum(np.abs(e) / dt, np.sqrt(2.0 * self._a_max * np.abs(e)))
            v_des = np.clip(v_des, -self._v_max, self._v_max)
            self.v = np.clip(v_des, self.v - self._a_max * dt, self.v + self._a_max * dt)
            q_new = self.q + self.v * dt
            hit = (q_new < self._q_min) | (q_new > self._q_max)
            self.q = np.clip(q_new, self._q_min, self._q_max)
            self.v[hit] = 0.0
            w_des = float(np.clip(self._width_traj.sample(now - lat.gripper_s), 0.0, cfg.gripper_max_width))
            step = cfg.gripper_speed * dt
            self.width += float(np.clip(w_des - self.width, -step, step))
            self._pose_traj.forget_before(now - lat.arm_s - 1.0)
            self._width_traj.forget_before(now - lat.gripper_s - 1.0)
        self._set_q(self.data, self.q)

    def sense(self) -> None:
        """Measure the state, capture due frames, deliver what has arrived (after :meth:`advance`)."""
        now = self._clock.now()
        self._measure(now)
        self._capture_frames(now)
        while self._in_flight and self._in_flight[0].t_receive <= now + 1e-12:
            self._states.append(self._in_flight.popleft())
        while self._frames_in_flight and self._frames_in_flight[0].t_receive <= now + 1e-12:
            self._frames.append(self._frames_in_flight.popleft())

    def _measure(self, now: float) -> None:
        T = self._tcp(self.data)
        self._truth.append((now, T, self.width, self.q.copy()))
        self._in_flight.append(ArmState(q=self.q.copy(), T_world_tcp=T, T_world_base=self.T_world_base.copy(),
                                        gripper_width=self.width, t_receive=now + self.latencies.proprio_s,
                                        t_measured=now))

    def _capture_frames(self, now: float) -> None:
        cfg, lat = self.config, self.latencies
        while self._next_frame / cfg.camera_fps <= now + 1e-12:
            k = self._next_frame
            self._next_frame += 1
            t_cap = k / cfg.camera_fps
            rho = lat.camera_jitter_corr
            self._jitter = rho * self._jitter + math.sqrt(1 - rho * rho) * lat.camera_jitter_s * float(
                self._rng.standard_normal())
            j = float(np.clip(self._jitter, -lat.camera_jitter_max_s, lat.camera_jitter_max_s))
            t_rec = t_cap + lat.camera_s + j
            if self._frames_in_flight:  # delivered in capture order
                t_rec = max(t_rec, self._frames_in_flight[-1].t_receive)
            elif self._frames:
                t_rec = max(t_rec, self._frames[-1].t_receive)
            self._capture_t[k] = t_cap
            if self._stall is not None and self._stall[0] <= t_cap < self._stall[1]:
                continue
            image = self.renderer(self.model, self.data) if self.renderer is not None else None
            render, scene = self.frame_source(k, t_cap) if self.frame_source is not None else (None, None)
            self._frames_in_flight.append(CameraFrame(frame_idx=k, t_receive=t_rec, image=image,
                                                      displayed_time=t_cap, scene=scene, render=render))

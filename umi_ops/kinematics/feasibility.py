"""Can a robot arm replay a demonstration? IK, joint limits, joint speed and collisions per step.

A demo is a TCP trajectory ``T_world_tcp`` (N,4,4) in the world (table tag) frame with its step
times ``t_s`` (N,) in seconds. The arm stands at a :class:`RobotPlacement`; the check solves IK
step by step with mink, each step warm-started from the previous one and constrained to the joint
speed limits: the joints may move at most ``velocity_fraction * v_max * dt`` in a step whose execution
time (``demo time / speed``) is ``dt`` (:class:`_StepBox`), so the IK cannot jump between branches
or swing a redundant arm's elbow faster than it can move. A step whose pose the speed-limited IK
cannot reach fails with "cannot follow within the joint velocity limits" when the pose is reachable
without the limit, otherwise on reach, a joint limit or a singularity. A posture task pulls the
redundancy towards the previous step's configuration. The check also looks at self-collisions and
collisions with the table (a box whose top is the world plane z = 0), and optionally the joint
acceleration. The first offending step and a readable reason come back in a :class:`FeasibilityResult`.

Several first-step IK seeds (the robot's home and its :attr:`RobotSpec.ik_seeds`) give different
IK branches (elbow up/down and swung out, wrist flips); they are tracked in order of the first pose's
joint-limit margin (largest first, at most ``max_seeds``); the first branch that makes the whole
trajectory feasible wins, otherwise the branch that got furthest is reported.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields
from functools import lru_cache, partial
from typing import Any

import mink
import mujoco
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation, Slerp

from umi_ops import se3
from umi_ops.kinematics.robots import (
    TABLE_GEOM,
    TCP_SITE,
    RobotSpec,
    TableBox,
    ToolMount,
    UmiGripperModel,
    build_model,
    robot_spec,
)

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class RobotPlacement:
    """Where the robot's base stands in the world (table tag) frame.

    ``x, y, z`` (m) is the base origin (the foot of its first joint axis); ``yaw`` (rad) is the heading
    of the robot's front in the world xy-plane, counter-clockwise from world +x (pi/2 = facing +y);
    the base's own notion of front is :attr:`RobotSpec.forward_yaw`.

    Default: at the demonstrator's right, just off the table's near edge (x = 0.35, y = -0.45, on the
    table plane), facing the middle of the task area (yaw 128 deg). A search over bases along the
    demonstrator's side of the table (x in [0, 0.55], y in [-0.65, -0.4], yaw in [90, 160] deg) found
    none that makes every default cup_arrangement demo feasible: straight in front of the demonstrator
    (0, -0.6) the first poses sit over the base and the place poses of the half-turn demos (the gripper
    turned ~180 deg to face the demonstrator) are 0.94 m from the shoulder, beyond both arms' reach;
    further from the table fails more demos on reach; the yaw hardly matters (joint 1 takes it up). The
    corner chosen here keeps every pose within 0.25-0.82 m of the base. The demos that still fail are
    listed in tests/kinematics.
    """

    x: float = 0.35
    y: float = -0.45
    z: float = 0.0
    yaw: float = math.radians(128.0)

    def T_world_base(self, robot: str | RobotSpec) -> FloatArray:
        """4x4 pose of ``robot``'s base frame in the world."""
        spec = robot if isinstance(robot, RobotSpec) else robot_spec(robot)
        c, s = math.cos(self.yaw - spec.forward_yaw), math.sin(self.yaw - spec.forward_yaw)
        return se3.make_T(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), np.array([self.x, self.y, self.z]))

    @classmethod
    def from_xyz_yaw(cls, xyz: Sequence[float], yaw_deg: float) -> RobotPlacement:
        """From a base position ``(x, y, z)`` (m, world) and a heading ``yaw_deg`` (degrees)."""
        if len(xyz) != 3:
            raise ValueError(f"RobotPlacement.from_xyz_yaw: xyz must have 3 values, got {len(xyz)}")
        return cls(x=float(xyz[0]), y=float(xyz[1]), z=float(xyz[2]), yaw=math.radians(float(yaw_deg)))

    def xyz_yaw(self) -> tuple[tuple[float, float, float], float]:
        """``((x, y, z) m, yaw degrees)``, the inverse of :meth:`from_xyz_yaw`."""
        return (self.x, self.y, self.z), math.degrees(self.yaw)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RobotPlacement:
        """From a config mapping ``{x, y, z, yaw}`` (any subset; ``yaw_deg`` is accepted instead of ``yaw``)."""
        d = dict(d)
        if "yaw_deg" in d:
            d["yaw"] = math.radians(float(d.pop("yaw_deg")))
        unknown = set(d) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"RobotPlacement: unknown keys {sorted(unknown)}; expected x, y, z, yaw (or yaw_deg)")
        return cls(**{k: float(v) for k, v in d.items()})


DEFAULT_PLACEMENT = RobotPlacement()


def default_placement(robot: str, arm: int = 0, n_arms: int = 1) -> RobotPlacement:
    """The default base placement of ``robot`` for arm ``arm`` of ``n_arms`` (see :class:`RobotPlacement`).

    One arm: :data:`DEFAULT_PLACEMENT`, at the demonstrator's right. Two arms (bimanual sessions, gripper 0
    = the demonstrator's left hand, world -x): arm 1 stands at :data:`DEFAULT_PLACEMENT` and arm 0 at its
    mirror image in the world x = 0 plane (x -> -x, yaw -> pi - yaw).
    """
    robot_spec(robot)  # validates the name
    if n_arms not in (1, 2):
        raise ValueError(f"default_placement: n_arms must be 1 or 2, got {n_arms}")
    if not 0 <= arm < n_arms:
        raise ValueError(f"default_placement: arm must be in [0, {n_arms - 1}] for n_arms={n_arms}, got {arm}")
    if n_arms == 2 and arm == 0:
        p = DEFAULT_PLACEMENT
        return RobotPlacement(x=-p.x, y=p.y, z=p.z, yaw=math.pi - p.yaw)
    return DEFAULT_PLACEMENT


@dataclass(frozen=True)
class FeasibilityConfig:
    """How strictly a demo is checked.

    speed: execution speed factor; the robot runs the trajectory in ``demo time / speed`` seconds.
    pos_tol, rot_tol_deg: IK must reach every TCP pose within these (m, degrees).
    velocity_fraction / acceleration_fraction: the fraction of each joint's limit a step may use.
    table_clearance: every robot and gripper geom must stay this far (m) above the table top.
    """

    speed: float = 1.0
    pos_tol: float = 0.002
    rot_tol_deg: float = 1.0
    velocity_fraction: float = 0.9
    check_acceleration: bool = False
    acceleration_fraction: float = 1.0
    check_self_collision: bool = True
    check_table_collision: bool = True
    table_clearance: float = 0.005
    table: TableBox = field(default_factory=TableBox)
    mount: ToolMount | None = None  # T_flange_tcp; None: the robot's default (RobotSpec.mount)
    gripper: UmiGripperModel = field(default_factory=UmiGripperModel)
    max_iters: int = 25  # IK iterations per step (warm-started)
    max_iters_first: int = 300  # IK iterations for the first step of each seed
    max_seeds: int = 6  # IK branches tracked at most (first-step solutions, largest joint-limit margin first)
    ik_damping: float = 1e-3  # Levenberg-Marquardt damping of each IK step (keeps wrist/elbow from spinning)
    posture_cost: float = 0.02  # pull towards the seed's posture (redundancy resolution), before a final pure-TCP solve
    posture_iters: int = 2  # IK iterations per step with the posture task, before the pure-TCP ones
    posture_target: str = "previous"  # what the posture task pulls towards: "previous" step's q or the "start" q
    speed_limited_ik: bool = True  # keep each step's IK within the joint speed limits (no jumps between branches)

    def __post_init__(self) -> None:
        if not self.speed > 0:
            raise ValueError(f"speed must be > 0, got {self.speed}")
        if not (self.pos_tol > 0 and self.rot_tol_deg > 0):
            raise ValueError(f"IK tolerances must be > 0, got {self.pos_tol} m, {self.rot_tol_deg} deg")
        for name in ("velocity_fraction", "acceleration_fraction"):
            v = getattr(self, name)
            if not 0 < v <= 1.5:
                raise ValueError(f"{name} must be in (0, 1.5], got {v}")
        if self.table_clearance < 0:
            raise ValueError(f"table_clearance must be >= 0 m, got {self.table_clearance}")
        if self.max_iters < 1 or self.max_iters_first < 1 or self.max_seeds < 1:
            raise ValueError(f"max_iters, max_iters_first and max_seeds must be >= 1, got {self}")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FeasibilityConfig:
        """From a YAML-style mapping; ``table``, ``mount`` and ``gripper`` may be nested mappings."""
        d = dict(d)
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"FeasibilityConfig: unknown keys {sorted(unknown)}; expected some of {sorted(known)}")
        if isinstance(d.get("table"), dict):
            d["table"] = TableBox(**_tuples(d["table"]))
        if isinstance(d.get("mount"), dict):
            d["mount"] = ToolMount.from_dict(d["mount"])
        if isinstance(d.get("gripper"), dict):
            d["gripper"] = UmiGripperModel(**_tuples(d["gripper"]))
        return cls(**d)


def _tuples(d: dict[str, Any]) -> dict[str, Any]:
    """YAML lists -> tuples (the frozen dataclasses hold tuples so that they hash)."""
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}


@dataclass
class FeasibilityResult:
    """The outcome of :func:`check_trajectory`.

    ``q`` (N, n_joints) rad holds the joint path of the reported IK branch, NaN from the first step it
    could not solve; ``step``/``t_s`` locate the first offending step (None when feasible).
    ``max_velocity_fraction`` is the largest |dq/dt| / v_max over the solved steps at ``speed``.
    """

    robot: str
    feasible: bool
    step: int | None
    t_s: float | None
    reason: str | None
    q: FloatArray  # (N, n_joints)
    speed: float
    max_velocity_fraction: float
    max_pos_err: float  # m, over the solved steps
    max_rot_err_deg: float
    seed: int  # index of the first-step seed of the reported branch (0 = home)
    attempts: int


@lru_cache(maxsize=16)
def _cached_model(robot: str, placement: RobotPlacement, mount: ToolMount | None, gripper: UmiGripperModel,
                  table: TableBox | None) -> mujoco.MjModel:
    spec = robot_spec(robot)
    T_world_base = placement.T_world_base(spec)
    if table is not None:  # the robot's base stands on the table plane: make the box reach under it
        table = table.covering(T_world_base[:2, 3], margin=0.15)
    return build_model(robot, T_world_base, mount=mount, gripper=gripper, table=table, visuals=False)


class _StepBox(mink.Limit):
    """The joint speed limit of one trajectory step as an IK constraint.

    mink's :class:`mink.VelocityLimit` bounds the displacement of a single QP step (``|dq| <= v dt``); the
    IK of a trajectory step runs several QP iterations, so this limit bounds their sum instead: every
    iteration keeps ``|q - q_prev| <= half_width`` (rad, per joint), with ``half_width = velocity_fraction *
    v_max * dt`` for the step's execution time ``dt``. The IK then cannot jump to another branch or swing
    the redundancy faster than the joints can move; inactive (no constraint) until :meth:`set`.
    """

    def __init__(self, nv: int) -> None:
        self._G = np.vstack([np.eye(nv), -np.eye(nv)])
        self.lower: FloatArray | None = None
        self.upper: FloatArray | None = None

    def set(self, q_prev: FloatArray | None, half_width: FloatArray | None = None) -> None:
        """Centre the box on ``q_prev`` (rad) with ``half_width`` (rad); ``None`` switches it off."""
        if q_prev is None or half_width is None:
            self.lower = self.upper = None
        else:
            self.lower, self.upper = q_prev - half_width, q_prev + half_width

    def compute_qp_inequalities(self, configuration: mink.Configuration, dt: float) -> mink.Constraint:
        del dt  # the box is in configuration space: the step's time went into its width
        if self.lower is None or self.upper is None:
            return mink.Constraint()
        q = configuration.q
        return mink.Constraint(G=self._G, h=np.concatenate([np.maximum(self.upper - q, 0.0),
                                                            np.maximum(q - self.lower, 0.0)]))


class _Tracker:
    """IK, limit and collision checks for one robot model; reused across seeds of one trajectory."""

    def __init__(self, spec: RobotSpec, placement: RobotPlacement, cfg: FeasibilityConfig) -> None:
        self.spec = spec
        self.cfg = cfg
        table = cfg.table if cfg.check_table_collision else None
        self.model = _cached_model(spec.name, placement, cfg.mount, cfg.gripper, table)
        m = self.model
        self.qadr = np.array([m.joint(j).qposadr[0] for j in spec.joint_names])
        if len(self.qadr) != m.nq:
            raise ValueError(f"robot {spec.name}: model has {m.nq} dofs, spec names {len(self.qadr)} joints")
        self.configuration = mink.Configuration(m)
        self.data = self.configuration.data
        self.task = mink.FrameTask(TCP_SITE, "site", position_cost=1.0, orientation_cost=0.3, lm_damping=1e-3)
        self.box = _StepBox(m.nv)
        self.limits: list[mink.Limit] = [mink.ConfigurationLimit(m, gain=0.95), self.box]
        self.posture: mink.PostureTask | None = None
        if cfg.posture_cost > 0:  # the wrist roll (last joint) turns freely: it carries the demo's turns
            cost = np.full(m.nv, cfg.posture_cost)
            cost[m.joint(spec.joint_names[-1]).dofadr[0]] = 0.0
            self.posture = mink.PostureTask(m, cost=cost)
        self.site_id = m.site(TCP_SITE).id
        self.q_min = np.array(spec.q_min)
        self.q_max = np.array(spec.q_max)
        self.table_geom = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, TABLE_GEOM)
        if self.table_geom >= 0:
            m.geom_margin[self.table_geom] = cfg.table_clearance
        shoulder = m.body(spec.grounded_bodies[-1]).id
        self.data.qpos[:] = 0.0
        mujoco.mj_kinematics(m, self.data)
        self.shoulder_world = self.data.xpos[shoulder].copy()  # on the first joint axis, world frame
        self.T_flange_tcp = (cfg.mount or spec.mount).T_flange_tcp
        self.T_tcp_flange = se3.inv(self.T_flange_tcp)
        self.pos_tol = cfg.pos_tol
        self.rot_tol = math.radians(cfg.rot_tol_deg)

    def tcp_error(self, T_target: FloatArray) -> tuple[float, float]:
        """(position error m, rotation error rad) of the current TCP against ``T_target``."""
        p = self.data.site_xpos[self.site_id]
        R = self.data.site_xmat[self.site_id].reshape(3, 3)
        dp = float(np.linalg.norm(T_target[:3, 3] - p))
        c = 0.5 * (float(np.trace(R.T @ T_target[:3, :3])) - 1.0)
        return dp, math.acos(max(-1.0, min(1.0, c)))

    def solve(self, T_target: FloatArray, q0: FloatArray, iters: int, half_width: FloatArray | None = None,
              posture: FloatArray | None = None) -> tuple[FloatArray, float, float]:
        """IK from ``q0`` towards ``T_target`` (world); returns q and the residual (m, rad).

        ``half_width`` (rad per joint): keep every iterate within ``q0 +- half_width`` (the joint speed
        limit of a trajectory step, see :class:`_StepBox`); None: unbounded. A few iterations with the
        posture task first, pulling towards ``posture`` (default ``q0``): they resolve the redundancy and
        the wrist near where the arm already is; then pure TCP iterations remove the small residual the
        posture task leaves.
        """
        cfgn = self.configuration
        cfgn.update(q0)
        self.box.set(q0, half_width)
        self.task.set_target(mink.SE3.from_matrix(T_target))
        if self.posture is not None:
            self.posture.set_target(q0 if posture is None else posture)
        inner_p, inner_r = 0.25 * self.pos_tol, 0.25 * self.rot_tol
        dp, dr = self.tcp_error(T_target)
        with_posture: list[mink.Task] = [self.task] if self.posture is None else [self.task, self.posture]
        n_posture = self.cfg.posture_iters if self.posture is not None else 0
        for k in range(iters):
            tasks = with_posture if k < n_posture else [self.task]
            if k >= n_posture and dp < inner_p and dr < inner_r:
                break
            v = mink.solve_ik(cfgn, tasks, 1.0, "daqp", damping=self.cfg.ik_damping, limits=self.limits)
            cfgn.integrate_inplace(v, 1.0)
            dp_new, dr_new = self.tcp_error(T_target)
            if (k >= n_posture and dp_new > 0.999 * dp and dr_new > 0.999 * dr
                    and dp < self.pos_tol and dr < self.rot_tol):
                dp, dr = dp_new, dr_new
                break  # no more progress, and good enough
            dp, dr = dp_new, dr_new
        self.box.set(None)
        return cfgn.q.copy(), dp, dr

    def solve_from_seed(self, T_target: FloatArray, seed: FloatArray, n_sub: int, iters: int
                        ) -> tuple[FloatArray, float, float]:
        """IK of a first step: walk the TCP from the seed's pose to ``T_target`` in ``n_sub`` interpolated
        poses (so the solution stays on the seed's branch), then converge with up to ``iters`` iterations."""
        self.configuration.update(seed)
        T0 = se3.make_T(self.data.site_xmat[self.site_id].reshape(3, 3), self.data.site_xpos[self.site_id])
        key = Rotation.from_matrix(np.stack([T0[:3, :3], T_target[:3, :3]]))
        slerp = Slerp([0.0, 1.0], key)
        q = np.asarray(seed, dtype=np.float64)
        for s in np.linspace(0.0, 1.0, n_sub + 1)[1:]:
            Ts = se3.make_T(slerp(s).as_matrix(), (1 - s) * T0[:3, 3] + s * T_target[:3, 3])
            q, _, _ = self.solve(Ts, q, 4, posture=seed)
        return self.solve(T_target, q, iters, posture=seed)

    def collision(self) -> str | None:
        """A description of the first contact at the configuration last solved, or None."""
        m, d = self.model, self.data
        mujoco.mj_collision(m, d)
        for i in range(d.ncon):
            c = d.contact[i]
            g1, g2 = int(c.geom1), int(c.geom2)
            if self.table_geom in (g1, g2):
                if not self.cfg.check_table_collision:
                    continue
                g = g2 if g1 == self.table_geom else g1
                body = m.body(m.geom_bodyid[g]).name
                z = float(c.pos[2])
                return (f"collision with the table ({body} geom {m.geom(g).name or g} at z={z:+.3f} m, "
                        f"clearance {self.cfg.table_clearance * 1000:.0f} mm)")
            if self.cfg.check_self_collision and c.dist < 0:
                b1, b2 = m.body(m.geom_bodyid[g1]).name, m.body(m.geom_bodyid[g2]).name
                return f"self-collision between {b1} and {b2} (penetration {-c.dist * 1000:.1f} mm)"
        return None

    def ik_failure(self, T_target: FloatArray, q: FloatArray, dp: float, dr: float) -> str:
        resid = f"IK leaves {dp * 1000:.0f} mm / {math.degrees(dr):.1f} deg"
        p_flange = (T_target @ self.T_tcp_flange)[:3, 3]
        dist = float(np.linalg.norm(p_flange - self.shoulder_world))
        if dist > self.spec.reach:
            return (f"TCP out of reach: flange target {dist:.2f} m from the shoulder (reach {self.spec.reach:.3f} m); "
                    f"{resid}")
        at_limit = [self.spec.joint_names[j] for j in range(len(q))
                    if q[j] - self.q_min[j] < 0.02 or self.q_max[j] - q[j] < 0.02]
        if at_limit:
            return f"joint limit: {', '.join(at_limit)} at its limit; {resid}"
        return f"TCP out of reach of this IK branch (singularity or workspace boundary): {resid}"


    def tracking_failure(self, where: str, T_target: FloatArray, q_prev: FloatArray, q: FloatArray, dp: float,
                         dr: float, dt: float) -> str:
        """Why a trajectory step's IK (from ``q_prev``, within ``dt`` s) left a residual: joint speed or reach.

        Solves again without the speed limit: if the pose is reachable from there, the arm could be at the
        pose but not that soon (velocity); otherwise it is a reach, joint-limit or singularity failure.
        """
        if not self.cfg.speed_limited_ik:
            return f"{where}: {self.ik_failure(T_target, q, dp, dr)}"
        q_free, dp_f, dr_f = self.solve(T_target, q, self.cfg.max_iters_first)
        if dp_f > self.pos_tol or dr_f > self.rot_tol:
            return f"{where}: {self.ik_failure(T_target, q_free, dp_f, dr_f)}"
        v_lim = self.cfg.velocity_fraction * np.asarray(self.spec.v_max)
        v = np.abs(q_free - q_prev) / dt
        j = int(np.argmax(v / v_lim))
        return (f"{where}: cannot follow within the joint velocity limits at speed {self.cfg.speed:g}x: with every joint at "
                f"most {self.cfg.velocity_fraction:.0%} of its limit the IK leaves {dp * 1000:.0f} mm / "
                f"{math.degrees(dr):.1f} deg; the nearest solution needs joint {self.spec.joint_names[j]} velocity "
                f"{v[j]:.2f} rad/s (limit {v_lim[j]:.2f} rad/s)")


def _fmt_step(i: int, t: float) -> str:
    return f"step {i} (t={t:.2f} s)"


@dataclass
class _Attempt:
    q: FloatArray
    fail_step: int | None
    reason: str | None
    max_vel_frac: float
    max_pos_err: float
    max_rot_err: float
    seed: int
    explain: Callable[[], str] | None = None  # works out ``reason`` when it is None (see _track)

    def why(self) -> str | None:
        return self.explain() if self.reason is None and self.explain is not None else self.reason


def _track(tr: _Tracker, T: FloatArray, t_exec: FloatArray, t_demo: FloatArray, q_first: FloatArray,
           first_err: tuple[float, float], seed: int) -> _Attempt:
    spec, cfg = tr.spec, tr.cfg
    n = len(T)
    q = np.full((n, spec.n_joints), np.nan)
    v_lim = cfg.velocity_fraction * np.asarray(spec.v_max)
    a_lim = cfg.acceleration_fraction * np.asarray(spec.a_max)
    v_max = np.asarray(spec.v_max)
    max_vf, max_p, max_r = 0.0, 0.0, 0.0
    v_prev: FloatArray | None = None
    for i in range(n):
        if i == 0:
            qi, dp, dr = q_first, *first_err
            tr.configuration.update(qi)
        else:
            dt = t_exec[i] - t_exec[i - 1]
            half = v_lim * dt if cfg.speed_limited_ik else None
            posture = q[i - 1] if cfg.posture_target == "previous" else q[0]
            qi, dp, dr = tr.solve(T[i], q[i - 1], cfg.max_iters, half_width=half, posture=posture)
        if dp > tr.pos_tol or dr > tr.rot_tol:
            if i == 0:
                return _Attempt(q, i, f"{_fmt_step(i, t_demo[i])}: {tr.ik_failure(T[i], qi, dp, dr)}",
                                max_vf, max_p, max_r, seed)
            # the reason costs a full IK solve: worked out only for the branch that gets reported
            return _Attempt(q, i, None, max_vf, max_p, max_r, seed,
                            partial(tr.tracking_failure, _fmt_step(i, t_demo[i]), T[i], q[i - 1].copy(), qi, dp, dr, dt))
        if np.any(qi < tr.q_min - 1e-6) or np.any(qi > tr.q_max + 1e-6):
            j = int(np.argmax(np.maximum(tr.q_min - qi, qi - tr.q_max)))
            return _Attempt(q, i, f"{_fmt_step(i, t_demo[i])}: joint limit: {spec.joint_names[j]} at "
                            f"{qi[j]:.3f} rad outside [{tr.q_min[j]:.3f}, {tr.q_max[j]:.3f}]", max_vf, max_p, max_r, seed)
        if i > 0:
            v = (qi - q[i - 1]) / dt
            over = np.abs(v) - v_lim * (1 + 1e-6)
            if np.any(over > 0):
                j = int(np.argmax(over / v_lim))
                return _Attempt(q, i, f"{_fmt_step(i, t_demo[i])}: joint {spec.joint_names[j]} velocity "
                                f"{abs(v[j]):.2f} rad/s exceeds {v_lim[j]:.2f} rad/s "
                                f"({cfg.velocity_fraction:.0%} of its {v_max[j]:.2f} rad/s limit) at speed "
                                f"{cfg.speed:g}x", max_vf, max_p, max_r, seed)
            max_vf = max(max_vf, float(np.max(np.abs(v) / v_max)))
            if cfg.check_acceleration and v_prev is not None:
                a = (v - v_prev) / (0.5 * (t_exec[i] - t_exec[i - 2]))
                over = np.abs(a) - a_lim
                if np.any(over > 0):
                    j = int(np.argmax(over / a_lim))
                    return _Attempt(q, i, f"{_fmt_step(i, t_demo[i])}: joint {spec.joint_names[j]} acceleration "
                                    f"{abs(a[j]):.1f} rad/s^2 exceeds {a_lim[j]:.1f} rad/s^2 at speed "
                                    f"{cfg.speed:g}x", max_vf, max_p, max_r, seed)
            v_prev = v
        hit = tr.collision()
        if hit is not None:
            return _Attempt(q, i, f"{_fmt_step(i, t_demo[i])}: {hit}", max_vf, max_p, max_r, seed)
        q[i] = qi
        max_p, max_r = max(max_p, dp), max(max_r, dr)
    return _Attempt(q, None, None, max_vf, max_p, max_r, seed)


def check_trajectory(
    robot: str,
    T_world_tcp: FloatArray,
    t_s: FloatArray,
    placement: RobotPlacement | None = None,
    config: FeasibilityConfig | None = None,
) -> FeasibilityResult:
    """Check whether ``robot`` at ``placement`` can follow the TCP poses ``T_world_tcp`` (N,4,4; world frame,
    metres) at times ``t_s`` (N,) seconds of demo time, run at ``config.speed``.

    Returns the first offending step and a reason, the joint path ``q`` (N, n_joints) rad of the best
    IK branch, and its largest joint velocity as a fraction of the limits.
    """
    spec = robot_spec(robot)
    cfg = config or FeasibilityConfig()
    place = placement or default_placement(robot)
    T = np.asarray(T_world_tcp, dtype=np.float64)
    t = np.asarray(t_s, dtype=np.float64)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) == 0:
        raise ValueError(f"robot {robot}: T_world_tcp must be (N,4,4) with N >= 1, got {T.shape}")
    if t.shape != (len(T),):
        raise ValueError(f"robot {robot}: t_s must be ({len(T)},) to match T_world_tcp, got {t.shape}")
    if not np.all(np.isfinite(T)) or not np.all(np.isfinite(t)):
        raise ValueError(f"robot {robot}: T_world_tcp and t_s must be finite")
    if len(t) > 1 and not np.all(np.diff(t) > 0):
        i = int(np.argmin(np.diff(t) > 0)) + 1
        raise ValueError(f"robot {robot}: t_s must increase strictly; step {i} has t={t[i]:.4f} s after {t[i - 1]:.4f} s")
    t_exec = (t - t[0]) / cfg.speed
    tr = _Tracker(spec, place, cfg)
    seeds = [np.asarray(spec.home), *(np.asarray(s) for s in spec.ik_seeds)]
    branches: list[tuple[int, FloatArray, float, float]] = []  # (seed index, q0, residual m, rad)
    for k, seed in enumerate(seeds):
        q0, dp, dr = tr.solve_from_seed(T[0], seed, 10, cfg.max_iters_first)
        if not any(np.max(np.abs(q0 - b[1])) < 0.05 for b in branches):  # else: a branch already found
            branches.append((k, q0, dp, dr))

    def rank(b: tuple[int, FloatArray, float, float]) -> tuple[bool, float]:
        """Solved first, then the largest joint-limit margin (rad) of the first pose."""
        solved = b[2] <= tr.pos_tol and b[3] <= tr.rot_tol
        return (not solved, -float(np.min(np.minimum(b[1] - tr.q_min, tr.q_max - b[1]))))

    branches.sort(key=rank)
    best: _Attempt | None = None
    tried = 0
    for k, q0, dp, dr in branches[: cfg.max_seeds]:
        tried += 1
        att = _track(tr, T, t_exec, t, q0, (dp, dr), k)
        if att.fail_step is None:
            best = att
            break
        if best is None or (best.fail_step is not None and att.fail_step > best.fail_step):
            best = att
    assert best is not None
    fs = best.fail_step
    reason = None if fs is None else f"{robot}: {best.why()}"
    if fs is not None and "out of reach:" not in (reason or ""):
        # Near the edge of the workspace joint speeds blow up before the pose itself is out of reach:
        # when the demo goes on to leave the reach, that is the reason to give first.
        p_flange = (T[fs:] @ tr.T_tcp_flange)[:, :3, 3]
        dist = np.linalg.norm(p_flange - tr.shoulder_world, axis=1)
        out = np.flatnonzero(dist > spec.reach)
        if len(out):
            j = fs + int(out[0])
            reason = (f"{robot}: the demo leaves the reach: {_fmt_step(j, float(t[j]))}: flange target "
                      f"{float(dist[out[0]]):.2f} m from the shoulder (reach {spec.reach:.3f} m); the arm cannot "
                      f"follow from {best.why()}")
    return FeasibilityResult(
        robot=robot, feasible=fs is None, step=fs, t_s=None if fs is None else float(t[fs]),
        reason=reason, q=best.q, speed=cfg.speed,
        max_velocity_fraction=best.max_vel_frac, max_pos_err=best.max_pos_err,
        max_rot_err_deg=math.degrees(best.max_rot_err), seed=best.seed, attempts=tried,
    )


def forward_tcp(robot: str, q: FloatArray, placement: RobotPlacement | None = None,
                config: FeasibilityConfig | None = None) -> FloatArray:
    """``T_world_tcp`` (N,4,4) of joint configurations ``q`` (N, n_joints) rad by forward kinematics."""
    spec = robot_spec(robot)
    cfg = config or FeasibilityConfig()
    tr = _Tracker(spec, placement or default_placement(robot), cfg)
    qs = np.atleast_2d(np.asarray(q, dtype=np.float64))
    out = np.zeros((len(qs), 4, 4))
    for i, qi in enumerate(qs):
        tr.data.qpos[tr.qadr] = qi
        mujoco.mj_kinematics(tr.model, tr.data)
        out[i] = se3.make_T(tr.data.site_xmat[tr.site_id].reshape(3, 3), tr.data.site_xpos[tr.site_id])
    return out

"""The franky-sim protocol simulator with the deploy scene: ``python -m deploy.franky_server``.

One process on a loopback address serves a simulated Franka FR3 (with its Franka hand) over the real
libfranka network protocol (franky-sim's ``SimulationServer``: ports 1337/1338 of ``--host``), so that
:class:`deploy.franky_backend.FrankyArm` drives it through ``franky-control`` exactly as it would drive a
real arm. franky-sim's ``MujocoSimulator`` is built with its worldbody extended, before it starts, by:

- the virtual-gripper scene of the task (:func:`umi_ops.sim.scene.build_scene_xml`: room, table, table
  tag, task objects, and the hand-held gripper's fisheye camera rig as a visual-only mocap body), and
- the robot placed at :data:`deploy.franky_backend.FRANKY_PLACEMENT` in the table-tag world frame (franky-sim's ground plane
  is dropped: the scene's floor and table replace it).

Beside the robot protocol, a small publisher on ``--port`` (a :mod:`multiprocessing.connection` listener,
loopback only) carries what no robot protocol has: the wrist camera's frames, rendered from this
process's MuJoCo model and data with the same camera geometry as the hand-held gripper
(``T_cam_tcp`` from :class:`umi_ops.config.UmiHardware`, the TCP being the Franka hand's fingertip
midpoint, :data:`deploy.franky_backend.HAND_MOUNT`), each with the time display it shows (the host's
monotonic clock at capture, the analogue of UMI's rolling QR code) and the perfect-detector perception
(``T_cam_obj``) the scripted policy reads; the episode reset (objects placed, as a person resets a real
table); and the success check (object poses, what is held). Nothing else reaches the simulator's state:
the arm and the gripper move only through the commands the client sends, which the server counts.

Grasping: the Franka hand's fingers are simulated (force-limited PD on the finger joints), but contacts
between the robot and the task objects are excluded and an object is held by a state-based weld instead,
the same rule as :class:`deploy.sim_world.SimWorld` (fingers closed to the object's grip width around its
grip segment; released when they open past it): finger-friction grasps of the cup in franky-sim's contact
model are not what this test is about. A stated limit, as in ``SimWorld``.

Timing: the server paces its 1 kHz physics loop to absolute wall-clock deadlines (franky-sim's own loop
sleeps 1 ms after each tick and runs at ~94 % of real time); ``stats`` reports the achieved rate.
Stop it with SIGTERM (or SIGINT) by its pid: it closes its sockets and exits. Started by
:func:`franky_sim_server`, it also stops when its starter's process is gone (``--parent-pid``).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import os
import queue
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from multiprocessing.connection import Client, Connection, Listener
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from deploy.franky_backend import AUTHKEY, DEFAULT_SCENE_PORT, FRANKY_PLACEMENT, HAND_MOUNT
from deploy.sim_world import TABLE, Grippable, _segment_distance
from deploy.tasks import get_deploy_task
from umi_ops import se3
from umi_ops.config import UmiHardware
from umi_ops.kinematics.robots import robot_spec
from umi_ops.sim.gripper import GripperModel
from umi_ops.sim.scene import build_scene_xml, finger_body_name
from umi_ops.sim.world import PARKED, VirtualWorld

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]
ROBOT_PREFIX = "robot0_"
FLANGE_OFFSET = 0.107  # m: the FR3 flange along fr3_link7's z (Franka's link8)


@dataclass(frozen=True)
class FrankyServerConfig:
    """host: the loopback address the robot protocol binds (ports 1337/1338); port: the publisher's port
    (0: any free one, printed in the ready line); camera_fps: wrist-camera rate (wall clock);
    wrist_size: (width, height) of rendered fisheye frames, None for perception-only frames."""

    host: str = "127.0.0.1"
    port: int = DEFAULT_SCENE_PORT
    task: str = "cup_arrangement"
    camera_fps: float = 30.0
    wrist_size: tuple[int, int] | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        get_deploy_task(self.task)
        if not (math.isfinite(self.camera_fps) and self.camera_fps > 0):
            raise ValueError(f"camera_fps must be > 0, got {self.camera_fps}")
        if not 0 <= self.port < 65536:
            raise ValueError(f"port must be in [0, 65535], got {self.port}")


class _SceneHandles(VirtualWorld):
    """:class:`VirtualWorld`'s object and gripper-rig accessors (``set_object``, ``object_pose``,
    ``set_gripper``) over another model's data: the franky-sim model holds the same named bodies."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, object_names: tuple[str, ...]) -> None:
        self.model, self.data, self.n_grippers = model, data, 1
        self._mocap = [int(model.body("gripper0").mocapid[0])]
        self._fingers = [[int(model.body(finger_body_name(0, s)).mocapid[0]) for s in (-1, 1)]]
        self._obj_qpos = {n: int(model.joint(n).qposadr[0]) for n in object_names}
        self._obj_qvel = {n: int(model.joint(n).dofadr[0]) for n in object_names}
        self._obj_body = {n: int(model.body(n).id) for n in object_names}


def _children(root: ET.Element, tag: str) -> list[ET.Element]:
    e = root.find(tag)
    return [] if e is None else list(e)


def _body_names(elem: ET.Element) -> list[str]:
    return [b.attrib["name"] for b in elem.iter("body") if "name" in b.attrib]


def extend_scene(sim: Any, robot_body: ET.Element, task_name: str, seed: int, asset_dir: Path,
                 offscreen: int) -> None:
    """Add the task's virtual-gripper scene to franky-sim's MJCF tree (before ``sim.start()``).

    Its in-memory assets (textures) are written to ``asset_dir`` and referenced by absolute path; the
    gripper rig is made visual-only; contacts between the robot and the task objects are excluded."""
    task = get_deploy_task(task_name)
    hw = UmiHardware()
    xml, assets = build_scene_xml(n_grippers=1, gripper_model=GripperModel(geometry=hw.gripper, mirrors_enabled=True),
                                  tags=hw.tags, objects=task.sim_task.objects_xml, seed=seed, offscreen_size=offscreen)
    scene = ET.fromstring(xml)
    root = sim.scene
    for name, data in assets.items():
        (asset_dir / name).write_bytes(data)
    franky_asset = root.find("asset")
    for a in _children(scene, "asset"):
        if "file" in a.attrib:
            a.attrib["file"] = str(asset_dir / a.attrib["file"])
        franky_asset.append(a)
    wb = sim.worldbody
    for g in list(wb):  # franky-sim's ground plane: the scene's floor and table replace it
        if g.tag == "geom" and g.get("name") == "ground":
            wb.remove(g)
    rig = {"gripper0", finger_body_name(0, -1), finger_body_name(0, 1)}
    for child in _children(scene, "worldbody"):
        if child.tag == "body" and child.get("name") in rig:
            for geom in child.iter("geom"):
                geom.set("contype", "0")
                geom.set("conaffinity", "0")
        wb.append(child)
    vis = root.find("visual")
    glob = vis.find("global") if vis is not None else None
    if vis is not None and glob is None:
        glob = ET.SubElement(vis, "global")
    if glob is not None:
        glob.set("offwidth", str(max(offscreen, 480)))
        glob.set("offheight", str(max(offscreen, 480)))
    if vis is not None and vis.find("map") is None:
        ET.SubElement(vis, "map", znear="0.004", zfar="6")
    contact = root.find("contact")
    objects = [n for n in task.sim_task.object_names]
    object_bodies = [b for c in _children(scene, "worldbody") if c.tag == "body" and c.get("name") in objects
                     for b in _body_names(c)]
    for rb in _body_names(robot_body):
        for ob in object_bodies:
            ET.SubElement(contact, "exclude", body1=rb, body2=ob)


class _Counter:
    def __init__(self) -> None:
        self.counts: dict[str, int] = {}
        self._lock = threading.Lock()

    def add(self, key: str, n: int = 1) -> None:
        with self._lock:
            self.counts[key] = self.counts.get(key, 0) + n

    def snapshot(self) -> dict[str, int]:
        with self._lock:
            return dict(self.counts)


def _wrap_count(obj: Any, method: str, counter: _Counter, key: str) -> None:
    """Count the calls of ``obj.method`` (an instance attribute shadowing the class's method)."""
    orig = getattr(obj, method)

    def wrapped(*args: Any, **kwargs: Any) -> Any:
        counter.add(key)
        return orig(*args, **kwargs)

    setattr(obj, method, wrapped)


class SceneServer:
    """The physics-side state: grasp weld, camera capture, requests; runs in the simulator's loop."""

    def __init__(self, cfg: FrankyServerConfig, sim: Any, robot: Any, robot_server: Any) -> None:
        self.cfg = cfg
        self.task = get_deploy_task(cfg.task)
        self.sim, self.robot = sim, robot
        self.model: mujoco.MjModel = sim.model
        self.data: mujoco.MjData = sim.data
        self.h = _SceneHandles(self.model, self.data, self.task.sim_task.object_names)
        self.h.set_gripper(0, PARKED, 0.0)
        self.grippables: dict[str, Grippable] = {g.name: g for g in self.task.grippables}
        self.T_cam_tcp = UmiHardware().gripper.T_cam_tcp
        self.T_tcp_cam = se3.inv(self.T_cam_tcp)
        self.T_flange_tcp = HAND_MOUNT.T_flange_tcp
        self._link7 = self.model.body(f"{ROBOT_PREFIX}fr3_link7").id
        self.counter = _Counter()
        # every command the client sends over the robot protocol, counted where franky-sim handles it
        _wrap_count(robot_server, "_handle_udp_command", self.counter, "robot_udp_commands")
        _wrap_count(robot_server, "start_motion", self.counter, "robot_motions")
        gs = robot_server.gripper_server
        for m in ("start_move", "start_grasp", "stop", "start_homing"):
            _wrap_count(gs, m, self.counter, "gripper_commands")
        self.held: dict[str, FloatArray] = {}  # object -> its pose in the TCP frame
        self.gripped: set[str] = set()
        self.events: list[tuple[float, str]] = []
        self.requests: queue.Queue[tuple[Callable[[], Any], queue.Queue[Any]]] = queue.Queue()
        self.frames: queue.Queue[tuple[int, float, dict[str, FloatArray], tuple[FloatArray, ...] | None]] = \
            queue.Queue(maxsize=16)
        self._frame_idx = 0
        self._next_capture = time.monotonic()
        self._steps = 0
        self.tick_dt: list[float] = []  # wall seconds between loop ticks
        self.tick_busy: list[float] = []  # wall seconds each tick computed

    # --- in the simulator's loop ----------------------------------------------------------------------
    def true_tcp(self) -> FloatArray:
        d = self.data
        T_world_l7 = se3.make_T(d.xmat[self._link7].reshape(3, 3).copy(), d.xpos[self._link7].copy())
        return T_world_l7 @ se3.translation(0.0, 0.0, FLANGE_OFFSET) @ self.T_flange_tcp

    def post_step(self, _sim: Any) -> None:
        self._steps += 1
        while not self.requests.empty():
            fn, reply = self.requests.get_nowait()
            try:
                reply.put(("ok", fn()))
            except Exception as e:  # noqa: BLE001 - the request fails, the simulator goes on
                reply.put(("error", f"{type(e).__name__}: {e}"))
        T_tcp = self.true_tcp()
        width = float(self.robot.hand_width)
        self._grasp_update(T_tcp, width)
        now = time.monotonic()
        if now >= self._next_capture:
            self._capture(T_tcp, now)
            self._next_capture = max(self._next_capture + 1.0 / self.cfg.camera_fps, now - 0.5 / self.cfg.camera_fps)

    def _grasp_update(self, T_tcp: FloatArray, width: float) -> None:
        t = self._steps * 1e-3
        for name, T_tcp_obj in list(self.held.items()):
            g = self.grippables[name]
            if width > g.grip_width + g.open_tol:
                del self.held[name]
                self.h.set_object(name, T_tcp @ T_tcp_obj)
                self.events.append((t, f"released {name}"))
            else:
                self.h.set_object(name, T_tcp @ T_tcp_obj)
        if self._steps % 5:
            return
        for name, g in self.grippables.items():
            if name in self.held or width > g.grip_width + g.close_tol:
                continue
            T_obj = self.h.object_pose(name)
            p = se3.transform_points(se3.inv(T_obj), T_tcp[:3, 3][None])[0]
            if _segment_distance(p, np.array(g.p0), np.array(g.p1)) <= g.reach_tol:
                self.held[name] = se3.inv(T_tcp) @ T_obj
                self.gripped.add(name)
                self.events.append((t, f"grasped {name}"))

    def _capture(self, T_tcp: FloatArray, now: float) -> None:
        T_world_cam = T_tcp @ self.T_tcp_cam
        T_cam_world = se3.inv(T_world_cam)
        scene = {n: T_cam_world @ self.h.object_pose(n) for n in self.task.sim_task.object_names}
        scene[TABLE] = T_cam_world.copy()
        snap = None
        if self.cfg.wrist_size is not None:
            snap = (self.data.qpos.copy(), T_world_cam, np.array([float(self.robot.hand_width)]))
        k = self._frame_idx
        self._frame_idx += 1
        self.counter.add("frames")
        try:
            self.frames.put_nowait((k, now, scene, snap))
        except queue.Full:  # nobody reads the camera: the oldest frames are dropped, as a capture card does
            with contextlib.suppress(queue.Empty):
                self.frames.get_nowait()
            self.frames.put_nowait((k, now, scene, snap))

    # --- requests (any thread; run inside the simulator's loop) -------------------------------------
    def call(self, fn: Callable[[], Any], timeout: float = 5.0) -> Any:
        reply: queue.Queue[Any] = queue.Queue()
        self.requests.put((fn, reply))
        status, value = reply.get(timeout=timeout)
        if status != "ok":
            raise RuntimeError(value)
        return value

    def reset_objects(self, objects: dict[str, FloatArray]) -> bool:
        self.held.clear()
        self.gripped.clear()
        self.events.clear()
        for n, T in objects.items():
            self.h.set_object(n, np.asarray(T, dtype=np.float64))
        mujoco.mj_forward(self.model, self.data)
        self.counter.add("resets")
        return True

    def world_state(self) -> dict[str, Any]:
        self.counter.add("success_checks")
        return {"objects": {n: self.h.object_pose(n) for n in self.task.sim_task.object_names},
                "held": {n: 0 for n in self.held}, "gripped": {n: [0] for n in self.gripped},
                "events": list(self.events)}

    def probe(self) -> dict[str, Any]:
        """The simulator's true TCP pose and finger width, for tests of the client's kinematics (never control)."""
        self.counter.add("probes")
        return {"T_world_tcp": self.true_tcp(), "width": float(self.robot.hand_width)}

    def stats(self) -> dict[str, Any]:
        dt = np.array(self.tick_dt[-60000:]) if self.tick_dt else np.zeros(1)
        busy = np.array(self.tick_busy[-60000:]) if self.tick_busy else np.zeros(1)
        return {"counts": self.counter.snapshot(), "sim_steps": self._steps,
                "tick_hz": float(1.0 / max(dt.mean(), 1e-9)), "tick_dt_p50_ms": float(np.median(dt) * 1e3),
                "tick_dt_p99_ms": float(np.percentile(dt, 99) * 1e3), "tick_dt_max_ms": float(dt.max() * 1e3),
                "tick_busy_p50_ms": float(np.median(busy) * 1e3), "tick_busy_p99_ms": float(np.percentile(busy, 99) * 1e3),
                "late_ticks": int(np.count_nonzero(dt > 2e-3)), "ticks": len(dt)}


class Publisher:
    """The loopback listener: a ``frames`` connection streams camera frames; a ``control`` connection
    answers requests (``reset``, ``world``, ``stats``)."""

    def __init__(self, scene: SceneServer, host: str, port: int) -> None:
        self.scene = scene
        self.listener = Listener((host, port), authkey=AUTHKEY)
        self.address = self.listener.address
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._accept, daemon=True, name="franky-pub-accept")]
        self._frame_conns: list[Connection] = []
        self._lock = threading.Lock()
        self._threads.append(threading.Thread(target=self._send_frames, daemon=True, name="franky-pub-frames"))
        for t in self._threads:
            t.start()

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                conn = self.listener.accept()
            except (OSError, EOFError):
                if self._stop.is_set():
                    return
                continue  # a probe or a client with the wrong key
            try:
                role = conn.recv()
            except (EOFError, OSError):
                continue
            if role == "frames":
                with self._lock:
                    self._frame_conns.append(conn)
            else:
                threading.Thread(target=self._serve, args=(conn,), daemon=True, name="franky-pub-control").start()

    def _serve(self, conn: Connection) -> None:
        s = self.scene
        ops: dict[str, Callable[..., Any]] = {
            "reset": lambda objects: s.call(lambda: s.reset_objects(objects)),
            "world": lambda: s.call(s.world_state),
            "stats": lambda: s.call(s.stats),
            "probe": lambda: s.call(s.probe),
        }
        while not self._stop.is_set():
            try:
                op, args = conn.recv()
            except (EOFError, OSError):
                return
            try:
                conn.send(("ok", ops[op](*args)))
            except Exception as e:  # noqa: BLE001 - report to the client, keep serving
                conn.send(("error", f"{type(e).__name__}: {e}"))

    def _send_frames(self) -> None:
        render: Callable[[tuple[FloatArray, ...]], NDArray[np.uint8]] | None = None
        while not self._stop.is_set():
            try:
                k, t_disp, scene, snap = self.scene.frames.get(timeout=0.1)
            except queue.Empty:
                continue
            image = None
            if snap is not None:
                if render is None:
                    render = self._make_renderer()  # GL contexts belong to the thread that made them
                image = render(snap)
            with self._lock:
                conns = list(self._frame_conns)
            for c in conns:
                try:
                    c.send((k, t_disp, scene, image))
                except (OSError, EOFError):
                    with self._lock:
                        self._frame_conns.remove(c)

    def _make_renderer(self) -> Callable[[tuple[FloatArray, ...]], NDArray[np.uint8]]:
        from umi_ops.sim.render import FisheyeRenderer
        from umi_ops.sim.session import SynthConfig

        s = self.scene
        assert s.cfg.wrist_size is not None
        sc = SynthConfig(width=s.cfg.wrist_size[0], height=s.cfg.wrist_size[1])
        hw = UmiHardware()
        gm = GripperModel(geometry=hw.gripper, mirrors_enabled=True)
        r = FisheyeRenderer(s.model, 0, sc.intrinsics, gm, sc.face_size, math.radians(sc.fov_deg / 2))
        d = mujoco.MjData(s.model)
        h = _SceneHandles(s.model, d, s.task.sim_task.object_names)

        def render(snap: tuple[FloatArray, ...]) -> NDArray[np.uint8]:
            qpos, T_world_cam, width = snap
            d.qpos[:] = qpos
            h.set_gripper(0, T_world_cam, float(width[0]))
            mujoco.mj_forward(s.model, d)
            return np.asarray(r.render(d))

        return render

    def close(self) -> None:
        self._stop.set()
        self.listener.close()
        with self._lock:
            for c in self._frame_conns:
                c.close()


def serve(cfg: FrankyServerConfig, stop: threading.Event, ready: Callable[[str], None] | None = None) -> None:
    """Build the scene, serve the robot protocol and the publisher until ``stop`` is set."""
    import franky_sim
    from franky_sim.mujoco_simulator import MujocoSimulator

    T_world_base = FRANKY_PLACEMENT.T_world_base(robot_spec("franka"))
    with tempfile.TemporaryDirectory(prefix="umi_franky_scene_") as tmp, MujocoSimulator() as sim:
        robot = sim.add_robot(position=tuple(float(v) for v in T_world_base[:3, 3]))
        robot_body = sim.worldbody[-1]
        q = Rotation.from_matrix(T_world_base[:3, :3]).as_quat(scalar_first=True)
        robot_body.set("quat", " ".join(f"{v:.9g}" for v in q))
        face = 96
        if cfg.wrist_size is not None:
            from umi_ops.sim.session import SynthConfig

            face = SynthConfig(width=cfg.wrist_size[0], height=cfg.wrist_size[1]).face_size
        extend_scene(sim, robot_body, cfg.task, cfg.seed, Path(tmp), face)
        with franky_sim.SimulationServer(sim, hostname_candidates=[cfg.host]) as server:
            scene = SceneServer(cfg, sim, robot, server.robot_servers[0])
            sim.register_post_step_callback(scene.post_step)
            pub = Publisher(scene, cfg.host, cfg.port)
            try:
                if ready is not None:
                    ready(f"ready host={cfg.host} port={pub.address[1]} pid={os.getpid()}")
                _run_paced(server, scene, stop)
            finally:
                pub.close()


def _run_paced(server: Any, scene: SceneServer, stop: threading.Event, period: float = 1e-3) -> None:
    """franky-sim's ``run_once`` at absolute deadlines ``period`` apart (a late tick is not made up for
    beyond 50 ms: the simulation then runs slower than real time, as the stats say)."""
    t_next = time.perf_counter()
    t_prev = t_next
    while not stop.is_set():
        t0 = time.perf_counter()
        scene.tick_dt.append(t0 - t_prev)
        t_prev = t0
        server.run_once(realtime=False)
        t1 = time.perf_counter()
        scene.tick_busy.append(t1 - t0)
        if len(scene.tick_dt) > 200_000:
            del scene.tick_dt[:100_000], scene.tick_busy[:100_000]
        t_next += period
        wait = t_next - t1
        if wait > 0:
            time.sleep(wait)
        else:  # behind: still let the publisher's threads have the GIL
            time.sleep(0)
            if wait < -0.05:
                t_next = t1


# --- starting and stopping it from another process ---------------------------------------------------
def free_loopback_host(start: int = 2) -> str:
    """A 127.0.0.x address whose robot and gripper ports (1337, 1338) are free now."""
    for x in range(start, 255):
        host = f"127.0.0.{x}"
        if all(_port_free(host, p) for p in (1337, 1338)):
            return host
    raise RuntimeError("no free 127.0.0.x address for a franky-sim server")


def _port_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def server_running(host: str, port: int = DEFAULT_SCENE_PORT) -> bool:
    """Whether a scene publisher answers on ``host:port`` (a franky_server is up there)."""
    try:
        c = Client((host, port), authkey=AUTHKEY)
    except OSError:
        return False
    c.close()
    return True


@dataclass
class ServerHandle:
    host: str
    port: int
    pid: int
    proc: subprocess.Popen[str] = field(repr=False)


@contextlib.contextmanager
def franky_sim_server(cfg: FrankyServerConfig | None = None, timeout_s: float = 60.0,
                      log_path: Path | None = None) -> Iterator[ServerHandle]:
    """Run ``python -m deploy.franky_server`` in its own process session for the ``with`` block.

    Waits for its ready line; on exit sends SIGTERM to that pid (never by name) and waits for it, killing
    it after 10 s. ``log_path`` keeps its stderr (default: discarded)."""
    cfg = cfg or FrankyServerConfig()
    cmd = [sys.executable, "-m", "deploy.franky_server", "--host", cfg.host, "--port", str(cfg.port), "--task",
           cfg.task, "--camera-fps", str(cfg.camera_fps), "--seed", str(cfg.seed), "--parent-pid", str(os.getpid())]
    if cfg.wrist_size is not None:
        cmd += ["--wrist-size", f"{cfg.wrist_size[0]}x{cfg.wrist_size[1]}"]
    err = open(log_path, "w") if log_path is not None else subprocess.DEVNULL  # noqa: SIM115
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "osmesa")}
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True, start_new_session=True, env=env)
    try:
        line = _read_ready(proc, timeout_s)
        fields = dict(kv.split("=", 1) for kv in line.split()[1:])
        yield ServerHandle(host=fields["host"], port=int(fields["port"]), pid=proc.pid, proc=proc)
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGTERM)
            try:
                proc.wait(10.0)
            except subprocess.TimeoutExpired:
                os.kill(proc.pid, signal.SIGKILL)
                proc.wait(5.0)
        if proc.stdout is not None:
            proc.stdout.close()
        if log_path is not None and err is not subprocess.DEVNULL:
            err.close()  # type: ignore[union-attr]


@contextlib.contextmanager
def franky_session(address: str, start_sim: bool = False, task: str = "cup_arrangement",
                   log_path: Path | None = None) -> Iterator[str]:
    """Use the franky robot at ``address`` (``franky:HOST[:PORT]``) for the ``with`` block; yields the address.

    With ``start_sim``, a loopback HOST with no scene server answering gets one (:func:`franky_sim_server`)
    for the block. On exit the franky connections close (:meth:`FrankyCell.close_all`), then the server stops."""
    from deploy.franky_backend import FrankyCell, parse_address

    host, port = parse_address(address)
    with contextlib.ExitStack() as stack:
        stack.callback(FrankyCell.close_all)
        if start_sim and not server_running(host, port):
            if not host.startswith("127."):
                raise ValueError(f"--start-sim starts a local simulator on a loopback address, not on {host}")
            h = stack.enter_context(franky_sim_server(FrankyServerConfig(host=host, port=port, task=task),
                                                      log_path=log_path))
            log.info("started franky_server pid %d on %s:%d", h.pid, h.host, h.port)
            stack.callback(FrankyCell.close_all)  # runs before the server stops (LIFO)
        yield f"franky:{host}:{port}"


def _read_ready(proc: subprocess.Popen[str], timeout_s: float) -> str:
    assert proc.stdout is not None
    box: list[str] = []
    t = threading.Thread(target=lambda: box.append(proc.stdout.readline() if proc.stdout else ""), daemon=True)
    t.start()
    t.join(timeout_s)
    if not box or not box[0].startswith("ready"):
        raise RuntimeError(f"franky_server did not come up within {timeout_s:g} s (exit code {proc.poll()}, "
                           f"said {box[0].strip() if box else 'nothing'!r})")
    return box[0].strip()


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0] if __doc__ else None)
    p.add_argument("--host", default="127.0.0.1", help="loopback address of the robot protocol (1337/1338)")
    p.add_argument("--port", type=int, default=DEFAULT_SCENE_PORT, help="publisher port (0: any free one)")
    p.add_argument("--task", default="cup_arrangement")
    p.add_argument("--camera-fps", type=float, default=30.0)
    p.add_argument("--wrist-size", default=None, help="WxH of rendered fisheye frames (default: none)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--parent-pid", type=int, default=None,
                   help="stop when this process is gone (the one that started the server, killed before it could)")
    a = p.parse_args(argv)
    size = None
    if a.wrist_size:
        w, h = (int(v) for v in a.wrist_size.lower().split("x"))
        size = (w, h)
    logging.basicConfig(level=logging.WARNING)
    cfg = FrankyServerConfig(host=a.host, port=a.port, task=a.task, camera_fps=a.camera_fps, wrist_size=size,
                             seed=a.seed)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    if a.parent_pid is not None:
        threading.Thread(target=_watch_parent, args=(a.parent_pid, stop), daemon=True).start()
    serve(cfg, stop, ready=lambda line: print(line, flush=True))


def _watch_parent(pid: int, stop: threading.Event) -> None:
    """Set ``stop`` once process ``pid`` no longer exists (the server runs in its own session: nothing else
    would end it when its starter is killed)."""
    while not stop.wait(1.0):
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            log.warning("franky_server: parent %d is gone; stopping", pid)
            stop.set()
        except PermissionError:
            pass


if __name__ == "__main__":
    main()

"""The virtual world as MJCF: a textured room, a table with the table tag, task objects,
and one or two hand-held grippers (mocap bodies) carrying the fisheye camera rig.

World frame = the table tag's frame (docs/DESIGN.md section 4): origin at the tag centre on
the table top (z = 0), z up, x to the tag's right. MuJoCo's world frame is that frame.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from umi_ops.config import TagConfig
from umi_ops.sim import textures
from umi_ops.sim.gripper import GROUP_FINGERS, GROUP_HOUSING, GROUP_MIRROR, GripperModel, Mirror

TABLE_HALF = (0.6, 0.4)  # table top half sizes along x, y (m)
TABLE_CENTER_Y = 0.05
TABLE_HEIGHT = 0.75
ROOM_HALF = (2.4, 2.2)
ROOM_HEIGHT = 2.6
FACE_FOVY_DEG = 92.0  # a little over 90 so bilinear lookups never touch a face's border

# Cube faces of the fisheye rig: OpenCV-frame axes (columns x, y, z) of each face in the camera frame.
FACES: dict[str, np.ndarray] = {
    "front": np.eye(3),
    "right": np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]], dtype=np.float64),
    "left": np.array([[0, 0, -1], [0, 1, 0], [1, 0, 0]], dtype=np.float64),
    "down": np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], dtype=np.float64),
    "up": np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=np.float64),
}
_CV_TO_MJ_CAM = np.diag([1.0, -1.0, -1.0])  # MuJoCo cameras look along -z with y up


def mj_quat(R: np.ndarray) -> str:
    q = Rotation.from_matrix(R).as_quat(scalar_first=True)
    return " ".join(f"{v:.9f}" for v in q)


def vec(v: np.ndarray | tuple[float, ...]) -> str:
    return " ".join(f"{float(x):.6f}" for x in v)


def face_camera_name(gripper: int, face: str) -> str:
    return f"g{gripper}_face_{face}"


def mirror_camera_name(gripper: int, k: int) -> str:
    return f"g{gripper}_mirror{k}"


@dataclass(frozen=True)
class MirrorCamera:
    """The virtual camera of a mirror: the lens reflected across the mirror plane (camera frame)."""

    position: np.ndarray  # (3,)
    R: np.ndarray  # (3,3) OpenCV-frame axes of a proper rotation, columns in the camera frame
    fovy_deg: float


def mirror_camera(mirror: Mirror) -> MirrorCamera:
    c = np.asarray(mirror.center, dtype=np.float64)
    pos = mirror.reflect_point(np.zeros(3))
    corners = mirror.corners()
    dirs = corners - pos
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    z = (c - pos) / np.linalg.norm(c - pos)
    x = np.cross(np.array([0.0, 1.0, 0.0]), z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1)
    half = float(np.degrees(np.max(np.arccos(np.clip(dirs @ z, -1, 1)))))
    return MirrorCamera(position=pos, R=R, fovy_deg=min(2 * half * 1.5 + 4, 150.0))


@dataclass
class SceneAssets:
    """In-memory files for ``MjModel.from_xml_string(xml, assets)``."""

    files: dict[str, bytes] = field(default_factory=dict)
    _xml: list[str] = field(default_factory=list)

    def texture(self, name: str, img: np.ndarray) -> str:
        self.files[f"{name}.png"] = textures.png_bytes(img)
        self._xml.append(f'<texture name="{name}" type="2d" file="{name}.png"/>')
        self._xml.append(f'<material name="{name}" texture="{name}" specular="0.1" shininess="0.1"/>')
        return name

    def material(self, name: str, rgba: tuple[float, float, float, float], specular: float = 0.2) -> str:
        self._xml.append(f'<material name="{name}" rgba="{vec(rgba)}" specular="{specular}"/>')
        return name

    def xml(self) -> str:
        return "\n".join(self._xml)


ObjectsBuilder = Callable[[SceneAssets, np.random.Generator], str]


def _room(assets: SceneAssets, rng: np.random.Generator, clear_far_edge: bool = False) -> str:
    """Floor, four walls (one deliberately plain), table with legs, clutter with unique textures."""
    hx, hy = ROOM_HALF
    h = ROOM_HEIGHT
    z0 = -TABLE_HEIGHT
    parts = []
    assets.texture("floor", textures.wood_texture(int(rng.integers(1 << 30)), 1024, (150, 112, 80)))
    parts.append(f'<geom name="floor" type="plane" size="{hx} {hy} 0.05" pos="0 0 {z0}" material="floor"/>')
    up = np.array([0.0, 0.0, 1.0])
    walls = {  # name: (centre, half sizes (horizontal, vertical), inward normal)
        "wall_n": ((0, hy, z0 + h / 2), (hx, h / 2), (0.0, -1.0, 0.0)),
        "wall_s": ((0, -hy, z0 + h / 2), (hx, h / 2), (0.0, 1.0, 0.0)),
        "wall_e": ((hx, 0, z0 + h / 2), (hy, h / 2), (-1.0, 0.0, 0.0)),
        "wall_w": ((-hx, 0, z0 + h / 2), (hy, h / 2), (1.0, 0.0, 0.0)),
    }
    for name, (centre, half, normal) in walls.items():
        if name == "wall_e":
            assets.texture(name, textures.plain_texture(int(rng.integers(1 << 30))))
        else:
            assets.texture(name, textures.rich_texture(int(rng.integers(1 << 30)), 1024))
        nz = np.asarray(normal)
        R = np.stack([np.cross(up, nz), up, nz], axis=1)
        parts.append(
            f'<geom name="{name}" type="plane" size="{half[0]} {half[1]} 0.05" pos="{vec(centre)}" '
            f'quat="{mj_quat(R)}" material="{name}"/>'
        )
    assets.texture("ceiling", textures.plain_texture(int(rng.integers(1 << 30)), 128, (240, 240, 238)))
    parts.append(
        f'<geom name="ceiling" type="plane" size="{hx} {hy} 0.05" pos="0 0 {z0 + h}" quat="0 1 0 0" material="ceiling"/>'
    )
    tx, ty = TABLE_HALF
    assets.texture("table_top", textures.wood_texture(int(rng.integers(1 << 30)), 1024))
    parts.append(
        f'<geom name="table_top" type="box" size="{tx} {ty} 0.02" pos="0 {TABLE_CENTER_Y} -0.02" material="table_top"/>'
    )
    assets.material("table_leg", (0.35, 0.3, 0.25, 1))
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(
                f'<geom type="box" size="0.03 0.03 {(TABLE_HEIGHT - 0.04) / 2}" '
                f'pos="{sx * (tx - 0.05)} {TABLE_CENTER_Y + sy * (ty - 0.05)} {z0 + (TABLE_HEIGHT - 0.04) / 2}" '
                f'material="table_leg"/>'
            )
    # Clutter: boxes (books, cartons) on the floor, along the walls and at the far table edge.
    for k in range(14):
        name = f"clutter{k}"
        assets.texture(name, textures.rich_texture(int(rng.integers(1 << 30)), 256))
        if k < 4:  # far end of the table top, out of the task's way
            pos = (rng.uniform(-0.5, 0.5), TABLE_CENTER_Y + ty - rng.uniform(0.04, 0.1), 0.0)
            size = (rng.uniform(0.03, 0.07), rng.uniform(0.02, 0.04), rng.uniform(0.02, 0.08))
            if clear_far_edge:  # keep the middle of the far edge free (things are thrown over it)
                pos = (float(np.sign(pos[0]) or 1.0) * (0.4 + 0.2 * abs(pos[0])), pos[1], pos[2])
        else:
            ang = rng.uniform(0, 2 * np.pi)
            rad = rng.uniform(0.9, 1.9)
            pos = (rad * np.cos(ang), rad * np.sin(ang), z0)
            size = (rng.uniform(0.08, 0.3), rng.uniform(0.08, 0.3), rng.uniform(0.05, 0.45))
        R = Rotation.from_euler("z", rng.uniform(-0.5, 0.5)).as_matrix()
        parts.append(
            f'<geom name="{name}" type="box" size="{vec(size)}" pos="{vec((pos[0], pos[1], pos[2] + size[2]))}" '
            f'quat="{mj_quat(R)}" material="{name}"/>'
        )
    return "\n".join(parts)


def _table_tag(assets: SceneAssets, tags: TagConfig) -> str:
    margin = 0.125  # white margin as a fraction of the tag edge (a printed sheet)
    assets.texture("table_tag", textures.aruco_texture(tags.dictionary, tags.table_tag_id, margin))
    half = tags.table_tag_size * (1 + 2 * margin) / 2
    return (
        f'<geom name="table_tag" type="plane" size="{half} {half} 0.01" pos="0 0 0.0002" material="table_tag" '
        f'contype="0" conaffinity="0"/>'
    )


def _gripper(i: int, model: GripperModel, tags: TagConfig, assets: SceneAssets) -> str:
    """Mocap body ``gripper{i}`` (frame = OpenCV camera frame) plus two mocap finger bodies."""
    parts = [f'<body name="gripper{i}" mocap="true">']
    for face, Rf in FACES.items():
        parts.append(
            f'<camera name="{face_camera_name(i, face)}" pos="0 0 0" quat="{mj_quat(Rf @ _CV_TO_MJ_CAM)}" '
            f'fovy="{FACE_FOVY_DEG}"/>'
        )
    for k, mirror in enumerate(model.mirrors):
        mc = mirror_camera(mirror)
        parts.append(
            f'<camera name="{mirror_camera_name(i, k)}" pos="{vec(mc.position)}" quat="{mj_quat(mc.R @ _CV_TO_MJ_CAM)}" '
            f'fovy="{mc.fovy_deg:.4f}"/>'
        )
    if "housing" not in assets.files:
        assets.material("housing", (0.93, 0.93, 0.91, 1), specular=0.3)
        assets.material("mirror_frame", (0.2, 0.2, 0.22, 1))
        assets.material("mirror_glass", (0.55, 0.6, 0.65, 1), specular=0.9)
        assets.material("finger", (0.95, 0.42, 0.08, 1), specular=0.1)
        assets.files["housing"] = b""
    g = f'contype="0" conaffinity="0" group="{GROUP_HOUSING}"'
    # Housing: the rail the finger carriages slide on, below and in front of the lens, and the lens barrel.
    parts.append(f'<geom type="box" size="0.105 0.012 0.03" pos="0 0.09 0.06" material="housing" {g}/>')
    parts.append(f'<geom type="box" size="0.05 0.02 0.05" pos="0 0.115 0.0" material="housing" {g}/>')
    parts.append(f'<geom type="cylinder" size="0.03 0.012" pos="0 0 -0.014" material="housing" {g}/>')
    for k, mirror in enumerate(model.mirrors):
        n, u, v = mirror.n, mirror.u, mirror.v
        R = np.stack([u, v, n], axis=1)
        c = np.asarray(mirror.center)
        parts.append(
            f'<geom name="g{i}_mirror{k}" type="box" size="{mirror.half_u} {mirror.half_v} 0.0015" '
            f'pos="{vec(c - 0.0016 * n)}" quat="{mj_quat(R)}" material="mirror_glass" '
            f'contype="0" conaffinity="0" group="{GROUP_MIRROR}"/>'
        )
        parts.append(
            f'<geom type="box" size="{mirror.half_u + 0.003} {mirror.half_v + 0.003} 0.002" '
            f'pos="{vec(c - 0.0045 * n)}" quat="{mj_quat(R)}" material="mirror_frame" {g}/>'
        )
    parts.append("</body>")
    # Fingers: separate mocap bodies whose pose the simulator sets from the gripper pose and width.
    geo = model.geometry
    tcp = np.asarray(geo.cam_tcp_translation)
    for side, tag_id in zip((-1, 1), tags.finger_tag_ids[i], strict=True):
        tex = f"finger_tag_{tag_id}"
        if f"{tex}.png" not in assets.files:
            assets.texture(tex, textures.aruco_texture(tags.dictionary, tag_id, 0.2, px_per_cell=16))
        name = finger_body_name(i, side)
        parts.append(f'<body name="{name}" mocap="true">')
        # Body origin: the inner face of the fingertip line at the tag's depth; +x points outboard * side.
        tag_c = np.array([side * model.finger_tag_lateral, model.finger_tag_drop, geo.finger_tag_depth])
        zt = -(tag_c + np.array([side * 0.04, 0.0, 0.0]))  # tag normal roughly towards the lens
        zt /= np.linalg.norm(zt)
        yt = np.array([0.0, -1.0, 0.0]) - zt * (-zt[1])
        yt /= np.linalg.norm(yt)
        xt = np.cross(yt, zt)
        Rt = np.stack([xt, yt, zt], axis=1)
        half = tags.finger_tag_size * 1.4 / 2
        fg = f'contype="0" conaffinity="0" group="{GROUP_FINGERS}"'
        parts.append(
            f'<geom name="g{i}_tag{tag_id}" type="plane" size="{half} {half} 0.001" pos="{vec(tag_c)}" '
            f'quat="{mj_quat(Rt)}" material="{tex}" {fg}/>'
        )
        parts.append(
            f'<geom type="box" size="{half + 0.002} {half + 0.002} 0.003" pos="{vec(tag_c - 0.0032 * zt)}" '
            f'quat="{mj_quat(Rt)}" material="housing" {fg}/>'
        )
        # The soft finger: from the carriage forward and down to the fingertip (TCP line).
        a = np.array([side * 0.006, model.finger_tag_drop + 0.012, geo.finger_tag_depth + 0.01])
        b = np.array([side * 0.006, tcp[1], tcp[2] + 0.01])
        mid, d = (a + b) / 2, b - a
        L = float(np.linalg.norm(d))
        zf = d / L
        xf = np.array([1.0, 0.0, 0.0])
        yf = np.cross(zf, xf)
        Rf = np.stack([xf, yf, zf], axis=1)
        parts.append(
            f'<geom type="box" size="0.006 0.012 {L / 2}" pos="{vec(mid)}" quat="{mj_quat(Rf)}" material="finger" {fg}/>'
        )
        parts.append("</body>")
    return "\n".join(parts)


def finger_body_name(gripper: int, side: int) -> str:
    return f"g{gripper}_finger_{'l' if side < 0 else 'r'}"


def build_scene_xml(
    *,
    n_grippers: int,
    gripper_model: GripperModel,
    tags: TagConfig,
    objects: ObjectsBuilder,
    seed: int,
    offscreen_size: int,
    timestep: float = 0.002,
    clear_far_edge: bool = False,
) -> tuple[str, dict[str, bytes]]:
    """MJCF text and its in-memory assets. ``seed`` fixes every texture and the clutter layout;
    ``clear_far_edge`` moves the clutter on the table's far edge out to its corners (same draws)."""
    if n_grippers not in (1, 2):
        raise ValueError(f"n_grippers must be 1 or 2, got {n_grippers}")
    rng = np.random.default_rng(seed)
    assets = SceneAssets()
    room = _room(assets, rng, clear_far_edge)
    tag = _table_tag(assets, tags)
    objs = objects(assets, rng)
    grippers = "\n".join(_gripper(i, gripper_model, tags, assets) for i in range(n_grippers))
    assets.files.pop("housing", None)
    xml = f"""<mujoco model="umi_virtual_scene">
  <compiler angle="radian"/>
  <option timestep="{timestep}" gravity="0 0 -9.81" integrator="implicitfast"/>
  <statistic extent="2" center="0 0 0"/>
  <visual>
    <headlight diffuse="0 0 0" specular="0 0 0" ambient="0.42 0.42 0.42"/>
    <map znear="0.004" zfar="6"/>
    <quality shadowsize="0" offsamples="0" numslices="16" numstacks="8" numquads="1"/>
    <global offwidth="{offscreen_size}" offheight="{offscreen_size}"/>
  </visual>
  <asset>
{assets.xml()}
  </asset>
  <worldbody>
    <light name="sun" directional="true" pos="0 0 3" dir="0.3 0.4 -1" diffuse="0.45 0.45 0.43" specular="0.1 0.1 0.1" castshadow="false"/>
    <light name="fill" directional="true" pos="0 0 3" dir="-0.5 -0.2 -0.6" diffuse="0.22 0.22 0.25" specular="0 0 0" castshadow="false"/>
    <light name="lamp" pos="0.3 -0.4 1.6" dir="0 0 -1" diffuse="0.25 0.24 0.2" specular="0.1 0.1 0.1" castshadow="false" attenuation="1 0 0"/>
{room}
{tag}
{objs}
{grippers}
  </worldbody>
</mujoco>
"""
    return xml, assets.files

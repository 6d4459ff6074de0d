"""Scene maps: keyframes of the mapping video, COLMAP SfM, metric world frame from the table tag.

The map is built in three steps:

1. keyframes are chosen by motion (KLT flow since the last keyframe) from the mapping
   video(s), and carry OpenCV SIFT features (:mod:`umi_ops.slam.features`) and the table
   tag's corners;
2. COLMAP (pycolmap) matches them (sequential pairs plus retrieval pairs between distant
   keyframes that look alike) and runs incremental SfM with the fisheye camera held at the
   known intrinsics;
3. the table tag's four corners are triangulated from every keyframe that saw them, and the
   similarity that maps them onto the tag's printed geometry puts the map in the world frame
   of docs/DESIGN.md section 4 (metric, origin at the tag centre, z out of the tag). The angle
   between that z and gravity measured by the accelerometer in still keyframes is reported.

A map that cannot be built raises :class:`MappingError` with the reason.
"""

from __future__ import annotations

import json
import logging
import shutil
import tempfile
import threading
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pycolmap
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from umi_ops import se3
from umi_ops.artifacts import make_temp_dir, temp_prefix
from umi_ops.camera.fisheye import FisheyeIntrinsics
from umi_ops.config import TagConfig
from umi_ops.markers.detect import TagDetector
from umi_ops.slam.features import Features, SiftExtractor, frame_stride, iter_frames

__all__ = [
    "Keyframe", "MapOptions", "MappingError", "SceneMap", "build_map", "colmap_camera", "load_map", "save_map",
    "select_keyframes",
]

log = logging.getLogger(__name__)
FloatArray = NDArray[np.float64]
U8 = NDArray[np.uint8]


class MappingError(RuntimeError):
    """The scene could not be mapped; the message says why."""


@dataclass(frozen=True)
class MapOptions:
    keyframe_flow_px: float = 0.02  # new keyframe after this median flow (fraction of image width)
    keyframe_min_tracked: float = 0.6  # ... or when fewer of the keyframe's corners are still tracked
    # Keyframes are chosen among frames at about this rate (every 4th at 59.94 fps, every 2nd at 29.97): the KLT
    # motion search over half the frames of 30; HERO9 session 1.33 -> 1.41 mm (the same ingest and localization).
    select_fps: float = 15.0
    max_keyframes: int = 240
    # SIFT features per keyframe: 1200, not 2000, shortens matching and global SfM (HERO9 map 38 -> 30 s, the same
    # phase, for 0.99 -> 1.04 mm, measured with the demos' map keyframes spread evenly); localization's refresh frames
    # take their own count (LocalizeOptions.max_features)
    max_features: int = 1200
    # Each keyframe is matched with the next 8 (and the quadratic ones beyond, and retrieval pairs): a third fewer
    # pairs than 12, the HERO9 session's error unchanged (1.41 mm both).
    sequential_overlap: int = 8
    retrieval_pairs: int = 5  # per keyframe, extra pairs to similar keyframes far away in time
    min_registered_fraction: float = 0.6
    min_tag_views: int = 2
    seed: int = 0
    threads: int = 1  # SfM threads: with more, COLMAP's global SfM is not bit-for-bit repeatable
    workers: int = 2  # videos (keyframe selection) and keyframes (features) side by side in threads (the stage's workers)
    match_threads: int = 1  # with more, pairs reach the database in thread order and the SfM result varies
    ba_global_ratio: float = 1.1  # COLMAP's global bundle adjustment each time the model grows this much
    # Keyframes of each demo that extend the map: 8 rather than 12, a sixth fewer keyframes to describe, match and
    # solve (HERO9 session: map 29.4 -> 21.7 s, 1.26 -> 1.22 mm; default session 1.07 mm with track_fps 15).
    extension_keyframes: int = 8
    extension_select_fps: float = 10.0  # a demo's keyframes are chosen among frames at about this rate
    mapper: str = "global"  # COLMAP's global SfM (GLOMAP), or "incremental"
    # Global SfM's refinement (GLOMAP's defaults: 3 bundle adjustment rounds, then a retriangulation): one round
    # saves about 13 s of 65 on the HERO9 map; the default session's error goes from 1.04 to 1.11 mm. Without the
    # retriangulation it would be 1.75 mm (2.11 with one round): it stays.
    ba_iterations: int = 1
    retriangulate: bool = True
    # Global positioning on a subset of the tracks: the longest, until each keyframe has this many (GLOMAP's
    # track_required_tracks_per_view; 0: every track). The retriangulation then rebuilds every point.
    tracks_per_view: int = 200
    ba_function_tolerance: float = 1e-4  # bundle adjustments stop at this relative decrease of the cost (Ceres: 1e-5)


@dataclass
class Keyframe:
    video_id: str
    frame_idx: int
    gray: U8
    features: Features | None  # None until :func:`describe_keyframes` (only the keyframes the map keeps)
    tag_corners: FloatArray | None  # (4,2) px of the table tag, ArUco order
    name: str = ""

    @property
    def feats(self) -> Features:
        """The keyframe's features (after :func:`describe_keyframes`)."""
        if self.features is None:
            raise ValueError(f"keyframe {self.video_id}:{self.frame_idx} has no features yet (describe_keyframes)")
        return self.features


@dataclass
class SceneMap:
    """A metric map in the world frame: the COLMAP reconstruction and what was measured on it."""

    reconstruction: pycolmap.Reconstruction
    intrinsics: FisheyeIntrinsics
    keyframes: list[Keyframe]
    scale: float  # metres per SfM unit
    scale_spread: float  # relative spread of the tag's edge lengths after alignment
    tag_views: int
    tag_residual_px: float  # RMS reprojection error of the tag corners after the fit
    gravity_angle_deg: float | None
    gravity_world: FloatArray  # (3,) m/s^2, the gravity vector the map is aligned to
    T_world_cam: dict[str, FloatArray] = field(default_factory=dict)  # keyframe name -> pose

    @property
    def n_registered(self) -> int:
        return int(self.reconstruction.num_reg_images())

    @property
    def n_points(self) -> int:
        return int(self.reconstruction.num_points3D())

    def points_xyz(self) -> FloatArray:
        """(N,3) world coordinates of the map points."""
        pts = [p.xyz for p in self.reconstruction.points3D.values()]
        return np.array(pts, dtype=np.float64).reshape(-1, 3)

    @property
    def mean_reprojection_px(self) -> float:
        return float(self.reconstruction.compute_mean_reprojection_error())


def colmap_camera(intr: FisheyeIntrinsics) -> pycolmap.Camera:
    """The OPENCV_FISHEYE camera of ``intr`` (COLMAP's pixel centres sit at +0.5)."""
    return pycolmap.Camera(
        model="OPENCV_FISHEYE", width=intr.width, height=intr.height,
        params=[intr.fx, intr.fy, intr.cx + 0.5, intr.cy + 0.5, *intr.k],
    )


def select_keyframes(
    frames: Iterable[tuple[int, U8]],
    extractor: SiftExtractor,
    detector: TagDetector,
    video_id: str,
    opts: MapOptions,
) -> list[Keyframe]:
    """Keyframes of one video, chosen by motion: the first frame, then each frame whose KLT
    flow from the last keyframe exceeds ``keyframe_flow_px`` or that lost too many corners.

    Their features and table tag are found later (:func:`describe_keyframes`), for the keyframes the map
    keeps only: SIFT is most of the cost, and a demo gives many more keyframes than the map takes from it."""
    out: list[Keyframe] = []
    ref_pts: FloatArray | None = None
    n_ref = 1
    cur_pts: FloatArray | None = None
    prev: U8 | None = None
    width = 0
    for frame_idx, gray in frames:
        width = gray.shape[1]
        take = prev is None
        if prev is not None and ref_pts is not None and cur_pts is not None and len(cur_pts):
            nxt, st, _ = cv2.calcOpticalFlowPyrLK(prev, gray, cur_pts.astype(np.float32), None,
                                                  winSize=(21, 21), maxLevel=3)
            ok = st.ravel() == 1
            ref_pts, cur_pts = ref_pts[ok], nxt.reshape(-1, 2)[ok].astype(np.float64)
            flow = float(np.median(np.linalg.norm(cur_pts - ref_pts, axis=1))) if len(cur_pts) else np.inf
            take = flow > opts.keyframe_flow_px * width or len(cur_pts) < opts.keyframe_min_tracked * n_ref
        prev = gray
        if not take:
            continue
        out.append(Keyframe(video_id, int(frame_idx), gray, None, None))
        corners = cv2.goodFeaturesToTrack(gray, 300, 0.01, 8, mask=extractor.mask)
        ref_pts = corners.reshape(-1, 2).astype(np.float64) if corners is not None else np.zeros((0, 2))
        cur_pts = ref_pts.copy()
        n_ref = max(len(ref_pts), 1)
    return out


def describe_keyframes(keyframes: Sequence[Keyframe], extractor: SiftExtractor, detector: TagDetector,
                       workers: int = 1) -> None:
    """Fill in each keyframe's SIFT features and table tag corners (in place), ``workers`` keyframes at a time (each
    keyframe's result does not depend on the others)."""

    local = threading.local()

    def describe(kf: Keyframe) -> None:
        if not hasattr(local, "sift"):  # OpenCV's detectors are not documented thread-safe: one each
            local.sift, local.tags = extractor.copy(), TagDetector(detector.intr, detector.tags)
        kf.features = local.sift(kf.gray)
        tags = [d for d in local.tags.detect(kf.gray) if d.tag_id == detector.tags.table_tag_id]
        kf.tag_corners = tags[0].corners if tags else None

    with ThreadPoolExecutor(max_workers=max(1, workers)) as ex:
        list(ex.map(describe, keyframes))


def _retrieval_pairs(keyframes: list[Keyframe], k: int, min_gap: int) -> list[tuple[int, int]]:
    """Pairs of keyframes far apart in sequence that look alike (tiny-image correlation)."""
    if k <= 0 or len(keyframes) <= min_gap:
        return []
    thumbs = []
    for kf in keyframes:
        t = cv2.resize(kf.gray, (32, 24), interpolation=cv2.INTER_AREA).astype(np.float64).ravel()
        t = (t - t.mean()) / (t.std() + 1e-9)
        thumbs.append(t / np.sqrt(t.size))
    A = np.array(thumbs)
    sim = A @ A.T
    pairs: set[tuple[int, int]] = set()
    for i in range(len(keyframes)):
        far = [j for j in np.argsort(-sim[i]) if abs(int(j) - i) >= min_gap]
        for j in far[:k]:
            pairs.add((min(i, int(j)), max(i, int(j))))
    return sorted(pairs)


def _triangulate(rays: list[FloatArray], centers: list[FloatArray]) -> FloatArray:
    """Least-squares intersection of rays (unit directions, world) from camera centres."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for d, c in zip(rays, centers, strict=True):
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ c
    return np.asarray(np.linalg.solve(A, b), dtype=np.float64)


def _umeyama(src: FloatArray, dst: FloatArray) -> tuple[float, FloatArray, FloatArray]:
    """``s, R, t`` minimising ``|dst - (s R src + t)|``."""
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    U, S, Vt = np.linalg.svd(xd.T @ xs / len(src))
    D = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        D[2, 2] = -1
    R = U @ D @ Vt
    s = float(np.trace(np.diag(S) @ D) / (xs**2).sum(1).mean())
    return s, R, mu_d - s * R @ mu_s


def _tag_points(size: float) -> FloatArray:
    h = size / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def _cam_from_world(image: pycolmap.Image) -> FloatArray:
    return np.vstack([image.cam_from_world().matrix(), [0, 0, 0, 1]])


def _world_alignment(
    rec: pycolmap.Reconstruction,
    keyframes: list[Keyframe],
    intr: FisheyeIntrinsics,
    tags: TagConfig,
    min_views: int,
    usable: U8 | None,
) -> tuple[float, FloatArray, FloatArray, int, float, float]:
    """Similarity SfM -> world from the table tag: ``scale, R, t, views, RMS px, edge spread``.

    The tag's pose and the map's scale are fitted to every observed tag corner (reprojection
    error, Huber loss, cameras held fixed), starting from the corners' ray intersections;
    corners on the gripper mask or farther than 2 px from the fit are dropped and it is refitted."""
    by_name = {kf.name: kf for kf in keyframes}
    obs: list[tuple[FloatArray, FloatArray]] = []  # (cam_from_world 4x4, corners 4x2)
    for image in rec.images.values():
        kf = by_name.get(image.name)
        if kf is None or kf.tag_corners is None or not image.has_pose:
            continue
        c = kf.tag_corners
        if usable is not None:
            xi = np.clip(np.round(c).astype(int), 0, [usable.shape[1] - 1, usable.shape[0] - 1])
            if np.any(usable[xi[:, 1], xi[:, 0]] == 0):
                continue  # a corner sits on the gripper or a mirror: maybe occluded
        obs.append((_cam_from_world(image), c))
    if len(obs) < min_views:
        raise MappingError(
            f"the table tag (id {tags.table_tag_id}) was seen whole in {len(obs)} registered keyframe(s), "
            f"{min_views} are needed to fix the map's scale and origin")
    rays: list[list[FloatArray]] = [[] for _ in range(4)]
    centers: list[list[FloatArray]] = [[] for _ in range(4)]
    for T_cw, c in obs:
        T_wc = se3.inv(T_cw)
        d = intr.unproject(c)
        for i in range(4):
            rays[i].append(T_wc[:3, :3] @ (d[i] / np.linalg.norm(d[i])))
            centers[i].append(T_wc[:3, 3])
    sfm = np.array([_triangulate(rays[i], centers[i]) for i in range(4)])
    obj = _tag_points(tags.table_tag_size)
    s0, R0, t0 = _umeyama(obj, sfm)  # tag (metres) -> SfM units

    T_cw_all = np.array([o[0] for o in obs])
    uv_all = np.array([o[1] for o in obs])  # (V,4,2)
    keep = np.ones(uv_all.shape[:2], dtype=bool)

    def corners_sfm(x: FloatArray) -> FloatArray:
        R = Rotation.from_rotvec(x[:3]).as_matrix() @ R0
        return (np.exp(x[6]) * s0 * (R @ obj.T)).T + t0 + x[3:6]

    def residuals(x: FloatArray) -> FloatArray:
        X = corners_sfm(x)
        pc = np.einsum("vij,kj->vki", T_cw_all[:, :3, :3], X) + T_cw_all[:, None, :3, 3]
        uv = intr.project(pc.reshape(-1, 3)).reshape(uv_all.shape)
        return ((uv - uv_all) * keep[..., None]).ravel()

    x = np.zeros(7)
    for _ in range(2):
        x = least_squares(residuals, x, loss="huber", f_scale=0.5, x_scale="jac").x
        err = np.linalg.norm(residuals(x).reshape(uv_all.shape), axis=2)
        keep = keep & (err < 2.0)
    views = int(keep.all(axis=1).sum())
    rms = float(np.sqrt(np.mean(np.linalg.norm(residuals(x).reshape(uv_all.shape), axis=2)[keep] ** 2)))
    X = corners_sfm(x)
    s, R, t = _umeyama(X, obj)  # SfM -> world
    edges = np.linalg.norm(X - np.roll(X, -1, axis=0), axis=1)
    spread = float(edges.std() / edges.mean())
    return s, R, t, views, rms, spread


def _gravity(
    rec: pycolmap.Reconstruction, keyframes: list[Keyframe], accel_at: Callable[[str, int], FloatArray | None]
) -> FloatArray | None:
    """Mean specific force (world frame) over keyframes where the camera is nearly still."""
    by_name = {kf.name: kf for kf in keyframes}
    f_world = []
    for image in rec.images.values():
        kf = by_name.get(image.name)
        if kf is None or not image.has_pose:
            continue
        f_cam = accel_at(kf.video_id, kf.frame_idx)
        if f_cam is None:
            continue
        R_wc = se3.inv(_cam_from_world(image))[:3, :3]
        f_world.append(R_wc @ f_cam)
    if not f_world:
        return None
    return np.asarray(np.mean(f_world, axis=0), dtype=np.float64)


#: A video the map reads: ``(video_id, path)``, or ``(video_id, path, step)`` for a file holding every ``step``-th
#: frame of the recording (a proxy, :func:`umi_ops.ingest.proxy.work_step`); keyframes count the recording's frames.
MapVideo = tuple[str, Path] | tuple[str, Path, int]


def build_map(
    mapping_videos: Sequence[MapVideo],
    intr: FisheyeIntrinsics,
    out_dir: Path,
    *,
    tags: TagConfig | None = None,
    mask: U8 | None = None,
    accel_at: Callable[[str, int], FloatArray | None] | None = None,
    opts: MapOptions | None = None,
    work_root: Path | None = None,
    progress: Callable[[str], None] | None = None,
    extension_videos: Sequence[MapVideo] = (),
) -> SceneMap:
    """Map the scene from ``(video_id, path)`` mapping videos; write the reconstruction to ``out_dir``.

    ``extension_videos``: demo videos whose keyframes (at most ``opts.extension_keyframes``
    each) are added to the map, so that localization does not depend on the mapping video
    alone (UMI's "map as initialization"); matching is sequential within each video plus
    retrieval pairs across videos.

    ``mask``: 255 where features may be taken (gripper and mirrors black). ``accel_at(video_id,
    frame_idx)``: the accelerometer (camera frame, m/s^2) averaged around a frame, or None when
    the camera moved too much there; used for the gravity check."""
    tags = tags or TagConfig()
    opts = opts or MapOptions()
    say = progress or (lambda m: log.info(m))
    extractor = SiftExtractor(mask, max_features=opts.max_features)
    detector = TagDetector(intr, tags)
    keyframes: list[Keyframe] = []
    def select(video: MapVideo, fps: float) -> list[Keyframe]:
        video_id, path, step = _unpack(video)
        stride = frame_stride(path, fps) * step  # the file's own rate, in the recording's frames
        return select_keyframes(iter_frames(path, stride, step), extractor, detector, video_id, opts)

    # Videos side by side (OpenCV and the decoder let go of Python's lock); each video's keyframes as alone. A demo's
    # views join the map ("map as initialization"), chosen by motion as the mapping video's are but among fewer frames
    # (the map keeps only a few of a demo's keyframes).
    jobs = [(v, opts.select_fps) for v in mapping_videos] + [(v, opts.extension_select_fps) for v in extension_videos]
    with ThreadPoolExecutor(max_workers=max(1, opts.workers)) as ex:
        found = list(ex.map(lambda job: select(*job), jobs))
    selected, extended = found[:len(mapping_videos)], found[len(mapping_videos):]
    for (video_id, *_), kfs in zip(mapping_videos, selected, strict=True):
        say(f"{video_id}: {len(kfs)} keyframes")
        keyframes.extend(kfs)
    for (video_id, *_), kfs in zip(extension_videos, extended, strict=True):
        if len(kfs) > opts.extension_keyframes:  # thinned out evenly
            kfs = [kfs[int(i * len(kfs) / opts.extension_keyframes)] for i in range(opts.extension_keyframes)]
        say(f"{video_id}: {len(kfs)} keyframes extend the map")
        keyframes.extend(kfs)
    if len(keyframes) > opts.max_keyframes:
        step = len(keyframes) / opts.max_keyframes
        keyframes = [keyframes[int(i * step)] for i in range(opts.max_keyframes)]
    if len(keyframes) < 3:
        raise MappingError(f"only {len(keyframes)} keyframe(s) in the mapping video(s): the camera barely moved")
    describe_keyframes(keyframes, extractor, detector, workers=opts.workers)
    for i, kf in enumerate(keyframes):
        safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in kf.video_id)
        kf.name = f"kf{i:04d}_{safe}_{kf.frame_idx:06d}.png"

    pycolmap.set_random_seed(opts.seed)
    pycolmap.logging.minloglevel = 2  # COLMAP's INFO/WARNING chatter; errors still show
    work = make_temp_dir(Path(work_root or tempfile.gettempdir()) / "umi_map")
    try:
        rec = _sfm(keyframes, intr, work, opts, say)
        s, R, t, views, residual, spread = _world_alignment(rec, keyframes, intr, tags, opts.min_tag_views, mask)
        rec.transform(pycolmap.Sim3d(s, pycolmap.Rotation3d(R), t))
        g_meas = _gravity(rec, keyframes, accel_at) if accel_at is not None else None
        angle = None
        gravity = np.array([0.0, 0.0, -9.80665])
        if g_meas is not None and np.linalg.norm(g_meas) > 1.0:
            angle = float(np.degrees(np.arccos(np.clip(g_meas[2] / np.linalg.norm(g_meas), -1, 1))))
            if angle > 2.0:  # the tag does not lie level: trust the accelerometer's gravity
                gravity = -g_meas / np.linalg.norm(g_meas) * 9.80665
    finally:
        shutil.rmtree(work, ignore_errors=True)
    poses = {img.name: se3.inv(_cam_from_world(img)) for img in rec.images.values() if img.has_pose}
    sm = SceneMap(rec, intr, keyframes, scale=s, scale_spread=spread, tag_views=views, tag_residual_px=residual,
                  gravity_angle_deg=angle, gravity_world=gravity, T_world_cam=poses)
    save_map(sm, out_dir)
    return sm


def _unpack(video: MapVideo) -> tuple[str, Path, int]:
    return (video[0], Path(video[1]), int(video[2])) if len(video) == 3 else (video[0], Path(video[1]), 1)


def save_map(sm: SceneMap, out_dir: Path) -> Path:
    """Write the map to ``out_dir`` atomically: COLMAP binary model, keyframe features, facts."""
    out_dir = Path(out_dir)
    tmp = make_temp_dir(out_dir)
    try:
        (tmp / "colmap").mkdir()
        sm.reconstruction.write(str(tmp / "colmap"))
        kfs = sm.keyframes
        counts = np.array([len(k.feats) for k in kfs], dtype=np.int64)
        np.savez_compressed(
            tmp / "keyframes.npz",
            names=np.array([k.name for k in kfs]), video_ids=np.array([k.video_id for k in kfs]),
            frame_idx=np.array([k.frame_idx for k in kfs], dtype=np.int64), counts=counts,
            xy=np.concatenate([k.feats.xy for k in kfs]), scale_ori=np.concatenate([k.feats.scale_ori for k in kfs]),
            desc=np.concatenate([k.feats.desc for k in kfs]),
            tag_corners=np.array([k.tag_corners if k.tag_corners is not None else np.full((4, 2), np.nan) for k in kfs]),
        )
        sm.intrinsics.save(tmp / "camera_intrinsics.json")
        facts = {
            "scale": sm.scale, "scale_spread": sm.scale_spread, "tag_views": sm.tag_views,
            "tag_residual_px": sm.tag_residual_px, "gravity_angle_deg": sm.gravity_angle_deg,
            "gravity_world": [float(v) for v in sm.gravity_world],
        }
        (tmp / "map.json").write_text(json.dumps(facts, indent=2))
        if out_dir.exists():
            old = out_dir.with_name(f"{temp_prefix(out_dir.name)}old")
            shutil.rmtree(old, ignore_errors=True)
            out_dir.rename(old)
            tmp.rename(out_dir)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def load_map(map_dir: Path) -> SceneMap:
    """A map written by :func:`save_map` (keyframe images are not kept)."""
    map_dir = Path(map_dir)
    if not (map_dir / "map.json").exists():
        raise FileNotFoundError(f"{map_dir}: no scene map here (map.json missing)")
    rec = pycolmap.Reconstruction(str(map_dir / "colmap"))
    with np.load(map_dir / "keyframes.npz") as npz:
        z = {k: npz[k] for k in npz.files}  # decompress each array once (NpzFile reads lazily)
    offsets = np.concatenate([[0], np.cumsum(z["counts"])])
    kfs = []
    for i, name in enumerate(z["names"]):
        a, b = int(offsets[i]), int(offsets[i + 1])
        corners = z["tag_corners"][i]
        kfs.append(Keyframe(str(z["video_ids"][i]), int(z["frame_idx"][i]), np.zeros((0, 0), np.uint8),
                            Features(z["xy"][a:b], z["scale_ori"][a:b], z["desc"][a:b]),
                            None if np.isnan(corners).any() else corners, name=str(name)))
    facts = json.loads((map_dir / "map.json").read_text())
    intr = FisheyeIntrinsics.load(map_dir / "camera_intrinsics.json")
    poses = {img.name: se3.inv(_cam_from_world(img)) for img in rec.images.values() if img.has_pose}
    return SceneMap(rec, intr, kfs, scale=facts["scale"], scale_spread=facts["scale_spread"],
                    tag_views=facts["tag_views"], tag_residual_px=facts["tag_residual_px"],
                    gravity_angle_deg=facts["gravity_angle_deg"], gravity_world=np.array(facts["gravity_world"]),
                    T_world_cam=poses)


def _sfm(
    keyframes: list[Keyframe], intr: FisheyeIntrinsics, work: Path, opts: MapOptions, say: Callable[[str], None]
) -> pycolmap.Reconstruction:
    images = work / "images"
    images.mkdir()
    for kf in keyframes:
        cv2.imwrite(str(images / kf.name), kf.gray)
    db_path = work / "database.db"
    pycolmap.Database.open(db_path).close()  # creates the file
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "OPENCV_FISHEYE"
    cam = colmap_camera(intr)
    reader.camera_params = ",".join(f"{p:.10g}" for p in cam.params)
    pycolmap.import_images(db_path, images, pycolmap.CameraMode.SINGLE, [kf.name for kf in keyframes], reader)
    by_name = {kf.name: kf for kf in keyframes}
    db = pycolmap.Database.open(db_path)
    try:
        for image in db.read_all_images():
            f = by_name[image.name].feats
            db.write_keypoints(image.image_id, f.colmap_keypoints)
            db.write_descriptors(image.image_id, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, f.desc))
    finally:
        db.close()
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = opts.match_threads
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = opts.seed
    pairing = pycolmap.SequentialPairingOptions()
    pairing.overlap = opts.sequential_overlap
    pairing.quadratic_overlap = True
    say(f"matching {len(keyframes)} keyframes")
    pycolmap.match_sequential(db_path, matching, pairing, verification)
    extra = _retrieval_pairs(keyframes, opts.retrieval_pairs, min_gap=opts.sequential_overlap)
    if extra:
        pairs_file = work / "pairs.txt"
        pairs_file.write_text("".join(f"{keyframes[i].name} {keyframes[j].name}\n" for i, j in extra))
        imported = pycolmap.ImportedPairingOptions()
        imported.match_list_path = pairs_file
        pycolmap.match_image_pairs(db_path, matching, imported, verification)
    mapper = pycolmap.IncrementalPipelineOptions()
    mapper.ba_refine_focal_length = False
    mapper.ba_refine_principal_point = False
    mapper.ba_refine_extra_params = False
    mapper.mapper.abs_pose_refine_focal_length = False
    mapper.mapper.abs_pose_refine_extra_params = False
    mapper.random_seed = opts.seed
    mapper.mapper.random_seed = opts.seed
    mapper.triangulation.random_seed = opts.seed
    mapper.num_threads = opts.threads
    mapper.multiple_models = False
    mapper.ba_global_frames_ratio = opts.ba_global_ratio
    mapper.ba_global_points_ratio = opts.ba_global_ratio
    mapper.mapper.init_min_tri_angle = 4.0  # a hand-held scan has small baselines between keyframes
    mapper.extract_colors = False
    if opts.mapper == "global":
        g = pycolmap.GlobalPipelineOptions()
        g.random_seed = opts.seed
        g.num_threads = opts.threads
        g.multiple_models = False
        g.mapper.random_seed = opts.seed
        g.mapper.num_threads = opts.threads
        g.mapper.rotation_averaging.random_seed = opts.seed
        g.mapper.global_positioning.random_seed = opts.seed
        g.mapper.global_positioning.use_gpu = False
        g.mapper.retriangulation.random_seed = opts.seed
        g.mapper.ba_num_iterations = opts.ba_iterations
        g.mapper.skip_retriangulation = not opts.retriangulate
        if opts.tracks_per_view > 0:
            g.mapper.track_required_tracks_per_view = opts.tracks_per_view
        ba = g.mapper.bundle_adjustment
        ba.ceres.solver_options.function_tolerance = opts.ba_function_tolerance
        ba.refine_focal_length = False
        ba.refine_extra_params = False
        ba.refine_principal_point = False
        ba.ceres.use_gpu = False
        say("global SfM")
        models = pycolmap.global_mapping(db_path, images, work / "sparse", g)
    else:
        say("incremental SfM")
        models = pycolmap.incremental_mapping(db_path, images, work / "sparse", mapper)
    if not models:
        raise MappingError(f"COLMAP could not initialize a model from {len(keyframes)} keyframes "
                           "(too little texture or parallax in the mapping video)")
    rec = max(models.values(), key=lambda r: r.num_reg_images())
    frac = rec.num_reg_images() / len(keyframes)
    if frac < opts.min_registered_fraction:
        raise MappingError(f"only {rec.num_reg_images()} of {len(keyframes)} keyframes registered "
                           f"({frac:.0%} < {opts.min_registered_fraction:.0%})")
    say(f"SfM: {rec.num_reg_images()}/{len(keyframes)} keyframes, {rec.num_points3D()} points, "
        f"{rec.compute_mean_reprojection_error():.2f} px")
    return rec

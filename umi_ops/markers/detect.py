"""ArUco tag detection with poses through the fisheye model (docs/DESIGN.md sections 4 to 6).

Per frame (:func:`detect_frame`, or :class:`TagDetector` to reuse one across frames): the configured tags (finger tags of every gripper and the
table tag of :class:`~umi_ops.config.TagConfig`; other ids are ignored) are found with
``cv2.aruco.ArucoDetector`` (a fast pass, then a thorough one when a finger tag is missing), their corners refined to
sub-pixel accuracy (the large table tag's corners from its edges, :mod:`umi_ops.markers.edges`, which
cornerSubPix would bias inwards), and each tag's pose
``T_cam_tag`` (OpenCV camera frame, metres) is solved from its corners: the corners are
undistorted with the fisheye model (``cv2.fisheye.undistortPoints``) to normalized image
coordinates and passed to ``cv2.solvePnP(..., SOLVEPNP_IPPE_SQUARE)`` with an identity camera
matrix, so the fisheye image is never treated as pinhole. The tag frame is OpenCV's: origin at
the tag centre, x to the tag's right, y up in the tag's printed image, z out of the tag.
``reproj_px`` is the RMS distance (px) between the detected corners and the tag's corners
projected back through the fisheye model.

Per video (:func:`detect_video`): frames are decoded one at a time with PyAV (memory does not
grow with the video) and every ``stride``-th frame is searched; the rows form
:data:`TAG_DETECTIONS_SCHEMA`, sorted by ``frame_idx, tag_id``. ``frame_idx`` counts decoded
frames from 0, as the ``frames`` table of :mod:`umi_ops.ingest.videos` does.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import av
import cv2
import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from umi_ops import se3
from umi_ops.camera.fisheye import FisheyeIntrinsics
from umi_ops.config import TagConfig
from umi_ops.markers.edges import refine_corners_by_edges

__all__ = [
    "TAG_DETECTIONS_SCHEMA",
    "TagDetection",
    "TagDetector",
    "detect_frame",
    "detect_video",
    "detections_table",
    "iter_gray_frames",
]

FloatArray = NDArray[np.float64]

CORNER_COLUMNS = tuple(f"c{i}{a}" for i in range(4) for a in "xy")

TAG_DETECTIONS_SCHEMA = pa.schema(
    [
        pa.field("video_id", pa.string(), nullable=False),
        pa.field("frame_idx", pa.int32(), nullable=False),
        pa.field("tag_id", pa.int32(), nullable=False),
        *[pa.field(c, pa.float32(), nullable=False) for c in CORNER_COLUMNS],  # px, ArUco corner order
        *[pa.field(c, pa.float64(), nullable=False) for c in se3.pose_column_names("tag")],  # T_cam_tag
        pa.field("reproj_px", pa.float32(), nullable=False),
    ]
)


@dataclass(frozen=True)
class TagDetection:
    """One tag in one frame: ``corners`` (4,2) px in ArUco order (top-left, top-right,
    bottom-right, bottom-left of the printed tag), ``T_cam_tag`` (4,4), ``reproj_px`` RMS px."""

    tag_id: int
    corners: FloatArray
    T_cam_tag: FloatArray
    reproj_px: float

    @property
    def center_cam(self) -> FloatArray:
        """Tag centre (3,) in the camera frame, metres."""
        return self.T_cam_tag[:3, 3]


def _object_corners(size: float) -> FloatArray:
    """The tag's corners (4,3) in its own frame, in ArUco order (as ``SOLVEPNP_IPPE_SQUARE`` wants)."""
    h = size / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


def _params(*, thorough: bool) -> cv2.aruco.DetectorParameters:
    """Detector parameters: the fast default pass, or the thorough pass for frames where a
    finger tag is missing (finer adaptive-threshold windows, markers allowed to touch each other
    as a finger tag in front of the table tag does, and more bit-error correction; only the
    configured ids are kept, so a wrong id is unlikely)."""
    p = cv2.aruco.DetectorParameters()
    p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    p.cornerRefinementWinSize = 3
    p.cornerRefinementMinAccuracy = 0.01
    p.cornerRefinementMaxIterations = 50
    if thorough:
        p.adaptiveThreshWinSizeMin = 3
        p.adaptiveThreshWinSizeMax = 33
        p.adaptiveThreshWinSizeStep = 2
        p.minMarkerDistanceRate = 0.0
        p.errorCorrectionRate = 1.0
    return p


class TagDetector:
    """Detector for one dictionary, camera and tag configuration (reuse it across frames)."""

    def __init__(self, intr: FisheyeIntrinsics, tags: TagConfig) -> None:
        name = tags.dictionary
        if not name.startswith("DICT_") or not hasattr(cv2.aruco, name):
            raise ValueError(f"unknown ArUco dictionary {name!r} (expected a cv2.aruco name such as DICT_4X4_50)")
        self.intr = intr
        self.tags = tags
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
        self.detector = cv2.aruco.ArucoDetector(dictionary, _params(thorough=False))
        self.thorough = cv2.aruco.ArucoDetector(dictionary, _params(thorough=True))
        self.pairs = [tuple(p) for p in tags.finger_tag_ids]
        self.sizes: dict[int, float] = {i: tags.finger_tag_size for pair in tags.finger_tag_ids for i in pair}
        self.sizes[tags.table_tag_id] = tags.table_tag_size

    def detect(self, gray: NDArray[np.uint8]) -> list[TagDetection]:
        if gray.ndim != 2:
            raise ValueError(f"detect_frame expects a grayscale image (H, W), got shape {gray.shape}")
        best = self._detect_with(self.detector, gray, {})
        seen = set(best)
        complete = any(set(p) <= seen for p in self.pairs)
        partial = any(set(p) & seen and not set(p) <= seen for p in self.pairs)
        if partial or not complete:
            best = self._detect_with(self.thorough, gray, best)
        return [best[k] for k in sorted(best)]

    def _detect_with(
        self, detector: cv2.aruco.ArucoDetector, gray: NDArray[np.uint8], best: dict[int, TagDetection]
    ) -> dict[int, TagDetection]:
        """Add the configured tags that ``detector`` finds and ``best`` lacks (one per id)."""
        corners, ids, _ = detector.detectMarkers(gray)
        if ids is None:
            return best
        found: dict[int, TagDetection] = {}
        for c, i in zip(corners, ids.ravel(), strict=True):
            tag_id = int(i)
            size = self.sizes.get(tag_id)
            if size is None:
                continue
            cxy = np.asarray(c, dtype=np.float64).reshape(4, 2)
            if tag_id == self.tags.table_tag_id:  # large tag: unbiased corners from its edges
                refined = refine_corners_by_edges(gray, cxy, self.intr)
                cxy = refined if refined is not None else cxy
            det = self._pose(tag_id, cxy, size)
            if det is None:
                continue
            # A tag id seen twice (e.g. a reflection): keep the better fitting one.
            if tag_id not in found or det.reproj_px < found[tag_id].reproj_px:
                found[tag_id] = det
        return {**found, **best}

    def _pose(self, tag_id: int, corners: FloatArray, size: float) -> TagDetection | None:
        obj = _object_corners(size)
        norm = cv2.fisheye.undistortPoints(corners.reshape(1, 4, 2), self.intr.K, self.intr.D).reshape(4, 2)
        if not np.all(np.isfinite(norm)):
            return None
        ok, rvec, tvec = cv2.solvePnP(obj, norm, np.eye(3), None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        if not ok:
            return None
        R, _ = cv2.Rodrigues(rvec)
        T = se3.make_T(np.asarray(R, dtype=np.float64), np.asarray(tvec, dtype=np.float64).ravel())
        if T[2, 3] <= 0:
            return None
        reproj = self.intr.project(se3.transform_points(T, obj))
        err = float(np.sqrt(np.mean(np.sum((reproj - corners) ** 2, axis=1))))
        return TagDetection(tag_id=tag_id, corners=corners, T_cam_tag=T, reproj_px=err)


def detect_frame(gray: NDArray[np.uint8], intr: FisheyeIntrinsics, tags: TagConfig) -> list[TagDetection]:
    """The configured tags in one grayscale frame (H, W), sorted by id, one detection per id."""
    return TagDetector(intr, tags).detect(gray)


def iter_gray_frames(path: Path, stride: int = 1) -> Iterator[NDArray[np.uint8]]:
    """Decoded grayscale frames (H, W) of a video's first video stream, one at a time: frames 0, ``stride``,
    2 ``stride``, ... (every frame is decoded, only those are converted)."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        for k, frame in enumerate(container.decode(stream)):
            if k % stride == 0:
                yield np.asarray(frame.to_ndarray(format="gray"), dtype=np.uint8)


def detections_table(video_id: str, rows: list[tuple[int, TagDetection]]) -> pa.Table:
    """``(frame_idx, detection)`` pairs -> a :data:`TAG_DETECTIONS_SCHEMA` table."""
    n = len(rows)
    corners = np.array([d.corners.ravel() for _, d in rows], dtype=np.float32).reshape(n, 8)
    poses = np.array([d.T_cam_tag for _, d in rows]).reshape(n, 4, 4)
    cols: dict[str, object] = {
        "video_id": pa.array([video_id] * n, pa.string()),
        "frame_idx": pa.array([f for f, _ in rows], pa.int32()),
        "tag_id": pa.array([d.tag_id for _, d in rows], pa.int32()),
    }
    for k, name in enumerate(CORNER_COLUMNS):
        cols[name] = pa.array(corners[:, k], pa.float32())
    for name, values in se3.pose_columns("tag", poses).items():
        cols[name] = pa.array(values if n else np.zeros(0), pa.float64())
    cols["reproj_px"] = pa.array([d.reproj_px for _, d in rows], pa.float32())
    return pa.table(cols, schema=TAG_DETECTIONS_SCHEMA)


def detect_video(
    path: Path | str,
    intr: FisheyeIntrinsics,
    tags: TagConfig,
    *,
    video_id: str | None = None,
    stride: int = 1,
    step: int = 1,
    progress: Callable[[int], None] | None = None,
) -> pa.Table:
    """Tags of every ``stride``-th frame of the video at ``path`` (:data:`TAG_DETECTIONS_SCHEMA`).

    ``step``: the file holds every ``step``-th frame of the recording (a proxy, :func:`umi_ops.ingest.proxy.
    work_step`); ``stride`` and the detections' ``frame_idx`` count the recording's frames, and ``stride`` is a
    multiple of ``step``. ``video_id`` defaults to the file stem. ``progress(frame_idx)`` is called after each
    searched frame. The frames must have the intrinsics' resolution (the intrinsics of another
    resolution are rescaled with :meth:`FisheyeIntrinsics.scaled`)."""
    if stride < 1 or step < 1 or stride % step:
        raise ValueError(f"stride must be a positive multiple of step, got stride {stride}, step {step}")
    p = Path(path)
    vid = video_id if video_id is not None else p.stem
    detector: TagDetector | None = None
    rows: list[tuple[int, TagDetection]] = []
    for i, gray in enumerate(iter_gray_frames(p, stride // step)):
        k = i * stride
        if detector is None:
            h, w = gray.shape
            cam = intr if (intr.width, intr.height) == (w, h) else intr.scaled(w, h)
            detector = TagDetector(cam, tags)
        rows.extend((k, d) for d in detector.detect(gray))
        if progress is not None:
            progress(k)
    return detections_table(vid, rows)

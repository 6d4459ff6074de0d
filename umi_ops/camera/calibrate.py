"""Fisheye intrinsics from views of a calibration board (ChArUco or plain chessboard).

The flow of ``umi calibrate-camera``: :func:`detect_video` (every n-th frame of a video) or
:func:`detect_images` (a folder of images) finds the board's corners; :func:`select_views`
keeps a capped, well-spread subset (image-grid coverage first, then board-pose diversity);
:func:`calibrate_views` fits OpenCV's fisheye model (Kannala-Brandt, 4 coefficients, see
:mod:`umi_ops.camera.fisheye`), drops outlier views and refits; :func:`write_calibration`
writes the intrinsics in UMI's JSON layout, a report and a picture. Inputs that cannot give a
trustworthy calibration (too few boards, corners only in the image centre, too little of the
image covered) raise :class:`CalibrationError`, whose message names the input and the reason.

Board frames. Object points are in the board's frame (OpenCV's): origin at the outer corner
of the top-left square, x along the columns, y along the rows, z into the board; metres.
Image points are pixels (x right, y down, origin at the centre of the top-left pixel).
"""

from __future__ import annotations

import json
import os
import re
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from umi_ops.artifacts import write_bytes_atomic, write_text_atomic
from umi_ops.camera.fisheye import FisheyeIntrinsics

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

__all__ = [
    "BoardSpec",
    "CalibrationError",
    "CalibrationResult",
    "CameraCalibration",
    "CharucoSpec",
    "ChessboardSpec",
    "Detection",
    "DetectionSet",
    "board_from_options",
    "board_rotations",
    "calibrate",
    "calibrate_input",
    "calibrate_views",
    "coverage_fraction",
    "detect_images",
    "detect_video",
    "draw_calibration",
    "select_views",
    "write_calibration",
]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
VIDEO_SUFFIXES = (".mp4", ".mov", ".avi", ".mkv")


class CalibrationError(ValueError):
    """Input that cannot give a trustworthy calibration; the message names the input and why."""


# ----------------------------------------------------------------------------- boards
@dataclass(frozen=True)
class ChessboardSpec:
    """A plain chessboard of ``cols`` x ``rows`` squares (``(cols-1) x (rows-1)`` inner corners)."""

    cols: int
    rows: int
    square_size: float  # m

    def __post_init__(self) -> None:
        if self.cols < 3 or self.rows < 3:
            raise ValueError(f"a chessboard needs at least 3x3 squares, got {self.cols}x{self.rows}")
        if self.square_size <= 0:
            raise ValueError(f"square_size must be > 0 (m), got {self.square_size}")

    @property
    def pattern_size(self) -> tuple[int, int]:
        """Inner corners per row and per column, as OpenCV's chessboard functions take them."""
        return (self.cols - 1, self.rows - 1)

    @property
    def n_corners(self) -> int:
        return (self.cols - 1) * (self.rows - 1)

    def object_points(self) -> FloatArray:
        """(n_corners, 3) inner corners, row by row, in the board frame (m)."""
        nx, ny = self.pattern_size
        xy = np.mgrid[1 : nx + 1, 1 : ny + 1].T.reshape(-1, 2) * self.square_size
        return np.column_stack([xy, np.zeros(len(xy))]).astype(np.float64)

    def describe(self) -> dict[str, Any]:
        return {"type": "chessboard", "squares": [self.cols, self.rows], "square_size_m": self.square_size}


@dataclass(frozen=True)
class CharucoSpec:
    """A ChArUco board of ``cols`` x ``rows`` squares with ArUco markers of ``dictionary``."""

    cols: int
    rows: int
    square_size: float  # m
    marker_size: float  # m
    dictionary: str = "DICT_4X4_50"
    legacy_pattern: bool = False  # boards printed by OpenCV < 4.6 with an even row count

    def __post_init__(self) -> None:
        if self.cols < 3 or self.rows < 3:
            raise ValueError(f"a ChArUco board needs at least 3x3 squares, got {self.cols}x{self.rows}")
        if not 0 < self.marker_size < self.square_size:
            raise ValueError(
                f"marker_size must be in (0, square_size={self.square_size}) m, got {self.marker_size}"
            )
        if not hasattr(cv2.aruco, self.dictionary):
            raise ValueError(f"unknown ArUco dictionary {self.dictionary!r} (e.g. DICT_4X4_50)")
        n_markers = (self.cols * self.rows) // 2
        size = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary)).bytesList.shape[0]
        if n_markers > size:
            raise ValueError(f"{self.cols}x{self.rows} squares need {n_markers} markers; {self.dictionary} has {size}")

    @property
    def n_corners(self) -> int:
        return (self.cols - 1) * (self.rows - 1)

    def board(self) -> cv2.aruco.CharucoBoard:
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        b = cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_size, self.marker_size, d)
        b.setLegacyPattern(self.legacy_pattern)
        return b

    def object_points(self) -> FloatArray:
        """(n_corners, 3) inner (ChArUco) corners by id, in the board frame (m)."""
        return np.asarray(self.board().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)

    def image(self, px_per_square: int, margin_px: int = 0) -> NDArray[np.uint8]:
        """The board as printed: (rows*px + 2 margin, cols*px + 2 margin) uint8 gray, top row first."""
        size = (self.cols * px_per_square + 2 * margin_px, self.rows * px_per_square + 2 * margin_px)
        return np.asarray(self.board().generateImage(size, marginSize=margin_px, borderBits=1), dtype=np.uint8)

    def describe(self) -> dict[str, Any]:
        return {
            "type": "charuco",
            "squares": [self.cols, self.rows],
            "square_size_m": self.square_size,
            "marker_size_m": self.marker_size,
            "dictionary": self.dictionary,
            "legacy_pattern": self.legacy_pattern,
        }


BoardSpec = ChessboardSpec | CharucoSpec


def board_from_options(
    kind: str, squares: str, square_size: float, marker_size: float | None = None, dictionary: str = "DICT_4X4_50"
) -> BoardSpec:
    """A board from CLI-style options: ``kind`` 'charuco' | 'chessboard', ``squares`` like '7x5'."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", squares)
    if m is None:
        raise ValueError(f"squares must look like 7x5 (columns x rows of squares), got {squares!r}")
    cols, rows = int(m.group(1)), int(m.group(2))
    if kind == "chessboard":
        return ChessboardSpec(cols, rows, square_size)
    if kind == "charuco":
        if marker_size is None:
            raise ValueError("a ChArUco board needs --marker-size")
        return CharucoSpec(cols, rows, square_size, marker_size, dictionary)
    raise ValueError(f"board must be 'charuco' or 'chessboard', got {kind!r}")


class BoardDetector:
    """Finds one board in grayscale images; returns corner ids and sub-pixel image points."""

    def __init__(self, spec: BoardSpec, min_corners: int = 8) -> None:
        self.spec = spec
        self.min_corners = min_corners
        self._obj = spec.object_points()
        self._charuco: cv2.aruco.CharucoDetector | None = None
        if isinstance(spec, CharucoSpec):
            params = cv2.aruco.DetectorParameters()
            params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE  # ChArUco corners are refined themselves
            self._charuco = cv2.aruco.CharucoDetector(spec.board(), cv2.aruco.CharucoParameters(), params)

    def detect(self, gray: NDArray[np.uint8]) -> tuple[IntArray, FloatArray] | None:
        """``(ids (N,), image_points (N, 2))`` of the board's corners in ``gray``, or None."""
        if self._charuco is not None:
            corners, ids, _, _ = self._charuco.detectBoard(gray)
            if ids is None or len(ids) < self.min_corners:
                return None
            ids_a = np.asarray(ids, dtype=np.int64).ravel()
            pts = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
            if _collinear(pts):
                return None
            return ids_a, pts
        return self._detect_chessboard(gray)

    def _detect_chessboard(self, gray: NDArray[np.uint8]) -> tuple[IntArray, FloatArray] | None:
        assert isinstance(self.spec, ChessboardSpec)
        pattern = self.spec.pattern_size
        ok, corners = cv2.findChessboardCornersSB(
            gray, pattern, flags=cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
        )
        if not ok:
            ok, corners = cv2.findChessboardCorners(
                gray, pattern, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
            )
            if not ok:
                return None
            pts0 = np.asarray(corners, dtype=np.float32).reshape(-1, 2)
            # Search window: a third of the smallest corner spacing, so it never reaches a neighbour.
            grid = pts0.reshape(pattern[1], pattern[0], 2)
            spacing = min(
                float(np.min(np.linalg.norm(np.diff(grid, axis=0), axis=2))),
                float(np.min(np.linalg.norm(np.diff(grid, axis=1), axis=2))),
            )
            w = int(np.clip(spacing / 3, 2, 11))
            corners = cv2.cornerSubPix(
                gray, pts0.reshape(-1, 1, 2), (w, w), (-1, -1),
                (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 0.001),
            )
        pts = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
        return np.arange(len(pts), dtype=np.int64), pts

    def object_points(self, ids: IntArray) -> FloatArray:
        return self._obj[ids]


def _collinear(pts: FloatArray) -> bool:
    """True when the points lie (nearly) on one line: no homography, no pose."""
    c = pts - pts.mean(axis=0)
    s = np.linalg.svd(c, compute_uv=False)
    return bool(s[1] < 1e-3 * max(s[0], 1e-9) or s[1] < 2.0)


# ----------------------------------------------------------------------------- detection
@dataclass(frozen=True)
class Detection:
    """One view of the board: ``ids`` (N,), ``image_points`` (N, 2) px, ``object_points`` (N, 3) m.

    ``name`` is the image's file name or ``frame 123``; ``t_ns`` the frame's time since the
    first frame of its video (None for images)."""

    name: str
    ids: IntArray
    image_points: FloatArray
    object_points: FloatArray
    frame_index: int | None = None
    t_ns: int | None = None

    def __len__(self) -> int:
        return int(self.ids.shape[0])


@dataclass
class DetectionSet:
    """Every view of one input where the board was found, and what was looked at."""

    source: str
    board: BoardSpec
    width: int
    height: int
    detections: list[Detection]
    n_looked: int  # frames or images examined
    fps: float | None = None  # video frame rate, None for images

    def times_s(self) -> FloatArray:
        return np.array([(d.t_ns or 0) / 1e9 for d in self.detections])


def _gray(img: NDArray[np.uint8]) -> NDArray[np.uint8]:
    if img.ndim == 3:
        return np.asarray(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY), dtype=np.uint8)
    return img


def detect_images(
    folder: str | os.PathLike[str],
    board: BoardSpec,
    on_progress: Callable[[int, int], None] | None = None,
    min_corners: int = 8,
) -> DetectionSet:
    """Detect the board in every image of ``folder`` (sorted by name; PNG, JPEG, BMP, TIFF)."""
    src = Path(folder)
    files = sorted(p for p in src.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES) if src.is_dir() else []
    if not files:
        raise CalibrationError(f"{src}: no images ({', '.join(IMAGE_SUFFIXES)}) in this folder")
    det = BoardDetector(board, min_corners)
    size: tuple[int, int] | None = None
    found: list[Detection] = []
    for i, f in enumerate(files):
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise CalibrationError(f"{f}: cannot read this image")
        if size is None:
            size = (img.shape[1], img.shape[0])
        elif size != (img.shape[1], img.shape[0]):
            raise CalibrationError(
                f"{f}: image is {img.shape[1]}x{img.shape[0]}, the others {size[0]}x{size[1]}; one camera mode per run"
            )
        r = det.detect(np.asarray(img, dtype=np.uint8))
        if r is not None:
            found.append(Detection(f.name, r[0], r[1], det.object_points(r[0])))
        if on_progress is not None:
            on_progress(i + 1, len(files))
    assert size is not None
    return DetectionSet(str(src), board, size[0], size[1], found, len(files))


def iter_video_gray(
    path: str | os.PathLike[str], every: int = 1
) -> Iterator[tuple[int, int, NDArray[np.uint8]]]:
    """``(frame_index, t_ns since the first frame, gray (H, W) uint8)`` of every ``every``-th frame."""
    import av

    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        stream.thread_type = "AUTO"
        tb = stream.time_base
        pts0: int | None = None
        for i, frame in enumerate(container.decode(stream)):
            pts = frame.pts if frame.pts is not None else 0
            if pts0 is None:
                pts0 = pts
            if i % every:
                continue
            t_ns = round((pts - pts0) * tb * 1_000_000_000) if tb is not None else 0
            yield i, int(t_ns), np.asarray(frame.to_ndarray(format="gray"), dtype=np.uint8)


def video_frame_count(path: str | os.PathLike[str]) -> tuple[int, float, int, int]:
    """(frames as the container states them (0 if unknown), fps, width, height) of the first video stream."""
    import av

    try:
        with av.open(str(path)) as container:
            if not container.streams.video:
                raise CalibrationError(f"{path}: no video stream")
            s = container.streams.video[0]
            fps = float(s.average_rate) if s.average_rate else 0.0
            return int(s.frames or 0), fps, int(s.codec_context.width), int(s.codec_context.height)
    except av.error.FFmpegError as e:
        raise CalibrationError(f"{path}: cannot open as a video ({e})") from e


def detect_video(
    path: str | os.PathLike[str],
    board: BoardSpec,
    every: int = 1,
    on_progress: Callable[[int, int], None] | None = None,
    min_corners: int = 8,
) -> DetectionSet:
    """Detect the board in every ``every``-th frame of a video (decoded with PyAV).

    ``on_progress(frames_decoded, frames_total)`` is called per examined frame (total 0 when the
    container does not say)."""
    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    p = Path(path)
    if not p.is_file():
        raise CalibrationError(f"{p}: file not found")
    total, fps, width, height = video_frame_count(p)
    det = BoardDetector(board, min_corners)
    found: list[Detection] = []
    n = 0
    for idx, t_ns, gray in iter_video_gray(p, every):
        n += 1
        r = det.detect(gray)
        if r is not None:
            found.append(Detection(f"frame {idx}", r[0], r[1], det.object_points(r[0]), idx, t_ns))
        if on_progress is not None:
            on_progress(idx + 1, total)
    return DetectionSet(str(p), board, width, height, found, n, fps or None)


# ----------------------------------------------------------------------------- selection
def _cells(pts: FloatArray, width: int, height: int, grid: tuple[int, int]) -> set[int]:
    gx, gy = grid
    cx = np.clip((pts[:, 0] / width * gx).astype(int), 0, gx - 1)
    cy = np.clip((pts[:, 1] / height * gy).astype(int), 0, gy - 1)
    return set((cy * gx + cx).tolist())


def coverage_fraction(
    detections: Sequence[Detection], width: int, height: int, grid: tuple[int, int] = (8, 6)
) -> float:
    """Fraction of the ``grid`` cells over the image that hold at least one detected corner."""
    cells: set[int] = set()
    for d in detections:
        cells |= _cells(d.image_points, width, height, grid)
    return len(cells) / (grid[0] * grid[1])


def _view_descriptor(d: Detection, width: int, height: int) -> FloatArray:
    """Where the board is and how it looks, without intrinsics: centroid (normalized), log scale,
    and the affine shape of the board in the image (foreshortening = tilt) from a fit of image
    points to board points."""
    obj = d.object_points[:, :2] - d.object_points[:, :2].mean(axis=0)
    img = d.image_points - d.image_points.mean(axis=0)
    A, *_ = np.linalg.lstsq(obj, img, rcond=None)  # img ≈ obj @ A, A (2, 2)
    _, s, vt = np.linalg.svd(A)
    tilt = 1.0 - s[1] / max(s[0], 1e-9)  # 0 = seen face-on
    axis = vt[0]
    ang = 2.0 * np.arctan2(axis[1], axis[0])  # direction of least foreshortening, mod pi
    c = d.image_points.mean(axis=0)
    return np.array(
        [c[0] / width, c[1] / height, 0.3 * np.log(max(float(s[0] * s[1]), 1e-9)) / 4,
         tilt * np.cos(ang), tilt * np.sin(ang)]
    )


def select_views(
    det: DetectionSet,
    max_views: int = 40,
    grid: tuple[int, int] = (8, 6),
    rvecs: Sequence[FloatArray | None] | None = None,
) -> list[int]:
    """Indices into ``det.detections`` of a well-spread subset of at most ``max_views`` views.

    Greedy: each step takes the view that adds the most new grid cells of the image, plus a
    bonus for being unlike the views already taken (board position, scale and tilt; from
    ``rvecs`` (board rotation per detection) when given, else from the board's image shape),
    plus a small one for many corners. Near-duplicates (consecutive video frames) lose the
    bonus, so they are taken only once nothing new is left."""
    dets = det.detections
    n = len(dets)
    if n <= max_views:
        return list(range(n))
    cells = [_cells(d.image_points, det.width, det.height, grid) for d in dets]
    desc = np.stack([_view_descriptor(d, det.width, det.height) for d in dets])
    if rvecs is not None:
        normals = np.zeros((n, 3))
        for i, r in enumerate(rvecs):
            if r is not None:
                normals[i] = cv2.Rodrigues(np.asarray(r, dtype=np.float64))[0][:, 2]
        desc = np.column_stack([desc[:, :3], 0.6 * normals])
    n_max = max(len(d) for d in dets)
    covered: set[int] = set()
    chosen: list[int] = []
    min_dist = np.full(n, np.inf)
    taken = np.zeros(n, dtype=bool)
    for _ in range(max_views):
        best, best_score = -1, -np.inf
        for i in map(int, np.nonzero(~taken)[0]):
            gain = len(cells[i] - covered)
            diversity = 0.0 if not chosen else min(float(min_dist[i]), 0.3) / 0.3
            score = gain + 3.0 * diversity + 0.5 * len(dets[i]) / n_max
            if score > best_score:
                best, best_score = i, score
        chosen.append(best)
        taken[best] = True
        covered |= cells[best]
        min_dist = np.minimum(min_dist, np.linalg.norm(desc - desc[best], axis=1))
    return sorted(chosen)


# ----------------------------------------------------------------------------- fitting
@dataclass
class CalibrationResult:
    """A fitted camera and the evidence for it."""

    intrinsics: FisheyeIntrinsics
    rms_px: float
    views: list[Detection]  # the views used in the final fit
    per_view_rms_px: list[float]
    rvecs: list[FloatArray]  # board rotation per view (3,), R_cam_board
    tvecs: list[FloatArray]  # board position per view (3,), m, camera frame
    residuals: list[FloatArray]  # per view (N, 2) px, observed - projected
    coverage: float
    dropped: list[tuple[str, str]] = field(default_factory=list)  # (view, why)
    source: str = ""
    board: dict[str, Any] = field(default_factory=dict)
    n_detected: int = 0
    n_looked: int = 0

    def report(self) -> dict[str, Any]:
        i = self.intrinsics
        return {
            "source": self.source,
            "board": self.board,
            "image_size": [i.width, i.height],
            "rms_px": self.rms_px,
            "fx": i.fx,
            "fy": i.fy,
            "cx": i.cx,
            "cy": i.cy,
            "k": list(i.k),
            "coverage": self.coverage,
            "n_looked": self.n_looked,
            "n_detected": self.n_detected,
            "n_views": len(self.views),
            "views": [
                {"name": v.name, "n_corners": len(v), "rms_px": e, "t_ns": v.t_ns}
                for v, e in zip(self.views, self.per_view_rms_px, strict=True)
            ],
            "dropped": [{"name": n, "why": w} for n, w in self.dropped],
        }


_FLAGS = cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC | cv2.fisheye.CALIB_FIX_SKEW
_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-10)


def _equidistant_error(views: list[Detection], f: float, c: FloatArray) -> float:
    """Median (over views) RMS pixel error of the best homography board -> image for an
    equidistant lens (r = f theta) of focal ``f`` centred on ``c``: small near the true focal."""
    errs = []
    for v in views:
        d = (v.image_points - c) / f
        theta = np.linalg.norm(d, axis=1)
        if np.max(theta) >= np.pi / 2 - 0.05:
            errs.append(np.inf)
            continue
        scale = np.where(theta > 1e-12, np.tan(theta) / np.maximum(theta, 1e-12), 1.0)
        und = d * scale[:, None]
        H, _ = cv2.findHomography(v.object_points[:, :2], und, 0)
        if H is None:
            continue
        q = cv2.perspectiveTransform(v.object_points[:, :2].reshape(-1, 1, 2), H).reshape(-1, 2)
        rq = np.linalg.norm(q, axis=1)
        back = q * (np.arctan(rq) / np.maximum(rq, 1e-12))[:, None] * f
        errs.append(float(np.sqrt(np.mean(np.sum((back - d * f) ** 2, axis=1)))))
    return float(np.median(errs)) if errs else np.inf


def _initial_focal(views: list[Detection], size: tuple[int, int]) -> float:
    """A starting focal length (px) for the fit: the equidistant lens that makes the views most
    nearly homographies of the board (coarse grid in log f, then a finer one)."""
    c = np.array([(size[0] - 1) / 2, (size[1] - 1) / 2])
    base = max(size) / np.pi
    grid = base * np.exp(np.linspace(np.log(0.25), np.log(8.0), 40))
    errs = [_equidistant_error(views, float(f), c) for f in grid]
    f0 = float(grid[int(np.argmin(errs))])
    fine = f0 * np.exp(np.linspace(-0.1, 0.1, 11))
    errs = [_equidistant_error(views, float(f), c) for f in fine]
    return float(fine[int(np.argmin(errs))])


def _fit_once(
    views: list[Detection], size: tuple[int, int], extra_flags: int = 0
) -> tuple[float, FloatArray, FloatArray, list[FloatArray], list[FloatArray]]:
    obj = [v.object_points.reshape(1, -1, 3).astype(np.float64) for v in views]
    img = [v.image_points.reshape(1, -1, 2).astype(np.float64) for v in views]
    f0 = _initial_focal(views, size)
    K0 = np.array([[f0, 0.0, (size[0] - 1) / 2], [0.0, f0, (size[1] - 1) / 2], [0.0, 0.0, 1.0]])
    try:
        rms, K, D, rvecs, tvecs = cv2.fisheye.calibrate(
            obj, img, size, K0, np.zeros((4, 1)),
            flags=_FLAGS | cv2.fisheye.CALIB_USE_INTRINSIC_GUESS | extra_flags, criteria=_CRITERIA,
        )
    except cv2.error:
        if extra_flags & cv2.fisheye.CALIB_CHECK_COND:
            raise
        # OpenCV's own start (focal from the image size) as a second try.
        rms, K, D, rvecs, tvecs = cv2.fisheye.calibrate(
            obj, img, size, np.zeros((3, 3)), np.zeros((4, 1)), flags=_FLAGS | extra_flags, criteria=_CRITERIA
        )
    return (
        float(rms),
        np.asarray(K, dtype=np.float64),
        np.asarray(D, dtype=np.float64),
        [np.asarray(r, dtype=np.float64).ravel() for r in rvecs],
        [np.asarray(t, dtype=np.float64).ravel() for t in tvecs],
    )


def _ill_conditioned_view(views: list[Detection], size: tuple[int, int]) -> int | None:
    """The index OpenCV names when it checks the views' conditioning, else None."""
    try:
        _fit_once(views, size, cv2.fisheye.CALIB_CHECK_COND)
    except cv2.error as e:
        m = re.search(r"input array (\d+)", str(e))
        return int(m.group(1)) if m else None
    return None


def _residuals(v: Detection, K: FloatArray, D: FloatArray, rvec: FloatArray, tvec: FloatArray) -> FloatArray:
    proj, _ = cv2.fisheye.projectPoints(v.object_points.reshape(1, -1, 3), rvec, tvec, K, D)
    return np.asarray(v.image_points - proj.reshape(-1, 2), dtype=np.float64)


def calibrate_views(
    views: list[Detection],
    width: int,
    height: int,
    source: str = "<views>",
    min_views: int = 8,
    outlier_factor: float = 3.0,
    outlier_floor_px: float = 0.5,
    fps: float | None = None,
) -> CalibrationResult:
    """Fit the fisheye model to ``views``; drop views whose RMS exceeds ``outlier_factor`` x the
    median (and ``outlier_floor_px``) and refit, until none is left or ``min_views`` remain."""
    size = (width, height)
    views = list(views)
    dropped: list[tuple[str, str]] = []
    for _ in range(len(views)):
        if len(views) < min_views:
            raise CalibrationError(
                f"{source}: only {len(views)} usable board views after dropping bad ones (need {min_views})"
            )
        try:
            rms, K, D, rvecs, tvecs = _fit_once(views, size)
        except cv2.error as e:
            bad = _ill_conditioned_view(views, size)
            if bad is None:
                detail = " ".join(line.strip(" >") for line in str(e).strip().splitlines()[-4:])
                raise CalibrationError(
                    f"{source}: the fisheye fit failed: OpenCV could not start from these views ({detail}); "
                    "add views with the whole board closer to the camera"
                ) from e
            dropped.append((views[bad].name, "ill-conditioned (board nearly edge-on or too few corners)"))
            views.pop(bad)
            continue
        res = [_residuals(v, K, D, r, t) for v, r, t in zip(views, rvecs, tvecs, strict=True)]
        per_view = np.array([float(np.sqrt(np.mean(np.sum(r * r, axis=1)))) for r in res])
        limit = max(outlier_factor * float(np.median(per_view)), outlier_floor_px)
        bad_views = np.nonzero(per_view > limit)[0]
        if bad_views.size == 0 or len(views) - 1 < min_views:
            break
        worst = int(bad_views[np.argmax(per_view[bad_views])])
        dropped.append((views[worst].name, f"outlier: {per_view[worst]:.2f} px > {limit:.2f} px"))
        views.pop(worst)
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise CalibrationError(f"{source}: the fisheye fit diverged (fx={K[0, 0]:.1f}, fy={K[1, 1]:.1f})")
    kk = D.ravel()
    intr = FisheyeIntrinsics(
        width=width, height=height, fx=float(K[0, 0]), fy=float(K[1, 1]), cx=float(K[0, 2]), cy=float(K[1, 2]),
        k=(float(kk[0]), float(kk[1]), float(kk[2]), float(kk[3])),
    )
    if fps:
        intr = replace(intr, fps=float(fps))
    return CalibrationResult(
        intrinsics=intr, rms_px=rms, views=views, per_view_rms_px=per_view.tolist(), rvecs=rvecs, tvecs=tvecs,
        residuals=res, coverage=coverage_fraction(views, width, height), dropped=dropped, source=source,
    )


def check_spread(
    det: DetectionSet,
    views: Sequence[Detection],
    min_views: int = 8,
    min_coverage: float = 0.25,
    min_extent: float = 0.5,
    grid: tuple[int, int] = (8, 6),
) -> float:
    """Raise :class:`CalibrationError` unless ``views`` can constrain a fisheye model; return coverage.

    Needs ``min_views`` views, corners over at least ``min_coverage`` of the ``grid`` cells, and
    corners spanning at least ``min_extent`` of the image width and of its height (a lens's
    distortion is only seen away from its centre)."""
    src = det.source
    if len(det.detections) < min_views:
        raise CalibrationError(
            f"{src}: the board was found in only {len(det.detections)} of {det.n_looked} "
            f"{'frames' if det.fps else 'images'} (need at least {min_views}); check --board, --squares "
            f"and --dict, and show the whole board closer and better lit"
        )
    pts = np.concatenate([v.image_points for v in views])
    ext_x = float(np.ptp(pts[:, 0])) / det.width
    ext_y = float(np.ptp(pts[:, 1])) / det.height
    if ext_x < min_extent or ext_y < min_extent:
        raise CalibrationError(
            f"{src}: the board corners stay near the image centre (they span {100 * ext_x:.0f}% of the width "
            f"and {100 * ext_y:.0f}% of the height, need {100 * min_extent:.0f}%); move the board into the "
            f"edges and corners of the image"
        )
    cov = coverage_fraction(views, det.width, det.height, grid)
    if cov < min_coverage:
        raise CalibrationError(
            f"{src}: the board corners cover only {100 * cov:.0f}% of the image ({grid[0]}x{grid[1]} cells, "
            f"need {100 * min_coverage:.0f}%); sweep the board over the whole image"
        )
    return cov


def calibrate(
    det: DetectionSet,
    max_views: int = 40,
    min_views: int = 8,
    min_coverage: float = 0.25,
) -> CalibrationResult:
    """Select well-spread views of ``det``, check them, fit, and reselect with board poses.

    The first fit uses views chosen from image coverage and the boards' image shapes; with its
    intrinsics every detection gets a board pose, and the final views are chosen again with
    true board tilts. Raises :class:`CalibrationError` with the reason when the input falls short.
    """
    check_spread(det, det.detections, min_views, min_coverage)
    idx = select_views(det, max_views)
    views = [det.detections[i] for i in idx]
    check_spread(det, views, min_views, min_coverage)
    first = calibrate_views(views, det.width, det.height, det.source, min_views, fps=det.fps)
    result = first
    if len(det.detections) > max_views:
        rvecs = [board_pose(d, first.intrinsics)[0] if len(d) >= 6 else None for d in det.detections]
        idx = select_views(det, max_views, rvecs=rvecs)
        views = [det.detections[i] for i in idx]
        check_spread(det, views, min_views, min_coverage)
        second = calibrate_views(views, det.width, det.height, det.source, min_views, fps=det.fps)
        result = second
        result.dropped = first.dropped + second.dropped
    result.coverage = coverage_fraction(result.views, det.width, det.height)
    result.board = det.board.describe()
    result.n_detected = len(det.detections)
    result.n_looked = det.n_looked
    return result


def board_pose(d: Detection, intr: FisheyeIntrinsics) -> tuple[FloatArray, FloatArray]:
    """``(rvec, tvec)`` of the board in the camera frame (``R_cam_board``, m) from one view.

    The corners are undistorted to normalized image coordinates with the fisheye model, then a
    planar PnP (iterative, initialised by IPPE) finds the pose."""
    und = cv2.fisheye.undistortPoints(d.image_points.reshape(-1, 1, 2), intr.K, intr.D)
    und = np.asarray(und, dtype=np.float64).reshape(-1, 2)
    obj = d.object_points.astype(np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, und, np.eye(3), None, flags=cv2.SOLVEPNP_IPPE)
    if ok:
        ok, rvec, tvec = cv2.solvePnP(obj, und, np.eye(3), None, rvec, tvec, True, cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise CalibrationError(f"{d.name}: no board pose")
    return np.asarray(rvec, dtype=np.float64).ravel(), np.asarray(tvec, dtype=np.float64).ravel()


# ----------------------------------------------------------------------------- outputs
def draw_calibration(result: CalibrationResult, scale: float = 20.0) -> NDArray[np.uint8]:
    """(H, W, 3) BGR picture: every used corner (colour per view), its residual vector x ``scale``,
    the coverage grid, and the numbers."""
    i = result.intrinsics
    img = np.full((i.height, i.width, 3), 24, dtype=np.uint8)
    gx, gy = 8, 6
    used = set()
    for v in result.views:
        used |= _cells(v.image_points, i.width, i.height, (gx, gy))
    for c in range(gx * gy):
        x0, y0 = (c % gx) * i.width // gx, (c // gx) * i.height // gy
        x1, y1 = (c % gx + 1) * i.width // gx - 1, (c // gx + 1) * i.height // gy - 1
        if c in used:
            cv2.rectangle(img, (x0, y0), (x1, y1), (48, 64, 48), -1)
        cv2.rectangle(img, (x0, y0), (x1, y1), (70, 70, 70), 1)
    n = max(len(result.views), 1)
    for k, (v, res) in enumerate(zip(result.views, result.residuals, strict=True)):
        hue = int(180 * k / n)
        color = tuple(int(c) for c in cv2.cvtColor(np.array([[[hue, 200, 255]]], np.uint8), cv2.COLOR_HSV2BGR)[0, 0])
        for p, r in zip(v.image_points, res, strict=True):
            a = (round(float(p[0])), round(float(p[1])))
            b = (round(float(p[0] + scale * r[0])), round(float(p[1] + scale * r[1])))
            cv2.line(img, a, b, (255, 255, 255), 1, cv2.LINE_AA)
            cv2.circle(img, a, 2, color, -1, cv2.LINE_AA)
    cv2.drawMarker(img, (round(i.cx), round(i.cy)), (0, 0, 255), cv2.MARKER_CROSS, 16, 1)
    lines = [
        f"RMS {result.rms_px:.3f} px, {len(result.views)} views, coverage {100 * result.coverage:.0f}%",
        f"fx {i.fx:.2f} fy {i.fy:.2f} cx {i.cx:.2f} cy {i.cy:.2f}",
        f"residuals x{scale:g} (white)",
    ]
    fs = max(0.35, i.width / 1600)
    for k, line in enumerate(lines):
        cv2.putText(img, line, (8, int(18 * fs / 0.4) * (k + 1)), cv2.FONT_HERSHEY_SIMPLEX, fs, (230, 230, 230), 1,
                    cv2.LINE_AA)
    return img


def write_calibration(result: CalibrationResult, out_dir: str | os.PathLike[str]) -> dict[str, Path]:
    """Write ``camera_intrinsics.json`` (UMI's layout), ``calibration_report.json`` and
    ``calibration.png`` into ``out_dir``, each atomically. Returns the paths by kind."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    intr_path = result.intrinsics.save(
        out / "camera_intrinsics.json",
        extra={"final_reproj_error": result.rms_px, "nr_calib_images": len(result.views),
               "calibration_board": result.board},
    )
    report_path = write_text_atomic(out / "calibration_report.json", json.dumps(result.report(), indent=2) + "\n")
    ok, buf = cv2.imencode(".png", draw_calibration(result))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    png = write_bytes_atomic(out / "calibration.png", buf.tobytes())
    return {"intrinsics": intr_path, "report": report_path, "picture": png}


# ----------------------------------------------------------------------------- one call
@dataclass
class CameraCalibration:
    """What :func:`calibrate_input` made: the fit, the IMU alignment (GoPro videos), the files."""

    result: CalibrationResult
    alignment: Any = None  # umi_ops.camera.imu_align.ImuCameraAlignment | None
    alignment_note: str | None = None  # why there is no alignment
    paths: dict[str, Path] = field(default_factory=dict)


def board_rotations(det: DetectionSet, intr: FisheyeIntrinsics, min_corners: int = 6) -> tuple[FloatArray, FloatArray]:
    """Frame times (K,) s and board rotations ``R_cam_board`` (K, 3, 3) of the detections with
    at least ``min_corners`` corners (a pose needs a few; fewer ones are noisy)."""
    ts, Rs = [], []
    for d in det.detections:
        if len(d) < min_corners or d.t_ns is None:
            continue
        try:
            rvec, _ = board_pose(d, intr)
        except CalibrationError:
            continue
        ts.append(d.t_ns / 1e9)
        Rs.append(cv2.Rodrigues(rvec)[0])
    return np.asarray(ts, dtype=np.float64), np.asarray(Rs, dtype=np.float64).reshape(-1, 3, 3)


def calibrate_input(
    source: str | os.PathLike[str],
    board: BoardSpec,
    out_dir: str | os.PathLike[str],
    every: int = 1,
    max_views: int = 40,
    min_views: int = 8,
    min_coverage: float = 0.25,
    on_progress: Callable[[int, int], None] | None = None,
) -> CameraCalibration:
    """Calibrate from a video file or an image folder and write the results into ``out_dir``.

    Intrinsics, report and picture always (:func:`write_calibration`); for a GoPro MP4 with a
    GPMF gyroscope also ``imu_camera_alignment.json`` (the IMU-to-camera rotation and time
    offset, :mod:`umi_ops.camera.imu_align`). Raises :class:`CalibrationError` on refusal,
    before anything is written."""
    from umi_ops.camera.imu_align import AlignmentError, align_gopro_video, write_alignment

    src = Path(source)
    if src.is_dir():
        det = detect_images(src, board, on_progress)
    elif src.is_file():
        det = detect_video(src, board, every, on_progress)
    else:
        raise CalibrationError(f"{src}: no such file or folder")
    result = calibrate(det, max_views, min_views, min_coverage)
    out = CameraCalibration(result)
    out.paths = write_calibration(result, out_dir)
    if det.fps is None:
        out.alignment_note = "images: no IMU"
        return out
    t_s, R = board_rotations(det, result.intrinsics)
    try:
        al = align_gopro_video(src, t_s, R)
    except AlignmentError as e:
        out.alignment_note = str(e)
        return out
    if al is None:
        out.alignment_note = "no GPMF gyroscope in this video"
        return out
    out.alignment = al
    out.paths["imu_alignment"] = write_alignment(al, out_dir, extra={"source": str(src)})
    return out

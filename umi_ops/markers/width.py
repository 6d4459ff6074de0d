"""Gripper width from the two finger tags: per-gripper calibration and the width per frame.

Measurement. In one frame, a gripper's finger distance ``d`` (metres) is the distance along the
camera x axis between the centres of its right and left finger tags (tag ids ``(left, right)``
of :class:`~umi_ops.config.TagConfig`), both taken from the tags' fisheye PnP poses
(:mod:`umi_ops.markers.detect`): ``d = x_right - x_left`` in the OpenCV camera frame. The
fingers slide along x, so ``d`` grows one to one with the opening; the width (distance between
the fingertips' inner faces) is ``width = scale * d + offset`` with ``scale = 1``.

Calibration (:func:`calibrate_gripper`), from the gripper's calibration video, in which the
fingers are closed fully (width 0) and opened fully, several times: ``d_closed`` and
``d_open`` are the medians of the measurements within :data:`PLATEAU_M` of the 2nd and 98th
percentiles of ``d`` (the held closed / open plateaus; robust to single bad frames), and
``offset = -d_closed`` so the closed gripper reads 0. ``min_width`` / ``max_width`` are the
widths at ``d_closed`` / ``d_open`` (so ``min_width`` is 0). A calibration that cannot be
trusted has ``status = "error"`` and a ``reason``: the finger tags are never seen together,
the video shows another gripper's tags, or the range ``d_open - d_closed`` is under
``min_range`` (10 mm: the fingers never opened).

Width per frame (:func:`widths_for_video`): a frame where both tags are seen is ``measured``
(width clipped below at 0, a width cannot be negative). A frame where only one finger tag is seen
(the other hidden by a grasped object, or out of the image) is ``single_tag``, as in UMI: the
fingers move symmetrically, so ``d = 2 * |x_tag - x_mid|``, with ``x_mid`` the median midpoint
of the two tags over the video's own two-tag frames (at least :data:`MIN_MID_FRAMES` of them; UMI
assumes 0) and the tag at its usual depth (within :data:`SINGLE_TAG_DEPTH_M` of its median depth
in those frames, which rejects a stray detection). A frame between two such frames at most
``max_gap_s`` apart is ``interpolated`` linearly in time; every other frame (a long occlusion,
before the first or after the last measurement, no usable calibration) is ``unknown`` with a
null width. Nothing is extrapolated.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from numpy.typing import NDArray

from umi_ops.config import TagConfig

__all__ = [
    "CALIBRATION_STATUSES",
    "GRIPPER_CALIBRATIONS_SCHEMA",
    "GRIPPER_WIDTHS_SCHEMA",
    "PLATEAU_M",
    "WIDTH_STATES",
    "GripperCalibration",
    "calibrate_gripper",
    "finger_distances",
    "finger_measurements",
    "gripper_calibrations_table",
    "widths_for_video",
]

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

CALIBRATION_STATUSES = ("ok", "error")
WIDTH_STATES = ("measured", "single_tag", "interpolated", "unknown")
#: Two-tag frames a video needs before one tag alone may give its width (they fix the fingers' midpoint).
MIN_MID_FRAMES = 5
#: A lone finger tag further than this (m) from its median depth in the two-tag frames is not trusted.
SINGLE_TAG_DEPTH_M = 0.008
#: Half-width (m) of the band around the 2nd / 98th percentile that makes a closed / open plateau.
PLATEAU_M = 0.0015
NS_PER_S = 1_000_000_000
#: Finger tags unseen for at most this long (s) between two measured frames: the width is interpolated there;
#: longer stretches stay ``unknown`` (and make the frames unusable for episodes). The one gap fill of the
#: pipeline (the episode stage fills nothing more).
MAX_GAP_S = 1.0

GRIPPER_CALIBRATIONS_SCHEMA = pa.schema(
    [
        pa.field("scene", pa.string(), nullable=False),
        pa.field("gripper_id", pa.int32(), nullable=False),
        pa.field("camera_serial", pa.string()),
        pa.field("video_id", pa.string()),  # the calibration video it came from
        pa.field("left_tag_id", pa.int32(), nullable=False),
        pa.field("right_tag_id", pa.int32(), nullable=False),
        pa.field("min_width", pa.float64()),  # m, width at the closed plateau (0 by construction)
        pa.field("max_width", pa.float64()),  # m, width at the open plateau
        pa.field("d_closed", pa.float64()),  # m, finger-tag x distance when closed
        pa.field("d_open", pa.float64()),  # m, finger-tag x distance when open
        pa.field("scale", pa.float64()),  # width = scale * d + offset
        pa.field("offset", pa.float64()),  # m
        pa.field("n_frames", pa.int32(), nullable=False),  # frames with both finger tags seen
        pa.field("status", pa.string(), nullable=False),  # CALIBRATION_STATUSES
        pa.field("reason", pa.string()),  # why, when status is not ok
    ]
)

GRIPPER_WIDTHS_SCHEMA = pa.schema(
    [
        pa.field("video_id", pa.string(), nullable=False),
        pa.field("frame_idx", pa.int32(), nullable=False),
        pa.field("t_ns", pa.int64(), nullable=False),
        pa.field("gripper_width", pa.float64()),  # m, null when unknown
        pa.field("width_state", pa.string(), nullable=False),  # WIDTH_STATES
    ]
)


@dataclass(frozen=True)
class GripperCalibration:
    """One gripper's width calibration (a row of :data:`GRIPPER_CALIBRATIONS_SCHEMA`)."""

    scene: str
    gripper_id: int
    camera_serial: str | None
    video_id: str | None
    left_tag_id: int
    right_tag_id: int
    min_width: float | None
    max_width: float | None
    d_closed: float | None
    d_open: float | None
    scale: float | None
    offset: float | None
    n_frames: int
    status: str
    reason: str | None = None

    def __post_init__(self) -> None:
        if self.status not in CALIBRATION_STATUSES:
            raise ValueError(f"status must be one of {CALIBRATION_STATUSES}, got {self.status!r}")
        if self.status == "ok" and (self.scale is None or self.offset is None):
            raise ValueError("an ok calibration needs scale and offset")

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    def width(self, d: FloatArray) -> FloatArray:
        """Finger distances (N,) m -> widths (N,) m (clipped below at 0)."""
        if self.scale is None or self.offset is None:
            raise ValueError(f"gripper {self.gripper_id}: calibration is not usable ({self.reason})")
        return np.maximum(self.scale * np.asarray(d, dtype=np.float64) + self.offset, 0.0)


def finger_distances(detections: pa.Table, tag_ids: tuple[int, int]) -> tuple[IntArray, FloatArray]:
    """Frames where both finger tags ``(left, right)`` are seen, and ``d = x_right - x_left`` (m) there.

    ``detections`` is a :data:`~umi_ops.markers.detect.TAG_DETECTIONS_SCHEMA` table of one video.
    Returns ``(frame_idx (N,), d (N,))`` sorted by frame."""
    frame = np.asarray(detections.column("frame_idx").to_numpy(), dtype=np.int64)
    tag = np.asarray(detections.column("tag_id").to_numpy(), dtype=np.int64)
    x = np.asarray(detections.column("tag_x").to_numpy(), dtype=np.float64)
    left, right = tag_ids
    xl = dict(zip(frame[tag == left].tolist(), x[tag == left].tolist(), strict=True))
    xr = dict(zip(frame[tag == right].tolist(), x[tag == right].tolist(), strict=True))
    both = sorted(set(xl) & set(xr))
    return np.asarray(both, dtype=np.int64), np.asarray([xr[f] - xl[f] for f in both], dtype=np.float64)


def finger_measurements(detections: pa.Table, left: int, right: int) -> list[tuple[IntArray, FloatArray, str]]:
    """``(frame_idx, d, state)`` of the two-tag frames (``measured``) and the one-tag frames (``single_tag``)."""
    both, d = finger_distances(detections, (left, right))
    out = [(both, d, "measured")]
    if len(both) < MIN_MID_FRAMES:
        return out
    frame = np.asarray(detections.column("frame_idx").to_numpy(), dtype=np.int64)
    tag = np.asarray(detections.column("tag_id").to_numpy(), dtype=np.int64)
    x = np.asarray(detections.column("tag_x").to_numpy(), dtype=np.float64)
    z = np.asarray(detections.column("tag_z").to_numpy(), dtype=np.float64)
    in_both = np.isin(frame, both)
    xl = {f: v for f, v in zip(frame[(tag == left) & in_both].tolist(), x[(tag == left) & in_both].tolist(), strict=True)}
    mid = float(np.median([xl[f] + dd / 2 for f, dd in zip(both.tolist(), d.tolist(), strict=True)]))
    frames, dists = [], []
    for tag_id, sign in ((left, -1.0), (right, 1.0)):
        own = tag == tag_id
        z_ref = float(np.median(z[own & in_both]))
        lone = own & ~in_both & (np.abs(z - z_ref) <= SINGLE_TAG_DEPTH_M)
        frames.append(frame[lone])
        dists.append(2.0 * sign * (x[lone] - mid))
    f_all, d_all = np.concatenate(frames), np.concatenate(dists)
    order = np.argsort(f_all, kind="stable")
    out.append((f_all[order], d_all[order], "single_tag"))
    return out


def _failed(base: dict[str, object], n: int, reason: str) -> GripperCalibration:
    return GripperCalibration(
        **base,  # type: ignore[arg-type]
        min_width=None, max_width=None, d_closed=None, d_open=None, scale=None, offset=None,
        n_frames=n, status="error", reason=reason,
    )


def calibrate_gripper(
    detections: pa.Table,
    tag_ids: tuple[int, int],
    camera_serial: str | None,
    *,
    scene: str = "",
    gripper_id: int | None = None,
    tags: TagConfig | None = None,
    min_range: float = 0.010,
) -> GripperCalibration:
    """Calibrate the gripper carrying finger tags ``tag_ids = (left, right)`` from the tag
    detections of its calibration video (fully closed to fully open, several times).

    ``gripper_id`` defaults to the index of ``tag_ids`` in ``tags.finger_tag_ids``; ``tags``
    (default :class:`TagConfig`) also names the other grippers' tags, so that a calibration
    video of another gripper is reported as such. Never raises on bad content: the result's
    ``status`` / ``reason`` say what is wrong."""
    tags = tags or TagConfig()
    pairs = [tuple(p) for p in tags.finger_tag_ids]
    if gripper_id is None:
        if tuple(tag_ids) not in pairs:
            raise ValueError(f"finger tag ids {tag_ids} are not a pair of the tag config {tags.finger_tag_ids}")
        gripper_id = pairs.index(tuple(tag_ids))
    vids = detections.column("video_id").unique().to_pylist() if detections.num_rows else []
    base: dict[str, object] = {
        "scene": scene, "gripper_id": int(gripper_id), "camera_serial": camera_serial,
        "video_id": vids[0] if len(vids) == 1 else None,
        "left_tag_id": int(tag_ids[0]), "right_tag_id": int(tag_ids[1]),
    }
    frames, d = finger_distances(detections, tag_ids)
    n = len(frames)
    if n < 2:
        seen = set(detections.column("tag_id").to_pylist())
        others = [(k, p) for k, p in enumerate(pairs) if p != tuple(tag_ids) and set(p) & seen]
        if others:
            k, p = max(others, key=lambda kp: len(set(kp[1]) & seen))
            return _failed(base, n, f"the calibration video shows gripper {k}'s finger tags {p[0]}/{p[1]}, "
                                    f"not gripper {gripper_id}'s {tag_ids[0]}/{tag_ids[1]}: wrong gripper's video")
        missing = "never seen" if not (set(tag_ids) & seen) else "never seen together"
        return _failed(base, n, f"finger tags {tag_ids[0]}/{tag_ids[1]} {missing} in the calibration video "
                                f"({n} frame(s) with both; dictionary {tags.dictionary})")
    lo, hi = np.percentile(d, [2.0, 98.0])
    d_closed = float(np.median(d[d <= lo + PLATEAU_M]))
    d_open = float(np.median(d[d >= hi - PLATEAU_M]))
    if d_open - d_closed < min_range:
        return _failed(base, n, f"the fingers never open: finger-tag distance range {1e3 * (d_open - d_closed):.1f} mm "
                                f"< {1e3 * min_range:.0f} mm over {n} frames")
    scale, offset = 1.0, -d_closed
    return GripperCalibration(
        **base,  # type: ignore[arg-type]
        min_width=scale * d_closed + offset, max_width=scale * d_open + offset,
        d_closed=d_closed, d_open=d_open, scale=scale, offset=offset, n_frames=n, status="ok", reason=None,
    )


def gripper_calibrations_table(calibrations: Sequence[GripperCalibration]) -> pa.Table:
    """Calibrations -> a :data:`GRIPPER_CALIBRATIONS_SCHEMA` table, sorted by ``scene, gripper_id``."""
    rows = sorted((asdict(c) for c in calibrations), key=lambda r: (r["scene"], r["gripper_id"]))
    return pa.Table.from_pylist(rows, schema=GRIPPER_CALIBRATIONS_SCHEMA)


def widths_for_video(
    detections: pa.Table,
    frames: pa.Table,
    calibration: GripperCalibration,
    *,
    video_id: str | None = None,
    max_gap_s: float = MAX_GAP_S,
) -> pa.Table:
    """Gripper width per frame of one video (:data:`GRIPPER_WIDTHS_SCHEMA`, sorted by ``frame_idx``).

    ``frames`` has ``video_id, frame_idx, t_ns`` (the ingest ``frames`` table; rows of other
    videos are ignored when ``video_id`` is given, else it must hold one video). ``detections``
    are that video's tag detections. Gaps of at most ``max_gap_s`` between measured frames
    are interpolated; longer ones, and everything without a usable calibration, are unknown."""
    if max_gap_s < 0:
        raise ValueError(f"max_gap_s must be >= 0, got {max_gap_s}")
    if video_id is None:
        ids = frames.column("video_id").unique().to_pylist()
        if len(ids) > 1:
            raise ValueError(f"frames hold {len(ids)} videos; pass video_id= to pick one")
        video_id = ids[0] if ids else ""
    else:
        frames = frames.filter(pc.equal(frames.column("video_id"), video_id))
        if detections.num_rows:
            detections = detections.filter(pc.equal(detections.column("video_id"), video_id))
    order = np.argsort(np.asarray(frames.column("frame_idx").to_numpy()), kind="stable")
    fidx = np.asarray(frames.column("frame_idx").to_numpy(), dtype=np.int64)[order]
    t_ns = np.asarray(frames.column("t_ns").to_numpy(), dtype=np.int64)[order]
    n = len(fidx)
    width = np.full(n, np.nan)
    state = np.full(n, "unknown", dtype=object)
    if calibration.ok and n:
        for mf, d, name in finger_measurements(detections, calibration.left_tag_id, calibration.right_tag_id):
            pos = np.searchsorted(fidx, mf)
            keep = (pos < n) & (fidx[np.minimum(pos, n - 1)] == mf)
            pos, d = pos[keep], d[keep]
            width[pos] = calibration.width(d)
            state[pos] = name
        pos = np.flatnonzero(state != "unknown")
        if len(pos) >= 2:
            t_s = (t_ns - t_ns[0]) / NS_PER_S
            inside = np.arange(n)
            nxt = np.searchsorted(pos, inside)  # index into pos of the next measured frame
            gap = (nxt > 0) & (nxt < len(pos)) & (state == "unknown")
            i_prev, i_next = pos[np.maximum(nxt - 1, 0)], pos[np.minimum(nxt, len(pos) - 1)]
            short = gap & (t_s[i_next] - t_s[i_prev] <= max_gap_s + 1e-9)
            interp = np.interp(t_s, t_s[pos], width[pos])
            width[short] = interp[short]
            state[short] = "interpolated"
    return pa.table(
        {
            "video_id": pa.array([video_id] * n, pa.string()),
            "frame_idx": pa.array(fidx, pa.int32()),
            "t_ns": pa.array(t_ns, pa.int64()),
            "gripper_width": pa.array(width, pa.float64(), mask=np.isnan(width)),
            "width_state": pa.array(state.tolist(), pa.string()),
        },
        schema=GRIPPER_WIDTHS_SCHEMA,
    )

"""A picture per scene for humans: a few frames with the detected tags drawn, and the width over time.

:func:`sample_frames` decodes a few frames of a video (those with the most detected tags, spread
over the video) and :func:`scene_picture` writes one PNG: the frames on top (tag outlines and
ids drawn), the gripper width of each video over time below (measured, interpolated; unknown
frames leave a gap). Matplotlib with the Agg backend; no display needed.
"""

from __future__ import annotations

from collections.abc import Sequence
from itertools import pairwise
from pathlib import Path

import cv2
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pyarrow as pa
from numpy.typing import NDArray

from umi_ops.markers.detect import CORNER_COLUMNS, iter_gray_frames

__all__ = ["Sample", "sample_frames", "scene_picture"]

Sample = tuple[str, NDArray[np.uint8], pa.Table]  # (label, BGR image (H,W,3), that frame's detection rows)


def sample_frames(video_path: Path, detections: pa.Table, n: int = 3, label: str | None = None,
                  step: int = 1) -> list[Sample]:
    """Up to ``n`` frames of the video, spread over it, each the one with most tags in its stretch (``step``: the
    file holds every ``step``-th frame of the recording, whose frames the detections count)."""
    f = np.asarray(detections.column("frame_idx").to_numpy(), dtype=np.int64)
    if f.size == 0:
        return []
    counts = np.bincount(f)
    bounds = np.linspace(0, len(counts), n + 1).astype(int)
    picks = sorted({int(a + np.argmax(counts[a:b])) for a, b in pairwise(bounds.tolist()) if b > a})
    out: list[Sample] = []
    for i, gray in enumerate(iter_gray_frames(Path(video_path))):
        k = i * step
        if k in picks:
            rows = detections.filter(pa.array(f == k))
            bgr = np.asarray(cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR), dtype=np.uint8)
            out.append((f"{label or Path(video_path).stem} #{k}", bgr, rows))
        if k >= picks[-1]:
            break
    return out


def _draw(img: NDArray[np.uint8], rows: pa.Table) -> NDArray[np.uint8]:
    img = img.copy()
    c = np.stack([np.asarray(rows.column(n).to_numpy(), dtype=np.float64) for n in CORNER_COLUMNS], axis=1)
    thick = max(1, img.shape[0] // 240)
    for corners, tag_id in zip(c.reshape(-1, 4, 2), rows.column("tag_id").to_pylist(), strict=True):
        cv2.polylines(img, [np.rint(corners).astype(np.int32)], True, (0, 255, 0), thick, cv2.LINE_AA)
        cv2.circle(img, tuple(int(v) for v in np.rint(corners[0])), 2 * thick, (0, 0, 255), -1)
        org = tuple(int(v) for v in np.rint(corners.mean(axis=0)) + np.array([-4 * thick, -6 * thick]))
        cv2.putText(img, str(tag_id), org, cv2.FONT_HERSHEY_SIMPLEX, 0.4 * thick, (255, 64, 0), thick, cv2.LINE_AA)
    return img


def scene_picture(out_path: Path, samples: Sequence[Sample], widths: Sequence[pa.Table], title: str = "") -> Path:
    """Write the PNG: sample frames with tags (top row), width (mm) over time per video (bottom)."""
    n = max(1, len(samples))
    fig = plt.figure(figsize=(3.2 * n, 6.0), dpi=100)
    grid = fig.add_gridspec(2, n, height_ratios=[1.0, 0.9])
    for i, (label, img, rows) in enumerate(samples):
        ax = fig.add_subplot(grid[0, i])
        ax.imshow(cv2.cvtColor(_draw(img, rows), cv2.COLOR_BGR2RGB))
        ax.set_title(label, fontsize=8)
        ax.axis("off")
    ax = fig.add_subplot(grid[1, :])
    for table in widths:
        if table.num_rows == 0:
            continue
        t_ns = np.asarray(table.column("t_ns").to_numpy(), dtype=np.int64)
        w = np.asarray(table.column("gripper_width").to_numpy(zero_copy_only=False), dtype=np.float64) * 1e3
        state = np.asarray(table.column("width_state").to_pylist())
        t = (t_ns - t_ns[0]) / 1e9
        (line,) = ax.plot(t, w, lw=1.2, label=str(table.column("video_id")[0]))
        interp = state == "interpolated"
        if interp.any():
            ax.plot(t[interp], w[interp], "x", ms=3, color=line.get_color())
    ax.set_xlabel("time in video (s)")
    ax.set_ylabel("gripper width (mm); x = interpolated")
    ax.grid(alpha=0.3)
    if widths:
        ax.legend(fontsize=7, loc="upper right")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    out_path = Path(out_path)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_path)
    plt.close(fig)
    return out_path

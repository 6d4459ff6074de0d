"""Pictures of the SLAM stage: the map from above with every trajectory; errors over time.

Matplotlib with the Agg backend (no display needed); files are written atomically.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from matplotlib.figure import Figure

from umi_ops.artifacts import write_with_atomic
from umi_ops.slam.evaluate import VideoErrors

__all__ = ["error_picture", "map_picture"]


def _save(fig: Figure, path: Path) -> Path:
    try:
        return write_with_atomic(Path(path), lambda tmp: fig.savefig(tmp, dpi=110, format="png"))
    finally:
        plt.close(fig)


def map_picture(path: Path, points: np.ndarray, keyframes: pa.Table, trajectories: pa.Table,
                tag_size: float, title: str) -> Path:
    """Top view (world x-y) of map points, mapping keyframes and the TCP path of every demo."""
    fig, ax = plt.subplots(figsize=(8, 7))
    if len(points):
        lo, hi = np.percentile(points[:, :2], [1, 99], axis=0)
        pad = 0.15 * (hi - lo)
        sel = np.all((points[:, :2] > lo - pad) & (points[:, :2] < hi + pad), axis=1)
        ax.scatter(points[sel, 0], points[sel, 1], s=1, c=points[sel, 2], cmap="Greys", alpha=0.5, label="map points")
    if keyframes.num_rows:
        kx = keyframes.column("cam_x").to_numpy(zero_copy_only=False)
        ky = keyframes.column("cam_y").to_numpy(zero_copy_only=False)
        ax.plot(kx, ky, "o-", ms=2, lw=0.6, color="tab:gray", label="mapping keyframes")
    h = tag_size / 2
    ax.plot([-h, h, h, -h, -h], [h, h, -h, -h, h], "k-", lw=2, label="table tag (origin)")
    colors = plt.get_cmap("tab10")
    for i, vid in enumerate(sorted(set(trajectories.column("video_id").to_pylist()))):
        t = trajectories.filter(pc.field("video_id") == vid).sort_by("frame_idx")
        x = np.array(t.column("tcp_x").to_numpy(zero_copy_only=False), dtype=float)
        y = np.array(t.column("tcp_y").to_numpy(zero_copy_only=False), dtype=float)
        st = np.array(t.column("state").to_pylist())
        c = colors(i % 10)
        xt, yt = np.where(st == "tracked", x, np.nan), np.where(st == "tracked", y, np.nan)
        ax.plot(xt, yt, "-", lw=1.2, color=c, label=vid.split("/")[-1])
        inert = st == "inertial"
        if inert.any():
            ax.plot(x[inert], y[inert], ".", ms=3, color=c)
    ax.set_aspect("equal")
    ax.set_xlabel("world x (m)")
    ax.set_ylabel("world y (m)")
    ax.set_title(title + "\nTCP paths: lines tracked, dots bridged by the IMU")
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    return _save(fig, path)


def error_picture(path: Path, errors: Sequence[VideoErrors], fps: float, title: str) -> Path:
    """Per video, TCP position and rotation error against ground truth over time."""
    n = max(len(errors), 1)
    fig, axes = plt.subplots(n, 1, figsize=(9, 1.8 * n + 0.6), squeeze=False, sharex=True)
    for ax, e in zip(axes[:, 0], errors, strict=False):
        t = e.frame_idx / fps
        ax.plot(t, e.pos_m * 1e3, lw=0.9, color="tab:blue")
        st = np.array(e.state)
        for name, color in (("inertial", "tab:orange"), ("lost", "tab:red")):
            m = st == name
            if m.any():
                ax.fill_between(t, 0, 1, where=m, transform=ax.get_xaxis_transform(), color=color, alpha=0.25,
                                label=name)
        ax.set_ylabel("mm", color="tab:blue")
        ax2 = ax.twinx()
        ax2.plot(t, e.rot_deg, lw=0.7, color="tab:green")
        ax2.set_ylabel("deg", color="tab:green")
        pm, rm = e.mean()
        ax.set_title(f"{e.video_id}: mean {pm * 1e3:.2f} mm, {rm:.2f} deg (tracked frames)", fontsize=8)
        if (st != "tracked").any():
            ax.legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("time (s)")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)

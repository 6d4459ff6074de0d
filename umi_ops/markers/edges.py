"""Unbiased tag corners from the tag's edges, for large tags (the table tag).

``cv2.cornerSubPix`` is made for saddle points (chessboard X-junctions); at the convex
corners of a blurred dark square it pulls each corner towards the inside, so the tag looks
smaller and PnP puts it too far away (about 1 % of the range in the virtual sessions). Here
each edge is located instead: along the normal of the edge, the point where the intensity
profile crosses half-way between the black and the white level is an unbiased edge point
under symmetric blur (and exact at a sharp pixel edge);
the points are undistorted with the fisheye model, where the tag's straight edges are
straight again, fitted with lines (total least squares), and adjacent lines intersected.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from umi_ops.camera.fisheye import FisheyeIntrinsics

FloatArray = NDArray[np.float64]


def _edge_points(gray: NDArray[np.float32], a: FloatArray, b: FloatArray, n_samples: int,
                 half_px: float) -> FloatArray:
    """Sub-pixel edge points (K,2) between image points ``a`` and ``b`` (tag corners)."""
    d = b - a
    length = float(np.linalg.norm(d))
    if length < 6:
        return np.zeros((0, 2))
    t = d / length
    n = np.array([-t[1], t[0]])
    s = np.linspace(0.15, 0.85, n_samples)
    offs = np.arange(-half_px, half_px + 1e-9, 0.25)
    base = a[None, :] + s[:, None] * d[None, :]  # (K,2)
    pts = base[:, None, :] + offs[None, :, None] * n[None, None, :]  # (K,M,2)
    prof = cv2.remap(gray, pts[..., 0].astype(np.float32), pts[..., 1].astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)
    prof = prof.astype(np.float64)
    out = []
    for k in range(len(s)):
        row = prof[k]
        lo_side, hi_side = np.median(row[:4]), np.median(row[-4:])
        if abs(hi_side - lo_side) < 30.0:  # no clear black/white edge here (occluded, blurred away)
            continue
        half = 0.5 * (lo_side + hi_side)
        above = (row - half) * np.sign(hi_side - lo_side) > 0
        cross = np.nonzero(~above[:-1] & above[1:])[0]
        if len(cross) != 1:  # not one clean edge within the window
            continue
        i = int(cross[0])
        f = (half - row[i]) / (row[i + 1] - row[i])  # linear interpolation of the 50 % crossing
        out.append(base[k] + (offs[i] + f * 0.25) * n)
    return np.asarray(out, dtype=np.float64).reshape(-1, 2)


def _fit_line(p: FloatArray) -> FloatArray | None:
    """Homogeneous line (3,) through normalized points (K,2), total least squares."""
    if len(p) < 3:
        return None
    c = p.mean(axis=0)
    _, _, vt = np.linalg.svd(p - c)
    normal = vt[1]
    return np.array([normal[0], normal[1], -normal @ c])


def refine_corners_by_edges(gray: NDArray[np.uint8], corners: FloatArray, intr: FisheyeIntrinsics,
                            n_samples: int = 16, half_px: float = 3.0) -> FloatArray | None:
    """Corners (4,2) px in ArUco order re-estimated from the 4 edges; None when an edge is not found."""
    g = gray.astype(np.float32)
    lines = []
    for k in range(4):
        pts = _edge_points(g, corners[k], corners[(k + 1) % 4], n_samples, half_px)
        if len(pts) < 4:
            return None
        norm = cv2.fisheye.undistortPoints(pts.reshape(1, -1, 2), intr.K, intr.D).reshape(-1, 2)
        line = _fit_line(np.asarray(norm, dtype=np.float64))
        if line is None:
            return None
        lines.append(line)
    out = []
    for k in range(4):  # corner k is where edge k-1 (into it) meets edge k (out of it)
        x = np.cross(lines[k - 1], lines[k])
        if abs(x[2]) < 1e-12:
            return None
        out.append(x[:2] / x[2])
    norm_c = np.asarray(out)
    px = intr.project(np.concatenate([norm_c, np.ones((4, 1))], axis=1))
    if not np.all(np.isfinite(px)) or np.max(np.linalg.norm(px - corners, axis=1)) > 2.0:
        return None  # far from the detector's corners: keep those
    return px

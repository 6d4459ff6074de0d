"""Check a video's camera rotation against its gyroscope, without known intrinsics.

The pieces of :mod:`benchmarks.gopro_gyro_agreement` that are worth testing on their own:

- :func:`track_klt`: KLT feature tracks between two grey frames (forward-backward checked).
- :class:`Lens` and :func:`bearings`: a one-focal camera (pinhole or equidistant fisheye,
  principal point at the image centre) that turns pixels into unit bearing vectors.
- :func:`rotation_ransac` / :func:`kabsch`: the rotation ``R`` with ``b1 ≈ R @ b0`` between two
  sets of bearings (a pure-rotation model: fine for distant scenes and short frame gaps).
- :func:`visual_rotvecs`: inter-frame camera rotations ``log(R_a^T R_b)`` (the pose of frame b
  in frame a, as the gyroscope integrates it) for every tracked pair at a given focal.
- :class:`GyroIntegrator`: the gyroscope integrated to orientations, queried at any times.
- :func:`fit_time_offset`, :func:`fit_axes`, :func:`fit_focal`: self-calibration of the time
  offset (cross-correlation of rate norms), the camera-from-gyro rotation (Kabsch on rotation
  vectors) and the focal length (golden-section search on the rotation residual).
- :func:`window_agreement`: visual vs reference rotation over sliding windows (degrees).

Conventions: rotations are ``scipy.spatial.transform.Rotation``; angular rates and rotation
vectors are in the camera frame (x right, y down, z forward); times are float seconds on
the video clock; a time offset ``dt`` means the gyroscope sample at ``t + dt`` belongs to the
video at ``t``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import numpy.typing as npt
from scipy.spatial.transform import Rotation, Slerp

from umi_ops.gopro.klv import KLVError, decode_numeric, decode_strings, parse_klv
from umi_ops.gopro.mp4 import read_movie, telemetry_payloads
from umi_ops.numeric import golden_section

__all__ = [
    "Agreement",
    "GyroIntegrator",
    "Lens",
    "TrackPair",
    "bearings",
    "essential_rotation",
    "fit_axes",
    "fit_focal",
    "fit_time_offset",
    "frame_quaternions",
    "gpmf_settings",
    "kabsch",
    "nearest_signed_permutation",
    "project",
    "quat_wxyz",
    "refit_rotvecs",
    "rotation_angle_deg",
    "rotation_ransac",
    "slope_cost",
    "track_klt",
    "visual_rotvecs",
    "window_agreement",
    "window_cost",
]

F64 = npt.NDArray[np.float64]
LensKind = Literal["pinhole", "fisheye"]


# ------------------------------------------------------------------------------ camera model


@dataclass(frozen=True)
class Lens:
    """One-parameter camera: ``kind`` 'pinhole' (r = f tan θ) or 'fisheye' (equidistant,
    r = f θ), focal ``f`` in pixels, principal point (``cx``, ``cy``)."""

    kind: LensKind
    f: float
    cx: float
    cy: float

    def with_f(self, f: float) -> Lens:
        return Lens(self.kind, float(f), self.cx, self.cy)

    def hfov_deg(self, width: int) -> float:
        """Horizontal field of view over ``width`` pixels."""
        half = width / 2.0 / self.f
        return float(np.degrees(2.0 * (np.arctan(half) if self.kind == "pinhole" else half)))


def bearings(pts: F64, lens: Lens) -> F64:
    """Unit bearing vectors (N, 3) of pixel points (N, 2)."""
    d = np.asarray(pts, dtype=np.float64) - (lens.cx, lens.cy)
    if lens.kind == "pinhole":
        v = np.column_stack([d / lens.f, np.ones(len(d))])
        out: F64 = v / np.linalg.norm(v, axis=1, keepdims=True)
        return out
    r = np.linalg.norm(d, axis=1)
    theta = r / lens.f
    s = np.where(r > 1e-12, np.sin(theta) / np.maximum(r, 1e-12), 1.0 / lens.f)
    return np.column_stack([d * s[:, None], np.cos(theta)])


def project(b: F64, lens: Lens) -> F64:
    """Pixel points (N, 2) of bearing vectors (N, 3) (inverse of :func:`bearings`)."""
    b = np.asarray(b, dtype=np.float64)
    if lens.kind == "pinhole":
        uv = lens.f * b[:, :2] / b[:, 2:3]
    else:
        rxy = np.linalg.norm(b[:, :2], axis=1)
        theta = np.arctan2(rxy, b[:, 2])
        s = np.where(rxy > 1e-12, lens.f * theta / np.maximum(rxy, 1e-12), lens.f)
        uv = b[:, :2] * s[:, None]
    out: F64 = uv + (lens.cx, lens.cy)
    return out


# ------------------------------------------------------------------------------ rotations


def kabsch(a: F64, b: F64, w: F64 | None = None) -> F64:
    """Rotation R (3, 3) minimising ``sum w_i |b_i - R a_i|²``."""
    wa = a if w is None else a * w[:, None]
    u, _, vt = np.linalg.svd(wa.T @ b)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r: F64 = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r


def rotation_angle_deg(r: Rotation) -> npt.NDArray[np.float64]:
    """Rotation angles in degrees (one per rotation)."""
    return np.degrees(np.linalg.norm(np.atleast_2d(r.as_rotvec()), axis=1))


def rotation_ransac(
    b0: F64, b1: F64, thresh_rad: float, iters: int = 64, rng: np.random.Generator | None = None
) -> tuple[F64, npt.NDArray[np.bool_]]:
    """RANSAC (2-point samples) + least squares on the inliers: ``(R, inliers)`` with
    ``b1 ≈ R @ b0`` for the inliers, whose angular residual is under ``thresh_rad``."""
    n = len(b0)
    if n < 3:
        return np.eye(3), np.zeros(n, dtype=bool)
    rng = rng if rng is not None else np.random.default_rng(0)
    cos_t = np.cos(thresh_rad)
    best = np.zeros(n, dtype=bool)
    for _ in range(iters):
        i = rng.choice(n, 2, replace=False)
        r = kabsch(b0[i], b1[i])
        inl = np.einsum("ij,ij->i", b0 @ r.T, b1) > cos_t
        if inl.sum() > best.sum():
            best = inl
    if best.sum() < 3:
        return np.eye(3), best
    r = kabsch(b0[best], b1[best])
    best = np.einsum("ij,ij->i", b0 @ r.T, b1) > cos_t
    return kabsch(b0[best], b1[best]), best


def nearest_signed_permutation(r: F64) -> F64:
    """The proper signed permutation matrix closest to ``r`` (a 90°-grid rotation)."""
    best, best_err = np.eye(3), np.inf
    for perm in ([0, 1, 2], [0, 2, 1], [1, 0, 2], [1, 2, 0], [2, 0, 1], [2, 1, 0]):
        for signs in np.ndindex(2, 2, 2):
            p = np.zeros((3, 3))
            for row, (col, s) in enumerate(zip(perm, signs, strict=True)):
                p[row, col] = -1.0 if s else 1.0
            if np.linalg.det(p) < 0:
                continue
            err = float(np.linalg.norm(p - r))
            if err < best_err:
                best, best_err = p, err
    return best


# ------------------------------------------------------------------------------ tracking


@dataclass(frozen=True)
class TrackPair:
    """Matched pixel points of frame ``i0`` (time ``t0``) and frame ``i1`` (time ``t1``)."""

    i0: int
    i1: int
    t0: float
    t1: float
    p0: F64
    p1: F64


def track_klt(
    g0: npt.NDArray[np.uint8], g1: npt.NDArray[np.uint8], max_corners: int = 400, fb_px: float = 1.0
) -> tuple[F64, F64]:
    """KLT tracks from grey frame ``g0`` to ``g1``: points (N, 2) in each, forward-backward
    checked (round trip under ``fb_px`` pixels)."""
    p0 = cv2.goodFeaturesToTrack(g0, maxCorners=max_corners, qualityLevel=0.01, minDistance=8, blockSize=7)
    if p0 is None or len(p0) < 8:
        return np.zeros((0, 2)), np.zeros((0, 2))
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    p1, st1, _ = cv2.calcOpticalFlowPyrLK(g0, g1, p0, None, winSize=(21, 21), maxLevel=3, criteria=crit)
    p0r, st2, _ = cv2.calcOpticalFlowPyrLK(g1, g0, p1, None, winSize=(21, 21), maxLevel=3, criteria=crit)
    ok = (st1.ravel() == 1) & (st2.ravel() == 1) & (np.linalg.norm((p0 - p0r).reshape(-1, 2), axis=1) < fb_px)
    return p0.reshape(-1, 2)[ok].astype(np.float64), p1.reshape(-1, 2)[ok].astype(np.float64)


def essential_rotation(b0: F64, b1: F64, thresh_rad: float) -> tuple[F64, int]:
    """Rotation ``R`` with ``b1 ≈ R @ b0 + t`` from the essential matrix (RANSAC, 5-point) of
    bearings in front of the camera, and its number of inliers (0 when it fails)."""
    front = (b0[:, 2] > 0.2) & (b1[:, 2] > 0.2)
    if front.sum() < 8:
        return np.eye(3), 0
    n0 = np.ascontiguousarray(b0[front, :2] / b0[front, 2:3])
    n1 = np.ascontiguousarray(b1[front, :2] / b1[front, 2:3])
    e, mask = cv2.findEssentialMat(n0, n1, focal=1.0, pp=(0.0, 0.0), method=cv2.RANSAC, prob=0.999, threshold=thresh_rad)
    if e is None or e.shape != (3, 3):
        return np.eye(3), 0
    n_in, r, _, _ = cv2.recoverPose(e, n0, n1, focal=1.0, pp=(0.0, 0.0), mask=mask)
    return np.asarray(r, dtype=np.float64), int(n_in)


Method = Literal["rotation", "essential"]


def visual_rotvecs(
    pairs: Sequence[TrackPair], lens: Lens, thresh_px: float = 1.5, min_inliers: int = 15, method: Method = "rotation"
) -> tuple[F64, npt.NDArray[np.bool_], list[npt.NDArray[np.bool_]]]:
    """Camera rotation ``log(R_a^T R_b)`` (N, 3) of every pair (frame a = ``i0``, b = ``i1``),
    whether it is valid (enough consistent tracks), and each pair's inlier mask.

    A static point seen in both frames has ``b_b = R_b^T R_a (b_a - t)``; the fit (``method``
    'rotation': pure rotation, RANSAC on bearings; 'essential': essential matrix, which also
    absorbs a translation but degrades when the baseline is tiny) gives ``R_b^T R_a``, whose
    transpose is the camera's relative rotation."""
    rng = np.random.default_rng(0)
    out = np.zeros((len(pairs), 3))
    ok = np.zeros(len(pairs), dtype=bool)
    masks: list[npt.NDArray[np.bool_]] = []
    for k, pr in enumerate(pairs):
        inl = np.zeros(len(pr.p0), dtype=bool)
        if len(pr.p0) >= min_inliers:
            b0, b1 = bearings(pr.p0, lens), bearings(pr.p1, lens)
            if method == "essential":
                m, n_in = essential_rotation(b0, b1, thresh_px / lens.f)
            else:
                m, inl = rotation_ransac(b0, b1, thresh_px / lens.f, rng=rng)
                n_in = int(inl.sum())
            if n_in >= min_inliers:
                out[k] = Rotation.from_matrix(m.T).as_rotvec()
                ok[k] = True
        masks.append(inl)
    return out, ok, masks


def refit_rotvecs(pairs: Sequence[TrackPair], masks: Sequence[npt.NDArray[np.bool_]], lens: Lens) -> F64:
    """Like :func:`visual_rotvecs` ('rotation') with fixed inliers: least squares only (fast;
    for searching the focal). Pairs with fewer than 3 inliers get a zero rotation."""
    out = np.zeros((len(pairs), 3))
    for k, (pr, m) in enumerate(zip(pairs, masks, strict=True)):
        if m.sum() >= 3:
            r = kabsch(bearings(pr.p0[m], lens), bearings(pr.p1[m], lens))
            out[k] = Rotation.from_matrix(r.T).as_rotvec()
    return out


# ------------------------------------------------------------------------------ gyroscope


class GyroIntegrator:
    """Orientations ``R_world_cam(t)`` from angular rates ``w`` (N, 3, rad/s, camera frame) at
    times ``t`` (N,) s, each rate held over half the gaps to its neighbours (midpoint rule)."""

    def __init__(self, t: F64, w: F64) -> None:
        t = np.asarray(t, dtype=np.float64)
        w = np.asarray(w, dtype=np.float64)
        if len(t) < 2:
            raise ValueError("need at least 2 gyroscope samples")
        dt = np.diff(t)
        wm = 0.5 * (w[1:] + w[:-1])
        steps = Rotation.from_rotvec(wm * dt[:, None])
        q = np.empty((len(t), 4))
        cur = Rotation.identity()
        q[0] = cur.as_quat()
        for i, s in enumerate(steps):
            cur = cur * s
            q[i + 1] = cur.as_quat()
        self.t = t
        self.w = w
        self._slerp = Slerp(t, Rotation.from_quat(q))

    def at(self, t: F64) -> Rotation:
        """Orientations at times ``t`` (clipped to the sampled span)."""
        return self._slerp(np.clip(np.asarray(t, dtype=np.float64), self.t[0], self.t[-1]))

    def relative(self, t0: F64, t1: F64) -> Rotation:
        """``R(t0)^T R(t1)`` for every pair of times."""
        r: Rotation = self.at(t0).inv() * self.at(t1)
        return r

    def covers(self, t: F64) -> npt.NDArray[np.bool_]:
        t = np.asarray(t, dtype=np.float64)
        return (t >= self.t[0]) & (t <= self.t[-1])


# ------------------------------------------------------------------------------ self-calibration


def fit_time_offset(
    rv_vis: F64, dt: F64, ref: Callable[[float], F64], max_offset_s: float = 0.3, step_s: float = 0.002
) -> tuple[float, float]:
    """Time offset (s) that maximises the correlation between the rotation-rate norms of the
    visual rotations ``rv_vis`` (N, 3) over intervals ``dt`` (N,) and of the reference
    rotations ``ref(offset)`` (N, 3), and that correlation. Axis- and focal-free."""
    rate_vis = np.linalg.norm(rv_vis, axis=1) / dt
    best, best_c = 0.0, -np.inf
    for off in np.arange(-max_offset_s, max_offset_s + step_s / 2, step_s):
        rate_ref = np.linalg.norm(ref(float(off)), axis=1) / dt
        c = float(np.corrcoef(rate_vis, rate_ref)[0, 1])
        if c > best_c:
            best, best_c = float(off), c
    return best, best_c


def fit_axes(rv_vis: F64, rv_ref: F64) -> F64:
    """Camera-from-reference rotation M (3, 3) with ``rv_vis ≈ M @ rv_ref`` (Kabsch on
    rotation vectors); identity when the reference's axes are the camera's."""
    return kabsch(rv_ref, rv_vis)


def fit_focal(
    pairs: Sequence[TrackPair],
    masks: Sequence[npt.NDArray[np.bool_]],
    cost: Callable[[F64], float],
    lens0: Lens,
    f_range: tuple[float, float],
    n_grid: int = 16,
) -> tuple[float, float]:
    """Focal (px) whose visual rotations (:func:`refit_rotvecs` on the inliers ``masks``)
    minimise ``cost(rotvecs)`` (e.g. :func:`slope_cost`): coarse log-spaced grid, then
    golden-section search around the best grid point. Returns ``(f, cost)``."""

    def c(logf: float) -> float:
        return cost(refit_rotvecs(pairs, masks, lens0.with_f(float(np.exp(logf)))))

    grid = np.linspace(np.log(f_range[0]), np.log(f_range[1]), n_grid)
    costs = [c(x) for x in grid]
    k = int(np.argmin(costs))
    lo, hi = grid[max(k - 1, 0)], grid[min(k + 1, n_grid - 1)]
    best = golden_section(c, float(lo), float(hi), iters=16)
    return float(np.exp(best)), c(best)


def slope_cost(ok: npt.NDArray[np.bool_], rv_ref: F64) -> Callable[[F64], float]:
    """Cost for :func:`fit_focal`: ``|log s|`` with ``s = Σ <rv, ref> / Σ |ref|²`` the regression
    slope of the visual rotation vectors on the reference's (valid pairs ``ok``). A focal that is
    too short inflates the visual rotations (s > 1), too long shrinks them. Tracking noise and
    the apparent rotation from translation are (mostly) uncorrelated with the reference, so they
    do not bias ``s``; a residual cost would instead be minimised by shrinking them (too long a
    focal)."""
    ref = rv_ref[ok]
    den = float(np.sum(ref * ref))

    def cost(rv: F64) -> float:
        num = float(np.sum(rv[ok] * ref))
        return abs(float(np.log(num / den))) if num > 0 and den > 0 else float("inf")

    return cost


def window_cost(
    pairs: Sequence[TrackPair], ok: npt.NDArray[np.bool_], rv_ref: F64, window_s: float = 1.0
) -> Callable[[F64], float]:
    """Mean angle (degrees) between visual and reference rotations over ``window_s`` windows
    (a cost to compare lens models at their calibrated focal)."""

    def cost(rv: F64) -> float:
        a = window_agreement(pairs, rv, ok, rv_ref, window_s=window_s, step_s=window_s / 2)
        return float(np.mean(a.err_deg)) if len(a.err_deg) else float("inf")

    return cost


# ------------------------------------------------------------------------------ agreement


@dataclass(frozen=True)
class Agreement:
    """Visual vs reference rotation over windows: ``err_deg`` angle of ``R_vis^T R_ref`` per
    window, ``vis_deg``/``ref_deg`` the rotation angles, ``t0`` window starts (s)."""

    t0: F64
    err_deg: F64
    vis_deg: F64
    ref_deg: F64

    @property
    def median_deg(self) -> float:
        return float(np.median(self.err_deg)) if len(self.err_deg) else float("nan")

    @property
    def p90_deg(self) -> float:
        return float(np.percentile(self.err_deg, 90)) if len(self.err_deg) else float("nan")

    @property
    def ratio(self) -> float:
        """Visual over reference rotation, summed over the windows."""
        s = float(self.ref_deg.sum())
        return float(self.vis_deg.sum()) / s if s > 0 else float("nan")


def window_agreement(
    pairs: Sequence[TrackPair], rv_vis: F64, ok: npt.NDArray[np.bool_], rv_ref: F64, window_s: float = 1.0, step_s: float = 0.5
) -> Agreement:
    """Compose consecutive per-pair rotations (visual and reference, both ``log(R_a^T R_b)``)
    over windows of ``window_s`` and compare them. Pairs must be consecutive in time (each
    pair's ``t0`` is the previous pair's ``t1``); windows with an invalid pair are skipped."""
    t0 = np.array([p.t0 for p in pairs])
    t1 = np.array([p.t1 for p in pairs])
    rv = Rotation.from_rotvec(rv_vis)
    rr = Rotation.from_rotvec(rv_ref)
    starts, errs, vis, ref = [], [], [], []
    s = float(t0[0]) if len(t0) else 0.0
    while len(t0) and s + window_s <= t1[-1] + 1e-9:
        idx = np.nonzero((t0 >= s - 1e-9) & (t1 <= s + window_s + 1e-9))[0]
        if len(idx) and ok[idx].all():
            a, b = Rotation.identity(), Rotation.identity()
            for i in idx:
                a = a * rv[i]
                b = b * rr[i]
            starts.append(s)
            errs.append(rotation_angle_deg(a.inv() * b)[0])
            vis.append(rotation_angle_deg(a)[0])
            ref.append(rotation_angle_deg(b)[0])
        s += step_s
    return Agreement(np.array(starts), np.array(errs), np.array(vis), np.array(ref))


# ------------------------------------------------------------------------------ GoPro metadata


def gpmf_settings(path: str | Path) -> dict[str, str]:
    """Camera settings of a GoPro MP4 written in ``moov/udta/GPMF`` (HERO7 and later): FourCC ->
    value as text, e.g. ``EISE`` 'Y' (stabilisation enabled), ``EISA`` 'HS EIS' (which one),
    ``VFOV`` 'W' (lens mode), ``ZFOV`` (field of view, degrees). Empty when the file has none."""
    movie = read_movie(Path(path))
    if "GPMF" not in movie.udta:
        return {}
    out: dict[str, str] = {}
    for top in parse_klv(movie.udta["GPMF"]):
        for k in top.walk():
            if k.nested or k.key in out or k.key in ("DVID", "DVNM"):
                continue
            try:
                if k.type_char in ("c", "u", "F"):
                    out[k.key] = ",".join(s.strip() for s in decode_strings(k))
                elif k.repeat * k.struct_size <= 16:
                    out[k.key] = ",".join(f"{v:g}" for v in decode_numeric(k).astype(np.float64).ravel())
            except (KLVError, ValueError):
                continue
    return out


def frame_quaternions(path: str | Path, key: str) -> F64 | None:
    """A per-frame quaternion stream (``CORI`` camera orientation, ``IORI`` image orientation
    relative to the camera body; GoPro MAX, HERO8 and later) as (N, 4) ``w, x, y, z`` unit
    quaternions, sample i belonging to video frame i; None when the file has no such stream."""
    movie = read_movie(Path(path))
    parts: list[F64] = []
    for tp in telemetry_payloads(movie):
        try:
            devices = parse_klv(tp.data)
        except KLVError:
            continue
        for d in devices:
            for strm in d.find_all("STRM"):
                rec = strm.find(key)
                if rec is None:
                    continue
                scal = strm.find("SCAL")
                s = float(decode_numeric(scal).ravel()[0]) if scal is not None else 1.0
                q = decode_numeric(rec).astype(np.float64).reshape(-1, 4) / s
                parts.append(q / np.linalg.norm(q, axis=1, keepdims=True))
    return np.concatenate(parts) if parts else None


def quat_wxyz(q: F64) -> Rotation:
    """Rotations from (N, 4) ``w, x, y, z`` quaternions."""
    q = np.atleast_2d(q)
    return Rotation.from_quat(q[:, [1, 2, 3, 0]])

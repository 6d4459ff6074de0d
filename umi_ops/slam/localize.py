"""Visual localization of a video in a scene map: a tracking front end against fixed map points.

Per frame, the map points seen in the previous frame are followed with pyramidal KLT
(forward-backward checked) and the camera pose is refined from those 2D-3D pairs, starting at the
constant-velocity prediction (robust loss, fisheye model); COLMAP's LO-RANSAC P3P plus refinement solves
it instead on frames with new descriptor matches, after a loss, or when the refined pose leaves more than
a tenth of the tracks off (``follow_fraction``). Every ``refresh_every``
frames, and whenever tracking thins out, SIFT features of the frame are matched against the
descriptors of the map keyframes nearest to the predicted pose (all keyframes after a loss),
which adds points and removes KLT drift. A frame whose pose has too few inliers has no visual
pose; the inertial smoother (:mod:`umi_ops.slam.smoother`) bridges it or marks it lost.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, replace

import cv2
import numpy as np
import pycolmap
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from umi_ops import se3
from umi_ops.camera.fisheye import FisheyeIntrinsics
from umi_ops.numeric import rate_stride
from umi_ops.slam.features import Features, SiftExtractor
from umi_ops.slam.mapping import SceneMap, colmap_camera

__all__ = ["LocalizeOptions", "MapIndex", "VisualPose", "localize_frames"]

FloatArray = NDArray[np.float64]
U8 = NDArray[np.uint8]


@dataclass(frozen=True)
class LocalizeOptions:
    refresh_every: int = 10  # SIFT matches against the map every this many looked-at frames (2/3 s at 15 fps)
    max_features: int = 1000  # SIFT features of a refresh frame (0: the map's MapOptions.max_features)
    min_tracked: int = 80  # fewer KLT-tracked points than this: refresh with SIFT now
    min_inliers: int = 25  # fewer inliers than this: no visual pose for the frame
    max_error_px: float = 2.5
    ratio: float = 0.85
    search_radius_px: float = 30.0
    relocalize_every: int = 3  # while lost, try a global relocalization every this many frames
    recover_frames: int = 15  # after a loss, first search around the last good pose this many frames
    max_points: int = 300  # map points followed from frame to frame (spread over the image)
    near_keyframes: int = 6
    max_track_age: int = 12  # frames a KLT track may go without a descriptor match
    seed: int = 0
    # A frame that only follows KLT tracks (no new descriptor matches) refines the predicted pose instead of running
    # RANSAC when this share of its points stay within max_error_px (1: RANSAC on every frame)
    follow_fraction: float = 0.9
    klt_window: int = 15  # KLT window (px) and pyramid levels above the image
    klt_levels: int = 3
    # The front end looks at about this many frames a second (every 4th at 59.94 fps, every 2nd at 29.97); the
    # inertial smoother carries the pose across the frames between (0: every frame). Measured against 30: the
    # localization's CPU time -35 % on the HERO9 session (1.26 -> 1.36 mm, 0.118 -> 0.121 deg) and -50 % on the
    # default one (0.90 -> 1.08 mm); refreshing the SIFT matches as often in time as at 30 did not win it back.
    track_fps: float = 15.0

    def stride(self, fps: float) -> int:
        """Every how many frames of a ``fps`` video the front end looks at one (:attr:`track_fps`)."""
        return rate_stride(fps, self.track_fps)

    def at_fps(self, fps: float) -> LocalizeOptions:
        """The same options in time at another frame rate of the frames looked at: the frame counts above are tuned
        at 29.97 fps, so a 59.94 fps video looked at frame by frame (``track_fps`` 0) refreshes its SIFT matches
        every 20 frames (1/3 s) instead of every 10."""
        k = rate_stride(fps, 29.97)
        if k == 1:
            return self
        return replace(self, refresh_every=self.refresh_every * k, relocalize_every=self.relocalize_every * k,
                       recover_frames=self.recover_frames * k, max_track_age=self.max_track_age * k)


@dataclass(frozen=True)
class VisualPose:
    frame_idx: int
    T_world_cam: FloatArray | None
    n_inliers: int
    reproj_px: float
    relocalized: bool


class MapIndex:
    """Map points and, per keyframe, the descriptors of its observations, for 2D-3D matching."""

    def __init__(self, scene_map: SceneMap) -> None:
        rec = scene_map.reconstruction
        by_name = {kf.name: kf for kf in scene_map.keyframes}
        ids = sorted(rec.point3D_ids())
        index = {pid: i for i, pid in enumerate(ids)}
        self.points = np.array([rec.points3D[p].xyz for p in ids], dtype=np.float64).reshape(-1, 3)
        self.kf_desc: list[NDArray[np.float32]] = []
        self.kf_pidx: list[NDArray[np.int64]] = []
        self.kf_pose: list[FloatArray] = []
        for image in sorted(rec.images.values(), key=lambda im: im.name):
            if not image.has_pose or image.name not in by_name:
                continue
            feats: Features = by_name[image.name].feats
            rows, pidx = [], []
            for k, p2 in enumerate(image.points2D):
                if p2.has_point3D() and k < len(feats):
                    rows.append(k)
                    pidx.append(index[p2.point3D_id])
            self.kf_desc.append(feats.desc[np.array(rows, dtype=np.int64)].astype(np.float32))
            self.kf_pidx.append(np.array(pidx, dtype=np.int64))
            self.kf_pose.append(scene_map.T_world_cam[image.name])
        if not self.kf_pose:
            raise ValueError("the map has no registered keyframes")
        self.centers = np.array([T[:3, 3] for T in self.kf_pose])
        self.axes = np.array([T[:3, 2] for T in self.kf_pose])
        self.all_desc = np.concatenate(self.kf_desc)
        self.all_pidx = np.concatenate(self.kf_pidx)
        # One descriptor per map point (the mean of its observations) for relocalization
        # against the whole map: as many rows as points, not as observations.
        order = np.argsort(self.all_pidx, kind="stable")
        pid_sorted = self.all_pidx[order]
        starts = np.flatnonzero(np.r_[True, pid_sorted[1:] != pid_sorted[:-1]])
        sums = np.add.reduceat(self.all_desc[order].astype(np.float64), starts, axis=0)
        counts = np.diff(np.r_[starts, len(order)])[:, None]
        self.point_desc = (sums / counts).astype(np.float32)
        self.point_pidx = pid_sorted[starts]
        # Exact matching: FLANN's randomized trees would make relocalization non-deterministic.
        self.matcher = cv2.BFMatcher(cv2.NORM_L2)
        scale = float(np.median(np.linalg.norm(self.centers - self.centers.mean(0), axis=1))) or 1.0
        self._scale = scale

    def near(self, T_world_cam: FloatArray, k: int) -> list[int]:
        """The ``k`` keyframes that look most like a camera at ``T_world_cam`` would."""
        d = np.linalg.norm(self.centers - T_world_cam[:3, 3], axis=1) / self._scale
        a = 1.0 - self.axes @ T_world_cam[:3, 2]
        return [int(i) for i in np.argsort(d + 2.0 * a)[:k]]

    def candidates(self, keyframes: list[int] | None) -> tuple[NDArray[np.float32], NDArray[np.int64]]:
        if keyframes is None:
            return self.all_desc, self.all_pidx
        return (np.concatenate([self.kf_desc[i] for i in keyframes]),
                np.concatenate([self.kf_pidx[i] for i in keyframes]))


class _Solver:
    def __init__(self, scene_map: SceneMap, opts: LocalizeOptions) -> None:
        self.camera = colmap_camera(scene_map.intrinsics)
        self.est = pycolmap.AbsolutePoseEstimationOptions()
        self.est.ransac.max_error = opts.max_error_px
        self.est.ransac.random_seed = opts.seed
        self.est.ransac.num_threads = 1
        self.ref = pycolmap.AbsolutePoseRefinementOptions()
        self.intr = scene_map.intrinsics

    def solve(self, xy: FloatArray, X: FloatArray) -> tuple[FloatArray, NDArray[np.bool_]] | None:
        if len(xy) < 4:
            return None
        out = pycolmap.estimate_and_refine_absolute_pose(xy + 0.5, X, self.camera, self.est, self.ref)
        if out is None:
            return None
        T_cw = np.vstack([out["cam_from_world"].matrix(), [0, 0, 0, 1]])
        return se3.inv(T_cw), np.asarray(out["inlier_mask"], dtype=bool)

    def follow(self, T_pred: FloatArray, xy: FloatArray, X: FloatArray, min_inliers: int,
               min_fraction: float) -> tuple[FloatArray, NDArray[np.bool_]] | None:
        """The pose refined from the predicted ``T_pred`` (robust loss, no RANSAC), when at least ``min_inliers`` and
        ``min_fraction`` of the points reproject within ``max_error`` px; None: solve it with RANSAC instead."""
        if len(xy) < max(min_inliers, 4):
            return None
        T_cw = se3.inv(T_pred)
        start = pycolmap.Rigid3d(pycolmap.Rotation3d(T_cw[:3, :3]), T_cw[:3, 3])
        out = pycolmap.refine_absolute_pose(start, xy + 0.5, X, np.ones(len(xy), dtype=bool), self.camera, self.ref)
        if out is None:
            return None
        T = se3.inv(np.vstack([out["cam_from_world"].matrix(), [0, 0, 0, 1]]))
        inl = self.reprojection(T, xy, X) < self.est.ransac.max_error
        if inl.sum() < min_inliers or inl.mean() < min_fraction:
            return None
        return T, inl

    def reprojection(self, T_world_cam: FloatArray, xy: FloatArray, X: FloatArray) -> FloatArray:
        pc = se3.transform_points(se3.inv(T_world_cam), X)
        err = np.full(len(xy), np.inf)
        front = pc[:, 2] > 1e-6
        if front.any():
            err[front] = np.linalg.norm(self.intr.project(pc[front]) - xy[front], axis=1)
        return err


def _pick(qrows: NDArray[np.int64], cand: NDArray[np.int64], dist: FloatArray, cand_pid: NDArray[np.int64],
          ratio: float, max_dist: float) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Ratio test against the best candidate of a *different* map point; one query per point.

    ``cand`` (N,K) candidate rows (-1 = none), ``dist`` (N,K) descriptor distances."""
    dist = np.where(cand >= 0, dist, np.inf)
    order = np.argsort(dist, axis=1)
    d_sorted = np.take_along_axis(dist, order, 1)
    pid = np.where(cand >= 0, cand_pid[np.maximum(cand, 0)], -1)
    p_sorted = np.take_along_axis(pid, order, 1)
    best_pid, best_d = p_sorted[:, 0], d_sorted[:, 0]
    other = np.where(p_sorted != best_pid[:, None], d_sorted, np.inf).min(axis=1)
    ok = np.isfinite(best_d) & (best_d < max_dist) & (best_d < ratio * other)
    best: dict[int, tuple[float, int]] = {}
    for q, p, d in zip(qrows[ok], best_pid[ok], best_d[ok], strict=True):
        if p not in best or d < best[p][0]:
            best[int(p)] = (float(d), int(q))
    pts = np.array(sorted(best), dtype=np.int64)
    return np.array([best[p][1] for p in pts], dtype=np.int64), pts


MAX_DESC_DIST = 0.7 * 512  # COLMAP's max_distance on RootSIFT bytes


def _guided_match(query: Features, T_pred: FloatArray, index: MapIndex, kfs: list[int], solver: _Solver,
                  radius: float, ratio: float) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Matches between query keypoints and the map points of ``kfs`` projected near them."""
    desc, pidx = index.candidates(kfs)
    pc = se3.transform_points(se3.inv(T_pred), index.points[pidx])
    front = np.flatnonzero(pc[:, 2] > 0.01)
    if len(query) == 0 or len(front) < 2:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    uv = solver.intr.project(pc[front])
    tree = cKDTree(uv)
    k = min(8, len(front))
    _, j = tree.query(query.xy.astype(np.float64), k=k, distance_upper_bound=radius)
    j = np.asarray(j).reshape(len(query), k)
    cand = np.where(j < len(front), front[np.minimum(j, len(front) - 1)], -1)
    qd = query.desc.astype(np.float32)
    cd = desc[np.maximum(cand, 0)]
    dist = np.linalg.norm(cd - qd[:, None, :], axis=2).astype(np.float64)
    return _pick(np.arange(len(query), dtype=np.int64), cand, dist, pidx, ratio, MAX_DESC_DIST)


def _global_match(query: Features, index: MapIndex, ratio: float) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """Matches between query keypoints and every map observation (exact nearest neighbours)."""
    if len(query) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    knn = index.matcher.knnMatch(query.desc.astype(np.float32), index.point_desc, k=2)
    n = len(query)
    cand = np.full((n, 2), -1, np.int64)
    dist = np.full((n, 2), np.inf)
    for qi, ms in enumerate(knn):
        for c, m in enumerate(ms):
            cand[qi, c] = m.trainIdx
            dist[qi, c] = m.distance
    return _pick(np.arange(n, dtype=np.int64), cand, dist, index.point_pidx, ratio, MAX_DESC_DIST)


def _spread(xy: FloatArray, age: NDArray[np.int64], n: int, shape: tuple[int, ...]) -> NDArray[np.int64]:
    """At most ``n`` of the points, spread over the image (a 10x8 grid, youngest tracks first)."""
    if len(xy) <= n:
        return np.arange(len(xy))
    h, w = shape[:2]
    cell = (np.clip(xy[:, 1] * 8 // h, 0, 7) * 10 + np.clip(xy[:, 0] * 10 // w, 0, 9)).astype(np.int64)
    order = np.lexsort((age, cell))
    c = cell[order]
    first = np.r_[0, np.flatnonzero(c[1:] != c[:-1]) + 1]
    rank = np.arange(len(c)) - np.repeat(first, np.diff(np.r_[first, len(c)]))
    for cap in range(1, len(c) + 1):
        if (rank < cap).sum() >= n:
            break
    return np.sort(order[rank < cap])


def rolling_shutter_correction(intr: FisheyeIntrinsics, readout_s: float, omega_at: Callable[[int], FloatArray | None]
                               ) -> Callable[[int, FloatArray], FloatArray]:
    """``correct(frame_idx, xy)``: pixels of a rolling-shutter frame moved to where a global shutter at the frame's
    time (its middle row) would have seen them, from the camera's angular velocity during the readout.

    Row ``v`` is read at ``dt = ((v + 0.5) / H - 0.5) * readout_s`` from the frame time; its rays are turned by
    ``exp(omega * dt)`` (``omega_at(frame_idx)``: rad/s in the camera frame, None: no correction). The camera's
    translation during the readout (a few mm) is left to the smoother."""
    from scipy.spatial.transform import Rotation

    def correct(frame_idx: int, xy: FloatArray) -> FloatArray:
        omega = omega_at(frame_idx)
        if omega is None or not len(xy):
            return xy
        dt = ((xy[:, 1] + 0.5) / intr.height - 0.5) * readout_s
        rays = intr.unproject(xy)
        turned = np.einsum("nij,nj->ni", Rotation.from_rotvec(dt[:, None] * omega[None, :]).as_matrix(), rays)
        return intr.project(turned)

    return correct


def localize_frames(
    frames: Iterable[tuple[int, U8]],
    scene_map: SceneMap,
    index: MapIndex,
    extractor: SiftExtractor,
    opts: LocalizeOptions | None = None,
    progress: Callable[[int], None] | None = None,
    correct: Callable[[int, FloatArray], FloatArray] | None = None,
) -> list[VisualPose]:
    """Visual poses of ``(frame_idx, gray)`` frames in the map's world frame, one per frame.

    ``correct(frame_idx, xy)`` (e.g. :func:`rolling_shutter_correction`) maps tracked pixels to the ones the pose is
    solved from; tracking itself follows the pixels as seen."""
    opts = opts or LocalizeOptions()
    solver = _Solver(scene_map, opts)
    out: list[VisualPose] = []
    prev: U8 | None = None
    t_xy = np.zeros((0, 2))
    t_pid = np.zeros(0, np.int64)
    t_age = np.zeros(0, np.int64)
    T_prev: FloatArray | None = None
    T_prev2: FloatArray | None = None
    T_last: FloatArray | None = None
    since_refresh = 0
    since_lost = 0
    for frame_idx, gray in frames:
        # 1. Follow last frame's inlier points.
        if prev is not None and len(t_xy):
            p0 = t_xy.astype(np.float32).reshape(-1, 1, 2)
            win = (opts.klt_window, opts.klt_window)
            p1, st, _ = cv2.calcOpticalFlowPyrLK(prev, gray, p0, None, winSize=win, maxLevel=opts.klt_levels)
            pb, stb, _ = cv2.calcOpticalFlowPyrLK(gray, prev, p1, None, winSize=win, maxLevel=opts.klt_levels)
            fb = np.linalg.norm(pb.reshape(-1, 2) - t_xy, axis=1)
            ok = (st.ravel() == 1) & (stb.ravel() == 1) & (fb < 0.5)
            t_xy, t_pid, t_age = p1.reshape(-1, 2)[ok].astype(np.float64), t_pid[ok], t_age[ok] + 1
            keep = t_age <= opts.max_track_age
            t_xy, t_pid, t_age = t_xy[keep], t_pid[keep], t_age[keep]
        prev = gray
        # 2. Predicted pose: constant velocity.
        T_pred = None
        if T_prev is not None:
            T_pred = T_prev if T_prev2 is None else T_prev @ se3.inv(T_prev2) @ T_prev
        # 3. Refresh with descriptor matches when due, thin, or lost.
        since_refresh += 1
        relocalized = False
        lost_now = T_pred is None
        since_lost = since_lost + 1 if lost_now else 0
        # Shortly after a loss, search around the last good pose with a wider window.
        recent = lost_now and T_last is not None and since_lost <= opts.recover_frames
        if lost_now and not recent and since_lost > 1 and (since_lost - 1) % opts.relocalize_every != 0:
            out.append(VisualPose(int(frame_idx), None, 0, float("nan"), False))
            if progress is not None:
                progress(int(frame_idx))
            continue
        if lost_now or since_refresh >= opts.refresh_every or len(t_xy) < opts.min_tracked:
            since_refresh = 0
            relocalized = True
            feats = extractor(gray)
            guess = T_pred if T_pred is not None else (T_last if recent else None)
            if guess is not None:
                kfs = index.near(guess, opts.near_keyframes)
                radius = opts.search_radius_px * (1.0 if T_pred is not None else 3.0)
                rows, pts = _guided_match(feats, guess, index, kfs, solver, radius, opts.ratio)
            else:
                rows, pts = _global_match(feats, index, opts.ratio)
            if T_pred is None and len(rows) < opts.min_inliers:
                rows, pts = rows[:0], pts[:0]
            new_xy = feats.xy[rows].astype(np.float64)
            # Descriptor matches replace KLT tracks of the same points (no drift).
            fresh = ~np.isin(t_pid, pts)
            t_xy = np.concatenate([new_xy, t_xy[fresh]])
            t_pid = np.concatenate([pts, t_pid[fresh]])
            t_age = np.concatenate([np.zeros(len(pts), np.int64), t_age[fresh]])
        # 4. Pose.
        s_xy = correct(int(frame_idx), t_xy) if correct is not None else t_xy
        sol = None
        if len(t_xy) >= opts.min_inliers:
            if T_pred is not None and not relocalized and opts.follow_fraction < 1.0:
                sol = solver.follow(T_pred, s_xy, index.points[t_pid], opts.min_inliers, opts.follow_fraction)
            if sol is None:
                sol = solver.solve(s_xy, index.points[t_pid])
        pose = None
        n_in, rms = 0, float("nan")
        if sol is not None:
            T, inl = sol
            err = solver.reprojection(T, s_xy, index.points[t_pid])
            good = inl & (err < opts.max_error_px)
            n_in = int(good.sum())
            if n_in >= opts.min_inliers:
                pose = T
                rms = float(np.sqrt(np.mean(err[good] ** 2)))
                t_xy, t_pid, t_age = t_xy[good], t_pid[good], t_age[good]
                keep = _spread(t_xy, t_age, opts.max_points, gray.shape)
                t_xy, t_pid, t_age = t_xy[keep], t_pid[keep], t_age[keep]
        if pose is None:
            t_xy, t_pid, t_age = t_xy[:0], t_pid[:0], t_age[:0]
            T_prev = T_prev2 = None
        else:
            T_prev2, T_prev = T_prev, pose
            T_last = pose
        out.append(VisualPose(int(frame_idx), pose, n_in, rms, relocalized))
        if progress is not None:
            progress(int(frame_idx))
    return out

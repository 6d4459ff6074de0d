"""SLAM accuracy on fresh virtual sessions, against ground truth, with no alignment.

Usage::

    .venv/bin/python benchmarks/slam_accuracy.py [--seed 7] [--demos 4] [--unusable-s 0.3]
        [--unusable-kind blank] [--no-bimanual] [--root DIR] [--reuse] [--no-extend-map] [--self-calibrate]
        [--camera hero9] [--readout-ms 8.744] [--scene NAME] [--no-rolling-shutter]

Synthesizes (in ``--root``, default a temporary folder) a one-gripper ``cup_arrangement``
session at 640x480 whose demo 0 has an unusable stretch (a blank surface for 0.3 s), and a
two-gripper ``box_lift`` session; runs ingest, mapping and localization on each; prints
(issue D's "Done when"). ``--camera hero9`` records the one-gripper session with the HERO9-fidelity
camera instead (2704x2028 at 59.94 fps, rolling shutter; processed through the working-resolution
proxies as ``umi run`` does); ``--readout-ms`` overrides its readout (0: a global shutter, the twin
that isolates what the rolling shutter costs):

- TCP position / rotation error over all tracked frames (world frame, no alignment);
- frames kept (tracked + inertial) and the state counts;
- inside the unusable stretch: position error, and whether tracking is back within 1 s after it;
- bimanual: error of the relative pose between the two grippers' TCPs;
- mapping facts (keyframes, reprojection error, gravity angle).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from umi_ops.camera.fisheye import FisheyeIntrinsics
from umi_ops.ingest.registry import scan_raw_videos
from umi_ops.ingest.videos import ingest_scene
from umi_ops.sim.session import CAMERAS, SynthConfig, camera_settings, synthesize
from umi_ops.slam.evaluate import relative_pose_errors, trajectory_errors
from umi_ops.slam.stage import SlamConfig, localize_scene, map_scene


@dataclass
class SlamRun:
    scene_dir: Path
    videos: pa.Table
    map_summary: dict[str, Any]
    localization: pa.Table
    trajectories: pa.Table
    video_s: dict[str, float]  # seconds of video: mapping, demo
    seconds: dict[str, float]  # processing seconds: ingest, mapping, localization


def run_slam(cfg: SynthConfig, reuse: bool, slam: SlamConfig | None = None) -> SlamRun:
    """Synthesize (unless reused), ingest, map and localize one session; time each step."""
    scene_dir = Path(cfg.data_root) / "sessions" / cfg.scene
    if not (reuse and (scene_dir / "COPY_COMPLETE").exists()):
        t = time.perf_counter()
        synthesize(cfg)
        print(f"[{cfg.scene}] synthesized in {time.perf_counter() - t:.0f} s")
    seconds: dict[str, float] = {}
    t = time.perf_counter()
    res = ingest_scene(scene_dir, scan_raw_videos(scene_dir),
                       proxy_dir=Path(cfg.data_root) / "artifacts" / "proxies" / cfg.scene)
    seconds["ingest"] = time.perf_counter() - t
    out = Path(cfg.data_root) / "artifacts" / "bench" / cfg.scene
    t = time.perf_counter()
    m = map_scene(cfg.scene, scene_dir, res.videos, res.frames, res.imu, out / "map", config=slam,
                  work_root=Path(cfg.data_root))
    seconds["mapping"] = time.perf_counter() - t
    t = time.perf_counter()
    loc = localize_scene(cfg.scene, scene_dir, res.videos, res.frames, res.imu, m["map_summary"], out / "csv",
                         config=slam)
    seconds["localization"] = time.perf_counter() - t
    rows = res.videos.to_pylist()
    video_s = {role: sum(float(r["duration_s"] or 0) for r in rows if r["role"] == role and r["status"] == "ok")
               for role in ("mapping", "demo")}
    return SlamRun(scene_dir, res.videos, m["map_summary"].to_pylist()[0], loc["localization"], loc["trajectories"],
                   video_s, seconds)


def report(run: SlamRun) -> dict[str, float]:
    ms = run.map_summary
    print(f"map: {ms['status']} {ms['reason'] or ''} keyframes {ms['n_registered']}/{ms['n_keyframes']}, "
          f"{ms['n_points']} points, reprojection {ms['reprojection_px']:.2f} px, tag views {ms['tag_views']}, "
          f"gravity angle {ms['gravity_angle_deg']:.2f} deg" if ms["status"] == "ok" else f"map failed: {ms['reason']}")
    errors = trajectory_errors(run.scene_dir, run.videos, run.trajectories)
    names = dict(zip(run.videos.column("video_id").to_pylist(), run.videos.column("file_name").to_pylist(),
                     strict=True))
    pos_all, rot_all, stretch_err, recovered = [], [], [], []
    for e in errors:
        tracked = np.array([s == "tracked" for s in e.state])
        pos_all += list(e.pos_m[tracked])
        rot_all += list(e.rot_deg[tracked])
        gt = pq.read_table(run.scene_dir / "ground_truth" / f"{Path(names[e.video_id]).stem}.parquet")
        line = (f"  {names[e.video_id]}: {tracked.sum()}/{len(e.state)} tracked, "
                f"{e.state.count('inertial')} inertial, {e.state.count('lost')} lost; TCP "
                f"{np.mean(e.pos_m[tracked]) * 1e3:.2f} mm, {np.mean(e.rot_deg[tracked]):.3f} deg")
        if "unusable" in gt.column_names:
            u = np.array(gt.column("unusable").to_pylist(), dtype=bool)[: len(e.state)]
            if u.any():
                inside = e.pos_m[u]
                stretch_err += list(inside)
                after = np.flatnonzero(u)[-1] + 1
                back = [k for k in range(after, min(after + 31, len(e.state))) if e.state[k] == "tracked"]
                recovered.append(bool(back))
                inside_states = {s: [e.state[k] for k in np.flatnonzero(u)].count(s) for s in ("tracked", "inertial", "lost")}
                line += (f"; unusable stretch ({u.sum()} frames, states {inside_states}): error mean "
                         f"{np.nanmean(inside) * 1e3:.1f} mm, max {np.nanmax(inside) * 1e3:.1f} mm, tracking back "
                         f"{(back[0] - after) / 30:.2f} s after it" if back else "; not recovered within 1 s")
        print(line)
    states = run.trajectories.column("state").to_pylist()
    kept = (states.count("tracked") + states.count("inertial")) / max(len(states), 1)
    out = {"pos_mm": float(np.mean(pos_all) * 1e3) if pos_all else float("nan"),
           "rot_deg": float(np.mean(rot_all)) if rot_all else float("nan"), "kept": kept}
    print(f"TCP error over {len(pos_all)} tracked frames: {out['pos_mm']:.2f} mm, {out['rot_deg']:.3f} deg "
          f"(target <= 5 mm / 1.5 deg; aim 3 mm / 1 deg)")
    print(f"frames kept {100 * kept:.2f} % ({states.count('tracked')} tracked, {states.count('inertial')} inertial, "
          f"{states.count('lost')} lost; target >= 98 %)")
    if stretch_err:
        out["stretch_mm"] = float(np.nanmean(stretch_err) * 1e3)
        print(f"unusable stretches: mean error {out['stretch_mm']:.1f} mm (target <= 20 mm), recovered "
              f"{sum(recovered)}/{len(recovered)}")
    rows = run.videos.to_pylist()
    pairs: dict[str, list[str]] = {}
    for r in rows:
        if r["role"] == "demo" and r["pair_id"] and r["status"] == "ok":
            pairs.setdefault(r["pair_id"], []).append(r["video_id"])
    pp = [(v[0], v[1]) for v in pairs.values() if len(v) == 2]
    if pp:
        rel = relative_pose_errors(run.scene_dir, run.videos, run.trajectories, pp)
        for a, b, pe, re in rel:
            print(f"  relative pose {names[a]} - {names[b]}: {pe * 1e3:.2f} mm, {re:.3f} deg")
        if rel:
            out["rel_mm"] = float(np.mean([r[2] for r in rel]) * 1e3)
            out["rel_deg"] = float(np.mean([r[3] for r in rel]))
            print(f"bimanual relative pose: {out['rel_mm']:.2f} mm, {out['rel_deg']:.3f} deg (target <= 8 mm / 1 deg)")
    return out


def self_calibrated_intrinsics(root: Path, seed: int) -> FisheyeIntrinsics:
    """Record a virtual ChArUco calibration video of the session's lens and calibrate from it."""
    from umi_ops.camera.calibrate import calibrate_input
    from umi_ops.sim.calibration_video import CalibrationVideoConfig, record_calibration_video

    cfg = CalibrationVideoConfig(seed=seed)
    video = root / "calibration" / "calibration.MP4"
    video.parent.mkdir(parents=True, exist_ok=True)
    if not video.exists():
        record_calibration_video(video, cfg)
    calibrate_input(video, cfg.board, root / "calibration" / "out")
    return FisheyeIntrinsics.load(root / "calibration" / "out" / "camera_intrinsics.json")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--demos", type=int, default=4)
    ap.add_argument("--unusable-s", type=float, default=0.3)
    ap.add_argument("--unusable-kind", default="blank", choices=["blank", "blur"])
    ap.add_argument("--no-bimanual", action="store_true")
    ap.add_argument("--root", type=Path, default=None)
    ap.add_argument("--reuse", action="store_true", help="reuse sessions already synthesized in --root")
    ap.add_argument("--no-extend-map", action="store_true",
                    help="map from the mapping video alone (default: demo keyframes extend the map)")
    ap.add_argument("--camera", default="default", choices=sorted(CAMERAS),
                    help="virtual camera of the one-gripper session (hero9: 2.7K, 59.94 fps, rolling shutter)")
    ap.add_argument("--readout-ms", type=float, default=None, help="override the camera's rolling-shutter readout")
    ap.add_argument("--no-rolling-shutter", action="store_true",
                    help="track with the global-shutter model (no per-row keypoint correction) to see what it costs")
    ap.add_argument("--scene", default=None, help="scene name of the one-gripper session (default bench_cup_s<seed>)")
    ap.add_argument("--self-calibrate", action="store_true",
                    help="also run with intrinsics from `umi calibrate-camera` on a virtual calibration video")
    args = ap.parse_args()
    slam = SlamConfig(extend_map_with_demos=not args.no_extend_map, rolling_shutter=not args.no_rolling_shutter)
    root = args.root or Path(tempfile.mkdtemp(prefix="umi_slam_bench_"))
    print(f"data root {root}")
    camera = camera_settings(args.camera)
    if args.readout_ms is not None:
        camera["readout_s"] = args.readout_ms / 1e3
    single = SynthConfig(**camera, task="cup_arrangement", scene=args.scene or f"bench_cup_s{args.seed}",
                         demos=args.demos, seed=args.seed,
                         data_root=root, unusable_s=args.unusable_s, unusable_kind=args.unusable_kind,
                         unusable_demos=(0,) if args.unusable_s > 0 and args.demos else None)
    print(f"== one gripper, {single.task}, seed {args.seed}, {args.demos} demos "
          f"(demo 0 with a {args.unusable_s} s {args.unusable_kind} stretch), camera {args.camera}: "
          f"{single.width}x{single.height} @ {float(single.fps):.2f} fps, readout {single.readout_s * 1e3:.3f} ms")
    base = report(run_slam(single, args.reuse, slam))
    if args.self_calibrate:
        intr = self_calibrated_intrinsics(root, args.seed)
        print(f"== the same session with self-calibrated intrinsics (fx {intr.fx:.2f}, cx {intr.cx:.2f}, cy {intr.cy:.2f})")
        cal = report(run_slam(single, True, replace(slam, intrinsics=intr)))
        print(f"self-calibrated minus true intrinsics: {cal['pos_mm'] - base['pos_mm']:+.2f} mm, "
              f"{cal['rot_deg'] - base['rot_deg']:+.3f} deg (issue J: within 1 mm)")
    if not args.no_bimanual:
        bi = SynthConfig(task="box_lift", scene=f"bench_box_s{args.seed}", demos=max(1, args.demos // 2),
                         seed=args.seed, grippers=2, data_root=root)
        print(f"== two grippers, {bi.task}, seed {args.seed}, {bi.demos} demos")
        report(run_slam(bi, args.reuse, slam))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

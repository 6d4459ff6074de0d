"""Asset checks: what a person would look at first when a scene's ingest looks wrong.

Each check is declared on its asset (``check_specs``) and evaluated in the asset's own step, on the tables it has
just made: a check costs no process of its own (about a second each under ``umi run``'s multiprocess executor, the
last one on the scene's critical path). The UI shows them as usual, one result per scene; to run a check again,
materialize its asset again.
"""

import inspect
from collections.abc import Callable, Iterator
from typing import Any

import pyarrow as pa
from dagster import AssetCheckResult, AssetCheckSeverity, AssetCheckSpec

MAX_MAP_REPROJECTION_PX = 1.5
MAX_GRAVITY_ANGLE_DEG = 3.0
MIN_KEPT_FRACTION = 0.98

Outcome = tuple[bool, AssetCheckSeverity, dict[str, Any]]


def _result(name: str, asset: str, scene: str, outcome: Outcome) -> AssetCheckResult:
    """The check's result, saying which scene it ran on (in the metadata and the description)."""
    passed, severity, metadata = outcome
    return AssetCheckResult(check_name=name, asset_key=asset, passed=passed, severity=severity,
                            metadata={"scene": scene, **metadata},
                            description=f"scene {scene}: {'passed' if passed else 'FAILED'}")


def raw_videos_readable(raw_videos: pa.Table) -> Outcome:
    bad = [r for r in raw_videos.to_pylist() if r["error"]]
    return not bad, AssetCheckSeverity.WARN, {"unreadable": len(bad), "first": bad[0]["error"] if bad else ""}


def videos_accounted_for(raw_videos: pa.Table, video_timestamps: dict[str, pa.Table]) -> Outcome:
    v = video_timestamps["videos"]
    ids = v.column("video_id").to_pylist()
    missing_reason = [r["file_name"] for r in v.to_pylist() if r["status"] != "ok" and not r["error"]]
    passed = v.num_rows == raw_videos.num_rows and len(set(ids)) == len(ids) and not missing_reason
    return passed, AssetCheckSeverity.ERROR, {
        "raw_files": raw_videos.num_rows, "video_rows": v.num_rows, "without_reason": ", ".join(missing_reason)}


def scene_is_usable(video_timestamps: dict[str, pa.Table]) -> Outcome:
    rows = [r for r in video_timestamps["videos"].to_pylist() if r["status"] == "ok"]
    mapping = [r for r in rows if r["role"] == "mapping"]
    no_frames = [r["file_name"] for r in rows if not r["n_frames"]]
    problems = []
    if not mapping:
        problems.append("no mapping video: the scene cannot be mapped")
    if no_frames:
        problems.append(f"videos without frames: {', '.join(no_frames)}")
    return not problems, AssetCheckSeverity.ERROR, {
        "problems": "; ".join(problems) or "none", "ok_videos": len(rows), "mapping_videos": len(mapping)}


def map_reprojection_error(scene_map: dict[str, pa.Table]) -> Outcome:
    s = scene_map["map_summary"].to_pylist()[0]
    err = s["reprojection_px"]
    passed = s["status"] == "ok" and err is not None and err <= MAX_MAP_REPROJECTION_PX
    return passed, AssetCheckSeverity.ERROR, {
        "status": s["status"], "reason": s["reason"] or "", "reprojection_px": float(err or -1)}


def map_gravity_angle(scene_map: dict[str, pa.Table]) -> Outcome:
    angle = scene_map["map_summary"].to_pylist()[0]["gravity_angle_deg"]
    return angle is not None and angle <= MAX_GRAVITY_ANGLE_DEG, AssetCheckSeverity.WARN, {
        "gravity_angle_deg": float(angle if angle is not None else -1),
        "note": "no still keyframe to measure gravity" if angle is None else ""}


def frames_kept(localized_trajectories: dict[str, pa.Table]) -> Outcome:
    states = localized_trajectories["trajectories"].column("state").to_pylist()
    kept = (states.count("tracked") + states.count("inertial")) / max(len(states), 1)
    worst = sorted(localized_trajectories["localization"].to_pylist(), key=lambda r: r["kept_fraction"])[:1]
    return bool(states) and kept >= MIN_KEPT_FRACTION, AssetCheckSeverity.WARN, {
        "kept_fraction": kept, "frames": len(states),
        "worst_video": f"{worst[0]['file_name']}: {worst[0]['kept_fraction']:.1%}" if worst else ""}


def demos_accounted_for(video_timestamps: dict[str, pa.Table], filtered_episodes: dict[str, pa.Table]) -> Outcome:
    demos = {r["video_id"] for r in video_timestamps["videos"].to_pylist() if r["role"] == "demo"}
    eps = filtered_episodes["episodes"].to_pylist()
    seen = {v for e in eps for v in e["video_ids"].split(",")}
    silent = [e["episode_id"] for e in eps if not e["valid"] and not e["reject_reason"]]
    missing = sorted(demos - seen)
    return not missing and not silent, AssetCheckSeverity.ERROR, {
        "demos": len(demos), "valid_episodes": sum(e["valid"] for e in eps),
        "missing_demos": ", ".join(missing), "rejected_without_reason": ", ".join(silent)}


#: per asset: (check name, what it checks (the UI's description), the function that evaluates it). A function's
#: parameters are named after the assets whose values it reads: the asset's own output and its inputs.
CHECKS: dict[str, list[tuple[str, str, Callable[..., Outcome]]]] = {
    "raw_videos": [("raw_videos_readable", "Every raw file could be read (hashes computed).", raw_videos_readable)],
    "video_timestamps": [
        ("videos_accounted_for", "One row per raw file, unique video ids, a reason on every failure.",
         videos_accounted_for),
        ("scene_is_usable", "The scene has a mapping video and every ok video has frames.", scene_is_usable),
    ],
    "scene_map": [
        ("map_reprojection_error", f"The map was built; mean reprojection error <= {MAX_MAP_REPROJECTION_PX} px.",
         map_reprojection_error),
        ("map_gravity_angle", f"The table tag's z and measured gravity agree within {MAX_GRAVITY_ANGLE_DEG} deg.",
         map_gravity_angle),
    ],
    "localized_trajectories": [
        ("frames_kept", f"At least {MIN_KEPT_FRACTION:.0%} of demo frames are tracked or bridged by the IMU.",
         frames_kept)],
    "filtered_episodes": [
        ("demos_accounted_for", ("Every demo video appears in an episode row (valid, or with its reject reason); "
                                 "every rejected row states a reason."), demos_accounted_for)],
}


def specs(asset: str) -> list[AssetCheckSpec]:
    """The check specs of ``asset`` (its decorator's ``check_specs``)."""
    return [AssetCheckSpec(name, asset=asset, description=text) for name, text, _ in CHECKS[asset]]


def results(asset: str, scene: str, **values: Any) -> Iterator[AssetCheckResult]:
    """The results of ``asset``'s checks on ``scene``; ``values``: the asset's output under its own name and
    the inputs the checks read, under theirs."""
    for name, _, fn in CHECKS[asset]:
        args = {p: values[p] for p in inspect.signature(fn).parameters}
        yield _result(name, asset, scene, fn(**args))

"""``umi doctor SCENE``: every problem the pipeline found in one scene, with its reason and what to do.

Reads the catalog only (the tables are where bad input shows up, docs/DESIGN.md section 5): files that
could not be used, the gripper calibration, the map, the localization, rejected episodes and the
robots that cannot follow an episode. Nothing is changed.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import duckdb

__all__ = ["Problem", "diagnose"]


@dataclass(frozen=True)
class Problem:
    stage: str  # videos | gripper_calibration | map | localization | episodes | feasibility | catalog
    subject: str  # a file, a gripper, an episode
    reason: str
    remedy: str


_VIDEO_REMEDY = {
    "error": "copy the file off the camera again (unreadable, truncated or without GoPro telemetry); "
             "if it is not a GoPro recording, move it out of raw_videos/",
    "duplicate": "the same bytes are in the scene twice: delete one copy",
    "rejected": "record (or copy) the matching video of the other gripper's camera, or move this one out",
}
_TABLE_TAG_REMEDY = ("the table shows another tag than the config's table tag: print and lay down the configured "
                     "one (TagConfig.table_tag_id, DICT_4X4_50, 16 cm), or configure the id you used")
_UNKNOWN_GRIPPER_REMEDY = ("add this gripper's finger tags to the tag config (TagConfig.finger_tag_ids), or give its "
                           "videos a gripper_id in manifest.yaml")
_EPISODE_REMEDY = {
    "video_rejected": "fix the video first (see its row above)",
    "no_usable_frames": "the demo was never localized: check the map and the mapping video; keep the lens "
                        "uncovered and the scene in view",
    "no_overlap": "the two grippers' usable stretches do not overlap: record both cameras together",
    "not_synchronized": "the cameras' clocks differ by more than 1/60 s: sync them (GoPro Labs QR code)",
    "dropped_stretch": "tracking or the finger tags were lost there: move more slowly, keep the lens clear and "
                       "the fingers' tags visible",
    "too_short": "a piece under the minimum length; nothing to do unless many demos are cut this short",
}


def _rows(con: duckdb.DuckDBPyConnection, view: str, where: str, scene: str, order: str) -> list[dict[str, object]]:
    """Rows of ``view`` for ``scene`` as dicts (``SELECT *``: older artifacts may lack newer columns)."""
    if not con.execute("SELECT count(*) FROM duckdb_views() WHERE view_name = ?", [view]).fetchone()[0]:  # type: ignore[index]
        return []
    cur = con.execute(f"SELECT * FROM {view} WHERE scene = ? {where} ORDER BY {order}", [scene])
    cols = [d[0] for d in cur.description or []]
    return [dict(zip(cols, r, strict=True)) for r in cur.fetchall()]


def diagnose(root: Path, scene: str) -> list[Problem]:
    """The problems of ``scene`` in the catalog under ``root`` (empty: nothing found)."""
    path = Path(root) / "catalog.duckdb"
    if not path.exists():
        return [Problem("catalog", str(path), "no catalog yet", f"run `umi run {scene}`")]
    con = duckdb.connect(str(path), read_only=True)
    try:
        videos = _rows(con, "videos", "", scene, "file_name")
        if not videos:
            return [Problem("catalog", scene, "the scene is not in the catalog",
                            f"check the folder name under sessions/, then `umi run {scene}`")]
        out = [Problem("videos", str(v["file_name"]), str(v["error"] or v["status"]),
                       _VIDEO_REMEDY.get(str(v["status"]), "see the reason")) for v in videos
               if v["status"] not in ("ok", "chapter")]  # a chapter row is part of its recording's row
        roles = {v["role"] for v in videos if v["status"] == "ok"}
        for role, what in (("mapping", "a mapping video (a slow scan of the table with the table tag in view)"),
                           ("gripper_calibration", "a gripper calibration video (fingers fully closed and opened)"),
                           ("demo", "demonstrations")):
            if role not in roles:
                out.append(Problem("videos", scene, f"no usable {role} video", f"record {what}"))
        for v in videos:
            if v["status"] == "ok" and v["gripper_id"] is None and "gripper unknown: tags" in str(v["role_reason"]):
                why = next(p for p in str(v["role_reason"]).split("; ") if p.startswith("gripper unknown"))
                out.append(Problem("videos", str(v["file_name"]), why, _UNKNOWN_GRIPPER_REMEDY))
        for g in _rows(con, "gripper_calibrations", "AND status <> 'ok'", scene, "gripper_id"):
            out.append(Problem("gripper_calibration", f"gripper {g['gripper_id']}", str(g["reason"]),
                               "record a calibration video: close the fingers fully, then open them fully, "
                               "a few times, finger tags in view"))
        for m in _rows(con, "scene_maps", "AND status <> 'ok'", scene, "scene"):
            remedy = (_TABLE_TAG_REMEDY if "another id than the config's" in str(m["reason"]) else
                      "record a mapping video: move slowly around the table, the table tag in view from several sides")
            out.append(Problem("map", scene, str(m["reason"]), remedy))
        locs = _rows(con, "localization", "", scene, "file_name")
        no_map = [str(loc["file_name"]) for loc in locs if str(loc["reason"]).startswith("the scene has no map")]
        if no_map:
            out.append(Problem("localization", ", ".join(no_map), "not localized: the scene has no map",
                               "fix the map first (see [map] above), then `umi run` the scene again"))
        for loc in locs:
            kept = float(loc["kept_fraction"])  # type: ignore[arg-type]
            if str(loc["file_name"]) in no_map:
                continue
            if loc["status"] != "ok":
                out.append(Problem("localization", str(loc["file_name"]), str(loc["reason"]),
                                   "fix the map first, or re-record this demo"))
            elif kept < 0.99:
                out.append(Problem("localization", str(loc["file_name"]), f"only {kept:.1%} of its frames tracked "
                                   "or bridged by the IMU", "see its rejected episode pieces below"))
        for e in _rows(con, "episodes", "AND NOT valid", scene, "episode_id"):
            reason = str(e["reject_reason"])
            remedy = _EPISODE_REMEDY.get(str(e.get("reject_kind")), "see the reason")
            if "no gripper width known" in reason:
                remedy = (_UNKNOWN_GRIPPER_REMEDY if "gripper unknown" in reason else
                          "the gripper has no calibration: see its row above")
            elif "the scene has no map" in reason:
                remedy = "fix the map first (see [map] above)"
            out.append(Problem("episodes", str(e["episode_id"]), reason, remedy))
        for f in _rows(con, "feasibility", "AND NOT feasible", scene, "episode_id, robot, robot_idx"):
            robot = f["robot"]
            out.append(Problem("feasibility", f"{f['episode_id']} ({robot})", str(f["reason"]),
                               f"place the {robot} elsewhere (sessions/{scene}/robots.yaml), run it slower "
                               f"(speed), or leave this episode out of its dataset (--where feasible_{robot})"))
        return out
    finally:
        con.close()

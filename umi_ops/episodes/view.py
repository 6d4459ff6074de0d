"""``umi view EPISODE_ID``: one episode as a self-contained HTML page a person opens in any browser.

The page holds, with nothing fetched from the network (plotly.js and the frames are inline):

- the episode's wrist fisheye frames at its step rate, with a slider and a play button (one row per gripper);
- the TCP path in 3D in the scene map's world frame (metres, z up, the table tag at the origin), with the
  map's points and the table tag's outline, and a marker at the slider's step;
- the gripper width over time, with a cursor at the slider's step;
- the verdict: valid or the reject reason, and the kinematic feasibility per robot with its reason.

A rejected episode without steps (lost tracking, no map) still gets its page: the verdict and reasons.
"""

from __future__ import annotations

import base64
import html
import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from umi_ops.artifacts import write_text_atomic
from umi_ops.catalog import query
from umi_ops.ingest.proxy import work_step

__all__ = ["EpisodeView", "episode_view", "load_episode"]

#: Width (px) of the frames embedded in the page; their height keeps the video's aspect.
FRAME_WIDTH_PX = 320
#: At most this many map points are drawn (an even subsample).
MAX_MAP_POINTS = 4000


@dataclass
class EpisodeView:
    episode: dict[str, Any]  # the episodes row
    steps: list[dict[str, Any]]  # the steps rows, ordered by robot then step
    videos: dict[str, str]  # video_id -> file path
    map_points: np.ndarray  # (N, 3) map points in the world frame
    table_tag_size: float
    video_steps: dict[str, int] = field(default_factory=dict)  # video_id -> videos.work_step of its file (1)


def _sql_str(s: str) -> str:
    return "'" + s.replace("'", "''") + "'"


def _rows(root: Path, sql: str) -> list[dict[str, Any]]:
    cols, rows = query(root, sql)
    return [dict(zip(cols, r, strict=True)) for r in rows]


def load_episode(root: Path, episode_id: str) -> EpisodeView:
    """What the page shows of ``episode_id``, read from the catalog; a missing episode is a ValueError that
    names a few existing ones."""
    from umi_ops.config import TagConfig

    eps = _rows(root, f"SELECT * FROM episodes WHERE episode_id = {_sql_str(episode_id)}")
    if not eps:
        some = [r["episode_id"] for r in _rows(root, "SELECT episode_id FROM episodes ORDER BY episode_id LIMIT 5")]
        raise ValueError(f"no episode {episode_id!r} in {Path(root) / 'catalog.duckdb'}; episodes are named like "
                         f"{', '.join(some) or '(none: run `umi run SCENE` first)'}")
    ep = eps[0]
    steps = _rows(root, "SELECT * FROM steps WHERE episode_id = " + _sql_str(episode_id)
                  + " ORDER BY robot_idx, step_idx")
    ids = sorted({s["video_id"] for s in steps} | set(str(ep["video_ids"] or "").split(",")) - {""})
    videos, video_steps = {}, {}
    if ids:
        in_list = ", ".join(_sql_str(i) for i in ids)
        found = _rows(root, f"SELECT * FROM videos WHERE scene = {_sql_str(ep['scene'])} AND video_id IN ({in_list})")
        videos = {r["video_id"]: r.get("work_path") or r["path"] for r in found}
        video_steps = {r["video_id"]: work_step(r) for r in found}
    return EpisodeView(ep, steps, videos, _map_points(root, str(ep["scene"])), TagConfig().table_tag_size,
                       video_steps)


def _map_points(root: Path, scene: str) -> np.ndarray:
    from umi_ops.slam.mapping import load_map

    try:
        ms = _rows(root, f"SELECT status, map_dir FROM scene_maps WHERE scene = {_sql_str(scene)}")
    except Exception:  # noqa: BLE001 - a catalog without maps: draw the path alone
        return np.zeros((0, 3))
    if not ms or ms[0]["status"] != "ok" or not ms[0]["map_dir"]:
        return np.zeros((0, 3))
    try:
        pts = load_map(Path(str(ms[0]["map_dir"]))).points_xyz()
    except (FileNotFoundError, ValueError):
        return np.zeros((0, 3))
    if len(pts) > MAX_MAP_POINTS:
        pts = pts[np.linspace(0, len(pts) - 1, MAX_MAP_POINTS).astype(int)]
    return np.asarray(pts, dtype=float)


def _frames(path: Path, wanted: list[int], width: int) -> dict[int, str]:
    """JPEG data URIs of the frames ``wanted`` (decode order indices) of the video at ``path``."""
    import av
    from PIL import Image

    want = set(wanted)
    out: dict[int, str] = {}
    if not want:
        return out
    last = max(want)
    with av.open(str(path)) as container:
        for k, frame in enumerate(container.decode(video=0)):
            if k > last:
                break
            if k not in want:
                continue
            im = frame.to_image()
            h = max(1, round(im.height * width / im.width))
            buf = io.BytesIO()
            im.resize((width, h), Image.Resampling.BILINEAR).save(buf, format="JPEG", quality=80)
            out[k] = "data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode("ascii")
    return out


def _verdict(ep: dict[str, Any]) -> list[tuple[str, str]]:
    lines = [("verdict", "valid" if ep["valid"] else f"rejected ({ep['reject_kind']}): {ep['reject_reason']}")]
    for robot in sorted(k[len("feasible_"):] for k in ep if k.startswith("feasible_")):
        ok = ep[f"feasible_{robot}"]
        why = ep.get(f"infeasible_reason_{robot}")
        lines.append((f"feasible on {robot}", "not checked" if ok is None else "yes" if ok else f"no: {why}"))
    return lines


#: Map points farther than this (m) from the box around the TCP path and the table tag are not drawn: the room's
#: walls, metres away, would shrink the path to a dot.
MAP_MARGIN_M = 0.25


def _near_path(v: EpisodeView) -> np.ndarray:
    if not len(v.map_points) or not v.steps:
        return v.map_points
    xyz = np.array([[s["tcp_x"], s["tcp_y"], s["tcp_z"]] for s in v.steps] + [[0.0, 0.0, 0.0]])
    lo, hi = xyz.min(axis=0) - MAP_MARGIN_M, xyz.max(axis=0) + MAP_MARGIN_M
    keep = np.all((v.map_points >= lo) & (v.map_points <= hi), axis=1)
    return v.map_points[keep]


def _figures(v: EpisodeView) -> tuple[Any, Any]:
    import plotly.graph_objects as go

    fig3d = go.Figure()
    p = _near_path(v)
    if len(p):
        fig3d.add_trace(go.Scatter3d(x=p[:, 0], y=p[:, 1], z=p[:, 2], mode="markers", name="map points",
                                     marker={"size": 1.5, "color": "#9a9a9a"}, hoverinfo="skip"))
    h = v.table_tag_size / 2
    fig3d.add_trace(go.Scatter3d(x=[-h, h, h, -h, -h], y=[-h, -h, h, h, -h], z=[0] * 5, mode="lines",
                                 name="table tag", line={"color": "black", "width": 5}))
    robots = sorted({s["robot_idx"] for s in v.steps})
    fig_w = go.Figure()
    for r in robots:
        st = [s for s in v.steps if s["robot_idx"] == r]
        t = [(s["t_ns"] - st[0]["t_ns"]) * 1e-9 for s in st]
        fig3d.add_trace(go.Scatter3d(
            x=[s["tcp_x"] for s in st], y=[s["tcp_y"] for s in st], z=[s["tcp_z"] for s in st],
            mode="lines+markers", name=f"TCP gripper {r}",
            marker={"size": 2.5, "color": t, "colorscale": "Viridis"}, line={"width": 3, "color": "#2a6fdb"},
            text=[f"step {s['step_idx']}, {tt:.1f} s, width {1000 * s['gripper_width']:.0f} mm"
                  for s, tt in zip(st, t, strict=True)], hoverinfo="text"))
        fig_w.add_trace(go.Scatter(x=t, y=[1000 * s["gripper_width"] for s in st], mode="lines+markers",
                                   name=f"gripper {r}", marker={"size": 4}))
    for r in robots:  # the current-step markers, last so the page's script finds them by index
        s0 = next(s for s in v.steps if s["robot_idx"] == r)
        fig3d.add_trace(go.Scatter3d(x=[s0["tcp_x"]], y=[s0["tcp_y"]], z=[s0["tcp_z"]], mode="markers",
                                     name=f"now, gripper {r}", marker={"size": 7, "color": "red"}))
    fig3d.update_layout(margin={"l": 0, "r": 0, "t": 30, "b": 0}, height=520,
                        title="TCP path in the scene map (m; table tag at the origin, z up)",
                        scene={"aspectmode": "data", "xaxis_title": "x", "yaxis_title": "y", "zaxis_title": "z"},
                        legend={"orientation": "h"})
    fig_w.update_layout(margin={"l": 50, "r": 10, "t": 30, "b": 40}, height=260, title="gripper width",
                        xaxis_title="time in the episode (s)", yaxis_title="width (mm)",
                        shapes=[{"type": "line", "xref": "x", "yref": "paper", "x0": 0, "x1": 0, "y0": 0, "y1": 1,
                                 "line": {"color": "red", "width": 2}}])
    return fig3d, fig_w


def render_html(v: EpisodeView, frame_width: int = FRAME_WIDTH_PX) -> str:
    """The page of :func:`episode_view` as a string."""
    ep = v.episode
    robots = sorted({s["robot_idx"] for s in v.steps})
    frames: dict[int, list[str | None]] = {}
    times: list[float] = []
    for r in robots:
        st = [s for s in v.steps if s["robot_idx"] == r]
        if not times:
            times = [(s["t_ns"] - st[0]["t_ns"]) * 1e-9 for s in st]
        uris: list[str | None] = [None] * len(st)
        by_video: dict[str, list[int]] = {}
        for i, s in enumerate(st):
            by_video.setdefault(s["video_id"], []).append(i)
        for vid, idx in by_video.items():
            path = v.videos.get(vid)
            if path is None or not Path(path).exists():
                continue
            step = v.video_steps.get(vid, 1)  # the file holds every step-th frame of the recording
            in_file = {i: round(int(st[i]["frame_idx"]) / step) for i in idx}
            got = _frames(Path(path), list(in_file.values()), frame_width)
            for i in idx:
                uris[i] = got.get(in_file[i])
        frames[r] = uris
    facts = [("scene", str(ep["scene"])), ("videos", str(ep["video_ids"])),
             ("duration", f"{float(ep['duration_s'] or 0):.1f} s, {ep['n_steps']} steps"), *_verdict(ep)]
    rows = "".join(f"<tr><th>{html.escape(k)}</th><td>{html.escape(str(val))}</td></tr>" for k, val in facts)
    colour = "#1d7d32" if ep["valid"] else "#b3261e"
    head = (f"<h1>{html.escape(str(ep['episode_id']))} <span style='color:{colour}'>"
            f"{'valid' if ep['valid'] else 'rejected'}</span></h1><table class='facts'>{rows}</table>")
    if not v.steps:
        body = head + "<p>No steps: this episode has no tracked frames to show.</p>"
        return _page(str(ep["episode_id"]), body, "")
    fig3d, fig_w = _figures(v)
    plots = (fig3d.to_html(full_html=False, include_plotlyjs=True, div_id="path3d")
             + fig_w.to_html(full_html=False, include_plotlyjs=False, div_id="width"))
    imgs = "".join(f"<figure><img id='frame{r}' alt='wrist camera, gripper {r}' width='{frame_width}'>"
                   f"<figcaption>wrist camera, gripper {r}</figcaption></figure>" for r in robots)
    body = (head + "<div class='row'><div class='frames'>" + imgs
            + "<div><button id='play'>play</button> <input id='step' type='range' min='0' "
            + f"max='{len(times) - 1}' value='0' style='width:{frame_width}px'> <span id='now'></span></div></div>"
            + "<div class='plots'>" + plots + "</div></div>")
    n_traces = len(fig3d.data)
    data = {"frames": {str(r): frames[r] for r in robots}, "times": times, "robots": robots,
            "xyz": {str(r): [[s["tcp_x"], s["tcp_y"], s["tcp_z"]] for s in v.steps if s["robot_idx"] == r]
                    for r in robots},
            "width": {str(r): [s["gripper_width"] for s in v.steps if s["robot_idx"] == r] for r in robots},
            "marker0": n_traces - len(robots)}
    return _page(str(ep["episode_id"]), body, _SCRIPT.replace("__DATA__", json.dumps(data)))


_SCRIPT = """
const D = __DATA__;
const slider = document.getElementById('step'), now = document.getElementById('now');
function show(i) {
  D.robots.forEach((r, j) => {
    const img = document.getElementById('frame' + r), src = D.frames[String(r)][i];
    if (src) img.src = src;
    const p = D.xyz[String(r)][Math.min(i, D.xyz[String(r)].length - 1)];
    Plotly.restyle('path3d', {x: [[p[0]]], y: [[p[1]]], z: [[p[2]]]}, [D.marker0 + j]);
  });
  const t = D.times[i];
  Plotly.relayout('width', {'shapes[0].x0': t, 'shapes[0].x1': t});
  const w = D.robots.map(r => (1000 * D.width[String(r)][i]).toFixed(0) + ' mm').join(', ');
  now.textContent = 'step ' + i + ', ' + t.toFixed(1) + ' s, width ' + w;
}
slider.addEventListener('input', () => show(+slider.value));
let timer = null;
document.getElementById('play').addEventListener('click', (e) => {
  if (timer) { clearInterval(timer); timer = null; e.target.textContent = 'play'; return; }
  e.target.textContent = 'pause';
  const dt = D.times.length > 1 ? 1000 * (D.times[D.times.length - 1] - D.times[0]) / (D.times.length - 1) : 100;
  timer = setInterval(() => {
    slider.value = (+slider.value + 1) % D.times.length; show(+slider.value);
  }, dt);
});
window.addEventListener('load', () => show(0));
"""


def _page(title: str, body: str, script: str) -> str:
    return ("<!DOCTYPE html><html><head><meta charset='utf-8'><title>" + html.escape(title) + "</title><style>"
            "body{font-family:sans-serif;margin:16px;color:#222}h1{font-size:20px;margin:0 0 8px}"
            ".facts th{text-align:left;padding-right:12px;color:#555;font-weight:normal}.facts{margin-bottom:12px}"
            ".row{display:flex;gap:16px;align-items:flex-start}.frames figure{margin:0 0 8px}"
            "figcaption{font-size:12px;color:#555}.plots{flex:1;min-width:480px}"
            "</style></head><body>" + body + "<script>" + script + "</script></body></html>")


def episode_view(root: Path, episode_id: str, out: Path | None = None, frame_width: int = FRAME_WIDTH_PX) -> Path:
    """Write the page of ``episode_id`` (default ``$UMI_DATA/artifacts/views/<episode_id>.html``, atomically)
    and return its path."""
    v = load_episode(Path(root), episode_id)
    safe = "".join(c if c.isalnum() or c in "-_." else "_" for c in episode_id)
    path = Path(out) if out is not None else Path(root) / "artifacts" / "views" / f"{safe}.html"
    return write_text_atomic(path, render_html(v, frame_width))

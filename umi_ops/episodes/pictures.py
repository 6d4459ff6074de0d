"""A picture of a scene's episodes: where each demo was cut and why, and where robots cannot follow.

Left: one row per demonstration over time: valid episodes (green: every robot model can follow
it; amber: some cannot), dropped stretches and rejected pieces (red), with the reasons' first
words. Right: top view (world x-y) of every valid episode's TCP path, the robot bases used, and
the first step each robot could not follow (crosses).
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from umi_ops.artifacts import write_with_atomic

__all__ = ["episodes_picture"]


def _short(text: str | None, n: int = 48) -> str:
    text = text or ""
    return text if len(text) <= n else text[: n - 1] + "…"


def episodes_picture(scene: str, tables: dict[str, pa.Table], trajectories: pa.Table, path: Path) -> Path:
    """Write the PNG described in the module docstring to ``path`` (atomically); returns ``path``."""
    eps = tables["episodes"].to_pylist()
    steps = tables["steps"]
    feas = tables["feasibility"].to_pylist()
    robots = sorted({f["robot"] for f in feas})
    demos = sorted({e["video_ids"] for e in eps})
    t0 = {}
    for vid in {v for d in demos for v in d.split(",")}:
        t = trajectories.filter(pc.field("video_id") == vid).column("t_ns")
        t0[vid] = int(pc.min(t).as_py()) if len(t) else 0
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(15, max(4.0, 0.55 * len(demos) + 2)),
                                  gridspec_kw={"width_ratios": [1.4, 1]})
    for row, d in enumerate(demos):
        base = t0.get(d.split(",")[0], 0)
        for e in (e for e in eps if e["video_ids"] == d):
            if e["start_t_ns"] is None:
                ax.text(0, row, "  rejected: " + _short(e["reject_reason"], 90), va="center", fontsize=7, color="tab:red")
                continue
            a, b = (e["start_t_ns"] - base) * 1e-9, (e["end_t_ns"] - base) * 1e-9
            ok_all = e["valid"] and all(e.get(f"feasible_{r}") for r in robots)
            color = "tab:green" if ok_all else ("orange" if e["valid"] else "tab:red")
            ax.barh(row, max(b - a, 0.05), left=a, height=0.6, color=color, alpha=0.8)
            if not e["valid"]:
                ax.text(a, row + 0.38, _short(e["reject_reason"].split(":", 1)[-1] if e["reject_reason"] else ""),
                        fontsize=6, color="tab:red")
            elif not ok_all:
                bad = [r for r in robots if e.get(f"feasible_{r}") is False]
                ax.text(a, row + 0.38, "not for " + ", ".join(bad), fontsize=6, color="darkorange")
    ax.set_yticks(range(len(demos)), [d.replace(f"{scene}/", "") for d in demos], fontsize=7)
    ax.set_xlabel("time since the video's first frame (s)")
    ax.set_title(f"{scene}: episodes (green: valid, all robots; amber: some robot cannot; red: rejected)", fontsize=9)
    ax.invert_yaxis()
    # Top view: TCP paths of valid episodes, robot bases, first infeasible steps.
    colors = {r: c for r, c in zip(robots, ("tab:blue", "tab:purple", "tab:brown", "tab:olive"), strict=False)}
    for e in eps:
        if not e["valid"]:
            continue
        s = steps.filter(pc.field("episode_id") == e["episode_id"])
        for i in sorted(set(s.column("robot_idx").to_pylist())):
            si = s.filter(pc.field("robot_idx") == i).sort_by("step_idx")
            x, y = (np.asarray(si.column(c).to_numpy()) for c in ("tcp_x", "tcp_y"))
            ax2.plot(x, y, "-", lw=0.8, color="tab:green" if all(e.get(f"feasible_{r}") for r in robots) else "orange")
    for f in feas:
        if not f["feasible"] and f["step_idx"] is not None:
            s = steps.filter((pc.field("episode_id") == f["episode_id"]) & (pc.field("robot_idx") == f["robot_idx"])
                             & (pc.field("step_idx") == f["step_idx"])).to_pylist()
            if s:
                ax2.plot(s[0]["tcp_x"], s[0]["tcp_y"], "x", ms=9, mew=2, color=colors[f["robot"]])
    for r in robots:
        bases = {(f["base_x"], f["base_y"], f["base_yaw_deg"]) for f in feas if f["robot"] == r}
        for bx, by, yaw in bases:
            ax2.plot(bx, by, "s", ms=10, color=colors[r], label=f"{r} base (x: first step it cannot follow)")
            u = np.deg2rad(yaw)
            ax2.arrow(bx, by, 0.08 * np.cos(u), 0.08 * np.sin(u), width=0.004, color=colors[r])
    ax2.plot([-0.08, 0.08, 0.08, -0.08, -0.08], [0.08, 0.08, -0.08, -0.08, 0.08], "k-", lw=1.5)
    handles, labels = ax2.get_legend_handles_labels()
    uniq = dict(zip(labels, handles, strict=True))
    if uniq:
        ax2.legend(uniq.values(), uniq.keys(), fontsize=7, loc="upper left")
    ax2.set_aspect("equal")
    ax2.set_xlabel("world x (m)")
    ax2.set_ylabel("world y (m)")
    ax2.set_title("valid episodes from above (table tag at the origin)", fontsize=9)
    fig.tight_layout()
    try:
        return write_with_atomic(Path(path), lambda tmp: fig.savefig(tmp, dpi=100, format="png"))
    finally:
        plt.close(fig)

"""A contact sheet: a grid of fisheye frames sampled from a session's MP4s, labelled."""

from __future__ import annotations

from pathlib import Path

import av
import cv2
import numpy as np


def sample_frames(path: Path, n: int) -> list[np.ndarray]:
    """``n`` RGB frames evenly spread over the video (decoded with PyAV)."""
    with av.open(str(path)) as c:
        stream = c.streams.video[0]
        total = int(stream.frames or 0)
        if total <= 0:  # no frame count in the header: count once
            total = sum(1 for _ in c.decode(stream))
            c.seek(0)
        wanted = set(np.linspace(0, max(total - 1, 0), n).round().astype(int).tolist()) if total else set()
        out = []
        for i, f in enumerate(c.decode(stream)):
            if i in wanted:
                out.append(f.to_ndarray(format="rgb24"))
            if len(out) == len(wanted):
                break
    return out


def contact_sheet(
    videos: list[tuple[Path, str]], out: Path, per_video: int = 4, tile_width: int = 320
) -> Path:
    """Write a PNG with one row per video (``(path, label)``) of ``per_video`` frames each."""
    rows = []
    for path, label in videos:
        frames = sample_frames(path, per_video)
        if not frames:
            continue
        h, w = frames[0].shape[:2]
        th = round(tile_width * h / w)
        tiles = [cv2.resize(f, (tile_width, th), interpolation=cv2.INTER_AREA) for f in frames]
        row = np.hstack(tiles)
        bar = np.full((22, row.shape[1], 3), 255, np.uint8)
        cv2.putText(bar, label, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        rows.append(np.vstack([bar, row]))
    if not rows:
        raise ValueError("contact sheet: no decodable frames in the given videos")
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0))) for r in rows]
    sheet = np.vstack(rows)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.partial.png")
    if not cv2.imwrite(str(tmp), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR)):
        raise OSError(f"cannot write contact sheet {out}")
    tmp.replace(out)
    return out

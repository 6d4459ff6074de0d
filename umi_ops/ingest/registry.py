"""The file registry of one scene: every file under ``raw_videos/`` with size, hash, mtime.

Inputs are opened read-only and never modified. A file that cannot be read still gets a
row, with the reason in ``error``.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import pyarrow as pa

RAW_VIDEOS_SCHEMA = pa.schema(
    [
        ("scene", pa.string()),
        ("file_name", pa.string()),
        ("path", pa.string()),
        ("size_bytes", pa.int64()),
        ("sha256", pa.string()),
        ("mtime_ns", pa.int64()),
        ("error", pa.string()),
    ]
)
VIDEO_SUFFIXES = {".mp4", ".mov", ".360"}


def sha256_file(path: Path, chunk: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


def scan_raw_videos(scene_dir: Path) -> pa.Table:
    """Rows of :data:`RAW_VIDEOS_SCHEMA` for the video files of ``scene_dir/raw_videos``, sorted by name."""
    raw = Path(scene_dir) / "raw_videos"
    if not raw.is_dir():
        raise FileNotFoundError(f"{raw}: scene has no raw_videos folder")
    rows: list[dict[str, object]] = []
    for p in sorted(raw.iterdir()):
        if p.name.startswith(".") or not p.is_file() or p.suffix.lower() not in VIDEO_SUFFIXES:
            continue
        st = p.stat()
        row: dict[str, object] = {
            "scene": Path(scene_dir).name, "file_name": p.name, "path": str(p.resolve()),
            "size_bytes": st.st_size, "sha256": None, "mtime_ns": st.st_mtime_ns, "error": None,
        }
        try:
            row["sha256"] = sha256_file(p)
        except OSError as e:
            row["error"] = f"{p}: cannot read ({e.strerror or e})"
        rows.append(row)
    return pa.Table.from_pylist(rows, schema=RAW_VIDEOS_SCHEMA)

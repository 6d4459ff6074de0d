"""Atomic Parquet artifacts: ``<root>/artifacts/<asset>/<scene>.parquet`` or, for an asset
made of several tables, ``<root>/artifacts/<asset>/<scene>/<table>.parquet``.

Writes go to a temporary name in the same folder, then ``os.replace``: a reader never sees
half a file and an interrupted run leaves the previous version intact. Files are written
deterministically (no timestamps in the metadata), so the same table gives the same bytes.

Temporary names carry the writer's pid (:func:`temp_prefix`): a writer killed with SIGKILL cannot
clean up, so the next writer into the same folder removes what dead writers left there
(:func:`sweep_dead_temps`); a live writer's temporary files are never touched.
"""

from __future__ import annotations

import os
import re
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq


def data_root(root: str | os.PathLike[str] | None = None) -> Path:
    """The data root (docs/DESIGN.md section 3): ``root`` if given, else ``$UMI_DATA``, else ``./umi_data``."""
    return Path(root) if root else Path(os.environ.get("UMI_DATA", "umi_data"))


_TEMP = re.compile(r"^\..+\.tmp(\d+)-")


def temp_prefix(name: str) -> str:
    """The prefix of a temporary name for ``name``: hidden, and tagged with this process's pid."""
    return f".{name}.tmp{os.getpid()}-"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's live process
        return True
    return True


def sweep_dead_temps(folder: Path) -> list[Path]:
    """Remove the temporary files and folders (:func:`temp_prefix`) that writers which are no longer
    running left in ``folder``; returns what was removed."""
    removed: list[Path] = []
    try:
        entries = list(Path(folder).iterdir())
    except FileNotFoundError:
        return removed
    for p in entries:
        m = _TEMP.match(p.name)
        if m is None or _alive(int(m.group(1))):
            continue
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
        removed.append(p)
    return removed


def make_temp_dir(final: Path) -> Path:
    """A temporary folder beside ``final`` (to fill, then rename onto it); dead writers' leftovers go first."""
    final.parent.mkdir(parents=True, exist_ok=True)
    sweep_dead_temps(final.parent)
    return Path(tempfile.mkdtemp(prefix=temp_prefix(final.name), dir=final.parent))


def _replace_atomically(path: Path, write: Callable[[str], object]) -> Path:
    """Call ``write(tmp)`` on a temporary name beside ``path``, fsync it, rename it to ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    sweep_dead_temps(path.parent)
    fd, tmp = tempfile.mkstemp(prefix=temp_prefix(path.name), suffix=".partial", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def write_table_atomic(table: pa.Table, path: Path) -> Path:
    return _replace_atomically(path, lambda tmp: pq.write_table(table, tmp, compression="zstd"))


def write_text_atomic(path: Path, text: str) -> Path:
    """Write ``text`` to ``path`` through a temporary file in the same folder and a rename."""
    return _replace_atomically(path, lambda tmp: Path(tmp).write_text(text))


def write_bytes_atomic(path: Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename."""
    return _replace_atomically(path, lambda tmp: Path(tmp).write_bytes(data))


def write_with_atomic(path: Path, write: Callable[[str], object]) -> Path:
    """``write(tmp)`` writes the file under a temporary name; it then replaces ``path`` atomically."""
    return _replace_atomically(Path(path), write)


def artifact_path(root: Path, asset: str, scene: str, table: str | None = None) -> Path:
    base = Path(root) / "artifacts" / asset
    return base / scene / f"{table}.parquet" if table else base / f"{scene}.parquet"


def write_artifact(root: Path, asset: str, scene: str, value: pa.Table | dict[str, pa.Table]) -> list[Path]:
    """Write one table, or several named tables, for ``scene``; returns the paths written."""
    if isinstance(value, pa.Table):
        return [write_table_atomic(value, artifact_path(root, asset, scene))]
    return [write_table_atomic(t, artifact_path(root, asset, scene, name)) for name, t in sorted(value.items())]


def read_artifact(root: Path, asset: str, scene: str) -> pa.Table | dict[str, pa.Table]:
    single = artifact_path(root, asset, scene)
    if single.exists():
        return pq.read_table(single)
    folder = Path(root) / "artifacts" / asset / scene
    if not folder.is_dir():
        raise FileNotFoundError(f"{single}: no artifact of asset {asset!r} for scene {scene!r}")
    return {p.stem: pq.read_table(p) for p in sorted(folder.glob("*.parquet"))}

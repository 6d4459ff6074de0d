"""The DuckDB catalog: ``$UMI_DATA/catalog.duckdb`` holds views over every scene's Parquet
artifacts (docs/DESIGN.md section 5), so people query their data with SQL.

The catalog holds no data of its own: views over ``read_parquet`` globs, rebuilt into a
temporary file and renamed into place under a file lock (DuckDB allows one writer per
file; parallel scene runs must not write it at once). Readers open it read-only. The views,
and the asset and table each reads, are :data:`umi_ops.names.VIEWS`.
"""

from __future__ import annotations

import fcntl
import glob
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import duckdb
import pyarrow as pa

from umi_ops.names import FIRST_SCENE_ASSET, TABLES, VIEWS, View, table_glob


@dataclass(frozen=True)
class CatalogInfo:
    path: Path
    views: dict[str, int]  # view -> row count


class MissingViewError(FileNotFoundError):
    """Required catalog views without files; the message names the asset to materialize for each."""


def _files(root: Path, pattern: str) -> list[str]:
    return glob.glob(str(root.resolve() / pattern))


def missing_views(root: Path) -> list[View]:
    """The required views that have no files under ``root``, once any scene has entered the pipeline
    (a ``raw_videos`` artifact exists); none before that (a fresh data root, hand-made artifacts)."""
    root = Path(root)
    first = TABLES[FIRST_SCENE_ASSET][0]
    if not _files(root, table_glob(FIRST_SCENE_ASSET, first)):
        return []
    return [v for v in VIEWS if v.required and not _files(root, v.pattern)]


def build_catalog(root: Path) -> CatalogInfo:
    """(Re)build the catalog's views over the artifacts that exist under ``root``.

    A view without files is left out while nothing requires it: an optional view always, a required
    one until some scene has entered the pipeline. After that a required view without files (an asset
    renamed, a stage never run) raises :class:`MissingViewError` naming the asset to materialize, and
    the previous catalog stays as it was."""
    root = Path(root)
    missing = missing_views(root)
    if missing:
        raise MissingViewError("\n".join(
            f"view {v.name}: no files under {v.pattern}; materialize {v.asset}" for v in missing))
    root.mkdir(parents=True, exist_ok=True)
    final = root / "catalog.duckdb"
    with open(root / ".catalog.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        fd, tmp = tempfile.mkstemp(prefix=".catalog.", suffix=".duckdb", dir=root)
        os.close(fd)
        os.unlink(tmp)  # DuckDB creates the file itself
        counts: dict[str, int] = {}
        try:
            con = duckdb.connect(tmp)
            for v in VIEWS:
                if not _files(root, v.pattern):  # no scene has this table yet
                    continue
                pattern = str(root.resolve() / v.pattern)
                con.execute(
                    f"CREATE VIEW {v.name} AS SELECT * FROM read_parquet('{pattern}', union_by_name = true)"
                )
                row = con.execute(f"SELECT count(*) FROM {v.name}").fetchone()
                counts[v.name] = int(row[0]) if row else 0
            con.close()
            os.replace(tmp, final)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            Path(tmp + ".wal").unlink(missing_ok=True)
            raise
    return CatalogInfo(path=final, views=counts)


def query(root: Path, sql: str) -> tuple[list[str], list[tuple[object, ...]]]:
    """Run ``sql`` against the catalog (read-only); returns column names and rows."""
    path = Path(root) / "catalog.duckdb"
    if not path.exists():
        raise FileNotFoundError(f"{path}: no catalog yet; run `umi run SCENE` first")
    con = duckdb.connect(str(path), read_only=True)
    try:
        cur = con.execute(sql)
        cols = [d[0] for d in cur.description or []]
        return cols, [tuple(r) for r in cur.fetchall()]
    finally:
        con.close()


def format_table(cols: Sequence[str], rows: Sequence[Sequence[object]], max_rows: int = 200) -> str:
    """A plain-text table for the terminal."""
    shown = [["" if v is None else str(v) for v in r] for r in rows[:max_rows]]
    widths = [max([len(c)] + [len(r[i]) for r in shown]) for i, c in enumerate(cols)]
    line = "  ".join(c.ljust(w) for c, w in zip(cols, widths, strict=True))
    out = [line, "  ".join("-" * w for w in widths)]
    out += ["  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)) for r in shown]
    if len(rows) > max_rows:
        out.append(f"... {len(rows) - max_rows} more rows")
    out.append(f"({len(rows)} row{'s' if len(rows) != 1 else ''})")
    return "\n".join(out)


@dataclass(frozen=True)
class Selection:
    """Episodes picked from the catalog, their steps, and the videos their steps reference."""

    sql: str
    episodes: pa.Table
    steps: pa.Table
    videos: pa.Table


def select_episodes(root: Path, scenes: Sequence[str] = (), where: str = "") -> Selection:
    """The valid episodes of ``scenes`` (all when empty) that satisfy the SQL condition ``where``
    (over the ``episodes`` view, e.g. ``feasible_ur5e AND duration_s > 3``), in scene/episode order."""
    conds = ["valid"]
    if scenes:
        conds.append("scene IN (" + ", ".join("'" + s.replace("'", "''") + "'" for s in scenes) + ")")
    if where.strip():
        conds.append(f"({where})")
    sql = f"SELECT * FROM episodes WHERE {' AND '.join(conds)} ORDER BY scene, start_t_ns, episode_id"
    path = Path(root) / "catalog.duckdb"
    if not path.exists():
        raise FileNotFoundError(f"{path}: no catalog yet; run `umi run SCENE` first")
    con = duckdb.connect(str(path), read_only=True)
    try:
        try:
            eps = con.sql(sql).to_arrow_table()
        except duckdb.Error as e:
            raise ValueError(f"episode selection failed: {e} (query: {sql})") from None
        con.register("selected", eps.select(["episode_id"]))
        steps = con.sql("SELECT s.* FROM steps s JOIN selected USING (episode_id) "
                        "ORDER BY s.episode_id, s.step_idx, s.robot_idx").to_arrow_table()
        con.register("used", steps.select(["video_id"]))
        videos = con.sql("SELECT * FROM videos WHERE video_id IN (SELECT DISTINCT video_id FROM used) "
                         "ORDER BY video_id").to_arrow_table()
    finally:
        con.close()
    # Keep the episodes' order for the steps too.
    order = {e: k for k, e in enumerate(eps.column("episode_id").to_pylist())}
    rank = pa.array([order[e] for e in steps.column("episode_id").to_pylist()], pa.int64())
    steps = steps.append_column("_rank", rank).sort_by([("_rank", "ascending"), ("step_idx", "ascending"),
                                                        ("robot_idx", "ascending")]).drop(["_rank"])
    return Selection(sql=sql, episodes=eps, steps=steps, videos=videos)

"""The ``umi`` command (the commands that need no Dagster; ``pipelines.cli`` adds ``umi run``)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from umi_ops.artifacts import data_root

app = typer.Typer(help="UMI: hand-held gripper videos to trained, deployed policies.", no_args_is_help=True,
                  add_completion=False)


@app.callback()
def _root() -> None:
    """UMI pipeline commands."""


@app.command("sql")
def sql(
    statement: Annotated[str, typer.Argument(help='SQL, e.g. "SELECT role, count(*) FROM videos GROUP BY role".')],
    root: Annotated[Path | None, typer.Option("--data-root", help="Data root (default $UMI_DATA).")] = None,
) -> None:
    """Query the DuckDB catalog ($UMI_DATA/catalog.duckdb) and print a table."""
    import duckdb

    from umi_ops.catalog import format_table, query

    try:
        cols, rows = query(data_root(root), statement)
    except (FileNotFoundError, duckdb.Error) as e:
        typer.echo(f"error: {e}".splitlines()[0], err=True)
        raise typer.Exit(2) from None
    typer.echo(format_table(cols, rows))


@app.command("scenes")
def scenes(
    root: Annotated[Path | None, typer.Option("--data-root", help="Data root (default $UMI_DATA).")] = None,
) -> None:
    """List scene folders: complete or still being copied, and what the catalog knows of them."""
    import duckdb

    from umi_ops.catalog import format_table, query
    from umi_ops.scenes import is_complete, list_scenes, look

    r = data_root(root)
    counts: dict[str, tuple[int, int]] = {}
    try:
        _, rows = query(r, "SELECT scene, count(*), count(*) FILTER (WHERE status <> 'ok') FROM videos GROUP BY scene")
        counts = {str(s): (int(n), int(e)) for s, n, e in rows}  # type: ignore[call-overload]
    except (FileNotFoundError, duckdb.Error):  # no catalog or no videos view yet
        counts = {}
    out = []
    for s in list_scenes(r):
        seen = look(r, s)
        ok, why = is_complete(seen, None, 0.0, settle_s=float("inf"))
        n, e = counts.get(s, (0, 0))
        out.append((s, seen.n_files, "complete" if ok else "waiting", why,
                    "ingested" if s in counts else "not ingested", n, e))
    typer.echo(format_table(["scene", "files", "folder", "why", "catalog", "videos", "not ok"], out))


def _register() -> None:
    from umi_ops.gopro.cli import main as gopro_main
    from umi_ops.sim.cli import main as synth_main

    app.command("synth")(synth_main)
    app.command("gopro", help="Show what a GoPro MP4 (or .raw/.gpmf payload file) holds; export its IMU.")(gopro_main)


_register()

if __name__ == "__main__":
    app()

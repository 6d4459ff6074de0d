"""The library's ``umi`` commands (none needs Dagster): :func:`register` adds them to an app; ``pipelines.cli``
assembles the installed ``umi`` from them, ``deploy.cli``'s and its own."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Annotated

import typer

from umi_ops.artifacts import data_root


def sql(
    statement: Annotated[str, typer.Argument(help='SQL, e.g. "SELECT role, count(*) FROM videos GROUP BY role".')],
    root: Annotated[Path | None, typer.Option("--data-root", help="Data root (default $UMI_DATA).")] = None,
) -> None:
    """Query the DuckDB catalog ($UMI_DATA/catalog.duckdb) and print a table."""
    import duckdb

    from umi_ops.catalog import format_table, query

    if not statement.strip():
        typer.echo('error: empty SQL statement; e.g. umi sql "SELECT scene, count(*) FROM episodes GROUP BY scene"',
                   err=True)
        raise typer.Exit(2)
    try:
        cols, rows = query(data_root(root), statement)
    except (FileNotFoundError, duckdb.Error) as e:
        typer.echo(f"error: {e}", err=True)  # DuckDB's whole message: hints, candidates and the LINE ... ^ marker
        raise typer.Exit(2) from None
    typer.echo(format_table(cols, rows))


def doctor(
    scene: Annotated[str, typer.Argument(help="Scene folder name under $UMI_DATA/sessions/.")],
    root: Annotated[Path | None, typer.Option("--data-root", help="Data root (default $UMI_DATA).")] = None,
) -> None:
    """Print every problem found in SCENE (from the catalog), its reason and what to do; exit 1 if any."""
    from umi_ops.doctor import diagnose

    problems = diagnose(data_root(root), scene)
    if not problems:
        typer.echo(f"{scene}: no problems found")
        return
    typer.echo(f"{scene}: {len(problems)} problem{'s' if len(problems) != 1 else ''}")
    for p in problems:
        typer.echo(f"- [{p.stage}] {p.subject}: {p.reason}\n    what to do: {p.remedy}")
    raise typer.Exit(1)


def view(
    episode_id: Annotated[str, typer.Argument(help="Episode id, as in `umi sql \"SELECT episode_id FROM episodes\"`.")],
    out: Annotated[Path | None, typer.Option(help="HTML file (default $UMI_DATA/artifacts/views/<id>.html).")] = None,
    root: Annotated[Path | None, typer.Option("--data-root", help="Data root (default $UMI_DATA).")] = None,
) -> None:
    """Write one episode as a self-contained HTML page (wrist frames, TCP path in the map in 3D, gripper width,
    verdict and reasons) that opens in any browser, offline."""
    import duckdb

    from umi_ops.episodes.view import episode_view

    try:
        path = episode_view(data_root(root), episode_id, out)
    except (FileNotFoundError, ValueError, duckdb.Error) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    typer.echo(f"{episode_id}: {path} ({path.stat().st_size / 1e6:.1f} MB; open it in a browser)")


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


def calibrate_camera(
    source: Annotated[Path, typer.Argument(help="A calibration video (GoPro MP4) or a folder of images.")],
    out: Annotated[Path, typer.Option("--out", help="Folder for camera_intrinsics.json, the report and picture.")],
    board: Annotated[str, typer.Option(help="Board type: charuco or chessboard.")] = "charuco",
    squares: Annotated[str, typer.Option(help="Squares across x down, e.g. 7x5 (a chessboard of 9x7 "
                                              "squares has 8x6 inner corners).")] = "7x5",
    square_size: Annotated[float, typer.Option(help="Square edge (m).")] = 0.03,
    marker_size: Annotated[float, typer.Option(help="ChArUco marker edge (m).")] = 0.022,
    dictionary: Annotated[str, typer.Option("--dict", help="ChArUco marker dictionary.")] = "DICT_4X4_50",
    every: Annotated[int, typer.Option(help="Look at every N-th video frame.")] = 1,
    max_views: Annotated[int, typer.Option(help="Most views used in the fit (well spread ones).")] = 40,
) -> None:
    """Calibrate a fisheye camera (OpenCV fisheye / Kannala-Brandt, 4 coefficients) from a board,
    and for a GoPro MP4 with GPMF also the IMU-to-camera rotation and time offset."""
    from umi_ops.camera.calibrate import CalibrationError, board_from_options, calibrate_input

    try:
        spec = board_from_options(board, squares, square_size, marker_size, dictionary)
        if every < 1:
            raise ValueError(f"--every must be >= 1, got {every}")
    except ValueError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    with typer.progressbar(length=1, label=f"detecting the board in {source.name}", width=30) as bar:
        def progress(done: int, total: int) -> None:
            bar.length = max(total, done)
            bar.update(done - bar.pos)

        try:
            cal = calibrate_input(source, spec, out, every=every, max_views=max_views, on_progress=progress)
        except CalibrationError as e:
            bar.render_finish()
            typer.echo(f"error: {e}", err=True)
            raise typer.Exit(2) from None
    r = cal.result
    i = r.intrinsics
    typer.echo(f"RMS {r.rms_px:.3f} px over {len(r.views)} views ({r.n_detected} with the board of {r.n_looked}); "
               f"coverage {100 * r.coverage:.0f}% of the image")
    typer.echo(f"fx {i.fx:.3f}  fy {i.fy:.3f}  cx {i.cx:.3f}  cy {i.cy:.3f}  (px, {i.width}x{i.height})")
    typer.echo("k " + "  ".join(f"{v:.6f}" for v in i.k))
    for name, why in r.dropped:
        typer.echo(f"  dropped {name}: {why}")
    al = cal.alignment
    if al is not None:
        rows = "  ".join("[" + " ".join(f"{v:+.4f}" for v in row) + "]" for row in al.R_cam_imu)
        dev = f", {al.deviation_deg:.2f} deg from the model's nominal axes" if al.deviation_deg is not None else ""
        typer.echo(f"IMU: time offset {1e3 * al.time_offset_s:+.2f} ms (t_imu = t_cam + offset), "
                   f"residual {al.residual_rad_s:.3f} rad/s over {al.n_samples} pose pairs{dev}")
        typer.echo(f"R_cam_imu {rows}")
    elif cal.alignment_note:
        typer.echo(f"IMU alignment: none ({cal.alignment_note})")
    for kind, path in cal.paths.items():
        typer.echo(f"  {kind}: {path}")


def synth_calibration(
    out: Annotated[Path, typer.Argument(help="The MP4 to write (ground truth goes beside it as <stem>_truth.json).")],
    width: Annotated[int, typer.Option(help="Video width (4:3).")] = 640,
    height: Annotated[int, typer.Option(help="Video height.")] = 480,
    duration: Annotated[float, typer.Option(help="Seconds.")] = 12.0,
    offset_ms: Annotated[float, typer.Option(help="IMU time offset to bake in (ms, t_imu = t_cam + offset).")] = 5.0,
    seed: Annotated[int, typer.Option(help="Seed of the hand motion.")] = 0,
) -> None:
    """Record a virtual ChArUco calibration video (7x5 squares, 30 mm, 22 mm markers, DICT_4X4_50)
    with the virtual gripper's fisheye camera and IMU."""
    from umi_ops.sim.calibration_video import CalibrationVideoConfig, record_calibration_video

    try:
        cfg = CalibrationVideoConfig(width=width, height=height, duration_s=duration, time_offset_s=offset_ms / 1e3,
                                     seed=seed)
    except ValueError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    with typer.progressbar(length=cfg.n_frames, label=f"rendering {out.name}", width=30) as bar:
        truth = record_calibration_video(out, cfg, on_frame=lambda n: bar.update(n - bar.pos))
    i = truth.intrinsics
    typer.echo(f"wrote {truth.path} ({truth.n_frames} frames) and {out.with_name(out.stem + '_truth.json')}")
    typer.echo(f"truth: fx {i.fx:.3f} fy {i.fy:.3f} cx {i.cx:.3f} cy {i.cy:.3f}, "
               f"IMU offset {1e3 * truth.time_offset_s:+.2f} ms")
    b = cfg.board
    typer.echo(f"calibrate with: umi calibrate-camera {out} --board charuco --squares {b.cols}x{b.rows} "
               f"--square-size {b.square_size} --marker-size {b.marker_size} --dict {b.dictionary} --out DIR")


def check(
    path: Annotated[Path, typer.Argument(help="A video (MP4), a frame (PNG/JPEG) or a folder (every one under it).")],
    frames: Annotated[int, typer.Option(min=1, help="Frames sampled per video for the tags.")] = 8,
) -> None:
    """Preflight a recording before copying a session in: per file the camera, resolution, frame rate, lens,
    stabilization, IMU, serial, clock, the tags in view and a verdict with the fix; exit 1 if any is unusable."""
    from umi_ops.check import check_path, format_checks

    checks = check_path(path, frames=frames)
    typer.echo(format_checks(checks))
    raise typer.Exit(0 if all(c.usable for c in checks) else 1)


def register(app: typer.Typer) -> None:
    """Add the library's commands (none needs Dagster) to ``app``; ``pipelines.cli`` assembles the ``umi`` app."""
    from umi_ops.gopro.cli import main as gopro_main
    from umi_ops.policy.cli import train_command
    from umi_ops.sim.cli import main as synth_main

    app.command("synth")(synth_main)
    app.command("synth-calibration")(synth_calibration)
    app.command("gopro", help="Show what a GoPro MP4 (or .raw/.gpmf payload file) holds; export its IMU.")(gopro_main)
    app.command("calibrate-camera")(calibrate_camera)
    app.command("check")(check)
    app.command("scenes")(scenes)
    app.command("sql")(sql)
    app.command("doctor")(doctor)
    app.command("view")(view)
    app.command("train")(train_command)


def make_app(*registrars: Callable[[typer.Typer], None]) -> typer.Typer:
    """The ``umi`` app with the library's commands and those each of ``registrars`` adds."""
    app = typer.Typer(help="UMI: hand-held gripper videos to trained, deployed policies.", no_args_is_help=True,
                      add_completion=False)

    @app.callback()
    def _root() -> None:
        """UMI pipeline commands."""

    for add in (register, *registrars):
        add(app)
    return app


#: The library's commands alone (``python -m umi_ops.cli``); the installed ``umi`` is ``pipelines.cli.app``.
app = make_app()

if __name__ == "__main__":
    app()

"""``umi gopro FILE``: what a GoPro MP4 (or ``.raw``/``.gpmf`` payload file) holds.

Prints the camera (model, serial, firmware), timing (start time, duration, timecode), the video
(fps, size, frames), every IMU stream (samples, rate, stored axis layout) and the other
telemetry streams, and any warning. ``--imu-out`` writes the ``imu`` table as Parquet
(atomically: a temporary file in the same folder, renamed when complete).
"""

from __future__ import annotations

import datetime as _dt
from pathlib import Path
from typing import Annotated

import typer

from umi_ops.artifacts import write_table_atomic
from umi_ops.gopro.reader import GoProError, GoProFile, ImuStream, imu_table, read_any

__all__ = ["main"]


def _fmt_time(t_ns: int | None) -> str:
    if t_ns is None:
        return "unknown"
    sec, frac = divmod(t_ns, 1_000_000_000)
    t = _dt.datetime.fromtimestamp(sec, tz=_dt.UTC)
    return f"{t:%Y-%m-%d %H:%M:%S}.{frac // 1_000_000:03d} (camera clock)"


def _imu_line(s: ImuStream) -> str:
    layout = s.orin + (f" -> {s.orio} via MTRX" if s.orio and s.mtrx is not None else "")
    return (
        f"  {s.name}: {len(s)} samples, {s.rate_hz:.2f} Hz, {s.unit}, stored axes {layout}, "
        f"SCAL {'/'.join(f'{v:g}' for v in dict.fromkeys(s.scal.tolist()))}"
    )


def _describe(g: GoProFile) -> list[str]:
    lines = [
        f"file:       {g.path}",
        f"model:      {g.model or 'unknown'}",
        f"serial:     {g.serial or 'none'}",
    ]
    if g.firmware:
        lines.append(f"firmware:   {g.firmware}")
    lines.append(f"duration:   {g.duration_s:.3f} s ({g.n_payloads} telemetry payloads)")
    if g.video is not None:
        v = g.video
        lines.append(
            f"start:      {_fmt_time(g.start_t_ns)}" + (f", timecode {g.timecode}" if g.timecode else "")
        )
        lines.append(
            f"video:      {v.codec} {v.width}x{v.height}, {v.fps} fps ({float(v.fps):.3f}), {v.n_frames} frames"
        )
    else:
        lines.append("video:      none (payload file; times count from the first payload)")
    lines.append("imu:")
    for imu in (g.accl, g.gyro):
        if imu is not None:
            lines.append(_imu_line(imu))
    if g.accl is None and g.gyro is None:
        lines.append("  none")
    others = [info for info in g.streams if info.key not in ("ACCL", "GYRO")]
    if others:
        lines.append("other streams:")
        for info in others:
            rate = f"{info.rate_hz:.2f} Hz" if info.rate_hz else "rate unknown"
            name = f" {info.name}" if info.name else ""
            lines.append(f"  {info.device}/{info.key}:{name} ({info.n_samples} samples, {rate})")
    if g.warnings:
        lines.append("warnings:")
        lines.extend(f"  {w}" for w in g.warnings)
    return lines


def main(
    file: Annotated[Path, typer.Argument(help="GoPro .MP4/.MOV, or a .raw/.gpmf file of GPMF payloads.")],
    imu_out: Annotated[
        Path | None,
        typer.Option(
            "--imu-out", help="Write the imu table (camera frame, m/s² and rad/s) to this Parquet file."
        ),
    ] = None,
    video_id: Annotated[
        str | None,
        typer.Option("--video-id", help="video_id column of the imu table (default: the file name's stem)."),
    ] = None,
) -> None:
    """Show what a GoPro MP4 (or .raw/.gpmf payload file) holds; export its IMU."""
    try:
        g = read_any(file)
        for line in _describe(g):
            typer.echo(line)
        if imu_out is not None:
            table = imu_table(g, video_id or file.stem)
            write_table_atomic(table, imu_out)
            typer.echo(f"wrote {table.num_rows} imu rows to {imu_out}")
    except GoProError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(1) from e
    except OSError as e:
        typer.echo(f"error: {e.filename or file}: {e.strerror or e}", err=True)
        raise typer.Exit(1) from e

"""``umi synth``: record a virtual UMI session as GoPro MP4s with ground truth."""

from __future__ import annotations

import json
from fractions import Fraction
from pathlib import Path

import typer

from umi_ops.artifacts import data_root as resolve_root

_SHEET_OPTION = typer.Option(
    None, "--contact-sheet", help="Where to write the PNG contact sheet (default: <scene>/contact_sheet.png)."
)
_ROOT_OPTION = typer.Option(None, help="Data root (default $UMI_DATA or ./umi_data).")
_UNUSABLE_S_OPTION = typer.Option(
    0.0, help="Seconds of unusable video in the middle of each demo (0: none); ground truth and IMU go on."
)
_UNUSABLE_KIND_OPTION = typer.Option("blank", help="blank (a blank surface fills the view) or blur (extreme motion blur).")
_UNUSABLE_DEMOS_OPTION = typer.Option(
    None, help="Comma-separated demo indices that get an unusable stretch, e.g. 0,2 (default: every demo)."
)


def _indices(text: str, option: str) -> tuple[int, ...]:
    from umi_ops.sim.session import SynthError

    try:
        return tuple(int(d) for d in text.split(",") if d.strip())
    except ValueError:
        raise SynthError(f"{option} must be comma-separated demo indices, got {text!r}") from None


def main(
    task: str = typer.Option("cup_arrangement", help="Virtual task (cup_arrangement, dynamic_toss, box_lift)."),
    scene: str = typer.Option("demo_cup", help="Scene folder name under $UMI_DATA/sessions/."),
    demos: int = typer.Option(8, help="Number of demonstrations."),
    seed: int = typer.Option(0, help="Seed: the same seed gives the same session."),
    grippers: int = typer.Option(1, help="1, or 2 for a bimanual session (box_lift)."),
    camera: str = typer.Option(
        "default", help="Virtual camera: default (640x480 @ 29.97, global shutter) or hero9 (2704x2028 @ 59.94, "
                        "60 Mbit/s, rolling shutter: a UMI user's GoPro)."),
    width: int | None = typer.Option(None, help="Video width (4:3; default: the camera's)."),
    height: int | None = typer.Option(None, help="Video height (default: the camera's)."),
    fps: str | None = typer.Option(None, help="Frame rate, e.g. 30000/1001 or 60000/1001 (default: the camera's)."),
    mirrors: bool = typer.Option(True, "--mirrors/--no-mirrors", help="Render the side mirrors."),
    chapter_s: float = typer.Option(0.0, help="Split recordings into chapter files of this many seconds "
                                                "(GH01nnnn, GH02nnnn, ... as a GoPro does at 4 GB); 0: never."),
    workers: int = typer.Option(2, help="Parallel render processes."),
    overwrite: bool = typer.Option(False, help="Replace an existing scene folder."),
    unusable_s: float = _UNUSABLE_S_OPTION,
    unusable_kind: str = _UNUSABLE_KIND_OPTION,
    unusable_demos: str | None = _UNUSABLE_DEMOS_OPTION,
    reach_out_demos: str = typer.Option(
        "", help="Comma-separated demo indices that end with a reach past a robot's workspace (a planted fault)."),
    contact_sheet: Path | None = _SHEET_OPTION,
    no_sheet: bool = typer.Option(False, "--no-contact-sheet", help="Skip the contact sheet."),
    data_root: Path | None = _ROOT_OPTION,
) -> None:
    """Render mapping, gripper calibration and demonstration videos of one virtual scene."""
    from tqdm import tqdm

    from umi_ops.sim.session import SynthConfig, SynthError, camera_settings, synthesize

    try:
        only = None if unusable_demos is None else _indices(unusable_demos, "--unusable-demos")
        cam = camera_settings(camera)
        cam.update({k: v for k, v in (("width", width), ("height", height)) if v is not None})
        if fps is not None:
            cam["fps"] = Fraction(fps)
        cfg = SynthConfig(
            task=task, scene=scene, demos=demos, seed=seed, grippers=grippers, **cam, mirrors=mirrors, chapter_s=chapter_s, workers=workers, overwrite=overwrite,
            data_root=resolve_root(data_root), unusable_s=unusable_s, unusable_kind=unusable_kind,
            unusable_demos=only, reach_out_demos=_indices(reach_out_demos, "--reach-out-demos"),
        )
    except (SynthError, ValueError, ZeroDivisionError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    bar = tqdm(total=0, unit="frame", desc=f"synth {scene}", dynamic_ncols=True, mininterval=0.5)

    def progress(done: int, total: int) -> None:
        if bar.total != total:
            bar.total = total
            bar.refresh()
        bar.update(done - bar.n)

    try:
        summary = synthesize(cfg, on_progress=progress)
    except SynthError as e:
        bar.close()
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None
    bar.close()
    scene_dir = summary.scene_dir
    typer.echo(f"wrote {scene_dir} in {summary.seconds:.1f} s ({summary.n_frames} frames)")
    for v in summary.videos:
        typer.echo(
            f"  raw_videos/{v['file_name']}  {v['role']:<19} camera {v['serial']}  "
            f"{v['n_frames']:>4} frames  {v['duration_s']:.1f} s"
            + (f"  unusable frames {v['unusable'][0]}-{v['unusable'][1] - 1}" if v.get("unusable") else "")
        )
    typer.echo(f"  camera_intrinsics.json, masks/, ground_truth/ ({len(summary.videos)} videos + session.json)")
    if not no_sheet:
        from umi_ops.sim.contact_sheet import contact_sheet as make_sheet

        out = contact_sheet or scene_dir / "contact_sheet.png"
        vids = [(scene_dir / "raw_videos" / v["file_name"], f"{v['file_name']}  {v['role']}") for v in summary.videos]
        make_sheet(vids, out)
        typer.echo(f"contact sheet: {out}")
    typer.echo(json.dumps({"scene_dir": str(scene_dir), "videos": len(summary.videos), "frames": summary.n_frames}))

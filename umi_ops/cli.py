"""The ``umi`` command."""

from __future__ import annotations

import typer

app = typer.Typer(help="UMI: hand-held gripper videos to trained, deployed policies.", no_args_is_help=True,
                  add_completion=False)


@app.callback()
def _root() -> None:
    """UMI pipeline commands."""


def _register() -> None:
    from umi_ops.gopro.cli import main as gopro_main
    from umi_ops.sim.cli import main as synth_main

    app.command("synth")(synth_main)
    app.command("gopro", help="Show what a GoPro MP4 (or .raw/.gpmf payload file) holds; export its IMU.")(gopro_main)


_register()

if __name__ == "__main__":
    app()

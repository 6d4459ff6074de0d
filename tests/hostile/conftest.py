"""Hostile inputs built from virtual sessions: broken files, odd recordings and whole odd sessions.

Every crafted recording starts from a real virtual MP4 (its frames, IMU, serial and clock as the virtual
GoPro wrote them) and changes one thing, the way it goes wrong in the field. Helpers reach the tests as
fixtures so that test modules import nothing from this file.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
NS_PER_S = 1_000_000_000
DAY_NS = 86_400 * NS_PER_S


@dataclass(frozen=True)
class Recording:
    """What the virtual GoPro wrote into one MP4: decoded RGB frames, IMU, serial, clock."""

    frames: list[np.ndarray]
    fps: Fraction
    accl: Any  # umi_ops.gopro.writer.ImuSeries, times relative to the first frame
    gyro: Any
    serial: str
    model: str
    start_time_ns: int


def read_recording(path: Path) -> Recording:
    import av

    from umi_ops.gopro.reader import read_gopro
    from umi_ops.gopro.writer import ImuSeries

    g = read_gopro(path)
    assert g.accl is not None and g.gyro is not None and g.start_t_ns is not None and g.serial
    with av.open(str(path)) as c:
        rate = c.streams.video[0].average_rate
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    t0 = g.start_t_ns
    return Recording(frames, Fraction(rate), ImuSeries(g.accl.t_ns - t0, g.accl.xyz),
                     ImuSeries(g.gyro.t_ns - t0, g.gyro.xyz), g.serial, g.model or "HERO9 Black", t0)


def write_recording(path: Path, rec: Recording, *, telemetry: bool = True) -> Path:
    from umi_ops.gopro.writer import write_gopro_mp4

    h, w = rec.frames[0].shape[:2]
    return write_gopro_mp4(path, iter(rec.frames), fps=rec.fps, width=w, height=h, accl=rec.accl, gyro=rec.gyro,
                           serial=rec.serial, model=rec.model, start_time_ns=rec.start_time_ns, crf=18,
                           telemetry=telemetry)


def covered(frames: list[np.ndarray], start: int = 0, stop: int | None = None, seed: int = 0) -> list[np.ndarray]:
    """A finger over the lens for frames [start, stop): nearly black, a little sensor noise, no texture."""
    rng = np.random.default_rng(seed)
    out = list(frames)
    for i in range(start, len(frames) if stop is None else stop):
        out[i] = np.clip(rng.normal(6.0, 1.5, frames[i].shape), 0, 255).astype(np.uint8)
    return out


def corrupt_telemetry_payload(path: Path, which: float = 0.5, seed: int = 0) -> int:
    """Scramble the inside of one GPMF payload (by default the middle one) in place, as a bad card sector
    would; returns the payload's index."""
    from umi_ops.gopro.mp4 import read_movie

    track = next(t for t in read_movie(path).tracks if t.sample_format == "gpmd")
    i = int(len(track.samples) * which)
    off, size = int(track.samples.offsets[i]), int(track.samples.sizes[i])
    data = bytearray(path.read_bytes())
    data[off + 16: off + size - 16] = np.random.default_rng(seed).integers(0, 256, size - 32, dtype=np.uint8).tobytes()
    path.write_bytes(bytes(data))
    return i


def sha256s(folder: Path) -> dict[str, str]:
    """sha256 of every readable file of a folder (by name); unreadable ones are marked so."""
    out = {}
    for p in sorted(folder.iterdir()):
        try:
            out[p.name] = hashlib.sha256(p.read_bytes()).hexdigest()
        except PermissionError:
            out[p.name] = "unreadable"
    return out


def make_unreadable(path: Path) -> None:
    path.chmod(0)


def run_umi(root: Path, *args: str, drop_root_read: bool = False, timeout: float = 600) -> subprocess.CompletedProcess[str]:
    """The ``umi`` command in a child process on data root ``root``, as a user runs it.

    ``drop_root_read``: when the tests run as root (CI containers), the child runs without the
    capabilities that let root read any file (``setpriv``), so a mode-000 file is unreadable to it as
    it is to a normal user."""
    env = {**os.environ, "UMI_DATA": str(root), "DAGSTER_HOME": str(root / "dagster_home"), "MUJOCO_GL": "osmesa"}
    (root / "dagster_home").mkdir(parents=True, exist_ok=True)
    cmd = [str(Path(sys.executable).with_name("umi")), *args]
    if drop_root_read and os.geteuid() == 0:
        cmd = ["setpriv", "--bounding-set", "-dac_override,-dac_read_search", "--", *cmd]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout, cwd=REPO, check=False)


def can_drop_root_read() -> bool:
    return os.geteuid() != 0 or shutil.which("setpriv") is not None


def copy_raw(src_scene: Path, dst_scene: Path, names: list[str] | None = None) -> Path:
    """A new scene whose raw_videos are copies of ``src_scene``'s MP4s (or those of ``names``)."""
    raw = dst_scene / "raw_videos"
    raw.mkdir(parents=True)
    for p in sorted((src_scene / "raw_videos").glob("*.MP4")):
        if names is None or p.name in names:
            shutil.copyfile(p, raw / p.name)
    return raw


@pytest.fixture(scope="session")
def hostile() -> SimpleNamespace:
    """The helpers above as one namespace (``hostile.read_recording(path)``, ...), and ``DAY_NS``."""
    return SimpleNamespace(
        read_recording=read_recording, write_recording=write_recording, covered=covered,
        corrupt_telemetry_payload=corrupt_telemetry_payload, sha256s=sha256s, make_unreadable=make_unreadable,
        run_umi=run_umi, can_drop_root_read=can_drop_root_read, copy_raw=copy_raw, DAY_NS=DAY_NS)

"""``umi check PATH``: a preflight of a user's own recordings before a session is copied in.

For each file (an MP4, or a frame as PNG/JPEG; a folder: every such file under it) it reads the metadata and a few
frames, never the whole video, and says what the pipeline will find: camera model, resolution, frame rate, lens
(GoPro's ``VFOV``), whether HyperSmooth/EIS was on (``EISE``/``EISA``: stabilization warps the image, and SLAM fails
on it, as measured on the HERO7 and MAX clips), the IMU and its rates, the serial, the clock, which finger tags
and whether the table tag are in view. A *problem* makes the file unusable and comes with the fix; a *warning* is
a departure from UMI's setting (HERO9 + Max Lens Mod, 2.7K at 59.94 fps, HyperSmooth off) the pipeline copes with.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import av
import cv2
import numpy as np
from numpy.typing import NDArray

from umi_ops.camera.fisheye import UMI_HERO9_2_7K
from umi_ops.config import TagConfig
from umi_ops.gopro.reader import GoProError, read_gopro
from umi_ops.markers.detect import TagDetector

VIDEO_SUFFIXES = (".mp4", ".mov")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
#: GoPro's ``VFOV`` letters (the lens / digital field of view of the recording)
LENSES = {"W": "Wide", "S": "SuperView", "L": "Linear (dewarped: not a fisheye)", "N": "Narrow",
          "H": "HyperView", "M": "Medium", "X": "Max SuperView"}
UMI_SIZE, UMI_FPS = (2704, 2028), 60000 / 1001


@dataclass
class FileCheck:
    """What ``umi check`` found in one file: ``facts`` (name -> text, in print order), ``problems`` (each makes
    the file unusable, with its fix) and ``warnings`` (usable, but not UMI's setting)."""

    path: Path
    facts: dict[str, str] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    finger_pairs: list[int] = field(default_factory=list)  # grippers whose two finger tags were seen together
    table_tag: bool = False

    @property
    def usable(self) -> bool:
        return not self.problems


def check_path(path: Path | str, tags: TagConfig | None = None, frames: int = 8) -> list[FileCheck]:
    """:func:`check_file` of ``path``, or of every video and image under a folder (sorted by path)."""
    p = Path(path)
    if p.is_dir():
        files = sorted(f for f in p.rglob("*") if f.is_file() and f.suffix.lower() in VIDEO_SUFFIXES + IMAGE_SUFFIXES
                       and not f.name.startswith("."))
        if not files:
            c = FileCheck(p)
            c.problems.append(f"no video ({', '.join(VIDEO_SUFFIXES)}) or frame in this folder")
            return [c]
        return [check_file(f, tags, frames) for f in files]
    return [check_file(p, tags, frames)]


def check_file(path: Path | str, tags: TagConfig | None = None, frames: int = 8) -> FileCheck:
    """The preflight of one MP4 (metadata and ``frames`` frames spread over it) or one still frame."""
    tags = tags or TagConfig()
    p = Path(path)
    c = FileCheck(p)
    if not p.is_file():
        c.problems.append("no such file")
        return c
    if p.suffix.lower() in IMAGE_SUFFIXES:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            c.problems.append("cannot be read as an image")
            return c
        c.facts["resolution"] = f"{img.shape[1]}x{img.shape[0]} (a still frame: tags only)"
        _tags(c, [np.asarray(img, dtype=np.uint8)], tags)
        return c
    try:
        g = read_gopro(p)
    except (GoProError, OSError, ValueError) as e:
        c.problems.append(f"cannot be read ({e}): copy the file again from the camera's card")
        return c
    c.facts["model"] = g.model or "unknown (no model in the file)"
    if g.firmware:
        c.facts["firmware"] = g.firmware
    if g.video is None:
        c.problems.append("no video track")
        return c
    v = g.video
    c.facts["resolution"] = f"{v.width}x{v.height} {v.codec}"
    c.facts["frame rate"] = f"{float(v.fps):.2f} fps, {v.n_frames} frames, {g.duration_s:.1f} s"
    if (v.width, v.height) != UMI_SIZE:
        c.warnings.append(f"{v.width}x{v.height}, not UMI's 2704x2028 (2.7K 4:3 with the Max Lens Mod): another "
                          "field of view; calibrate this camera (umi calibrate-camera) or give its "
                          "camera_intrinsics.json")
    if abs(float(v.fps) - UMI_FPS) > 0.05:
        c.warnings.append(f"{float(v.fps):.2f} fps, not UMI's 59.94: fewer frames per motion, more blur")
    vfov = g.settings.get("VFOV")
    c.facts["lens"] = f"{LENSES.get(vfov, vfov)} (VFOV {vfov})" if vfov else "not recorded in this file"
    if vfov == "L":
        c.problems.append("Linear lens mode: the camera dewarps the fisheye; record in Wide (Max Lens Mod) mode")
    eis, which = g.settings.get("EISE"), g.settings.get("EISA")
    if eis is None:
        c.facts["stabilization"] = "not recorded in this file"
    else:
        c.facts["stabilization"] = ("on" if eis.upper() == "Y" else "off") + (f" ({which})" if which else "")
        if eis.upper() == "Y":
            c.problems.append(f"HyperSmooth/EIS on ({which or 'EIS'}): the stabilized image breaks the fixed fisheye "
                              "model and SLAM fails on it; turn HyperSmooth off")
    if g.accl is None or g.gyro is None:
        missing = " and ".join(n for n, s in (("gyroscope", g.gyro), ("accelerometer", g.accl)) if s is None)
        c.facts["IMU"] = f"no {missing}"
        c.problems.append(f"no {missing} in the GPMF telemetry: SLAM needs both; copy the MP4 unchanged from the "
                          "card (editors drop the gpmd track), on a HERO5 or later")
    else:
        c.facts["IMU"] = f"gyro {g.gyro.rate_hz:.0f} Hz, accelerometer {g.accl.rate_hz:.0f} Hz"
    c.facts["rolling shutter"] = (f"readout {g.readout_s * 1e3:.2f} ms (SROT)" if g.readout_s is not None
                                  else "readout not recorded in this file")
    c.facts["serial"] = g.serial or "none"
    if not g.serial:
        c.warnings.append("no camera serial (CASN): two grippers cannot be told apart by camera; name each video's "
                          "gripper in the scene's manifest.yaml")
    if g.start_t_ns is not None:
        c.facts["clock"] = datetime.fromtimestamp(g.start_t_ns / 1e9, UTC).strftime("%Y-%m-%d %H:%M:%S.%f UTC")
    else:
        c.facts["clock"] = "no creation time: videos of this camera cannot be put in time order"
        c.warnings.append("no creation time in the MP4: sync and pairing of the grippers need the camera clock")
    try:
        sampled = _sample_frames(p, frames)
    except (av.error.FFmpegError, OSError, ValueError) as e:
        c.problems.append(f"frames cannot be decoded ({e})")
        return c
    _tags(c, sampled, tags, v.width, v.height)
    return c


def _sample_frames(path: Path, n: int) -> list[NDArray[np.uint8]]:
    """``n`` grey frames spread over the video (seeks to the keyframe before each, decodes one frame)."""
    out: list[NDArray[np.uint8]] = []
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        tb = float(stream.time_base) if stream.time_base else 1e-6
        duration = stream.duration * tb if stream.duration else float(container.duration or 0) / 1e6
        for t in np.linspace(0.05, 0.95, max(1, n)) * duration:
            container.seek(int(t / tb), stream=stream, backward=True, any_frame=False)
            frame = next(container.decode(stream), None)
            if frame is not None:
                out.append(np.asarray(frame.to_ndarray(format="gray"), dtype=np.uint8))
    if not out:
        raise ValueError("no frame decoded")
    return out


def _tags(c: FileCheck, frames: list[NDArray[np.uint8]], tags: TagConfig, width: int | None = None,
          height: int | None = None) -> None:
    h, w = frames[0].shape
    # only which tags are in view is reported: UMI's lens model at this size serves (no pose is reported)
    detector = TagDetector(UMI_HERO9_2_7K.scaled(width or w, height or h), tags)
    seen: Counter[int] = Counter()
    pairs: Counter[int] = Counter()
    for f in frames:
        ids = {d.tag_id for d in detector.detect(f)}
        seen.update(ids)
        pairs.update(g for g, pair in enumerate(tags.finger_tag_ids) if set(pair) <= ids)
    n = len(frames)
    c.finger_pairs = sorted(pairs)
    c.table_tag = seen[tags.table_tag_id] > 0
    if pairs:
        c.facts["finger tags"] = ", ".join(
            f"gripper {g} (tags {tags.finger_tag_ids[g][0]},{tags.finger_tag_ids[g][1]}) in {k}/{n} frames"
            for g, k in sorted(pairs.items()))
    else:
        singles = sorted(i for pair in tags.finger_tag_ids for i in pair if seen[i])
        c.facts["finger tags"] = f"no pair in {n} sampled frames" + (f" (only tag {singles})" if singles else "")
        c.problems.append(f"no finger tag pair ({' or '.join(f'{a},{b}' for a, b in tags.finger_tag_ids)}) seen in "
                          f"{n} sampled frames: the pipeline cannot tell the gripper or its width; is this a UMI "
                          "gripper's camera, are the finger tags on and lit?")
    c.facts["table tag"] = (f"id {tags.table_tag_id} in {seen[tags.table_tag_id]}/{n} frames" if c.table_tag
                            else f"id {tags.table_tag_id} not seen (a scene's mapping video needs it)")
    others = sorted(set(seen) - {tags.table_tag_id} - {i for pair in tags.finger_tag_ids for i in pair})
    if others:
        c.facts["other tags"] = ", ".join(str(i) for i in others)


def format_checks(checks: list[FileCheck]) -> str:
    """The report: per file its facts, problems and warnings and a verdict; then, for several files, a summary
    (and whether any shows the table tag, which a scene's mapping needs)."""
    lines: list[str] = []
    for c in checks:
        lines.append(f"{c.path}: {'usable' if c.usable else 'NOT USABLE'}")
        lines += [f"  {k + ':':15s} {v}" for k, v in c.facts.items()]
        lines += [f"  problem:        {p}" for p in c.problems]
        lines += [f"  warning:        {w}" for w in c.warnings]
    if len(checks) > 1:
        ok = sum(c.usable for c in checks)
        lines.append(f"{ok}/{len(checks)} files usable")
        if not any(c.table_tag for c in checks):
            lines.append("no file shows the table tag: the scene cannot be mapped; record a slow mapping video with "
                         "the table tag in view")
    return "\n".join(lines)

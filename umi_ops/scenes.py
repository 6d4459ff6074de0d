"""Scene folders under ``$UMI_DATA/sessions/`` and when a folder counts as complete.

A person copies MP4s into ``sessions/<scene>/raw_videos/``; the pipeline must not start
on a half-copied folder. A scene is **complete** when its ``raw_videos/`` holds at least
one file, no file looks like an unfinished copy (a name starting with ``.`` or ending in
``.partial``, ``.part``, ``.tmp``, ``.crdownload`` or ``~``), and either

- the marker file ``sessions/<scene>/COPY_COMPLETE`` exists (touch it when the copy is
  done; ``umi synth`` writes it), or
- the folder's signature (every file's name, size and mtime) has not changed for
  ``settle_s`` seconds (default 120) between two looks.

Folders whose name starts with ``.`` or ``_`` are ignored.

What a scene's demonstrations do (:func:`scene_task`): the ``task`` of its ``manifest.yaml``, else
for a virtual session the description of the simulated task it recorded.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

MARKER = "COPY_COMPLETE"
UNFINISHED_SUFFIXES = (".partial", ".part", ".tmp", ".crdownload", "~")
DEFAULT_SETTLE_S = 120.0


@dataclass(frozen=True)
class SceneLook:
    scene: str
    signature: str | None  # None: nothing to look at yet
    marker: bool
    unfinished: tuple[str, ...]  # file names that look like copies in progress
    n_files: int


def list_scenes(root: Path) -> list[str]:
    sessions = Path(root) / "sessions"
    if not sessions.is_dir():
        return []
    return sorted(p.name for p in sessions.iterdir() if p.is_dir() and not p.name.startswith((".", "_")))


def look(root: Path, scene: str) -> SceneLook:
    """Look at one scene folder now (no waiting)."""
    d = Path(root) / "sessions" / scene
    raw = d / "raw_videos"
    entries: list[tuple[str, int, int]] = []
    unfinished: list[str] = []
    if raw.is_dir():
        for p in sorted(raw.iterdir()):
            if p.name.startswith(".") or p.name.endswith(UNFINISHED_SUFFIXES):
                unfinished.append(p.name)
                continue
            try:
                st = p.stat()
            except OSError:
                continue
            entries.append((p.name, st.st_size, st.st_mtime_ns))
    sig = hashlib.sha256(repr(entries).encode()).hexdigest()[:16] if entries else None
    return SceneLook(scene, sig, (d / MARKER).exists(), tuple(unfinished), len(entries))


def is_complete(now: SceneLook, previous_signature: str | None, seconds_since_previous: float,
                settle_s: float = DEFAULT_SETTLE_S) -> tuple[bool, str]:
    """Whether ``now`` is a complete scene, given what an earlier look saw; and why (or why not)."""
    if now.unfinished:
        return False, f"still being copied: {', '.join(now.unfinished[:3])}"
    if now.signature is None:
        return False, "no files in raw_videos/ yet"
    if now.marker:
        return True, f"marker {MARKER} present"
    if previous_signature == now.signature and seconds_since_previous >= settle_s:
        return True, f"unchanged for {seconds_since_previous:.0f} s"
    if previous_signature != now.signature:
        return False, "files changed since the last look"
    return False, f"unchanged for {seconds_since_previous:.0f} s of {settle_s:.0f} s"


def scene_task(scene_dir: Path | str) -> str | None:
    """The instruction a scene's demonstrations carry out: its ``manifest.yaml``'s ``task``, else the
    description of the virtual task in ``ground_truth/session.json``; None when neither says."""
    from umi_ops.ingest.roles import load_manifest

    d = Path(scene_dir)
    manifest = load_manifest(d)
    if manifest is not None and manifest.get("task"):
        return str(manifest["task"]).strip()
    session = d / "ground_truth" / "session.json"
    if session.is_file():
        from umi_ops.sim.tasks import TASKS

        name = json.loads(session.read_text()).get("task")
        task = TASKS.get(str(name))
        if task is not None:
            return task.description
    return None


def dataset_task(root: Path | str, scenes: list[str]) -> str:
    """The task text of a dataset built from ``scenes`` (under ``root/sessions``): their :func:`scene_task`
    texts, distinct, joined by "; "; a scene that states none counts by its name."""
    texts: list[str] = []
    for scene in sorted(set(scenes)):
        t = scene_task(Path(root) / "sessions" / scene) or scene
        if t not in texts:
            texts.append(t)
    return "; ".join(texts)


def virtual_room_seed(root: Path | str, scenes: list[str]) -> int | None:
    """The seed of the virtual room ``scenes`` (under ``root/sessions``) were recorded in (``seed`` of their
    ``ground_truth/session.json``), so a simulated deployment of a policy trained on them happens in the same room
    (textures, furniture, cup); None when none is a virtual session. Raises ValueError when they come from several
    rooms (a deployment must then be given its room)."""
    seeds: dict[int, str] = {}
    for scene in sorted(set(scenes)):
        manifest = Path(root) / "sessions" / scene / "ground_truth" / "session.json"
        if manifest.is_file():
            seed = json.loads(manifest.read_text()).get("seed")
            if seed is not None:
                seeds.setdefault(int(seed), scene)
    if len(seeds) > 1:
        rooms = ", ".join(f"seed {k} ({v})" for k, v in seeds.items())
        raise ValueError(f"the virtual scenes come from several rooms ({rooms})")
    return next(iter(seeds)) if seeds else None

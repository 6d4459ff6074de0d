"""Roles of a scene's videos (mapping, gripper calibration, demo), gripper identity, bimanual pairs.

Everything here is decided from the videos' content and timing; a manifest in the scene
folder overrides the guesses. The result of every decision is written, with its reason, to
the ``role``, ``role_reason``, ``gripper_id``, ``pair_id`` and ``gripper_side`` columns of
the ``videos`` table (:mod:`umi_ops.ingest.videos`).

Content features (:func:`content_features`, streaming). The video is decoded with PyAV one
frame at a time and every k-th frame (about 3 per second, at least ~40 per video) is kept just
long enough to look for ArUco tags with ``cv2.aruco.ArucoDetector`` at full resolution (frames
under 480 px high are enlarged first; nothing is ever shrunk). Candidate squares that OpenCV
finds but cannot decode (tags of a few pixels, as in tiny virtual sessions) are matched
against every id of the dictionary (4 rotations) by normalized correlation of their 4x4
inner cells; a match needs a correlation of at least 0.75 and a lead of 0.1 over any other id
(matching the configured ids only made the tags of an unknown gripper pass for a known one). Per sampled frame we keep: which configured tags are seen, and for
each gripper whose two finger tags are both seen, the pixel distance between their centres
(it grows as the gripper opens); and the tags of the dictionary that are not configured, by the
number of sampled frames they are seen in (an unknown gripper's finger tags). The camera's motion is the mean gyroscope rate ``mean |ω|``
(rad/s) over the whole video.

Rules (:func:`assign_roles`), applied to the videos whose status is ``ok``:

1. **Gripper id.** Finger tag pair i of :class:`~umi_ops.config.TagConfig` is gripper i (UMI:
   ids 0/1 gripper 0, 6/7 gripper 1). A video's own gripper is the pair seen in the most
   sampled frames, when it is seen in at least 20% of them (and at least 2) and in at least
   twice as many frames as any other pair (the other gripper of a bimanual demo may be in
   view). Otherwise the id is inherited from the videos of the same camera serial (majority);
   else it is unknown (null); its reason then names the unconfigured tags seen in at least 20%
   of the sampled frames (the finger tags of a gripper missing from the tag config). A serial whose videos show two different grippers is reported
   in the ``role_reason`` of each of them.
2. **Gripper calibration.** The finger-tag distance of the video's gripper oscillates: its
   range (5th to 95th percentile) is at least 30% of its open value (95th percentile), and it
   crosses from below 30% to above 70% of that range and back at least 3 times (hysteresis
   cycle count); while the camera is comparatively still: ``mean |ω|`` at most
   max(0.15 rad/s, half the median ``mean |ω|`` of the scene's videos).
3. **Mapping**, per camera serial, among its videos that are not calibrations: the earliest
   one that (a) overlaps in time no non-calibration video of another camera (those are
   bimanual demos), (b) shows no gripper actuation (finger-tag distance range under 10% of
   the serial's calibration range, or of the video's own open distance when the serial has
   no calibration; a video whose finger tags are never measured passes), and (c) sees the
   table tag (the world frame of the map) in at least 5% of the sampled frames and at least
   2 of them. The UMI protocol records the mapping scan first; it need not be the longest
   video. Two cues that the protocol suggests are deliberately weak here: the table tag's
   visible fraction (in 160x120 virtual sessions the tag is a few pixels wide and found in
   only 10-40% of a mapping scan's frames, as often as in a demo) and motion (reported in
   the reason, not used: short virtual scans turn faster than demos). A serial without such
   a video has no mapping video.
4. **Demo**: every other video.
5. **Bimanual pairing.** Demos of different cameras whose ``[start_t_ns, end_t_ns]`` overlap
   (clocks are synced to 1/60 s; a tolerance of 0.1 s is allowed) form one demonstration:
   candidate pairs are joined greedily, largest overlap first, at most one video per camera
   per demonstration; ``pair_id`` = ``f"{scene}/pair{k:03d}"`` numbered by start time. The
   gripper with the smaller gripper id is ``gripper_side`` "left" (UMI's tags 0/1 are the left
   gripper), the other "right". Cameras are the distinct serials of the scene's ``ok`` videos
   (videos without a serial count as one camera). In a scene with two or more a demo that pairs with
   nothing gets status ``rejected`` ("no overlapping video from the other camera"); in a
   one-camera scene demos are single-gripper (``pair_id`` null, status ok).

Manifest (:func:`load_manifest`): ``<scene_dir>/manifest.yaml`` overrides the guesses::

    task: put the cup on the saucer with its handle to the left
    gripper_calibration_from: [2024-05-01_kitchen]
    videos:
      GH010001.MP4: {role: mapping, gripper_id: 0}
      GH010002.MP4: {role: gripper_calibration}
      GH010003.MP4: {gripper_id: 1}

``task`` (optional) is the instruction the scene's demonstrations carry out, stored with the
training datasets built from it (:func:`umi_ops.scenes.scene_task`). ``gripper_calibration_from``
(optional, a scene name or a list of them) names the scenes whose gripper calibrations a gripper without a
calibration video of its own in this scene may use (the newest ok one of the same finger tags): a declared
input, so a scene's widths never depend on which other scenes happen to have run. Keys of ``videos`` are file names of ``raw_videos/``; each entry may give ``role`` (one of :data:`ROLES`)
and/or ``gripper_id`` (int >= 0, or null for unknown). An overridden value says "manifest"
in ``role_reason``. A serial with a manifest mapping video gets no guessed one. The manifest
applies to usable videos only (it cannot make a broken file ``ok``); entries naming files
that are not in the scene are ignored. Unknown keys or values raise :class:`ManifestError`.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import yaml

from umi_ops.config import TagConfig
from umi_ops.ingest.decode import Decoded, recording_frames
from umi_ops.ingest.proxy import ProxyWriter, work_stride

__all__ = [
    "DEFAULT_TAGS",
    "MANIFEST_NAME",
    "ROLES",
    "ContentFeatures",
    "ManifestError",
    "RoleDecision",
    "TagSampler",
    "VideoFacts",
    "assign_roles",
    "content_features",
    "dominant_pair",
    "finger_cycles",
    "load_manifest",
]

ROLES = ("mapping", "gripper_calibration", "demo")
MANIFEST_NAME = "manifest.yaml"
NS_PER_S = 1_000_000_000
#: The default tags (UMI's gripper); a frozen config, safe to share.
DEFAULT_TAGS = TagConfig()

#: Sampling of frames for tag detection: about this many per second, at least MIN_SAMPLES per video.
SAMPLES_PER_S = 3.0
MIN_SAMPLES = 40
#: Frames lower than this are enlarged (integer factor) before detection; larger ones are used as they are.
DETECT_MIN_HEIGHT = 480
#: Low-resolution matching of undecoded candidates: max side (original px), correlation, lead.
LOWRES_MAX_SIDE_PX = 16.0
LOWRES_MIN_SCORE = 0.75
LOWRES_MIN_LEAD = 0.1

#: Starts the part of ``role_reason`` of a still video with finger tags in view whose fingers do not open and
#: close enough for a gripper calibration (a calibration recorded without working the gripper).
CALIBRATION_NEAR_MISS = "not a calibration"

#: Rule thresholds (see the module docstring).
GRIPPER_MIN_FRACTION = 0.2
CALIB_MIN_CYCLES = 3
CALIB_MIN_RELATIVE_RANGE = 0.3
CALIB_STILL_RAD_S = 0.15
MAPPING_MAX_ACTUATION = 0.1
MAPPING_MIN_TABLE_FRACTION = 0.05
MAPPING_MIN_TABLE_FRAMES = 2
PAIR_TOLERANCE_NS = 100_000_000


class ManifestError(ValueError):
    """A manifest file that cannot be used; the message names the file and the entry."""


# ------------------------------------------------------------------------------ tag detection


def _marker_cells(dictionary: Any, tag_id: int) -> npt.NDArray[np.float32]:
    """(6, 6) cells of a 4x4 marker with its 1-cell black border, 0 black / 1 white."""
    img = dictionary.generateImageMarker(tag_id, 6)
    return (np.asarray(img, dtype=np.float32) / 255.0).reshape(6, 6)


class TagSampler:
    """Finds the tags of a dictionary in single grayscale frames.

    ``detect(gray)`` returns ``{tag_id: (x, y)}`` for the configured tags (finger and table), tag
    centres in pixels of the given frame; ``detect_all(gray)`` also the set of other ids seen."""

    _CELL = 8  # canonical patch: px per cell

    def __init__(self, tags: TagConfig = DEFAULT_TAGS) -> None:
        name = tags.dictionary
        if not hasattr(cv2.aruco, name):
            raise ValueError(f"unknown ArUco dictionary {name!r} (expected a cv2.aruco name such as DICT_4X4_50)")
        self.dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
        self.detector = cv2.aruco.ArucoDetector(self.dictionary, cv2.aruco.DetectorParameters())
        small = cv2.aruco.DetectorParameters()
        small.polygonalApproxAccuracyRate = 0.05  # enlarged tiny tags have soft, rounded corners
        self.small_detector = cv2.aruco.ArucoDetector(self.dictionary, small)
        self.ids = tuple(sorted({i for pair in tags.finger_tag_ids for i in pair} | {tags.table_tag_id}))
        c = self._CELL
        s = 6 * c
        self._dst = np.array([[0, 0], [s, 0], [s, s], [0, s]], dtype=np.float32)
        self._inner = np.zeros((s, s), dtype=bool)
        self._inner[c:-c, c:-c] = True
        ids: list[int] = []
        rows: list[npt.NDArray[np.float64]] = []
        for tag_id in range(int(self.dictionary.bytesList.shape[0])):
            cells = _marker_cells(self.dictionary, tag_id)
            big = cv2.resize(cells, (s, s), interpolation=cv2.INTER_NEAREST)
            big = cv2.GaussianBlur(big, (0, 0), c / 2)  # what a tag of ~1 px per cell looks like
            for r in range(4):
                v = np.rot90(big, r)[self._inner].astype(np.float64)
                v -= v.mean()
                rows.append(v / np.linalg.norm(v))
                ids.append(tag_id)
        self._tmpl = np.stack(rows)  # (n_ids * 4, inner pixels), zero mean, unit norm
        self._tmpl_ids = np.array(ids)

    def _match(self, image: npt.NDArray[np.uint8], quad: npt.NDArray[np.float32]) -> tuple[int, float] | None:
        h = cv2.getPerspectiveTransform(quad.astype(np.float32), self._dst)
        s = 6 * self._CELL
        patch = cv2.warpPerspective(image, h, (s, s), flags=cv2.INTER_LINEAR).astype(np.float64)
        v = patch[self._inner]
        v = v - v.mean()
        norm = float(np.linalg.norm(v))
        border = patch[~self._inner].mean()
        if norm < 1e-6 or border >= patch[self._inner].mean():
            return None
        scores = self._tmpl @ (v / norm)
        best = int(np.argmax(scores))
        best_id = int(self._tmpl_ids[best])
        others = scores[self._tmpl_ids != best_id]
        lead = float(scores[best] - (others.max() if others.size else -1.0))
        if scores[best] < LOWRES_MIN_SCORE or lead < LOWRES_MIN_LEAD:
            return None
        return best_id, float(scores[best])

    def detect(self, gray: npt.NDArray[np.uint8]) -> dict[int, tuple[float, float]]:
        return self.detect_all(gray)[0]

    def detect_all(self, gray: npt.NDArray[np.uint8]) -> tuple[dict[int, tuple[float, float]], set[int]]:
        height = gray.shape[0]
        scale = max(1, math.ceil(DETECT_MIN_HEIGHT / max(height, 1)))
        image = gray
        if scale > 1:
            image = np.asarray(cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC), np.uint8)
        detector = self.detector if scale == 1 else self.small_detector
        corners, ids, rejected = detector.detectMarkers(image)
        found: dict[int, tuple[float, float, float]] = {}  # id -> (x, y, score)
        others: set[int] = set()
        if ids is not None:
            for quad, tag_id in zip(corners, ids.ravel(), strict=True):
                if int(tag_id) not in self.ids:
                    others.add(int(tag_id))
                else:
                    x, y = quad.reshape(4, 2).mean(axis=0) / scale
                    found[int(tag_id)] = (float(x), float(y), 2.0)
        for quad in rejected:
            q = quad.reshape(4, 2)
            side = float(np.linalg.norm(q - np.roll(q, 1, axis=0), axis=1).mean()) / scale
            if side > LOWRES_MAX_SIDE_PX:
                continue
            m = self._match(image, q.astype(np.float32))
            if m is None:
                continue
            low_id, score = m
            if low_id not in self.ids:
                others.add(low_id)
            elif low_id not in found or found[low_id][2] < score:
                cx, cy = q.mean(axis=0) / scale
                found[low_id] = (float(cx), float(cy), score)
        return {k: (v[0], v[1]) for k, v in sorted(found.items())}, others


# ------------------------------------------------------------------------------ features


@dataclass(frozen=True)
class ContentFeatures:
    """Cheap content features of one video (see the module docstring).

    ``pair_frames[i]``: sampled frames in which a tag of finger pair i was seen;
    ``distance_px``: (M,) finger-tag distance of the dominant pair, in sampled-frame order,
    over the M sampled frames where both its tags were seen; ``gyro_mean_rad_s``: mean |ω|
    (None without a gyroscope)."""

    n_sampled: int
    sample_step: int
    table_frames: int
    pair_frames: tuple[int, ...]
    distance_px: npt.NDArray[np.float64] = field(repr=False)
    gyro_mean_rad_s: float | None
    duration_s: float
    n_decoded: int = 0
    other_tag_frames: tuple[tuple[int, int], ...] = ()  # (unconfigured tag id, sampled frames), by id

    @property
    def table_fraction(self) -> float:
        return self.table_frames / self.n_sampled if self.n_sampled else 0.0

    @property
    def dominant_pair(self) -> int | None:
        """Index of the finger pair that is this video's own gripper, by the rule of the docstring."""
        return dominant_pair(self.pair_frames, self.n_sampled)

    @property
    def cycles(self) -> int:
        return finger_cycles(self.distance_px)

    @property
    def open_px(self) -> float | None:
        return float(np.percentile(self.distance_px, 95)) if self.distance_px.size else None

    @property
    def range_px(self) -> float | None:
        d = self.distance_px
        return float(np.percentile(d, 95) - np.percentile(d, 5)) if d.size else None


def dominant_pair(pair_frames: Sequence[int], n_sampled: int) -> int | None:
    """The finger pair seen in the most sampled frames, if in >= 20% of them (and >= 2) and in at
    least twice as many as any other pair; else None."""
    if not pair_frames or n_sampled == 0:
        return None
    order = sorted(range(len(pair_frames)), key=lambda i: (-pair_frames[i], i))
    top = order[0]
    n = pair_frames[top]
    second = pair_frames[order[1]] if len(order) > 1 else 0
    if n < max(2, GRIPPER_MIN_FRACTION * n_sampled) or n < 2 * second:
        return None
    return top


def finger_cycles(distance_px: npt.NDArray[np.float64]) -> int:
    """Open/close cycles of a finger-tag distance series: hysteresis at 30% and 70% of its
    5th-95th percentile range; 0 when the range is under 30% of the open (95th) value."""
    d = np.asarray(distance_px, dtype=np.float64)
    if d.size < 4:
        return 0
    lo, hi = float(np.percentile(d, 5)), float(np.percentile(d, 95))
    if hi <= 0 or hi - lo < CALIB_MIN_RELATIVE_RANGE * hi:
        return 0
    low, high = lo + 0.3 * (hi - lo), lo + 0.7 * (hi - lo)
    state: int | None = None
    transitions = 0
    for v in d:
        s = 0 if v < low else 1 if v > high else None
        if s is None:
            continue
        if state is not None and s != state:
            transitions += 1
        state = s
    return transitions // 2


def sample_step(fps: float, n_frames: int) -> int:
    """Keep every k-th frame: about SAMPLES_PER_S per second, at least MIN_SAMPLES per video."""
    by_rate = max(1, round(fps / SAMPLES_PER_S)) if fps > 0 else 1
    by_count = max(1, n_frames // MIN_SAMPLES)
    return max(1, min(by_rate, by_count))


def content_features(
    path: str | Path | Sequence[str | Path],
    *,
    fps: float,
    n_frames: int,
    gyro_xyz: npt.NDArray[np.float64] | None,
    duration_s: float,
    tags: TagConfig = DEFAULT_TAGS,
    sampler: TagSampler | None = None,
    proxy: ProxyWriter | None = None,
) -> ContentFeatures:
    """Decode ``path`` frame by frame and measure the tag features of every k-th frame.

    ``path`` may list the chapter files of one recording, decoded in order as one video. With a
    ``proxy`` (:class:`~umi_ops.ingest.proxy.ProxyWriter`, open) every frame also goes into the
    working-resolution proxy, and the features are measured on the working-resolution frames (what
    later stages see). Only the current frame is alive at any time, so memory does not grow with
    the video's length. ``gyro_xyz`` (N, 3) rad/s (any frame). Raises ``av.error.FFmpegError`` (or
    ``ValueError``) when the video data cannot be decoded."""
    sampler = sampler or TagSampler(tags)
    n_pairs = len(tags.finger_tag_ids)
    step = sample_step(fps, n_frames)
    if proxy is not None:  # the samples are frames the proxy keeps (measured at its resolution)
        step = work_stride(step, proxy.step)
    pair_frames = [0] * n_pairs
    table_frames = 0
    n_sampled = 0
    distances: list[list[float]] = [[] for _ in range(n_pairs)]
    other_frames: Counter[int] = Counter()
    paths = [path] if isinstance(path, (str, Path)) else list(path)
    counts = Decoded()
    # frames the proxy does not keep and no other frame is predicted from are not decoded (umi_ops.ingest.decode)
    for i, frame in recording_frames(paths, keep_every=proxy.step if proxy is not None else 1, stats=counts):
        small = proxy.add(frame, gray=i % step == 0, index=i) if proxy is not None else None
        if i % step:
            continue
        gray = small if small is not None else np.asarray(frame.to_ndarray(format="gray"), dtype=np.uint8)
        seen, others = sampler.detect_all(gray)
        other_frames.update(others)
        del gray
        n_sampled += 1
        table_frames += tags.table_tag_id in seen
        for k, (a, b) in enumerate(tags.finger_tag_ids):
            if a in seen or b in seen:
                pair_frames[k] += 1
            if a in seen and b in seen:
                (xa, ya), (xb, yb) = seen[a], seen[b]
                distances[k].append(math.hypot(xa - xb, ya - yb))
    own = dominant_pair(pair_frames, n_sampled)
    return ContentFeatures(
        n_sampled=n_sampled,
        sample_step=step,
        table_frames=table_frames,
        pair_frames=tuple(pair_frames),
        distance_px=np.asarray(distances[own] if own is not None else [], dtype=np.float64),
        gyro_mean_rad_s=(
            float(np.linalg.norm(gyro_xyz, axis=1).mean()) if gyro_xyz is not None and len(gyro_xyz) else None
        ),
        duration_s=duration_s,
        n_decoded=counts.decoded + counts.skipped,
        other_tag_frames=tuple(sorted(other_frames.items())),
    )


def _other_tags_hint(f: ContentFeatures, tags: TagConfig) -> str:
    """For a video that misses the table tag: the unconfigured tags it sees often (a table tag of another id?)."""
    finger = {i for pair in tags.finger_tag_ids for i in pair}
    often = [(i, n) for i, n in f.other_tag_frames if i not in finger and n >= max(2, GRIPPER_MIN_FRACTION * f.n_sampled)]
    if not often:
        return ""
    listing = ", ".join(f"{i} in {n}" for i, n in often)
    return f", but tag {listing} of them: is the table tag another id than the config's?"


def _unknown_gripper_reason(f: ContentFeatures, tags: TagConfig) -> str:
    """Why a video has no gripper: no finger tags at all, or tags that no configured gripper has."""
    frequent = [(i, n) for i, n in f.other_tag_frames if i != tags.table_tag_id
                and n >= max(2, GRIPPER_MIN_FRACTION * f.n_sampled)]
    if not frequent:
        return "gripper unknown: no finger tags seen"
    listing = ", ".join(f"{i} in {n}/{f.n_sampled}" for i, n in frequent)
    pairs = " and ".join(f"{a},{b}" for a, b in tags.finger_tag_ids)
    return (f"gripper unknown: tags {listing} sampled frames are not the finger tags of any configured gripper "
            f"({pairs}): a gripper missing from the tag config")


def no_mapping_reason(videos: Sequence[Mapping[str, Any]]) -> str:
    """Why a scene has no mapping video, from its ``videos`` rows: per camera, what its first video
    (the one the protocol records as the mapping scan) lacks."""
    first: dict[str, Mapping[str, Any]] = {}
    for r in sorted(videos, key=lambda r: (r["start_t_ns"] or 0, r["file_name"])):
        if r["status"] == "ok" and r["role"] == "demo":
            first.setdefault(str(r["camera_serial"]), r)
    why = "; ".join(f"{r['file_name']} (first video of camera {serial}): {str(r['role_reason']).split('; ')[0]}"
                    for serial, r in sorted(first.items()))
    return ("no usable mapping video in the scene" + (f": {why}" if why else " (see videos.role / videos.error)")
            + ". Record the mapping scan first, the table tag in view, or name it in manifest.yaml (role: mapping)")


def calibration_near_misses(videos: Sequence[Mapping[str, Any]], gripper_id: int) -> list[str]:
    """``"<file>: <why not>"`` for the videos of a gripper that look like a calibration attempt that failed."""
    out = []
    for r in videos:
        if r["gripper_id"] == gripper_id and r["role"] == "demo":
            miss = [part for part in str(r["role_reason"] or "").split("; ") if part.startswith(CALIBRATION_NEAR_MISS)]
            out += [f"{r['file_name']}: {m}" for m in miss]
    return out


# ------------------------------------------------------------------------------ manifest


def _manifest_entries(manifest: Mapping[str, Any] | None, where: str = "manifest") -> dict[str, dict[str, Any]]:
    """Validated ``{file_name: {"role"?: str, "gripper_id"?: int | None}}`` of a manifest dict."""
    if manifest is None:
        return {}
    if not isinstance(manifest, Mapping):
        raise ManifestError(f"{where}: expected a mapping with a 'videos' key, got {type(manifest).__name__}")
    unknown = set(manifest) - {"videos", "task", "gripper_calibration_from"}
    if unknown:
        raise ManifestError(f"{where}: unknown top-level keys {sorted(unknown)} (expected 'videos', 'task' and "
                            "'gripper_calibration_from')")
    sources = manifest.get("gripper_calibration_from")
    if sources is not None and not (isinstance(sources, str) and sources.strip() or isinstance(sources, list) and all(
            isinstance(x, str) and x.strip() for x in sources)):
        raise ManifestError(f"{where}: 'gripper_calibration_from' must be a scene name or a list of scene names, "
                            f"got {sources!r}")
    task = manifest.get("task")
    if task is not None and (not isinstance(task, str) or not task.strip()):
        raise ManifestError(f"{where}: 'task' must be a non-empty text, got {task!r}")
    videos = manifest.get("videos") or {}
    if not isinstance(videos, Mapping):
        raise ManifestError(f"{where}: 'videos' must map file names to entries, got {type(videos).__name__}")
    out: dict[str, dict[str, Any]] = {}
    for name, entry in videos.items():
        if not isinstance(entry, Mapping):
            raise ManifestError(f"{where}: entry {name!r} must be a mapping, got {entry!r}")
        bad = set(entry) - {"role", "gripper_id"}
        if bad:
            raise ManifestError(f"{where}: entry {name!r} has unknown keys {sorted(bad)} (expected role, gripper_id)")
        e: dict[str, Any] = {}
        if "role" in entry:
            if entry["role"] not in ROLES:
                raise ManifestError(f"{where}: entry {name!r}: role must be one of {ROLES}, got {entry['role']!r}")
            e["role"] = entry["role"]
        if "gripper_id" in entry:
            g = entry["gripper_id"]
            if g is not None and (isinstance(g, bool) or not isinstance(g, int) or g < 0):
                raise ManifestError(f"{where}: entry {name!r}: gripper_id must be an int >= 0 or null, got {g!r}")
            e["gripper_id"] = g
        out[str(name)] = e
    return out


def load_manifest(scene_dir: str | Path) -> dict[str, Any] | None:
    """``scene_dir/manifest.yaml`` as a validated dict (format in the module docstring), or
    None when the scene has no manifest. Raises :class:`ManifestError` for an invalid file."""
    p = Path(scene_dir) / MANIFEST_NAME
    if not p.is_file():
        return None
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        raise ManifestError(f"{p}: cannot read the manifest ({e})") from e
    if data is None:
        return {"videos": {}}
    _manifest_entries(data, str(p))
    return dict(data)


# ------------------------------------------------------------------------------ rules


@dataclass(frozen=True)
class VideoFacts:
    """What the rules need of one ``ok`` video: times on the camera clock (ns) and features."""

    file_name: str
    serial: str | None
    start_t_ns: int
    end_t_ns: int
    features: ContentFeatures


@dataclass
class RoleDecision:
    """The outcome for one video; ``status`` is "ok" or "rejected" (then ``error`` says why)."""

    role: str = "demo"
    reasons: list[str] = field(default_factory=list)
    gripper_id: int | None = None
    finger_tag_ids: str | None = None
    pair_id: str | None = None
    gripper_side: str | None = None
    status: str = "ok"
    error: str | None = None

    @property
    def role_reason(self) -> str:
        return "; ".join(self.reasons)


def _camera(v: VideoFacts) -> str:
    return v.serial if v.serial is not None else "(no serial)"


def _overlap_ns(a: VideoFacts, b: VideoFacts) -> int:
    return min(a.end_t_ns, b.end_t_ns) - max(a.start_t_ns, b.start_t_ns)


def _is_still(f: ContentFeatures, scene_median: float | None) -> bool:
    if f.gyro_mean_rad_s is None:
        return True
    limit = max(CALIB_STILL_RAD_S, 0.5 * scene_median) if scene_median is not None else CALIB_STILL_RAD_S
    return f.gyro_mean_rad_s <= limit


def _motion(f: ContentFeatures) -> str:
    return f"mean |ω| {f.gyro_mean_rad_s:.2f} rad/s" if f.gyro_mean_rad_s is not None else "no gyroscope"


def assign_roles(
    scene: str,
    videos: Sequence[VideoFacts],
    *,
    tags: TagConfig = DEFAULT_TAGS,
    manifest: Mapping[str, Any] | None = None,
) -> list[RoleDecision]:
    """One :class:`RoleDecision` per video of ``videos`` (same order), by the module's rules."""
    entries = _manifest_entries(manifest)
    n = len(videos)
    out = [RoleDecision() for _ in range(n)]
    gyros = [v.features.gyro_mean_rad_s for v in videos if v.features.gyro_mean_rad_s is not None]
    median_gyro = float(np.median(gyros)) if gyros else None
    by_serial: dict[str, list[int]] = {}
    for i, v in enumerate(videos):
        by_serial.setdefault(_camera(v), []).append(i)

    _assign_grippers(videos, out, entries, tags, by_serial)
    fixed = _assign_calibrations(videos, out, entries, median_gyro)
    _assign_mapping(videos, out, fixed, by_serial, tags)
    _pair_demos(scene, videos, out, by_serial)
    return out


def _assign_grippers(videos: Sequence[VideoFacts], out: list[RoleDecision], entries: Mapping[str, Mapping[str, Any]],
                     tags: TagConfig, by_serial: Mapping[str, list[int]]) -> None:
    """1. Gripper ids: own evidence, then the camera's majority, then the manifest."""
    own: list[int | None] = [v.features.dominant_pair for v in videos]
    for i, v in enumerate(videos):
        f, d = v.features, out[i]
        if own[i] is not None:
            g = own[i]
            assert g is not None
            d.gripper_id = g
            ids = tags.finger_tag_ids[g]
            d.reasons.append(
                f"gripper {g}: finger tags {ids[0]},{ids[1]} in {f.pair_frames[g]}/{f.n_sampled} sampled frames"
            )
    for serial, idx in by_serial.items():
        seen: Counter[int] = Counter(g for g in (own[i] for i in idx) if g is not None)
        if len(seen) > 1:
            listing = " and ".join(str(g) for g in sorted(seen))
            for i in idx:
                out[i].reasons.append(f"camera {serial} seen with gripper ids {listing}")
        if seen:
            inherited, _ = min(seen.items(), key=lambda kv: (-kv[1], kv[0]))
            donors = [videos[i].file_name for i in idx if own[i] == inherited]
            for i in idx:
                if own[i] is None:
                    out[i].gripper_id = inherited
                    out[i].reasons.append(f"gripper {inherited}: inherited from camera {serial} ({', '.join(donors)})")
    for i, v in enumerate(videos):
        e = entries.get(v.file_name, {})
        if "gripper_id" in e:
            out[i].gripper_id = e["gripper_id"]
            out[i].reasons.append(f"gripper {e['gripper_id']}: manifest")
        elif out[i].gripper_id is None:
            out[i].reasons.append(_unknown_gripper_reason(v.features, tags))
        g = out[i].gripper_id
        if g is not None and g < len(tags.finger_tag_ids):
            a, b = tags.finger_tag_ids[g]
            out[i].finger_tag_ids = f"{a},{b}"



def _assign_calibrations(videos: Sequence[VideoFacts], out: list[RoleDecision],
                         entries: Mapping[str, Mapping[str, Any]], median_gyro: float | None) -> list[bool]:
    """2. Calibration videos (and the manifest's roles); per video, whether its role is now fixed."""
    n = len(videos)
    fixed = [False] * n
    for i, v in enumerate(videos):
        f, d = v.features, out[i]
        e = entries.get(v.file_name, {})
        if "role" in e:
            d.role = e["role"]
            d.reasons.insert(0, f"{d.role}: manifest")
            fixed[i] = True
            continue
        cycles = f.cycles
        if cycles >= CALIB_MIN_CYCLES and _is_still(f, median_gyro):
            d.role = "gripper_calibration"
            d.reasons.insert(0, f"gripper_calibration: finger tags open and close {cycles} times, camera still "
                                f"({_motion(f)})")
            fixed[i] = True
        elif cycles >= CALIB_MIN_CYCLES:
            d.reasons.append(f"not a calibration: {cycles} finger cycles but the camera moves ({_motion(f)})")
        elif _is_still(f, median_gyro) and f.dominant_pair is not None and f.distance_px.size >= 4:
            d.reasons.append(f"{CALIBRATION_NEAR_MISS}: the camera is still with the finger tags in view, but the "
                             f"fingers open and close {cycles} times (a calibration needs {CALIB_MIN_CYCLES}, "
                             f"finger-tag distance {np.percentile(f.distance_px, 5):.1f}-{f.open_px:.1f} px)")

    return fixed


def _assign_mapping(videos: Sequence[VideoFacts], out: list[RoleDecision], fixed: list[bool],
                    by_serial: Mapping[str, list[int]], tags: TagConfig) -> None:
    """3. The mapping video of each camera; every other video not fixed stays a demo, saying why."""
    n = len(videos)
    def calib_range(idx: list[int]) -> float | None:
        ranges = [videos[i].features.range_px for i in idx if out[i].role == "gripper_calibration"]
        vals = [r for r in ranges if r is not None and r > 0]
        return max(vals) if vals else None

    why: dict[int, str] = {}
    for serial, idx in by_serial.items():
        if any(out[i].role == "mapping" for i in idx):
            continue
        ref_range = calib_range(idx)
        best: int | None = None
        for i in sorted(idx, key=lambda j: (videos[j].start_t_ns, videos[j].file_name)):
            if fixed[i]:
                continue
            v, f = videos[i], videos[i].features
            partner = next(
                (videos[j].file_name for j in range(n)
                 if _camera(videos[j]) != serial and out[j].role != "gripper_calibration"
                 and _overlap_ns(v, videos[j]) > 0),
                None,
            )
            if partner is not None:
                why[i] = f"overlaps {partner} of another camera"
                continue
            rng = f.range_px
            ref = ref_range if ref_range is not None else f.open_px
            if rng is not None and ref is not None and ref > 0 and rng >= MAPPING_MAX_ACTUATION * ref:
                why[i] = f"gripper actuates ({rng:.1f} px of {ref:.1f} px)"
                continue
            if f.table_fraction < MAPPING_MIN_TABLE_FRACTION or f.table_frames < MAPPING_MIN_TABLE_FRAMES:
                why[i] = (f"table tag (id {tags.table_tag_id}) in only {f.table_frames} of {f.n_sampled} sampled "
                          f"frames{_other_tags_hint(f, tags)}")
                continue
            best = i
            break
        if best is not None:
            f = videos[best].features
            out[best].role = "mapping"
            out[best].reasons.insert(
                0,
                f"mapping: first video of camera {serial} with the table tag in view ({f.table_fraction:.0%} of "
                f"sampled frames), no gripper actuation, no other camera recording ({_motion(f)})",
            )
    mapping_of = {
        s: videos[i].file_name for s, idx in by_serial.items() for i in idx if out[i].role == "mapping"
    }
    for i in range(n):
        if out[i].role == "demo" and not fixed[i]:
            if i in why:
                extra = f" ({why[i]})"
            elif _camera(videos[i]) in mapping_of:
                extra = f" (camera's mapping video is {mapping_of[_camera(videos[i])]})"
            else:
                extra = ""
            out[i].reasons.insert(0, f"demo: not calibration, not mapping{extra}")



def _pair_demos(scene: str, videos: Sequence[VideoFacts], out: list[RoleDecision],
                by_serial: Mapping[str, list[int]]) -> None:
    """4. Bimanual pairing: demos of different cameras that overlap in time, most overlap first; in a scene of
    two or more cameras a demo that pairs with nothing is rejected."""
    n = len(videos)
    cameras = sorted(by_serial)
    demos = [i for i in range(n) if out[i].role == "demo"]
    edges: list[tuple[int, int, int]] = []
    for a_pos, i in enumerate(demos):
        for j in demos[a_pos + 1:]:
            if _camera(videos[i]) == _camera(videos[j]):
                continue
            ov = _overlap_ns(videos[i], videos[j])
            if ov > -PAIR_TOLERANCE_NS:
                edges.append((ov, i, j))
    edges.sort(key=lambda e: (-e[0], videos[e[1]].file_name, videos[e[2]].file_name))
    group_of = {i: i for i in demos}
    members: dict[int, list[int]] = {i: [i] for i in demos}
    for _ov, i, j in edges:
        gi, gj = group_of[i], group_of[j]
        if gi == gj:
            continue
        cams_i = {_camera(videos[k]) for k in members[gi]}
        if any(_camera(videos[k]) in cams_i for k in members[gj]):
            continue
        for k in members[gj]:
            group_of[k] = gi
        members[gi].extend(members.pop(gj))
    groups = sorted(
        (sorted(m, key=lambda k: videos[k].file_name) for m in members.values() if len(m) > 1),
        key=lambda m: (min(videos[k].start_t_ns for k in m), videos[m[0]].file_name),
    )
    for k, m in enumerate(groups):
        pid = f"{scene}/pair{k:03d}"
        gids = [out[i].gripper_id for i in m]
        known = [g for g in gids if g is not None]
        sides_ok = len(known) == len(m) and len(set(known)) == len(m)
        for i in m:
            d = out[i]
            d.pair_id = pid
            others = ", ".join(videos[j].file_name for j in m if j != i)
            ov_s = min(_overlap_ns(videos[i], videos[j]) for j in m if j != i) / NS_PER_S
            d.reasons.append(f"bimanual {pid} with {others} (overlap {ov_s:.2f} s)")
            if sides_ok and d.gripper_id is not None:
                d.gripper_side = "left" if d.gripper_id == min(known) else "right"
                d.reasons.append(f"gripper {d.gripper_id} is {d.gripper_side} (smaller gripper id = left)")
            else:
                d.reasons.append(f"sides unknown: gripper ids {gids} are not distinct and known")
    if len(cameras) >= 2:
        for i in demos:
            if out[i].pair_id is None:
                d = out[i]
                d.status = "rejected"
                d.error = (f"{videos[i].file_name}: no overlapping video from the other camera "
                           f"(scene has cameras {', '.join(cameras)})")
                d.reasons.append("rejected: no overlapping video from the other camera")


def calibration_sources(scene_dir: str | Path) -> list[str]:
    """The scenes ``scene_dir``'s manifest lets its grippers borrow a calibration from (``gripper_calibration_from``;
    none without a manifest or the key). Raises :class:`ManifestError` for an invalid manifest."""
    manifest = load_manifest(scene_dir) or {}
    sources = manifest.get("gripper_calibration_from") or []
    return [sources.strip()] if isinstance(sources, str) else [str(x).strip() for x in sources]

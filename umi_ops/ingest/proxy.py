"""Decode each recording once: the working-resolution copy (*proxy*) that every later stage reads.

A UMI user's GoPro records 2704x2028 at 59.94 fps; decoding that is the dominant cost of the whole
chain on a CPU (about 12 frames/s on two cores). Ingest already decodes every frame once (the tag
features of :func:`umi_ops.ingest.roles.content_features`); while it does, each frame is resized to
the *working resolution* (:data:`WORK_WIDTH` wide, the aspect kept; at most :data:`WORK_FPS` frames a second,
so every other frame of a 59.94 fps recording) and encoded into a proxy MP4
that tag detection, mapping, localization, the dataset build and the episode viewer decode instead,
at a fraction of the cost. A recording split into chapter files (GH01xxxx, GH02xxxx, ...) gets one
proxy holding its frames in order, so later stages see one continuous video.

The proxy is written only where it helps: a recording at or below the working resolution in one
file is read as it is (the default virtual camera's 640x480: no extra work, no extra file).
Deterministic: the same input gives byte-identical proxies (one encoder thread, fixed settings).
Written atomically (a hidden temporary file tagged with the writer's pid, renamed when complete).

Why 640 px wide: tag detection and SLAM are measured at that resolution (widths under 1 mm, SLAM
about 1 mm on the default camera); ``benchmarks/fidelity_speed.py --work-width`` measures other
choices against speed on a HERO9-fidelity session (README, "Full-fidelity footage").
"""

from __future__ import annotations

import os
import queue
import tempfile
import threading
from collections.abc import Mapping
from fractions import Fraction
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import av
import numpy as np
from numpy.typing import NDArray

from umi_ops.artifacts import sweep_dead_temps, temp_prefix
from umi_ops.numeric import rate_stride

__all__ = [
    "PROXY_CRF", "PROXY_PRESET", "WORK_FPS", "WORK_WIDTH", "ProxyWriter", "needs_proxy", "proxy_step", "shrink",
    "work_size", "work_source", "work_step", "work_stride",
]

#: Width of the working resolution (pixels); the height keeps the recording's aspect ratio. The environment
#: variable ``UMI_WORK_WIDTH`` sets another (``benchmarks/fidelity_speed.py --work-width`` measures them).
WORK_WIDTH = int(os.environ.get("UMI_WORK_WIDTH", "640"))
#: Frames a second the proxy keeps at most: the stages look at fewer (tags, the SLAM front end and map keyframes at
#: about 15; the inertial smoother carries the pose across the frames between), and episode steps take frames the
#: proxy holds, at most 1/60 s from their grid times at 30 (UMI's bimanual sync). So a 59.94 fps recording's proxy
#: holds every other frame (:func:`proxy_step`): half the resizing and encoding at ingest (ingest does not even
#: decode the others where the stream allows, :mod:`umi_ops.ingest.decode`), half the decoding in every later stage.
#: ``UMI_WORK_FPS`` sets another rate (0: every frame).
WORK_FPS = float(os.environ.get("UMI_WORK_FPS", "30"))
#: Constant quality of the proxy's H.264 (near-lossless at this size: 50 dB PSNR against the resized frame).
PROXY_CRF = 12
#: x264's fastest preset (no CABAC, no B-frames): measured at 640x480 against ``veryfast``, about 1 ms a frame to
#: encode instead of 3 and 1.3 ms to decode instead of 2.1 (the proxy is decoded by four later stages), for files
#: five times larger (about 22 kB a frame, 10 Mbit/s at 59.94 fps).
PROXY_PRESET = "ultrafast"


def work_size(width: int, height: int, work_width: int = WORK_WIDTH) -> tuple[int, int]:
    """The working resolution of a ``width`` x ``height`` recording (even sizes, aspect kept)."""
    if width <= work_width:
        return width, height
    h = round(height * work_width / width / 2) * 2
    return work_width, max(h, 2)


def proxy_step(fps: float, work_fps: float = WORK_FPS) -> int:
    """Every how many frames of a ``fps`` recording its proxy keeps one (2 at 59.94 fps, 1 at 29.97 fps)."""
    return rate_stride(fps, work_fps)


def work_step(row: Mapping[str, Any]) -> int:
    """For a ``videos`` row: the file later stages decode (:func:`work_source`) holds every this many frames of the
    recording, frame ``k`` of the file being the recording's frame ``k * step`` (``work_step``; 1 when the table
    does not say)."""
    return int(row.get("work_step") or 1)


def work_stride(stride: int, step: int) -> int:
    """The stride, in the recording's frames, that a reader of a file holding every ``step``-th frame uses when it
    wants every ``stride``-th: the nearest multiple of ``step`` at or above ``stride``."""
    return step * max(1, -(-max(stride, 1) // step))


def needs_proxy(width: int, height: int, n_chapters: int = 1, work_width: int = WORK_WIDTH) -> bool:
    """Whether a recording is read through a proxy: above the working resolution, or split in chapters."""
    return n_chapters > 1 or work_size(width, height, work_width) != (width, height)


class ProxyWriter:
    """Encodes decoded frames, resized to ``width`` x ``height``, into the proxy MP4 at ``path``: every ``step``-th
    frame of a recording of ``fps`` frames a second (the proxy's rate is ``fps / step``).

    Use as a context manager: the file appears under its name only when the block ends without an
    error. :meth:`add` takes each PyAV frame of the recording in turn (any pixel format) and returns the
    working-resolution gray image (the Y plane) of the frames it keeps for whoever needs it."""

    def __init__(self, path: Path, width: int, height: int, fps: Fraction, step: int = 1) -> None:
        self.path = Path(path)
        self.width, self.height, self.step = int(width), int(height), max(1, int(step))
        self.fps = Fraction(fps) / self.step  # the proxy's frame rate
        self.n = 0  # frames encoded
        self.seen = 0  # frames of the recording given to add
        self._tmp: Path | None = None
        self._container: av.container.OutputContainer | None = None
        self._stream: av.video.stream.VideoStream | None = None
        # The encoder runs in its own thread (PyAV lets go of the GIL while it codes), beside the decoder's
        # threads, which leave part of a core idle; frames reach it in order, so the bytes do not change.
        self._queue: queue.Queue[av.VideoFrame | None] = queue.Queue(maxsize=16)
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None

    def __enter__(self) -> Self:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        sweep_dead_temps(self.path.parent)
        fd, tmp = tempfile.mkstemp(prefix=temp_prefix(self.path.name), suffix=".partial", dir=self.path.parent)
        os.close(fd)
        self._tmp = Path(tmp)
        self._container = av.open(str(self._tmp), mode="w", format="mp4")
        s = self._container.add_stream("libx264", rate=self.fps)
        s.width, s.height, s.pix_fmt = self.width, self.height, "yuv420p"
        s.thread_count = 1  # one thread: the same bytes on every machine and run
        s.options = {"crf": str(PROXY_CRF), "preset": PROXY_PRESET, "threads": "1"}
        self._stream = s
        self._thread = threading.Thread(target=self._encode_all, name=f"proxy {self.path.name}", daemon=True)
        self._thread.start()
        return self

    def _encode_all(self) -> None:
        assert self._container is not None and self._stream is not None
        try:
            while (frame := self._queue.get()) is not None:
                for pkt in self._stream.encode(frame):
                    self._container.mux(pkt)
            for pkt in self._stream.encode(None):
                self._container.mux(pkt)
        except BaseException as e:  # noqa: BLE001 - whatever it is, the caller's thread re-raises it
            self._error = e
            while self._queue.get() is not None:  # let the producer finish
                pass

    def add(self, frame: av.VideoFrame, gray: bool = True, index: int | None = None) -> NDArray[np.uint8] | None:
        """Take a frame of the recording, ``index`` (its frame number; None: the one after the last given): encode
        it when the proxy keeps it (every ``step``-th), and return its working-resolution gray image (H, W) uint8
        (None when not ``gray`` or not kept). Frames come in order; ones the proxy does not keep may be left out
        (:func:`umi_ops.ingest.decode.recording_frames` does not decode them)."""
        assert self._container is not None and self._stream is not None, "use ProxyWriter as a context manager"
        k = self.seen if index is None else int(index)
        if k < self.seen:
            raise ValueError(f"{self.path.name}: frame {k} given after frame {self.seen - 1}")
        self.seen = k + 1
        if k % self.step:
            return None
        if k // self.step != self.n:
            raise ValueError(f"{self.path.name}: frame {k} given, but the proxy's frame {self.n} (the recording's "
                             f"frame {self.n * self.step}) was not")
        small = shrink(frame, self.width, self.height)
        small.pts = self.n
        small.time_base = 1 / self.fps
        image = np.asarray(small.to_ndarray(format="gray"), dtype=np.uint8) if gray else None
        if self._error is not None:
            raise self._error
        self._queue.put(small)
        self.n += 1
        return image

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if self._thread is not None:
            self._queue.put(None)
            self._thread.join()
        container, self._container = self._container, None
        tmp = self._tmp
        if tmp is None:  # never entered
            return
        try:
            if container is not None:
                container.close()
            if self._error is not None and exc_type is None:
                raise self._error
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        if exc_type is not None or self.n == 0:
            tmp.unlink(missing_ok=True)
            return
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, self.path)


def shrink(frame: av.VideoFrame, width: int, height: int) -> av.VideoFrame:
    """``frame`` resized to ``width`` x ``height`` as a ``yuv420p`` frame by FFmpeg's area scaler (anti-aliased;
    a full-range ``yuvj420p`` frame, a real GoPro's, is turned to the video range). Measured against Gaussian
    pyramid halvings in OpenCV: the same CPU time (3.4 ms a 2.7K frame), and the pyramid's softer picture cost
    0.3 mm / 0.07 deg of SLAM error on the HERO9 session (README, "Real GoPro fidelity")."""
    return frame.reformat(width=width, height=height, format="yuv420p", interpolation="AREA")


def work_source(row: Mapping[str, Any]) -> tuple[Path, int, int]:
    """``(file, width, height)`` that later stages decode for a ``videos`` row: its proxy when ingest
    wrote one (``work_path``), else the recording itself (``path``)."""
    path = row.get("work_path") or row["path"]
    w = row.get("work_width") or row["width"]
    h = row.get("work_height") or row["height"]
    return Path(str(path)), int(w), int(h)

"""RGB frames of source MP4s by frame index, decoded sequentially (PyAV), never the whole video.

A :class:`VideoFrames` keeps one decoder open and moves forward; asking for an earlier frame
reopens the file. Frame ``k`` is the ``k``-th frame the decoder returns, as
:func:`umi_ops.markers.detect.iter_gray_frames` counts them. :class:`FramePool` keeps a few
readers open, keyed by ``video_id``.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Iterator
from pathlib import Path
from typing import Self

import av
import numpy as np
from numpy.typing import NDArray

__all__ = ["FramePool", "VideoFrames", "VideoReadError"]


class VideoReadError(RuntimeError):
    """A source video is missing, unreadable, or lacks a requested frame; the message names the file."""


class VideoFrames:
    """Frames of one video by index, for non-decreasing indices (decreasing ones reopen the file)."""

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise VideoReadError(f"{self.path}: video file not found")
        self._container: av.container.InputContainer | None = None
        self._frames: Iterator[av.VideoFrame] | None = None
        self._next = 0  # index of the next frame the decoder returns
        self._last: tuple[int, NDArray[np.uint8]] | None = None
        self.reopens = 0

    def _open(self) -> None:
        self.close()
        try:
            self._container = av.open(str(self.path))
            if not self._container.streams.video:
                raise VideoReadError(f"{self.path}: no video stream")
            stream = self._container.streams.video[0]
            stream.thread_type = "AUTO"
            self._frames = self._container.decode(stream)
        except av.error.FFmpegError as e:
            self.close()
            raise VideoReadError(f"{self.path}: cannot open the video: {e}") from e
        self._next = 0

    def get(self, idx: int) -> NDArray[np.uint8]:
        """Frame ``idx`` as (H, W, 3) uint8 RGB."""
        if idx < 0:
            raise VideoReadError(f"{self.path}: frame index {idx} is negative")
        if self._last is not None and self._last[0] == idx:
            return self._last[1]
        if self._frames is None or idx < self._next:
            if self._frames is not None:
                self.reopens += 1
            self._open()
        assert self._frames is not None
        frame: av.VideoFrame | None = None
        try:
            while self._next <= idx:
                frame = next(self._frames)
                self._next += 1
        except StopIteration:
            n = self._next
            self.close()
            raise VideoReadError(f"{self.path}: frame {idx} requested, but the video has only {n} frames") from None
        except av.error.FFmpegError as e:
            self.close()
            raise VideoReadError(f"{self.path}: decoding failed before frame {idx}: {e}") from e
        assert frame is not None
        rgb = np.asarray(frame.to_ndarray(format="rgb24"), dtype=np.uint8)
        self._last = (idx, rgb)
        return rgb

    def close(self) -> None:
        if self._container is not None:
            self._container.close()
        self._container = None
        self._frames = None
        self._last = None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class FramePool:
    """Open :class:`VideoFrames` by ``video_id`` (at most ``max_open`` at once, least recently used closed).

    ``steps``: per video, its file holds every this many frames of the recording (``videos.work_step``, a proxy's);
    :meth:`get` takes the recording's frame index and returns the file's nearest frame."""

    def __init__(self, paths: dict[str, Path], max_open: int = 4, steps: dict[str, int] | None = None) -> None:
        self._paths = paths
        self._steps = steps or {}
        self._max_open = max_open
        self._open: OrderedDict[str, VideoFrames] = OrderedDict()

    def reader(self, video_id: str) -> VideoFrames:
        if video_id in self._open:
            self._open.move_to_end(video_id)
            return self._open[video_id]
        if video_id not in self._paths:
            raise VideoReadError(f"video {video_id!r} is not in the videos table")
        r = VideoFrames(self._paths[video_id])
        self._open[video_id] = r
        while len(self._open) > self._max_open:
            _, old = self._open.popitem(last=False)
            old.close()
        return r

    def get(self, video_id: str, idx: int) -> NDArray[np.uint8]:
        step = self._steps.get(video_id, 1)
        return self.reader(video_id).get(idx if step == 1 else round(idx / step))

    def close(self) -> None:
        for r in self._open.values():
            r.close()
        self._open.clear()

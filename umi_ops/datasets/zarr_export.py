"""UMI's zarr replay buffer, written episode by episode, and its reader.

Layout (UMI's ``ReplayBuffer``; N frames over E episodes; i = robot / camera index)::

    replay_buffer.zarr/            zarr format 2 (UMI's code reads it with zarr 2.x)
      data/camera{i}_rgb            (N, H, W, 3) uint8, one frame per chunk
      data/robot{i}_eef_pos         (N, 3) float32, world frame, m
      data/robot{i}_eef_rot_axis_angle  (N, 3) float32, rotation vector of the TCP orientation
      data/robot{i}_gripper_width   (N, 1) float32, m
      data/robot{i}_demo_start_pose (N, 6) float64, pos + rotation vector of the episode's first step
      data/robot{i}_demo_end_pose   (N, 6) float64, same for the last step
      meta/episode_ends             (E,) int64, cumulative exclusive end index of each episode

``replay_buffer.zarr.zip`` (:func:`zip_replay_buffer`) holds the same files, stored uncompressed with
their keys at the zip's root: what UMI's training dataset (``UmiDataset``) opens, with
``zarr.ZipStore(path, mode="r")``.

Format 2 rather than 3: UMI (and diffusion_policy) read replay buffers with zarr 2.x, which
cannot open format 3. Images are JPEG by default under the codec id ``imagecodecs_jpeg``
with a ``level`` (quality) setting, so that a reader with ``imagecodecs``' numcodecs codecs
registered (as UMI's environment has them) decodes the chunks; this module registers an
OpenCV implementation of that codec when no other is registered. ``blosc`` (lossless, zstd)
needs nothing beyond numcodecs.
"""

from __future__ import annotations

import os
import zipfile
from pathlib import Path
from typing import Any

import cv2
import numcodecs
import numpy as np
import zarr
from numcodecs.abc import Codec
from numcodecs.compat import ensure_contiguous_ndarray, ndarray_copy
from numpy.typing import NDArray

__all__ = ["JpegCodec", "ReplayBufferWriter", "lowdim_keys", "read_replay_buffer", "register_jpeg_codec",
           "stored_image", "zip_replay_buffer"]


class JpegCodec(Codec):  # type: ignore[misc]
    """Baseline JPEG of one (1, H, W, 3) or (H, W, 3) RGB uint8 chunk (OpenCV), ``level`` = quality.

    Wire-compatible with ``imagecodecs.numcodecs.Jpeg``: same id, same parameter, standard JPEG bytes."""

    codec_id = "imagecodecs_jpeg"

    def __init__(self, level: int | None = 95, **_ignored: Any) -> None:
        self.level = 95 if level is None else int(level)

    def encode(self, buf: Any) -> bytes:
        img = np.asarray(buf)
        if img.dtype != np.uint8 or img.shape[-1] != 3:
            raise ValueError(f"JPEG chunks must be RGB uint8 (..., H, W, 3), got {img.dtype} {img.shape}")
        img = img.reshape(img.shape[-3:])
        ok, data = cv2.imencode(".jpg", np.ascontiguousarray(img[..., ::-1]), [cv2.IMWRITE_JPEG_QUALITY, self.level])
        if not ok:
            raise ValueError(f"JPEG encoding of a {img.shape} chunk failed")
        return bytes(data.tobytes())

    def decode(self, buf: Any, out: Any = None) -> Any:
        raw = ensure_contiguous_ndarray(buf).view(np.uint8)
        bgr = cv2.imdecode(raw, cv2.IMREAD_COLOR)
        if bgr is None:
            raise ValueError("corrupt JPEG chunk")
        rgb = np.ascontiguousarray(bgr[..., ::-1])
        return ndarray_copy(rgb, out) if out is not None else rgb

    def get_config(self) -> dict[str, Any]:
        return {"id": self.codec_id, "level": self.level}


def register_jpeg_codec() -> None:
    """Register :class:`JpegCodec` under ``imagecodecs_jpeg`` unless a codec has that id already."""
    try:
        numcodecs.get_codec({"id": JpegCodec.codec_id})
    except (ValueError, KeyError):
        numcodecs.register_codec(JpegCodec)


register_jpeg_codec()


def lowdim_keys(n_robots: int) -> dict[str, tuple[tuple[int, ...], str]]:
    """Per UMI low-dimensional key its per-step shape and dtype."""
    out: dict[str, tuple[tuple[int, ...], str]] = {}
    for i in range(n_robots):
        out[f"robot{i}_eef_pos"] = ((3,), "float32")
        out[f"robot{i}_eef_rot_axis_angle"] = ((3,), "float32")
        out[f"robot{i}_gripper_width"] = ((1,), "float32")
        out[f"robot{i}_demo_start_pose"] = ((6,), "float64")
        out[f"robot{i}_demo_end_pose"] = ((6,), "float64")
    return out


def _image_compressor(kind: str, quality: int) -> Any:
    if kind == "jpeg":
        return JpegCodec(level=quality)
    if kind == "blosc":
        return numcodecs.Blosc(cname="zstd", clevel=5, shuffle=numcodecs.Blosc.NOSHUFFLE)
    return None


def stored_image(image: NDArray[np.uint8], image_codec: str, jpeg_quality: int) -> NDArray[np.uint8]:
    """``image`` (H, W, 3) uint8 as a reader of a replay buffer written with ``image_codec`` gets it back: through
    JPEG at ``jpeg_quality`` (encoded as the writer does, decoded by the codec a reader resolves for its id) for
    "jpeg", unchanged for the lossless ones. A deployed policy sees its images so, as it was trained on them."""
    comp = _image_compressor(image_codec, jpeg_quality)
    if not isinstance(comp, JpegCodec):
        return image
    reader = numcodecs.get_codec(comp.get_config())
    out = np.asarray(reader.decode(comp.encode(image)), dtype=np.uint8)
    return out.reshape(image.shape)


class ReplayBufferWriter:
    """Appends episodes to a new replay buffer at ``path`` (which must not exist)."""

    def __init__(self, path: Path, n_robots: int, image_hw: tuple[int, int], *, image_codec: str = "jpeg",
                 jpeg_quality: int = 95, lowdim_chunk: int = 16384, attrs: dict[str, Any] | None = None) -> None:
        self.path = Path(path)
        self.n_robots = n_robots
        self.root = zarr.open_group(str(self.path), mode="w-", zarr_format=2)
        data = self.root.require_group("data")
        meta = self.root.require_group("meta")
        lowdim_codec = numcodecs.Blosc(cname="lz4", clevel=5, shuffle=numcodecs.Blosc.NOSHUFFLE)
        self.arrays: dict[str, zarr.Array] = {}
        for key, (shape, dtype) in lowdim_keys(n_robots).items():
            self.arrays[key] = data.create_array(key, shape=(0, *shape), chunks=(lowdim_chunk, *shape), dtype=dtype,
                                                 compressors=lowdim_codec, fill_value=0)
        h, w = image_hw
        comp = _image_compressor(image_codec, jpeg_quality)
        for i in range(n_robots):
            self.arrays[f"camera{i}_rgb"] = data.create_array(
                f"camera{i}_rgb", shape=(0, h, w, 3), chunks=(1, h, w, 3), dtype="uint8",
                compressors=comp, fill_value=0)
        self.episode_ends = meta.create_array("episode_ends", shape=(0,), chunks=(16384,), dtype="int64",
                                              compressors=None, fill_value=0)
        if attrs:
            self.root.attrs.update(attrs)
        self.n = 0
        self._episode: tuple[int, int] | None = None

    def begin_episode(self, n_steps: int, lowdim: dict[str, NDArray[Any]]) -> int:
        """Grow every array by ``n_steps`` and write the episode's low-dim data; returns its start index."""
        if self._episode is not None:
            raise RuntimeError("begin_episode called twice without end_episode")
        start, stop = self.n, self.n + n_steps
        for key, arr in self.arrays.items():
            arr.resize((stop, *arr.shape[1:]))
            if key in lowdim:
                v = np.asarray(lowdim[key], dtype=arr.dtype)
                if v.shape != (n_steps, *arr.shape[1:]):
                    raise ValueError(f"{key}: expected shape {(n_steps, *arr.shape[1:])}, got {v.shape}")
                arr[start:stop] = v
        missing = set(lowdim_keys(self.n_robots)) - set(lowdim)
        if missing:
            raise ValueError(f"episode low-dim data lacks {sorted(missing)}")
        self._episode = (start, stop)
        return start

    def write_images(self, camera: int, offset: int, frames: NDArray[np.uint8]) -> None:
        """Write ``frames`` (K, H, W, 3) of ``camera`` at ``offset`` steps into the current episode."""
        if self._episode is None:
            raise RuntimeError("write_images outside an episode")
        start, stop = self._episode
        a, b = start + offset, start + offset + len(frames)
        if b > stop:
            raise ValueError(f"camera{camera}: {b - start} frames written to an episode of {stop - start} steps")
        self.arrays[f"camera{camera}_rgb"][a:b] = frames

    def end_episode(self) -> None:
        if self._episode is None:
            raise RuntimeError("end_episode without begin_episode")
        stop = self._episode[1]
        self.episode_ends.append(np.array([stop], dtype=np.int64))
        self.n = stop
        self._episode = None


def read_replay_buffer(path: Path | str) -> dict[str, Any]:
    """Open a replay buffer read-only: ``{"data": {key: zarr.Array (lazy)}, "meta": {"episode_ends": (E,) int64},
    "attrs": {...}}``. Slicing a ``data`` array decodes only the chunks it touches."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no replay buffer")
    root = zarr.open_group(str(p), mode="r")
    try:
        data_g = root["data"]
        meta_g = root["meta"]
    except KeyError as e:
        raise ValueError(f"{p}: not a replay buffer (no {e} group)") from e
    assert isinstance(data_g, zarr.Group) and isinstance(meta_g, zarr.Group)
    data = {k: v for k, v in data_g.arrays()}
    ends_arr = meta_g["episode_ends"]
    assert isinstance(ends_arr, zarr.Array)
    ends = np.asarray(ends_arr[:], dtype=np.int64)
    return {"data": data, "meta": {"episode_ends": ends}, "attrs": dict(root.attrs)}


def zip_replay_buffer(folder: Path | str, out: Path | str) -> Path:
    """Write the replay buffer ``folder`` (a ``replay_buffer.zarr`` directory) as the zip file ``out``: every
    file stored uncompressed (the chunks are compressed already) under its path relative to ``folder``,
    in sorted order, with a fixed timestamp, so the same folder gives the same bytes. Written beside ``out``
    and renamed into place."""
    src, dst = Path(folder), Path(out)
    if not (src / ".zgroup").is_file():
        raise ValueError(f"{src}: not a zarr format 2 group (no .zgroup)")
    files = sorted(p for p in src.rglob("*") if p.is_file())
    tmp = dst.with_name(f".{dst.name}.tmp-{os.getpid()}")
    try:
        with zipfile.ZipFile(tmp, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
            for f in files:
                info = zipfile.ZipInfo(f.relative_to(src).as_posix(), date_time=(1980, 1, 1, 0, 0, 0))
                info.external_attr = 0o644 << 16
                zf.writestr(info, f.read_bytes(), compress_type=zipfile.ZIP_STORED)
        os.replace(tmp, dst)
    finally:
        tmp.unlink(missing_ok=True)
    return dst

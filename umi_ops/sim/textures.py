"""Procedural textures for the virtual scene.

Every surface gets its own image (SfM is misled by repeated textures, see
STACK_NOTES.md), rich in corners and blobs so that SIFT finds thousands of features per
frame; a few surfaces are deliberately plain, as painted walls are in a real room.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

Image = NDArray[np.uint8]


def _value_noise(rng: np.random.Generator, size: int, octaves: int = 5) -> NDArray[np.float64]:
    """Multi-octave value noise in [0, 1], (size, size)."""
    acc = np.zeros((size, size))
    amp, total = 1.0, 0.0
    for o in range(octaves):
        cells = 4 * 2**o
        grid = rng.random((cells + 1, cells + 1))
        acc += amp * cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
        total += amp
        amp *= 0.55
    acc /= total
    return (acc - acc.min()) / max(acc.max() - acc.min(), 1e-9)


def rich_texture(seed: int, size: int = 512, palette: tuple[tuple[int, int, int], ...] | None = None) -> Image:
    """A cluttered, feature-rich RGB texture: noise background, shapes, strokes and print-like text."""
    rng = np.random.default_rng(seed)
    if palette is None:
        palette = tuple((int(c[0]), int(c[1]), int(c[2])) for c in rng.integers(30, 230, (6, 3)))
    base = np.asarray(palette[0], dtype=np.float64)
    noise = _value_noise(rng, size)[..., None]
    img = (base * (0.55 + 0.6 * noise)).clip(0, 255).astype(np.uint8)
    n_shapes = int(size * size / 900)
    for _ in range(n_shapes):
        color = tuple(int(c) for c in palette[int(rng.integers(len(palette)))])
        jitter = tuple(int(np.clip(c + rng.integers(-40, 40), 0, 255)) for c in color)
        x, y = (int(v) for v in rng.integers(0, size, 2))
        kind = rng.integers(4)
        s = int(rng.integers(3, max(4, size // 14)))
        if kind == 0:
            cv2.circle(img, (x, y), s, jitter, -1, lineType=cv2.LINE_AA)
        elif kind == 1:
            cv2.rectangle(img, (x, y), (x + s, y + int(rng.integers(3, s + 4))), jitter, -1)
        elif kind == 2:
            x2, y2 = (int(v) for v in rng.integers(-s * 2, s * 2, 2))
            cv2.line(img, (x, y), (x + x2, y + y2), jitter, int(rng.integers(1, 4)), lineType=cv2.LINE_AA)
        else:
            pts = (np.array([x, y]) + rng.integers(-s, s, (3, 2))).astype(np.int32)
            cv2.fillConvexPoly(img, pts, jitter, lineType=cv2.LINE_AA)
    for _ in range(size // 64):
        txt = "".join(chr(int(c)) for c in rng.integers(65, 91, int(rng.integers(3, 9))))
        cv2.putText(
            img, txt, (int(rng.integers(0, size - 60)), int(rng.integers(15, size))),
            cv2.FONT_HERSHEY_SIMPLEX, float(rng.uniform(0.3, 0.9)), (20, 20, 20), 1, cv2.LINE_AA,
        )
    return img


def wood_texture(seed: int, size: int = 1024, tint: tuple[int, int, int] = (196, 170, 132)) -> Image:
    """Wood-grain-like texture with knots and scratches (a table top or floor boards)."""
    rng = np.random.default_rng(seed)
    yy, _xx = np.mgrid[0:size, 0:size].astype(np.float64) / size
    warp = _value_noise(rng, size, octaves=4)
    grain = 0.5 + 0.5 * np.sin(2 * np.pi * (yy * 38 + 2.5 * warp))
    fine = _value_noise(rng, size, octaves=6)
    v = 0.78 + 0.14 * grain + 0.16 * (fine - 0.5)
    img = (np.asarray(tint, dtype=np.float64)[None, None] * v[..., None]).clip(0, 255).astype(np.uint8)
    for _ in range(60):
        x, y = (int(t) for t in rng.integers(0, size, 2))
        cv2.ellipse(
            img, (x, y), (int(rng.integers(3, 14)), int(rng.integers(2, 6))), float(rng.uniform(0, 180)),
            0, 360, tuple(int(c * 0.6) for c in tint), -1, cv2.LINE_AA,
        )
    for _ in range(120):
        x, y = (int(t) for t in rng.integers(0, size, 2))
        dx, dy = (int(t) for t in rng.integers(-40, 40, 2))
        cv2.line(img, (x, y), (x + dx, y + dy), tuple(int(c * 0.75) for c in tint), 1, cv2.LINE_AA)
    return img


def plain_texture(seed: int, size: int = 256, color: tuple[int, int, int] = (225, 222, 214)) -> Image:
    """A nearly uniform painted surface (texture-poor on purpose)."""
    rng = np.random.default_rng(seed)
    noise = _value_noise(rng, size, octaves=2)
    v = 0.96 + 0.05 * noise
    return (np.asarray(color, dtype=np.float64)[None, None] * v[..., None]).clip(0, 255).astype(np.uint8)


def aruco_texture(dictionary: str, tag_id: int, margin_ratio: float, px_per_cell: int = 32) -> Image:
    """An ArUco tag with a white margin; ``margin_ratio`` is margin width / tag edge length.

    The image is upright as the tag is printed (row 0 at the top of the tag).
    """
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    cells = d.markerSize + 2
    side = cells * px_per_cell
    tag = cv2.aruco.generateImageMarker(d, tag_id, side)
    m = round(margin_ratio * side)
    tag = cv2.copyMakeBorder(tag, m, m, m, m, cv2.BORDER_CONSTANT, value=255)
    return np.ascontiguousarray(np.repeat(tag[..., None], 3, axis=2))


def png_bytes(img: Image) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()

"""The fisheye camera model (OpenCV fisheye = Kannala-Brandt with 4 coefficients).

Projection of a point ``(X, Y, Z)`` in the OpenCV camera frame::

    theta = atan2(sqrt(X^2 + Y^2), Z)
    theta_d = theta * (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8)
    u = fx * theta_d * X / r + cx,   v = fy * theta_d * Y / r + cy

Intrinsics are read and written in UMI's JSON layout (OpenImuCameraCalibrator, see
``../shared/real/umi/gopro_intrinsics_2_7k.json``): ``focal_length`` is ``fx`` and
``aspect_ratio`` is ``fy / fx``.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from umi_ops.artifacts import write_text_atomic

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class FisheyeIntrinsics:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k: tuple[float, float, float, float]
    fps: float = 59.94005994005994

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be > 0, got {self.width}x{self.height}")
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"focal lengths must be > 0, got fx={self.fx}, fy={self.fy}")
        if len(self.k) != 4:
            raise ValueError(f"fisheye model needs 4 distortion coefficients, got {len(self.k)}")

    @property
    def K(self) -> FloatArray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def D(self) -> FloatArray:
        return np.asarray(self.k, dtype=np.float64).reshape(4, 1)

    def scaled(self, width: int, height: int) -> FisheyeIntrinsics:
        """The same lens at another resolution (same aspect ratio expected)."""
        sx, sy = width / self.width, height / self.height
        return replace(
            self,
            width=width,
            height=height,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
        )

    def theta_d(self, theta: FloatArray) -> FloatArray:
        t2 = theta * theta
        k1, k2, k3, k4 = self.k
        return theta * (1 + t2 * (k1 + t2 * (k2 + t2 * (k3 + t2 * k4))))

    def project(self, pts_cam: FloatArray) -> FloatArray:
        """Points (N,3) in the camera frame -> pixels (N,2). Valid for any direction with theta < pi."""
        p = np.asarray(pts_cam, dtype=np.float64).reshape(-1, 3)
        r = np.hypot(p[:, 0], p[:, 1])
        theta = np.arctan2(r, p[:, 2])
        scale = np.where(r > 1e-12, self.theta_d(theta) / np.maximum(r, 1e-12), 1.0 / np.maximum(p[:, 2], 1e-12))
        return np.stack([self.fx * p[:, 0] * scale + self.cx, self.fy * p[:, 1] * scale + self.cy], axis=1)

    def unproject(self, uv: FloatArray, iterations: int = 20) -> FloatArray:
        """Pixels (N,2) -> unit rays (N,3) in the camera frame (Newton on theta_d(theta))."""
        uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
        mx = (uv[:, 0] - self.cx) / self.fx
        my = (uv[:, 1] - self.cy) / self.fy
        td = np.hypot(mx, my)
        theta = td.copy()
        k1, k2, k3, k4 = self.k
        for _ in range(iterations):
            t2 = theta * theta
            f = self.theta_d(theta) - td
            df = 1 + t2 * (3 * k1 + t2 * (5 * k2 + t2 * (7 * k3 + t2 * 9 * k4)))
            theta = theta - f / df
        s = np.where(td > 1e-12, np.sin(theta) / np.maximum(td, 1e-12), 1.0)
        rays = np.stack([mx * s, my * s, np.cos(theta)], axis=1)
        return rays / np.linalg.norm(rays, axis=1, keepdims=True)

    def max_monotonic_theta(self, limit: float = np.pi) -> float:
        """Largest field angle (rad) up to which ``theta_d`` still grows (the model is invertible)."""
        th = np.linspace(1e-4, limit, 4000)
        d = np.diff(self.theta_d(th))
        bad = np.nonzero(d <= 0)[0]
        return float(th[bad[0]]) if bad.size else float(limit)

    # --- UMI / OpenImuCameraCalibrator JSON -------------------------------------------------
    def to_umi_json(self, extra: dict[str, Any] | None = None) -> dict[str, Any]:
        d: dict[str, Any] = {
            "final_reproj_error": 0.0,
            "fps": self.fps,
            "image_height": self.height,
            "image_width": self.width,
            "intrinsic_type": "FISHEYE",
            "intrinsics": {
                "aspect_ratio": self.fy / self.fx,
                "focal_length": self.fx,
                "principal_pt_x": self.cx,
                "principal_pt_y": self.cy,
                "radial_distortion_1": self.k[0],
                "radial_distortion_2": self.k[1],
                "radial_distortion_3": self.k[2],
                "radial_distortion_4": self.k[3],
                "skew": 0.0,
            },
            "nr_calib_images": 0,
            "stabelized": False,
        }
        if extra:
            d.update(extra)
        return d

    @classmethod
    def from_umi_json(cls, data: dict[str, Any], source: str = "<dict>") -> FisheyeIntrinsics:
        try:
            if data["intrinsic_type"] != "FISHEYE":
                raise ValueError(f"{source}: intrinsic_type must be FISHEYE, got {data['intrinsic_type']!r}")
            i = data["intrinsics"]
            fx = float(i["focal_length"])
            return cls(
                width=int(data["image_width"]),
                height=int(data["image_height"]),
                fx=fx,
                fy=fx * float(i.get("aspect_ratio", 1.0)),
                cx=float(i["principal_pt_x"]),
                cy=float(i["principal_pt_y"]),
                k=(
                    float(i["radial_distortion_1"]),
                    float(i["radial_distortion_2"]),
                    float(i["radial_distortion_3"]),
                    float(i["radial_distortion_4"]),
                ),
                fps=float(data.get("fps", 59.94005994005994)),
            )
        except KeyError as e:
            raise ValueError(f"{source}: UMI intrinsics JSON lacks the key {e}") from e

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> FisheyeIntrinsics:
        p = Path(path)
        try:
            data = json.loads(p.read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise ValueError(f"{p}: cannot read camera intrinsics ({e})") from e
        return cls.from_umi_json(data, source=str(p))

    def save(self, path: str | os.PathLike[str], extra: dict[str, Any] | None = None) -> Path:
        p = Path(path)
        write_text_atomic(p, json.dumps(self.to_umi_json(extra), indent=2) + "\n")
        return p


# UMI's calibration of its HERO9 + Max Lens Mod at 2.7K (../shared/real/umi/gopro_intrinsics_2_7k.json).
UMI_HERO9_2_7K = FisheyeIntrinsics(
    width=2704,
    height=2028,
    fx=796.8544625226342,
    fy=796.8544625226342 * 1.0029788958491257,
    cx=1354.4265245977356,
    cy=1011.4847310011687,
    k=(-0.02196117964405394, -0.018959717016668237, 0.001693880829392453, -0.00016807228608000285),
    fps=59.94005994005994,
)

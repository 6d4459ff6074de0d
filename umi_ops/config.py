"""Physical defaults of a UMI gripper (docs/DESIGN.md section 6) as typed, validated configs.

These follow UMI's real gripper so that a real session runs with no configuration.
Change them only through configuration, never by editing numbers in algorithm code.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from umi_ops import se3


@dataclass(frozen=True)
class TagConfig:
    """ArUco tags: dictionary, ids and edge lengths (metres, black border to black border)."""

    dictionary: str = "DICT_4X4_50"
    finger_tag_ids: tuple[tuple[int, int], ...] = ((0, 1), (6, 7))  # per gripper: (left, right)
    finger_tag_size: float = 0.016
    table_tag_id: int = 13
    table_tag_size: float = 0.16

    def __post_init__(self) -> None:
        if self.finger_tag_size <= 0 or self.table_tag_size <= 0:
            raise ValueError(
                f"tag sizes must be > 0, got finger {self.finger_tag_size}, table {self.table_tag_size}"
            )
        ids = [i for pair in self.finger_tag_ids for i in pair]
        if self.table_tag_id in ids or len(set(ids)) != len(ids):
            raise ValueError(f"tag ids must be distinct, got finger {self.finger_tag_ids}, table {self.table_tag_id}")


@dataclass(frozen=True)
class GripperGeometry:
    """Where the TCP and the finger tags sit relative to the camera (OpenCV camera frame, metres)."""

    cam_tcp_translation: tuple[float, float, float] = (0.0, 0.086, 0.2197)
    finger_tag_depth: float = 0.072
    max_width: float = 0.08  # finger stroke between the inner faces of the fingertips

    def __post_init__(self) -> None:
        if not 0.0 < self.max_width <= 0.2:
            raise ValueError(f"max_width must be in (0, 0.2] m, got {self.max_width}")
        if self.finger_tag_depth <= 0:
            raise ValueError(f"finger_tag_depth must be > 0 m, got {self.finger_tag_depth}")

    @property
    def T_cam_tcp(self) -> np.ndarray:
        """4x4 pose of the TCP in the camera frame (a pure translation, as UMI's ``tx_cam_tcp``)."""
        return se3.translation(*self.cam_tcp_translation)


@dataclass(frozen=True)
class UmiHardware:
    tags: TagConfig = field(default_factory=TagConfig)
    gripper: GripperGeometry = field(default_factory=GripperGeometry)

"""ArUco tag detection, per-gripper width calibration and the gripper width per frame (issue C)."""

from umi_ops.markers.detect import (
    TAG_DETECTIONS_SCHEMA,
    TagDetection,
    TagDetector,
    detect_frame,
    detect_video,
)
from umi_ops.markers.width import (
    GRIPPER_CALIBRATIONS_SCHEMA,
    GRIPPER_WIDTHS_SCHEMA,
    GripperCalibration,
    calibrate_gripper,
    finger_distances,
    gripper_calibrations_table,
    widths_for_video,
)

__all__ = [
    "GRIPPER_CALIBRATIONS_SCHEMA",
    "GRIPPER_WIDTHS_SCHEMA",
    "TAG_DETECTIONS_SCHEMA",
    "GripperCalibration",
    "TagDetection",
    "TagDetector",
    "calibrate_gripper",
    "detect_frame",
    "detect_video",
    "finger_distances",
    "gripper_calibrations_table",
    "widths_for_video",
]

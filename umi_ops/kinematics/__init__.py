"""Kinematic feasibility of demonstration trajectories on robot arms (UR5e, Franka FR3) with a UMI gripper."""

from umi_ops.kinematics.feasibility import (
    FeasibilityConfig,
    FeasibilityResult,
    RobotPlacement,
    check_trajectory,
    default_placement,
)
from umi_ops.kinematics.robots import ROBOT_NAMES, robot_spec

ROBOTS = ROBOT_NAMES

__all__ = [
    "ROBOTS",
    "ROBOT_NAMES",
    "FeasibilityConfig",
    "FeasibilityResult",
    "RobotPlacement",
    "check_trajectory",
    "default_placement",
    "robot_spec",
]

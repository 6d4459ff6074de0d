"""Kinematic feasibility of demonstration trajectories on robot arms (UR5e, Franka FR3) with a UMI gripper."""

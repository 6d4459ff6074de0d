"""Ingest: the file registry of a scene's raw videos (read-only inputs, :mod:`.registry`), and per
video its camera, frame times, IMU, role, gripper and bimanual pairing (:mod:`.videos`, :mod:`.roles`)."""

"""Cameras that measure the tether: sources (a V4L2 device, a replayed video or image folder,
the twin rendered by MuJoCo), capture threads on the rig's clock, ChArUco calibration into
the rig's frame, detection of the line and its tip, and verticality and tip radius from one
camera (with the arm's angle) or two (triangulation)."""

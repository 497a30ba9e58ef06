"""`rigd camera ...`: each module registers its own subcommands (cv2 and mujoco are imported
only when a command runs, so `rigd --help` stays fast)."""
from __future__ import annotations


def add_parser(sub) -> None:
    from rigd.camera import calibrate, detect, devices, render
    p = sub.add_parser("camera", help="cameras that measure the tether: list, board, calibrate, render, detect")
    csub = p.add_subparsers(dest="camera_command", required=True)
    devices.register(csub)        # rigd camera list
    calibrate.register(csub)      # rigd camera board, rigd camera calibrate
    render.register(csub)         # rigd camera render
    detect.register(csub)         # rigd camera detect

"""`--camera NAME=DEVICE` and `--camera-cal NAME=FILE` into a run's camera channels.

DEVICE: a V4L2 device (/dev/videoN or N), a video file or a folder of images (replayed), or
`render:side` / `render:POSE.toml`: the rig's true tether drawn by MuJoCo at that camera pose
(only with `--sim`: the virtual rig then carries a physical MuJoCo tether as its load, the
one the camera sees; `--sim-tether KEY=VALUE` sets its parameters apart from the twin's, so
that fitting the twin to the cameras has something to find).

A rendered camera without --camera-cal uses its exact calibration (the pose it is rendered
from); with one, the calibration given (e.g. one `rigd camera calibrate` made from rendered
board images), so the whole chain is what a real camera's would be.
"""
from __future__ import annotations

import re
from pathlib import Path

from rigd.config import ConfigError

NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_-]{0,31}$")


def parse_pairs(values: list[str], option: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for v in values:
        name, sep, spec = v.partition("=")
        if not sep or not spec:
            raise ConfigError(f"{option} {v}: expected NAME=VALUE (e.g. {option} side=/dev/video0)")
        if not NAME.match(name):
            raise ConfigError(f"{option} {v}: the name {name!r} must be a letter then letters, digits, - or _ "
                              "(it names the camera's entity in the recording)")
        if name in out:
            raise ConfigError(f"{option} {v}: camera {name!r} given twice")
        out[name] = spec
    return out


def rendered(specs: dict[str, str]) -> bool:
    return any(s.startswith("render:") for s in specs.values())


def check(specs: dict[str, str], cals: dict[str, str], sim: bool) -> None:
    """Refuse before anything moves: rendered cameras without --sim, a calibration for a camera
    that is not there, a calibration file that does not load."""
    from rigd.camera.calibration import CameraCalibration
    for name, spec in specs.items():
        if spec.startswith("render:") and not sim:
            raise ConfigError(f"--camera {name}={spec}: a rendered camera draws the simulated rig's tether; "
                              "it needs --sim (a real rig needs a real camera: /dev/videoN)")
    for name, path in cals.items():
        if name not in specs:
            raise ConfigError(f"--camera-cal {name}={path}: no --camera {name}=... to calibrate")
        CameraCalibration.load(path)


def _render_pose(name: str, what: str, twin_cfg):
    from rigd.camera.render import CameraPose, side_view
    if what == "side":
        return side_view(twin_cfg.tow_radius, twin_cfg.tether.length)
    path = Path(what)
    if path.suffix != ".toml":
        raise ConfigError(f"--camera {name}=render:{what}: expected render:side or render:POSE.toml")
    import tomllib
    from rigd.config import validate
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"--camera {name}=render:{what}: no such file") from None
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{path}: not a readable camera pose TOML: {exc}") from None
    return validate(data, str(path), CameraPose)


def build_channels(specs: dict[str, str], cals: dict[str, str], device=None, load=None, twin_cfg=None):
    """The run's CameraChannels; `device` and `load` (the virtual rig and its MuJoCo tether)
    for rendered cameras."""
    from rigd.camera.calibration import CameraCalibration
    from rigd.camera.run import CameraChannel
    channels = []
    try:
        for name, spec in specs.items():
            cal = CameraCalibration.load(cals[name]) if name in cals else None
            if spec.startswith("render:"):
                from rigd.camera.render import RenderedCamera, Scene
                pose = _render_pose(name, spec[len("render:"):], load.twin.cfg)
                plant, twin = device.plant, load.twin

                def state(plant=plant, twin=twin, device=device):
                    return device.time_s, plant.angle_rad, twin.observe().polyline_m
                source = RenderedCamera(name, Scene(pose), state)
                channels.append(CameraChannel(name, source, cal or pose.calibration(name),
                                              truth=lambda twin=twin: twin.observe().polyline_m))
            else:
                from rigd.camera.sources import open_source
                source = open_source(name, spec, 640, 480, 30.0)
                channels.append(CameraChannel(name, source, cal))
    except Exception:
        for ch in channels:
            ch.source.close()
        raise
    return channels

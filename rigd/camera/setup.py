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
from dataclasses import dataclass
from pathlib import Path

from rigd.config import ConfigError

NAME = re.compile(r"^[A-Za-z][A-Za-z0-9_-]{0,31}$")
RESERVED = {"clock"}                 # run.json's cameras block has a key of that name


def parse_pairs(values: list[str], option: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for v in values:
        name, sep, spec = v.partition("=")
        if not sep or not spec:
            raise ConfigError(f"{option} {v}: expected NAME=VALUE (e.g. {option} side=/dev/video0)")
        if not NAME.match(name) or name in RESERVED:
            raise ConfigError(f"{option} {v}: the name {name!r} must be a letter then up to 31 letters, digits, "
                              "- or _, and not 'clock' (it names the camera's entity in the recording)")
        if name in out:
            raise ConfigError(f"{option} {v}: camera {name!r} given twice")
        out[name] = spec
    return out


def rendered(specs: dict[str, str]) -> bool:
    return any(s.startswith("render:") for s in specs.values())


def check(specs: dict[str, str], cals: dict[str, str], sim: bool) -> None:
    """Refuse before anything opens: rendered cameras without --sim, a live camera in virtual
    time, a device or file that is not there, a calibration for a camera that is not there
    (prepare() loads the calibrations)."""
    import os
    for name, spec in specs.items():
        if spec.startswith("render:"):
            if not sim:
                raise ConfigError(f"--camera {name}={spec}: a rendered camera draws the simulated rig's tether; "
                                  "it needs --sim (a real rig needs a real camera: /dev/videoN)")
            _render_options(name, spec[len("render:"):])
            continue
        where, _ = _device_options(name, spec)
        if sim and (where.startswith("/dev/") or where.isdigit()):
            raise ConfigError(f"--camera {name}={spec}: --sim runs on virtual time, which a live camera's frames "
                              "are not on; give a recorded video or image folder (replayed a frame per frame "
                              "time) or render:side")
        elif where.startswith("/dev/") and not os.path.exists(where):
            raise ConfigError(f"--camera {name}={spec}: no such device (`rigd camera list` shows the cameras there are)")
        elif not where.startswith("/dev/") and not where.isdigit() and not Path(where).exists():
            raise ConfigError(f"--camera {name}={spec}: no such file or folder to replay, and not a device "
                              "(/dev/videoN, N, a video file, an image folder, or render:side)")
    for name, path in cals.items():
        if name not in specs:
            raise ConfigError(f"--camera-cal {name}={path}: no --camera {name}=... to calibrate")


# each option: (type, low, high), inclusive
RENDER_OPTIONS = {"fps": (float, 0.1, 1000.0), "width": (int, 16, 8192), "height": (int, 16, 8192),
                  "distance_m": (float, 0.1, 100.0), "samples": (int, 0, 16)}
RENDER_SAMPLES = 0            # no multisampling: 3x faster in software GL; the bead's centre moved 0.05 mm


DEVICE_OPTIONS = {"fps": (float, 0.1, 1000.0), "width": (int, 16, 8192), "height": (int, 16, 8192)}


def _device_options(name: str, spec: str) -> tuple[str, dict]:
    """DEVICE[,width=W,height=H,fps=N] -> (device, options): the mode to ask a V4L2 camera
    for (default 640x480 at 30), or a replay's rate (default its own)."""
    return _options(name, spec, spec, DEVICE_OPTIONS)


def _options(name: str, spec: str, what: str, allowed: dict) -> tuple[str, dict]:
    where, *opts = what.split(",")
    options = {}
    for o in opts:
        k, sep, v = o.partition("=")
        if k not in allowed or not sep:
            raise ConfigError(f"--camera {name}={spec}: {o!r}: expected one of "
                              + ", ".join(f"{k}=..." for k in allowed))
        kind, low, high = allowed[k]
        try:
            options[k] = kind(v)
        except ValueError:
            raise ConfigError(f"--camera {name}={spec}: {k}={v}: not {'an integer' if kind is int else 'a number'}") from None
        if not low <= options[k] <= high:          # NaN fails this too
            raise ConfigError(f"--camera {name}={spec}: {k}={v}: outside {low:g}..{high:g}")
    return where, options


def _render_options(name: str, what: str) -> tuple[str, dict]:
    """render:side|POSE.toml[,fps=N,width=W,height=H,distance_m=D,samples=S] -> (where, options)."""
    where, options = _options(name, f"render:{what}", what, RENDER_OPTIONS)
    if where != "side" and not (where.endswith(".toml") and Path(where).is_file()):
        raise ConfigError(f"--camera {name}=render:{what}: expected render:side or render:POSE.toml "
                          f"(an existing file)")
    return where, options


def _render_pose(name: str, what: str, twin_cfg):
    """The rendered camera's pose and multisampling."""
    from rigd.camera.render import CameraPose, side_view
    where, options = _render_options(name, what)
    samples = options.pop("samples", RENDER_SAMPLES)
    if where == "side":
        return side_view(twin_cfg.tow_radius, twin_cfg.tether.length, **options), samples
    path = Path(where)
    if "distance_m" in options:
        raise ConfigError(f"--camera {name}=render:{what}: distance_m is for render:side (a pose file "
                          "places the camera itself)")
    from rigd.config import validate
    return validate({**CameraPose.load(path).model_dump(), **options}, f"--camera {name}", CameraPose), samples


@dataclass
class Prepared:
    """A camera opened and checked before anything is written or moves: its source (or, when
    rendered, its pose: the source needs the virtual rig, made later) and its calibration."""
    name: str
    calibration: object | None
    source: object | None = None
    pose: object | None = None
    samples: int = RENDER_SAMPLES

    def close(self) -> None:
        if self.source is not None:
            try:
                self.source.close()
            except Exception:
                pass


def prepare(specs: dict[str, str], cals: dict[str, str], virtual: bool, tether_cfg=None) -> list[Prepared]:
    """Open every camera and load every calibration now, so that a camera that cannot be used
    is one line before the run folder exists (CameraError or ConfigError). `virtual`: a --sim
    run (replays give a frame per frame time); `tether_cfg`: the rendered line's TwinConfig."""
    from rigd.camera.calibration import CameraCalibration
    out: list[Prepared] = []
    try:
        for name, spec in specs.items():
            cal = CameraCalibration.load(cals[name]) if name in cals else None
            if spec.startswith("render:"):
                pose, samples = _render_pose(name, spec[len("render:"):], tether_cfg)
                out.append(Prepared(name, cal or pose.calibration(name), pose=pose, samples=samples))
                size = (pose.width, pose.height)
            else:
                where, opts = _device_options(name, spec)
                if virtual:
                    from rigd.camera.sources import ReplayCamera
                    source = ReplayCamera(name, where, fps=opts.get("fps"), realtime=False)
                else:                               # a replay at its own rate unless fps= says
                    from rigd.camera.sources import open_source
                    source = open_source(name, where, opts.get("width", 640), opts.get("height", 480),
                                         opts.get("fps"))
                out.append(Prepared(name, cal, source=source))
                size = (source.width, source.height)
            if cal is not None and (cal.width, cal.height) != size:
                raise ConfigError(f"--camera-cal {name}={cals.get(name)}: calibrated at {cal.width}x{cal.height}, "
                                  f"but camera {name} gives {size[0]}x{size[1]} frames; calibrate it at the "
                                  "size it runs at")
    except Exception:
        for p in out:
            p.close()
        raise
    return out


def build_channels(prepared: list[Prepared], device=None, load=None):
    """The run's CameraChannels; `device` and `load` (the virtual rig and its MuJoCo tether)
    for rendered cameras."""
    from rigd.camera.run import CameraChannel
    channels = []
    for p in prepared:
        if p.pose is not None:
            from rigd.camera.render import RenderedCamera, Scene
            plant, twin = device.plant, load.twin

            def state(plant=plant, twin=twin, device=device):
                return device.time_s, plant.angle_rad, twin.observe().polyline_m
            p.source = RenderedCamera(p.name, Scene(p.pose, samples=p.samples), state)
            channels.append(CameraChannel(p.name, p.source, p.calibration,
                                          truth=lambda twin=twin: twin.observe().polyline_m))
        else:
            channels.append(CameraChannel(p.name, p.source, p.calibration))
    return channels

"""Installs the compiled drag callback (see _drag.c), and a numpy twin of it for tests.

MuJoCo's passive callback is process-global; the compiled one only acts on models that
carry the `rigd_drag` field, so installing it never disturbs another model.
"""
from __future__ import annotations

import ctypes

import mujoco
import numpy as np

from rigd.twin import _drag
from rigd.twin.mjcf import (DRAG_FIELD, DRAG_HEADER, DRAG_RECORD, DRAG_VERSION, KIND_ADAMS, KIND_CROSSFLOW,
                            LAW_SCHILLER_NAUMANN, LAW_WHITE_CYLINDER)

_lib = ctypes.CDLL(_drag.__file__)
_lib.rigd_abi_version.restype = ctypes.c_int
# a ctypes function pointer: MuJoCo's bindings call its address directly, without Python
_CALLBACK = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_void_p)(
    ctypes.cast(_lib.rigd_passive, ctypes.c_void_p).value)
DRAG_CONTRACT = 2                 # the callback adds to qfrc_passive; rigd_drag_xfrc gives the wrenches


def _built_contract() -> int:
    try:
        return _lib.rigd_drag_contract()
    except AttributeError:        # a build from sources before the contract had a number: xfrc_applied
        return 1


def check_abi() -> None:
    built = _lib.rigd_abi_version()
    running = mujoco.mj_version()
    if built != running:
        raise RuntimeError(
            f"rigd's drag callback was compiled against MuJoCo {built} but MuJoCo {running} is "
            "installed; reinstall rigd (pip install -e .) so it is rebuilt")
    # a build from older sources would read the records another way (or skip them), or put
    # the forces where this rigd does not look for them
    layout = getattr(_lib, "rigd_drag_layout", lambda: 1)()
    contract = _built_contract()
    if layout != DRAG_VERSION or contract != DRAG_CONTRACT:
        raise RuntimeError(
            f"rigd's drag callback was compiled from older sources (record layout {layout}, drag contract "
            f"{contract}; this rigd writes layout {DRAG_VERSION} and needs contract {DRAG_CONTRACT}); "
            "reinstall rigd (pip install -e .) so it is rebuilt")


def install() -> None:
    """Make the compiled drag active in this process (idempotent)."""
    check_abi()
    mujoco.set_mjcb_passive(_CALLBACK)


def uninstall() -> None:
    mujoco.set_mjcb_passive(None)


def write_xfrc(model: mujoco.MjModel, data: mujoco.MjData) -> None:
    """The compiled drag's wrenches at each body's COM into data.xfrc_applied, at data's
    state (positions and velocities computed: after mj_forward). The callback itself adds
    the drag to qfrc_passive; this is for what reads body forces (mj_rnePostConstraint's
    cfrc_int) and for tests. Clear xfrc_applied before stepping again, or the drag counts twice."""
    _lib.rigd_drag_xfrc(ctypes.c_void_p(model._address), ctypes.c_void_p(data._address))


def drag_coefficient(re: float, law: int) -> float:
    """C(Re) of a drag law (the C side's, written here from the correlations as published)."""
    if law == LAW_WHITE_CYLINDER:
        return 1.0 + 10.0 * re ** (-2.0 / 3.0)
    if law == LAW_SCHILLER_NAUMANN:
        return 24.0 / re * (1.0 + 0.15 * re ** 0.687) if re < 1000.0 else 0.44
    return 1.0


def drag_wrench_numpy(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """The same forces as the C callback, as an (nbody, 6) force:torque array at each COM.

    Slow (Python loop); it exists so tests can check the compiled one independently.
    """
    p = model.numeric(DRAG_FIELD).data
    n, fade_t, wind = int(p[1]), p[2], p[3:6]
    fade = 1.0
    if fade_t > 0 and data.time < fade_t:
        s = max(data.time, 0.0) / fade_t
        fade = s * s * (3 - 2 * s)
    out = np.zeros((model.nbody, 6))
    for r in range(n):
        rec = p[DRAG_HEADER + DRAG_RECORD * r: DRAG_HEADER + DRAG_RECORD * (r + 1)]
        b, kind, law, d_over_nu = int(rec[0]), int(rec[1]), int(rec[5]), rec[6]

        def c(speed):
            return drag_coefficient(speed * d_over_nu, law) if speed > 0 else 0.0
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_XBODY, b, vel, 0)
        # mj_objectVelocity gives the body frame origin's velocity; move it to the COM
        w, v0 = vel[:3], vel[3:]
        v = v0 + np.cross(w, data.xipos[b] - data.xpos[b]) - wind
        R = data.xmat[b].reshape(3, 3)
        arm = np.zeros(3)
        if kind == KIND_CROSSFLOW:
            t = R[:, 2]
            vt = v @ t
            vn = v - vt * t
            sn = np.linalg.norm(vn)
            f = -(rec[2] * c(sn) * sn * vn + rec[3] * abs(vt) * vt * t)
        else:
            s = np.linalg.norm(v)
            f = -rec[2] * c(s) * s * v
            if kind == KIND_ADAMS:
                arm = data.xpos[b] + R[:, 2] * rec[4] - data.xipos[b]
        out[b, :3] = fade * f
        out[b, 3:] = fade * np.cross(arm, f)
    return out

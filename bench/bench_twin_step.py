"""Cost of one twin physics step with drag, against a bare mj_step of the same model.

Measured side by side in one run, interleaved (A B A B ...) and reported as medians, for
the 5-link benchmark and the rig's line (spiderwire-58in: 36 links since issue 24, 29 before):
  bare      mj_step of the exported model with no drag callback, one Python call per step
  bare-n    the same, nstep=10 per call (how the twin calls it)
  twin      Twin.follow at constant speed: compiled drag inside the step, arm set per 10 steps
  numpy     a vectorised numpy drag between mj_step1 and mj_step2 (the naive way)
Goals (issue 12): twin/bare <= 1.2; the rig's line at 1 kHz >= 25x real time (set for 29 links), the 5-link
benchmark >= 80x (issue 2 had asked twin/bare <= 2.0 and 50x).
Run: python bench/bench_twin_step.py [--seconds S]
"""
from __future__ import annotations

import argparse
import statistics
import time

import mujoco
import numpy as np

from rigd.twin import drag
from rigd.twin.engine import Twin
from rigd.twin.motion import ConstantSpeed
from rigd.twin.presets import load_twin_config


def numpy_drag_step(m, d, links, k, end_offset):
    """One step with an isotropic ADAMS-form drag computed in numpy (vectorised over links)."""
    mujoco.mj_step1(m, d)
    w, vc = d.cvel[links, :3], d.cvel[links, 3:]
    r = d.xipos[links] - d.subtree_com[m.body_rootid[links]]
    v = vc + np.cross(w, r)
    f = -k * np.linalg.norm(v, axis=1)[:, None] * v
    arm = d.xpos[links] + d.xmat[links].reshape(-1, 3, 3)[:, :, 2] * end_offset - d.xipos[links]
    d.xfrc_applied[links, :3] = f
    d.xfrc_applied[links, 3:] = np.cross(arm, f)
    mujoco.mj_step2(m, d)


def measure(preset: str, steps: int, rounds: int) -> dict:
    cfg = load_twin_config(preset)
    twin = Twin(cfg)
    twin.follow(ConstantSpeed(10.0, 2.0), 3.0)          # a whirling state, drag fully on
    state = (twin.data.qpos.copy(), twin.data.qvel.copy(), twin.data.time)
    m = mujoco.MjModel.from_xml_string(twin.xml)
    d = mujoco.MjData(m)
    links = np.arange(2, 2 + cfg.tether.links)
    k = 0.5 * cfg.environment.air_density * cfg.drag.cd * cfg.tether.diameter * cfg.link_length

    def reset(data):
        mujoco.mj_resetData(m, data)        # also clears forces left by the previous sample
        data.qpos[:], data.qvel[:], data.time = state

    def bare():
        drag.uninstall()
        reset(d)
        t = time.perf_counter()
        for _ in range(steps):
            mujoco.mj_step(m, d)
        return (time.perf_counter() - t) / steps

    def bare_n():
        drag.uninstall()
        reset(d)
        t = time.perf_counter()
        mujoco.mj_step(m, d, steps)
        return (time.perf_counter() - t) / steps

    motion = ConstantSpeed(10.0, 0.0)

    def twin_step():
        drag.install()
        reset(twin.data)
        t0 = twin.time
        t = time.perf_counter()
        twin.follow(motion, t0 + steps * twin.dt)
        return (time.perf_counter() - t) / steps

    def numpy_step():
        drag.uninstall()
        reset(d)
        t = time.perf_counter()
        for _ in range(steps):
            numpy_drag_step(m, d, links, k, -cfg.link_length)
        return (time.perf_counter() - t) / steps

    samples = {name: [] for name in ("bare", "bare-n", "twin", "numpy")}
    fns = {"bare": bare, "bare-n": bare_n, "twin": twin_step, "numpy": numpy_step}
    for _ in range(rounds):
        for name, fn in fns.items():
            samples[name].append(fn())
            for data in (d, twin.data):  # a diverged sample (MuJoCo resets it) is no sample
                if data.warning[mujoco.mjtWarning.mjWARN_BADQACC].number:
                    raise RuntimeError(f"{preset}: {name} diverged; figures would be meaningless")
    drag.install()
    return {name: statistics.median(v) for name, v in samples.items()} | {"nv": m.nv, "dt": cfg.physics.timestep}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=3000, help="steps per sample")
    ap.add_argument("--rounds", type=int, default=7)
    args = ap.parse_args()
    print(f"{'preset':24} {'nv':>3} {'bare us':>8} {'bare-n us':>9} {'twin us':>8} {'numpy us':>9} "
          f"{'twin/bare':>9} {'twin/bare-n':>11} {'numpy/bare':>10} {'x real time':>11}")
    for preset in ("russell-anderson-1977", "spiderwire-58in"):
        r = measure(preset, args.steps, args.rounds)
        us = {k: v * 1e6 for k, v in r.items() if k not in ("nv", "dt")}
        rtf = r["dt"] / r["twin"]
        print(f"{preset:24} {r['nv']:3d} {us['bare']:8.2f} {us['bare-n']:9.2f} {us['twin']:8.2f} "
              f"{us['numpy']:9.2f} {r['twin'] / r['bare']:9.2f} {r['twin'] / r['bare-n']:11.2f} "
              f"{r['numpy'] / r['bare']:10.2f} {rtf:11.1f}")
    print("goals (issue 12): twin/bare <= 1.2; spiderwire-58in >= 25x and russell-anderson-1977 >= 80x real time at 1 kHz")


if __name__ == "__main__":
    main()

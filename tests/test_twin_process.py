"""Issue 22 item 3: in real time the lockstep twin's physics runs in a process of its own, so
the control loop and the link reader no longer share the interpreter lock with it (py-spy
--gil: the twin held it in ~24 % of samples beside busy loops). Its interface is Twin's: the
same physics, bit for bit; a child that dies is a twin restart, never a lost run."""
import json
import os
import subprocess
import sys

import pytest

from rigd.twin.engine import Twin, TwinUnstable
from rigd.twin.lockstep import LockstepTwin
from rigd.twin.presets import load_twin_config
from rigd.twin.twin_process import TwinProcess
from test_realtime_run import rig, rigd, model_file  # noqa: F401  (the pty rig fixture)

CFG = load_twin_config("spiderwire-58in")


def test_the_twin_in_its_process_steps_exactly_as_in_process():
    here, there = Twin(CFG), TwinProcess(CFG)
    try:
        w = 12.0
        for k in range(1, 151):
            t = k * 0.01
            assert here.advance_to(t, w * t, w) == there.advance_to(t, w * t, w)
        a, b = here.observe(), there.observe()
        assert there.time == here.time
        assert (a.tip_radius_m, a.verticality_m, a.load_torque_Nm) == (b.tip_radius_m, b.verticality_m, b.load_torque_Nm)
        assert (a.node_position_m == b.node_position_m).all() if a.node_position_m is not None else True
    finally:
        there.close()
    assert there._proc.poll() is not None                 # closed: the child ended


def test_a_dead_child_is_a_twin_restart_and_a_fresh_child_goes_on():
    twin = LockstepTwin(CFG, threaded=False, twin=TwinProcess(CFG))
    try:
        for k in range(1, 21):
            twin.post(k * 0.01, 0.1 * k, 10.0)
        assert twin.latest is not None and twin.resets == 0
        twin.twin._proc.kill()                             # the OOM killer, a segfault
        twin.twin._proc.wait()
        twin.post(0.21, 2.1, 10.0)
        assert twin.resets == 1 and "the twin's process" in twin.last_error
        for k in range(22, 40):
            twin.post(k * 0.01, 0.1 * k, 10.0)
        # on the rig's clock since the first post (0.01 s), as before the death
        assert twin.latest is not None and twin.twin.time == pytest.approx(0.38, abs=0.002)
    finally:
        twin.close()


def _children(pid: int) -> list[str]:
    out = []
    for task in os.listdir(f"/proc/{pid}/task"):
        try:
            kids = open(f"/proc/{pid}/task/{task}/children").read().split()
        except OSError:
            continue
        for kid in kids:
            try:
                out.append(open(f"/proc/{kid}/cmdline").read().replace("\0", " "))
            except OSError:
                pass
    return out


def test_a_real_time_run_through_the_pty_runs_its_twin_in_a_child(rig, tmp_path):
    r = rig(False)
    f = tmp_path / "hold.toml"
    f.write_text('name = "h"\n[[segment]]\nkind = "settle"\nspeed_rad_s = 12\ntolerance_frac = 0.02\n'
                 'min_s = 1\ntimeout_s = 20\n[[segment]]\nkind = "hold"\nspeed_rad_s = 12\nduration_s = 6\n')
    p = rigd(tmp_path, "run", f, "--port", r.link, "--model", model_file(tmp_path), "--runs-dir",
             tmp_path / "runs", "--json", wait=False)
    import time
    seen = []
    deadline = time.monotonic() + 60
    while p.poll() is None and time.monotonic() < deadline and not seen:
        seen = [c for c in _children(p.pid) if "rigd.twin.twin_process" in c]
        time.sleep(0.2)
    out, err = p.communicate(timeout=120)
    assert p.returncode == 0, err
    assert seen, "no twin child process seen while the run ran"
    (run_dir,) = (tmp_path / "runs").iterdir()
    meta = json.loads((run_dir / "run.json").read_text())
    # kept up: p99 within the 50 ms lag limit (a loaded machine gave one 60 ms sample)
    assert meta["twin_resets"] == 0 and meta["twin_lag"]["p99_s"] < 0.05, meta["twin_lag"]
    hold = json.loads(out)["segments"][1]
    assert 0.3 < hold["twin_tip_radius_m"] < 0.6              # the twin observed, through the child


def test_the_threaded_twin_survives_its_child_dying_mid_run():
    """Killed without waiting (as the OOM killer does): the worker thread lives on, counts one
    restart, and a fresh child observes again; what the dead one said is dropped."""
    import time
    twin = LockstepTwin(CFG, threaded=True, twin=TwinProcess(CFG))
    try:
        def feed(k0, k1):
            for k in range(k0, k1):
                twin.post(k * 0.01, 0.1 * k, 10.0)
                time.sleep(0.01)
        feed(1, 30)
        assert twin.latest is not None
        twin.twin._proc.kill()
        feed(30, 60)
        deadline = time.monotonic() + 60
        while (twin.resets == 0 or twin.latest is None) and time.monotonic() < deadline:
            feed(60, 61)
        assert twin.resets == 1 and twin.latest is not None and twin._thread.is_alive(), twin.last_error
    finally:
        twin.close()

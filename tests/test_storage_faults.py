"""Storage faults are trips, never tracebacks (issue 21, items 3 and 4): a full disk, a link log
deleted under the run, a read-only run folder, a dead or stalled recording thread. Each ends
the run at the control loop's next tick with one line naming the cause, the motor stopped
(from the rig's own state), run.json finalised truthfully, and what was recorded readable.

The full disk is real: a small tmpfs mounted by the test (root only, as CI runs; skipped with
the reason otherwise), filled by another process (dd) mid-run."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from rigd import _sim_import

_sim_import.ensure()                # `sim` as rigd's simulated rigs (rigd.cli does it for a command)

from rigd.control.loop import ControlLoop, LoopSettings, RunAborted  # noqa: E402
from rigd.control.model import MotorModel  # noqa: E402
from rigd.record.run_folder import RunFolder  # noqa: E402
from rigd.record.run_recording import RunRecording  # noqa: E402
from rigd.service.recorded import RecordedRun  # noqa: E402
from rigd.service.runner import SimSession  # noqa: E402
from rigd.sim_command import make_device  # noqa: E402
from sim.plant import MotorParams  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MODEL = MotorModel.from_plant_params(MotorParams())
HOLD = """name = "long-hold"
[[segment]]
kind = "hold"
speed_rad_s = {w}
duration_s = {s}
"""
AS_ROOT = pytest.mark.skipif(os.geteuid() != 0, reason="mounting a tmpfs (a real full disk, a read-only "
                             "bind mount) needs root; CI runs the suite as root")


# ------------------------------------------------------------------ helpers
@pytest.fixture
def tmpfs(tmp_path):
    """mount(size) -> a fresh tmpfs of that size at tmp_path/disk, unmounted afterwards."""
    mounted = []

    def mount(size: str) -> Path:
        where = tmp_path / f"disk{len(mounted)}"
        where.mkdir()
        r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                           capture_output=True, text=True)
        if r.returncode:
            pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip()})")
        mounted.append(where)
        return where
    yield mount
    for where in reversed(mounted):
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


@pytest.fixture
def read_only(tmp_path):
    """make(folder): folder read-only from now on (a read-only bind mount over itself, which
    root cannot write through either; files open already stay writable, as a remount leaves
    them)."""
    made = []

    def make(folder: Path) -> None:
        for args in (["mount", "--bind", str(folder), str(folder)],
                     ["mount", "-o", "remount,bind,ro", str(folder)]):
            r = subprocess.run(args, capture_output=True, text=True)
            if r.returncode:
                pytest.skip(f"cannot bind-mount read-only here ({r.stderr.strip()})")
        made.append(folder)
    yield make
    for folder in made:
        subprocess.run(["umount", "-l", str(folder)], capture_output=True)


def fill(disk: Path) -> float:
    """Another writer fills `disk` to the last byte (dd until ENOSPC); the wall time it ended."""
    subprocess.run(["dd", "if=/dev/zero", f"of={disk / 'filler'}", "bs=64k"], capture_output=True)
    assert shutil.disk_usage(disk).free < 64 * 1024, shutil.disk_usage(disk)
    return time.monotonic()


def sim_run(tmp_path, **recorded):
    """A loop on the virtual rig recording into a run folder (with its link log), armed."""
    device, _ = make_device(False)
    folder = RunFolder(tmp_path / "runs", "storage", {})
    session = SimSession(device, tlog=folder.tlog)
    rec = RecordedRun(folder, link_summary=session.link.summary, **recorded)
    loop = ControlLoop(session, LoopSettings(model=MODEL), on_sample=rec.on_sample, on_event=rec.on_event)
    loop.start()
    return device, session, rec, loop


def tick_until_trip(loop, seconds: float) -> tuple[float, RunAborted]:
    """Tick at 10 rad/s until the RunAborted; (device time it took, the exception)."""
    t0 = loop.time_s
    while loop.time_s - t0 < seconds:
        try:
            loop.tick(10.0)
        except RunAborted as exc:
            return loop.time_s - t0, exc
    raise AssertionError(f"no trip within {seconds} s of device time")


def rigd(*args, **kw):
    return subprocess.run([sys.executable, "-m", "rigd.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=ROOT, **kw)


def one_line_cause(stderr: str) -> str:
    """The run's storage cause: on one line, no traceback, nothing from Rerun's logger."""
    assert "Traceback" not in stderr and "internal error" not in stderr, stderr
    assert "ERROR" not in stderr and "re_log" not in stderr, stderr
    lines = [ln for ln in stderr.splitlines() if "storage:" in ln]
    assert len(lines) == 1, stderr
    return lines[0]


def exported(run_dir: Path, tmp_path) -> list[list[str]]:
    out = tmp_path / "export.csv"
    r = rigd("export", run_dir, "--csv", out)
    assert r.returncode == 0 and "Traceback" not in r.stderr, r.stderr
    rows = [ln.split(",") for ln in out.read_text().splitlines()]
    return rows


def finalised(run_dir: Path) -> dict:
    meta = json.loads((run_dir / "run.json").read_text())
    assert meta["status"] == "aborted" and meta["ended"].startswith("storage:"), meta.get("ended")
    assert meta["stop_confirmed"] is True, meta
    assert all((run_dir / name).exists() for name in meta["files"]), meta["files"]
    assert not (run_dir / "run.json.reserve").exists()     # spent on the final run.json
    return meta


# ------------------------------------------------------------------ a full disk, for real
@AS_ROOT
def test_disk_filled_mid_run_in_virtual_time_is_a_trip(tmp_path, tmpfs):
    """`rigd run --sim` (virtual time) with its run folder on a 128 MB tmpfs that dd fills
    mid-run: exit 3, one line, run.json aborted, the recording readable up to the cut."""
    disk = tmpfs("128m")
    sched = tmp_path / "hold.toml"
    sched.write_text(HOLD.format(w=10, s=36000))         # ten hours: only the full disk ends it
    proc = subprocess.Popen([sys.executable, "-m", "rigd.cli", "run", sched, "--sim", "--speedup", "50",
                             "--runs-dir", disk / "runs", "--twin-preset", "none"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        deadline = time.monotonic() + 60
        while not any(p.stat().st_size > 1_000_000 for p in disk.glob("runs/*/run.rrd")):   # well into it
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.05)
        fill(disk)
        out, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 3, err
    line = one_line_cause(err)
    print(f"virtual time, disk filled: {line}")
    assert "motor stopped" in line
    run_dir = next(disk.glob("runs/*"))
    meta = finalised(run_dir)
    rows = exported(run_dir, tmp_path)
    assert rows[0][0] == "time_s" and len(rows) > 1000, len(rows)   # well over 10 s at 100 Hz
    assert meta["files"]["run.rrd"] == (run_dir / "run.rrd").stat().st_size


@AS_ROOT
def test_disk_filled_mid_run_through_the_pty_stops_the_motor(tmp_path, tmpfs):
    """`rigd run --port` in real time against a rig on a pty served from this process: the
    plant's own duty goes to 0 right after the disk fills and stays there."""
    from test_realtime_run import Rig, model_file, wait_driven
    disk = tmpfs("128m")
    r = Rig(tmp_path)
    try:
        sched = tmp_path / "hold.toml"
        sched.write_text(HOLD.format(w=12, s=600))
        proc = subprocess.Popen([sys.executable, "-m", "rigd.cli", "run", sched, "--port", r.link, "--model",
                                 model_file(tmp_path), "--runs-dir", disk / "runs", "--twin-preset", "none"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
        try:
            wait_driven(r, proc, 2.0)
            filled = fill(disk)
            out, err = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
    finally:
        r.close()
    assert proc.returncode == 3, err
    line = one_line_cause(err)
    after = [(wall, d) for wall, _, _, d in r.samples if wall >= filled]
    stopped = next(wall for wall, d in after if d == 0)
    assert all(d == 0 for wall, d in after if wall >= stopped)       # and it stays stopped
    print(f"pty, disk filled: duty 0 {1e3 * (stopped - filled):.0f} ms after dd ended; {line}")
    assert stopped - filled <= 1.0
    run_dir = next(disk.glob("runs/*"))
    finalised(run_dir)
    assert len(exported(run_dir, tmp_path)) > 100


@AS_ROOT
def test_the_final_run_json_lands_on_a_full_disk(tmp_path, tmpfs):
    disk = tmpfs("8m")
    folder = RunFolder(disk, "full", {})
    fill(disk)
    folder.update(note="x" * 100_000)               # no room: latched, not raised
    assert folder.faults.cause == "storage: no space left on device writing run.json"
    folder.close("storage: no space left on device writing run.json", status="aborted")
    assert folder.final_error is None
    meta = json.loads((folder.path / "run.json").read_text())
    assert meta["status"] == "aborted" and meta["storage_fault"] == folder.faults.cause
    assert meta["note"] == "x" * 100_000            # the final state is whole
    assert not list(folder.path.glob("run.json.*"))


@AS_ROOT
def test_a_full_disk_stops_the_motor_at_the_next_tick(tmp_path, tmpfs):
    """In-process, nothing mocked: the first write that finds no room (the tlog's, the
    recording's) trips the loop at its next tick, the motor stopped."""
    disk = tmpfs("8m")
    device, session, rec, loop = sim_run(disk, min_free_bytes=0)   # no early warning: the writes fail
    for _ in range(100):
        loop.tick(10.0)
    fill(disk)
    took, exc = tick_until_trip(loop, 2.0)
    assert str(exc).startswith("storage: no space left on device writing"), exc
    assert device.duty == 0 and not loop.armed
    print(f"full disk in-process: tripped {took:.2f} s of device time after: {exc}")
    rec.close(str(exc), status="aborted")
    session.close()
    assert json.loads((rec.folder.path / "run.json").read_text())["status"] == "aborted"


# ------------------------------------------------------------------ files under the run
def test_a_deleted_link_log_trips_within_a_second(tmp_path):
    device, session, rec, loop = sim_run(tmp_path)
    for _ in range(50):
        loop.tick(10.0)
    rec.folder.tlog.unlink()
    took, exc = tick_until_trip(loop, 5.0)
    assert str(exc) == "storage: link.tlog was deleted under the link log", exc
    assert took <= 1.0 + 0.02                        # the writer looks once a second (device time)
    assert device.duty == 0 and not loop.armed
    rec.close(str(exc), status="aborted")
    session.close()
    meta = json.loads((rec.folder.path / "run.json").read_text())
    assert "link.tlog" not in meta["files"] and meta["storage_fault"] == str(exc)


def test_a_job_after_the_link_log_is_gone_never_runs(tmp_path):
    """The next job (arm, tick) trips at its first tick instead of running without a log."""
    device, session, rec, loop = sim_run(tmp_path)
    loop.tick(10.0)
    rec.folder.tlog.unlink()
    tick_until_trip(loop, 5.0)
    loop.start()
    took, exc = tick_until_trip(loop, 1.0)
    assert took <= 0.011 and "link.tlog" in str(exc)
    rec.close(str(exc), status="aborted")
    session.close()


@AS_ROOT
def test_a_read_only_run_folder_at_rotation_is_a_trip_and_close_never_raises(tmp_path, read_only):
    device, session, rec, loop = sim_run(tmp_path)
    rec.enable_rotation(clock=session.clock)
    for _ in range(50):
        loop.tick(10.0)
    read_only(rec.folder.path)
    rec.rotate("hold")                               # a new segment: renames the .tlog and .rrd
    took, exc = tick_until_trip(loop, 1.0)
    assert str(exc) == "storage: read-only file system renaming link.tlog to link.0001.tlog", exc
    assert took <= 0.011 and device.duty == 0 and not loop.armed
    rec.close(str(exc), status="aborted")            # run.json cannot be written: said, not raised
    assert rec.folder.final_error == "storage: read-only file system writing the final run.json"
    session.close()


def test_a_dead_recording_thread_trips_within_two_ticks(tmp_path, monkeypatch):
    device, session, rec, loop = sim_run(tmp_path)

    def broken(*args):
        raise ValueError("broken")
    monkeypatch.setattr(RunRecording, "_send", broken)
    deadline = time.monotonic() + 10                 # it dies at its next batch (0.1 s)
    while rec.recording.fault is None:
        assert time.monotonic() < deadline, "the recording thread never died"
        time.sleep(0.01)
    took, exc = tick_until_trip(loop, 1.0)
    assert took <= 0.021, took
    assert str(exc) == "recording: the recording thread died (ValueError: broken)"
    assert device.duty == 0 and not loop.armed
    rec.close(str(exc), status="aborted")
    session.close()


def test_a_stalled_recording_never_blocks_rotation_or_the_loop(tmp_path, monkeypatch):
    """A recording thread stuck in a write (as Rerun's flush can hang on a full disk) with its
    queue full: rotation returns at once and the next tick trips, the motor stopped."""
    device, session, rec, loop = sim_run(tmp_path)
    rec.enable_rotation(clock=session.clock)
    stuck, release = threading.Event(), threading.Event()
    monkeypatch.setattr(RunRecording, "_send", lambda *a: (stuck.set(), release.wait()))
    assert stuck.wait(5)                             # the thread no longer takes from its queue
    rec.recording._q.maxsize = 20                    # full within a few ticks, not 100 000
    while not rec.recording._q.full():
        loop.tick(10.0)
    done = threading.Event()
    threading.Thread(target=lambda: (rec.rotate("size"), done.set()), daemon=True).start()
    assert done.wait(2.0), "rotate() blocked on the recording's queue"
    took, exc = tick_until_trip(loop, 1.0)
    assert took <= 0.011 and "could not be rotated" in str(exc), exc
    assert device.duty == 0 and not loop.armed
    release.set()
    rec.close(str(exc), status="aborted")
    session.close()


# ------------------------------------------------------------------ what was recorded stays readable
def test_a_recording_cut_mid_chunk_is_read_to_its_last_complete_chunk(tmp_path):
    from rigd.record.export import complete_length, read_scalars
    from rigd.plots.run_data import RunData
    device, session, rec, loop = sim_run(tmp_path)
    for _ in range(500):
        loop.tick(10.0)
    rec.close("completed")
    session.close()
    whole = read_scalars(rec.folder.rrd)["/rig/speed_rad_s"][0]
    data = rec.folder.rrd.read_bytes()
    rec.folder.rrd.write_bytes(data[:int(0.6 * len(data))])   # cut mid-chunk, as a full disk does
    cut = complete_length(rec.folder.rrd)
    assert cut is not None and cut < int(0.6 * len(data))
    t = read_scalars(rec.folder.rrd)["/rig/speed_rad_s"][0]
    assert 0 < len(t) <= len(whole) and list(t) == list(whole[:len(t)])
    r = rigd("export", rec.folder.path, "--csv", tmp_path / "cut.csv")
    assert r.returncode == 0 and r.stderr.strip() == f"{len(t)} rows to {tmp_path / 'cut.csv'}", r.stderr
    assert len(RunData.load(rec.folder.path).series("/rig/speed_rad_s")[0]) == len(t)

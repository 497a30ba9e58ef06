"""Issue 23, item 1: a daemon job shows its progress as it happens, exactly as a standalone
run does. Before: `rigd run SCHEDULE` handed to `rigd serve` printed nothing until the job
ended, then every line at once; `rigd status` said only `job: run running`.

In real time through the pty: `rigd sim --realtime` and `rigd serve --port PTY` as
subprocesses, the client `rigd run FILE` as a lab runs it."""
import json
import subprocess
import sys
import time

from rigd.client import Rig
from test_realtime_daemon import RIGD, bench, wait_for  # noqa: F401  (the sim + serve fixture)

THREE_HOLDS = """name = "three holds"
[[segment]]
kind = "hold"
speed_rad_s = 6
duration_s = 1.5
[[segment]]
kind = "hold"
speed_rad_s = 8
duration_s = 1.5
[[segment]]
kind = "hold"
speed_rad_s = 10
duration_s = 1.5
"""


def _lines_as_they_come(p):
    """(wall time, line) of the client's stderr as each arrives."""
    got = []
    for line in iter(p.stderr.readline, ""):
        got.append((time.monotonic(), line.rstrip("\n")))
    return got


def test_a_daemon_run_prints_each_segment_as_it_ends_and_status_names_the_segment(bench, tmp_path):
    bench.sim()
    bench.serve()
    f = tmp_path / "three.toml"
    f.write_text(THREE_HOLDS)
    import threading
    p = subprocess.Popen([*RIGD, "run", str(f), "--socket", str(bench.sock)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    lines = []
    reader = threading.Thread(target=lambda: lines.extend(_lines_as_they_come(p)), daemon=True)
    reader.start()
    # status while it runs: the job's segment, elapsed and remaining
    seen, whole = {}, {}

    def running():
        st = Rig.connect(socket=bench.sock).status()
        if st.get("progress"):
            seen.update(st["progress"])
            whole.update(st)
        return bool(seen)
    wait_for(running, 30, "the run's progress in status")
    assert seen["job"] == "schedule 'three holds'" and seen["of"] == 3 and seen["kind"] == "hold"
    assert 0 <= seen["elapsed_s"] <= 4.5 and seen["segment_elapsed_s"] <= 1.5 + 0.05
    # the remaining time is the schedule's nominal time less what has run
    ran = seen["index"] * 1.5 + seen["segment_elapsed_s"]
    assert abs(seen["remaining_s"] - (4.5 - ran)) <= 0.02, seen
    from rigd.service.status_text import status_lines            # what `rigd status` prints of it
    text = "\n".join(status_lines(whole))
    assert "job:       run running (schedule 'three holds'): segment" in text and "remaining" in text, text
    reader.join(60)
    out = p.stdout.read()
    p.wait(30)
    assert p.returncode == 0, lines
    segs = [(t, l) for t, l in lines if "] segment " in l]
    assert [l.split("] segment ")[1].split(" ")[0] for _, l in segs] == ["1", "2", "3"], lines
    assert all(l.startswith(f"rigd: [{k + 1}/3] segment") for k, (_, l) in enumerate(segs)), segs
    # as they happen: segment 1's line came while segments 2 and 3 (3 s of the rig's real
    # time) still ran; before, every line came in one burst with the reply
    assert lines[-1][0] - segs[0][0] >= 0.5, lines
    assert "remaining 0.0 s" in segs[-1][1] and "elapsed" in segs[0][1]
    assert "rigd: run completed on the daemon: 3 segments; motor stopped" in lines[-1][1], lines
    assert "setpoint" not in out or out == ""        # the lines go to stderr; stdout stays clean


def test_progress_is_asked_for_and_an_old_client_gets_only_the_reply(bench, tmp_path):
    """The protocol: progress lines only for a run that asks, each `{"progress": {...}}`, in
    order, then the reply; a client that does not ask reads one line, as before."""
    from rigd.service.servers import Client
    bench.sim()
    bench.serve()
    c = Client(bench.sock)
    events = []
    reply = c.call("run", schedule=THREE_HOLDS.replace("1.5", "0.5"), on_progress=events.append)
    assert reply["ok"] and len(reply["segments"]) == 3
    assert [e["event"] for e in events] == ["start", "segment"] * 3
    assert [e["stats"]["segment"] for e in events if e["event"] == "segment"] == ["1", "2", "3"]
    assert events[0]["remaining_s"] == 1.5 and events[4]["remaining_s"] == 0.5
    c.send({"cmd": "run", "schedule": THREE_HOLDS.replace("1.5", "0.3")})
    first = c.readline()
    assert "progress" not in first and first["ok"], first
    c.send({"cmd": "run", "schedule": THREE_HOLDS, "progress": "yes"})
    bad = c.readline()
    assert not bad["ok"] and "progress" in bad["error"] and len(bad["error"].splitlines()) == 1
    c.close()
    json.dumps(events)                                # plain JSON, for any client


def test_the_bar_of_segments_shows_on_a_terminal_only(tmp_path):
    """The same RunProgress for a standalone run and a daemon's: the lines, and a bar of the
    segments under them where stderr is a terminal (RIGD_PROGRESS=1 stands in for one here)."""
    import os
    f = tmp_path / "three.toml"
    f.write_text(THREE_HOLDS.replace("1.5", "0.5"))
    cmd = [*RIGD, "run", str(f), "--sim", "--speedup", "max", "--no-record"]
    plain = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
    shown = subprocess.run(cmd, capture_output=True, text=True, timeout=60, env={**os.environ, "RIGD_PROGRESS": "1"})
    assert plain.returncode == shown.returncode == 0
    assert "segments:" not in plain.stderr and plain.stderr.count("] segment ") == 3
    assert "segments: 100%" in shown.stderr and "3/3" in shown.stderr and shown.stderr.count("] segment ") == 3

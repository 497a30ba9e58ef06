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
    p = subprocess.Popen([*RIGD, "run", str(f), "--socket", str(bench.sock)], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    # status while it runs: the job's segment, elapsed and remaining
    seen = {}

    def running():
        st = Rig.connect(socket=bench.sock).status()
        if st.get("progress"):
            seen.update(st["progress"])
        return bool(seen)
    wait_for(running, 30, "the run's progress in status")
    assert seen["job"] == "schedule 'three holds'" and seen["of"] == 3 and seen["kind"] == "hold"
    assert 0 <= seen["elapsed_s"] <= 4.5 and seen["segment_elapsed_s"] <= 1.5 + 0.05
    # the remaining time is the schedule's nominal time less what has run
    ran = seen["index"] * 1.5 + seen["segment_elapsed_s"]
    assert abs(seen["remaining_s"] - (4.5 - ran)) <= 0.02, seen
    text = subprocess.run([*RIGD, "status", "--socket", str(bench.sock)], capture_output=True, text=True).stdout
    assert "job:       run running (schedule 'three holds'): segment" in text and "remaining" in text, text
    lines = _lines_as_they_come(p)
    out = p.stdout.read()
    p.wait(30)
    assert p.returncode == 0, lines
    segs = [(t, l) for t, l in lines if "] segment " in l]
    assert [l.split("] segment ")[1].split(" ")[0] for _, l in segs] == ["1", "2", "3"], lines
    assert all(l.startswith(f"rigd: [{k + 1}/3] segment") for k, (_, l) in enumerate(segs)), segs
    # as they happened: a line per segment end, about 1.5 s of real time apart (before: all at once)
    gaps = [b[0] - a[0] for a, b in zip(segs, segs[1:])]
    assert all(1.2 <= g <= 1.8 for g in gaps), gaps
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

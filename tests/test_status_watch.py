"""Issue 23, item 1: `rigd status --watch`, a live terminal view of the daemon (state,
speed/setpoint/duty with a short trace, trip, link, twin lag), stale values marked as
stale, a daemon that stops answering said so. Before: no --watch. Real time through the pty."""
import subprocess

from rigd.client import Rig
from test_realtime_daemon import RIGD, bench, wait_for  # noqa: F401  (the sim + serve fixture)


def watch(bench, count=4, interval=0.2):
    p = subprocess.run([*RIGD, "status", "--socket", str(bench.sock), "--watch", "--count", str(count),
                        "--interval", str(interval)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 0, p.stderr
    frames = [f for f in p.stdout.split("-- ")[1:]]
    assert len(frames) == count, p.stdout
    return frames


def test_watch_traces_a_hold_marks_a_stop_stale_and_says_when_the_daemon_is_gone(bench):
    bench.sim()
    daemon = bench.serve()
    rig = Rig.connect(socket=bench.sock)
    rig.set_speed(9.0)
    wait_for(lambda: abs(rig.status()["speed_rad_s"] - 9.0) < 0.2, 20, "the hold at 9 rad/s")
    frames = watch(bench)
    for f in frames:
        assert "speed:     " in f and "safety:    armed" in f and "link:      " in f and "twin:      " in f
        assert "trace:     speed    |" in f and "STALE" not in f
    speed_trace = frames[-1].split("trace:     speed    |")[1].split("|")[0]
    assert len(speed_trace) == 4 and set(speed_trace) <= set("▆▇█")     # 9 of 9 rad/s: the top bars
    rig.stop()
    frames = watch(bench, count=2)
    assert all("STALE" in f for f in frames)                 # disarmed: the last estimate, marked
    assert frames[-1].split("trace:     speed    |")[1].split("|")[0].endswith("?")
    rig.close()
    daemon.terminate()
    daemon.wait(20)
    frames = watch(bench, count=2, interval=0.1)
    assert all("daemon:    NOT answering" in f and "still trying" in f for f in frames), frames


def test_watch_options_are_checked_in_one_line(tmp_path):
    for args, words in ((["--watch", "--json"], "--watch and --json"), (["--watch", "--interval", "0"], "--interval 0"),
                        (["--count", "3"], "go with --watch")):
        p = subprocess.run([*RIGD, "status", "--socket", str(tmp_path / "none.sock"), *args],
                           capture_output=True, text=True, timeout=30)
        assert p.returncode == 2 and words in p.stderr and len(p.stderr.strip().splitlines()) == 1, p.stderr


def test_status_just_after_a_frozen_daemon_thaws_never_says_armed_without_saying_since_when(bench):
    """Probe finding: the first `status` after the daemon thawed from SIGSTOP could say "armed,
    no trip", from before the freeze, while the rig's watchdog had stopped the motor. Every
    reply now is either the trip the loop found or says how old its view of the rig is."""
    import os
    import signal
    import time
    bench.sim()
    daemon = bench.serve()
    rig = Rig.connect(socket=bench.sock)
    rig.set_speed(6.0)
    wait_for(lambda: abs(rig.status()["speed_rad_s"] - 6.0) < 0.3, 20, "the hold at 6 rad/s")
    wait_for(lambda: rig.status()["state_age_s"] < 0.25, 20, "a fresh view")   # read every tick while it runs
    os.kill(daemon.pid, signal.SIGSTOP)
    time.sleep(1.5)                                      # past the rig's 0.5 s watchdog
    os.kill(daemon.pid, signal.SIGCONT)
    replies = [rig.status() for _ in range(5)]
    for st in replies:
        unconfirmed = st["state_age_s"] is not None and st["state_age_s"] > 0.25
        assert not st["armed"] or st["tripped"] or unconfirmed, {k: st[k] for k in ("armed", "tripped", "state_age_s", "time_s", "tick_lateness")}
    wait_for(lambda: rig.status()["tripped"], 20, "the trip the thawed loop finds")
    p = subprocess.run([*RIGD, "status", "--socket", str(bench.sock)], capture_output=True, text=True, timeout=30)
    assert "TRIPPED" in p.stdout and "no trip" not in p.stdout, p.stdout
    rig.close()


def test_an_old_view_of_an_armed_rig_is_said_to_be_unconfirmed():
    from rigd.service.status_text import status_lines
    fresh = {"armed": True, "state_age_s": 0.01, "link": {}}
    assert "safety:    armed, no trip" in status_lines(fresh)
    old = status_lines({**fresh, "state_age_s": 1.7})
    assert any(line.startswith("safety:    armed as of 1.7 s ago, NOT confirmed since") for line in old), old

"""Issue 22 item 3: a late host is named as such, never as a lost link, and is warned of
before the rig's watchdog would stop the motor.

End to end in real time: `rigd run --port` against the virtual rig served from this test's
process, the rigd process frozen (SIGSTOP) for a while, as a PC too busy to run it would
leave it: the rig keeps its clock, its telemetry waits in rigd's input. Beside it, the
checks themselves, tick by tick.
"""
from __future__ import annotations

import json
import os
import random
import signal
import time

from rigd.control.lateness import TickLateness
from rigd.control.safety import LinkLoss, RigReportsTrip, TickFacts
from rigd.link import rigd_mavlink as mav
from test_realtime_run import SETTLE_HOLD, rig, run_port, wait_driven  # noqa: F401

TICK = 0.01


class Tel:
    def __init__(self, state=mav.RIG_STATE_ARMED, faults=0):
        self.state, self.faults, self.last_cmd_seq = state, faults, 1


def ticks(check, facts):
    for f in facts:
        cause = check.check(f)
        if cause:
            return cause
    return None


# ------------------------------------------------------------------ the checks
def test_a_silent_link_is_link_lost():
    c = LinkLoss(0.5)
    c.arm(None, 0)
    cause = ticks(c, [TickFacts(Tel(), False, TICK, 0, 0, 12.0) for _ in range(60)])
    assert cause.startswith("link lost: no telemetry for 0.50 s"), cause


def test_telemetry_waiting_unread_is_the_host_not_the_link():
    c = LinkLoss(0.5)
    c.arm(None, 0)
    stalled = [TickFacts(Tel(), False, TICK, 0, 0, 12.0) for _ in range(20)]
    stalled.append(TickFacts(Tel(), False, 0.31, 0, 0, 12.0, late_s=0.30, unread=lambda: 412))
    cause = ticks(c, stalled)
    assert cause.startswith("host too slow (tick 300 ms late): no telemetry read for 0.51 s while "
                            "412 bytes of it waited unread"), cause
    assert "link lost" not in cause


def test_a_late_host_with_nothing_waiting_is_still_a_lost_link():
    """The cable pulled, then the host stalls: nothing waits unread after the reader's turn,
    so the link was silent whatever the host did."""
    c = LinkLoss(0.5)
    c.arm(None, 0)
    cause = ticks(c, [TickFacts(Tel(), False, 0.6, 0, 0, 12.0, late_s=0.59, unread=lambda: 0)])
    assert cause.startswith("link lost: no telemetry for 0.60 s"), cause


def test_bytes_waiting_beside_an_on_time_host_are_not_the_hosts_fault():
    """Noise or frames that never parse sit in the input now and then: with every tick on time
    the host is not to blame."""
    c = LinkLoss(0.5)
    c.arm(None, 0)
    cause = ticks(c, [TickFacts(Tel(), False, TICK, 0, 0, 12.0, unread=lambda: 7) for _ in range(60)])
    assert cause.startswith("link lost"), cause


def test_a_watchdog_trip_after_a_late_tick_names_the_host():
    c = RigReportsTrip(0.25)
    c.arm(None, 0)
    failsafe = Tel(mav.RIG_STATE_FAILSAFE)
    late = c.check(TickFacts(failsafe, True, 0.31, 0, 0, 12.0, late_s=0.3, host_late_s=0.3))
    assert late.startswith("host too slow (tick 300 ms late): the rig's command watchdog expired"), late
    c.arm(None, 0)
    on_time = c.check(TickFacts(failsafe, True, TICK, 0, 0, 12.0))
    assert on_time.startswith("the rig's command watchdog expired"), on_time


def test_lateness_is_measured_and_warned_of_once_per_quiet_spell():
    lat = TickLateness(TICK, warn_s=0.05, watchdog_s=0.25)
    warnings = [lat.note(TICK + (0.002 if i % 100 else 0.0), i * TICK) for i in range(1000)]
    assert not any(warnings) and lat.max_s == 0.002
    first = lat.note(TICK + 0.08, 10.0)
    assert first.startswith("host late: tick 80 ms late (warns at 50 ms; the rig's watchdog stops the "
                            "motor at 250 ms"), first
    assert lat.note(TICK + 0.06, 12.0) is None                  # quiet for 10 s, but counted
    again = lat.note(TICK + 0.07, 21.0)
    assert again.startswith("host late: tick 70 ms late") and "1 more since the last warning" in again
    s = lat.summary()
    assert s["ticks"] == 1003 and s["ticks_over_warn"] == 3 and s["max_ms"] == 80.0
    assert s["p50_ms"] == 2.0 and s["p99_ms"] == 2.0


def test_the_last_seconds_worst_tick_is_the_worst_within_one_second():
    """What a trip judges the host by: the worst lateness among the ticks of the last second
    (kept as a decreasing window, checked here against every tick of that second)."""
    rng = random.Random(3)
    lat, ticks, t = TickLateness(TICK, warn_s=0.05, watchdog_s=0.25), [], 0.0
    for _ in range(3000):
        dt = TICK + rng.choice((0.0, 0.0, rng.uniform(0, 0.02), rng.uniform(0, 0.3)))
        t += dt
        lat.note(dt, t)
        ticks.append((t, max(0.0, dt - TICK)))
        assert lat.recent_max_s() == max(late for at, late in ticks if at >= t - 1.0)


# ------------------------------------------------------------------ end to end, real time
def freeze(proc, seconds: float) -> float:
    """SIGSTOP the process for `seconds`; how long it really was."""
    t0 = time.monotonic()
    os.kill(proc.pid, signal.SIGSTOP)
    time.sleep(seconds)
    os.kill(proc.pid, signal.SIGCONT)
    return time.monotonic() - t0


def test_a_host_frozen_past_the_watchdog_trips_as_host_too_slow(rig, tmp_path):
    """Before: "the rig's command watchdog expired (FAILSAFE)", as if the rig were at fault."""
    r = rig(False)
    proc = run_port(tmp_path, r, SETTLE_HOLD.format(w=12, hold=20), wait=False, record=True)
    wait_driven(r, proc, 2.0)
    frozen = freeze(proc, 0.4)
    out, err = proc.communicate(timeout=30)
    assert "Traceback" not in err, err
    assert proc.returncode == 3, err
    assert "host too slow (tick" in err and "command watchdog expired (FAILSAFE)" in err, err
    assert "link lost" not in err, err
    run = json.loads(next((tmp_path / "runs").glob("*/run.json")).read_text())
    late = run["tick_lateness"]["max_ms"]
    print(f"frozen {frozen * 1e3:.0f} ms: tick {late:.0f} ms late; {run['ended']}")
    assert frozen * 1e3 - 30 <= late <= frozen * 1e3 + 60
    cut = run["cut_segment"]                    # the settle or the hold: where it stood
    assert cut["of"] == 2 and cut["segment"] == str(cut["index"] + 1) and len(run["segments"]) == cut["index"]
    assert (f"it cut segment {cut['segment']} ({cut['kind']}, index {cut['index']}); {cut['index']} of 2 "
            "finished before it") in err, err


def test_a_host_frozen_within_the_watchdog_is_warned_of_and_the_run_goes_on(rig, tmp_path):
    """Watchdog 1 s, link-loss bound 0.5 s, rigd frozen 0.7 s: before, "link lost: no
    telemetry for 0.7 s" with the telemetry in rigd's own input. Now the reader has its turn
    first: the run completes, and the person was told how late the host was."""
    r = rig(False)
    proc = run_port(tmp_path, r, SETTLE_HOLD.format(w=12, hold=8), "--set", "link.watchdog_ms=1000",
                    wait=False, record=True)
    wait_driven(r, proc, 2.0)
    frozen = freeze(proc, 0.7)
    out, err = proc.communicate(timeout=60)
    assert "Traceback" not in err, err
    assert proc.returncode == 0, err
    assert "rigd: warning: host late: tick" in err and "link lost" not in err, err
    run = json.loads(next((tmp_path / "runs").glob("*/run.json")).read_text())
    late = run["tick_lateness"]
    print(f"frozen {frozen * 1e3:.0f} ms: {late}")
    assert frozen * 1e3 - 30 <= late["max_ms"] <= frozen * 1e3 + 60
    assert late["ticks_over_warn"] >= 1


def test_a_warning_that_would_come_after_the_watchdog_is_refused():
    import pytest
    from rigd.config import ConfigError, load_rigd_config
    with pytest.raises(ConfigError, match="late_warn_s 0.3 s must be below the rig's watchdog"):
        load_rigd_config(overrides=["control.late_warn_s=0.3"])
    assert load_rigd_config(overrides=["link.watchdog_ms=500", "control.late_warn_s=0.3"]).control.late_warn_s == 0.3


def test_rigd_status_prints_the_hosts_lateness_scheduling_and_last_warning():
    from rigd.service.status_text import status_lines
    st = {"ok": True, "tick_lateness": {"p99_ms": 1.5, "max_ms": 63.0, "ticks_over_warn": 1, "warn_ms": 50.0},
          "priority": {"loop": "SCHED_FIFO 20", "reader": "SCHED_FIFO 21"}, "limits_pushed": True,
          "last_warning": "host late: tick 63 ms late", "link": {}}
    host = next(x for x in status_lines(st) if x.startswith("host:"))
    assert host == ("host:      ticks late p99 1.5 ms, max 63.0 ms, 1 over 50.0 ms; loop SCHED_FIFO 20, reader "
                    "SCHED_FIFO 21; limits pushed; last warning: host late: tick 63 ms late"), host

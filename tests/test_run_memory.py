"""`rigd run`'s memory is bounded however long the run (issue 22 item 2).

What grew is Rerun's file writer: for the .rrd's footer it kept a manifest entry for every
chunk written (~1.1-1.3 KB each) until the file closed, and the recording writes a chunk per
entity per 100 ms batch: ~165 chunks a second at real time, ~0.7 GB an hour. Chunks, not
virtual minutes, are what it grew with, so the test makes many quickly: the run's recording
(rigd.service.recorded.RecordedRun, what `rigd run` and the daemon record through, with a
lockstep twin) takes 30 s of 100 Hz ticks, each in a batch of its own: ~33 000 chunks (3.4
minutes' worth at real time). With the footer's manifest RSS grew 34 MB after the first
quarter (33 200 chunks, at 3983515); without a footer it grows 0.1 MB. ~25 s.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest
from rerun.chunk import RrdReader

from rigd.control.loop import Sample
from rigd.record.run_folder import RunFolder
from rigd.service.recorded import RecordedRun
from rigd.twin.engine import Observation
from rigd.twin.lockstep import LockstepTwin

TICKS = 3000                 # 30 s of 100 Hz ticks, each in a batch of its own
TICK_S = 0.01
MAX_GROWTH_MB = 12           # after the first quarter: ~0 now; ~26 MB at 25 000 chunks before


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


class QuickTwin:
    """Twin's lockstep interface, without physics: a 29-link line that swings with the arm."""

    def __init__(self, links: int = 29):
        self.time = 0.0
        self._angle = self._omega = 0.0
        self._z = -np.linspace(0.0, 1.5, links + 1)

    def advance_to(self, t: float, angle: float, omega: float) -> bool:
        self.time, self._angle, self._omega = t, angle, omega
        return True

    def observe(self) -> Observation:
        r = 0.1 + 0.002 * np.arange(len(self._z))
        line = np.stack([r * np.cos(self._angle), r * np.sin(self._angle), self._z], axis=1)
        poly = np.vstack([[0.0, 0.0, 0.0], line])
        return Observation(self.time, self._angle, self._omega, float(r[-1]), float(-self._z[-1]),
                           poly[-1].copy(), poly, 1e-3)

    def close(self) -> None:
        pass

    def reset_to_rest(self, t: float, angle: float, omega: float) -> None:
        self.time = t


@pytest.mark.filterwarnings("ignore:RRD file has no footer")   # as it is written now
def test_a_long_run_records_in_bounded_memory(tmp_path):
    folder = RunFolder(tmp_path, "memory", {"test": "run memory"})
    twin = LockstepTwin(None, threaded=False, twin=QuickTwin())
    recorded = RecordedRun(folder, twin, link_summary=lambda: {"frames": 1, "bad_crc": 0, "telemetry_hz": 100.0})
    rec = recorded.recording
    rec._flush_s = 0.0005            # a batch per entity each tick (real time: each 10 ticks)
    marks = {}
    t0 = time.monotonic()
    try:
        for i in range(TICKS):
            t = i * TICK_S
            w = 12.0 + 13.0 * (i // 750 % 2)                 # holds of 7.5 s at 12 and 25 rad/s
            recorded.on_sample(Sample(t=t, setpoint=w, estimate=w, duty=0.3, true=w, angle=w * t))
            while rec._q.qsize():                             # the writer takes each tick alone:
                time.sleep(0.0002)
            time.sleep(2 * rec._flush_s)                      # its round ends before the next
            if i in (TICKS // 4, TICKS - 1):
                marks[i] = rss_mb()
    finally:
        recorded.close("completed")
    chunks = sum(1 for _ in RrdReader(str(folder.rrd)).stream())
    growth = marks[TICKS - 1] - marks[TICKS // 4]
    print(f"{chunks} chunks, RSS {marks} MB, {time.monotonic() - t0:.0f} s")
    assert rec.dropped == 0 and folder.faults.cause is None
    assert chunks > 25_000           # else the test would not have exercised what it tests
    assert growth <= MAX_GROWTH_MB, f"RSS grew {growth:.0f} MB after the first quarter of {chunks} chunks ({marks})"

"""The lockstep twin's lag: the rig's time of the latest sample minus the twin's simulated
time, as a series in the recording and a summary in run.json. A twin that cannot keep up
(its step sleeps) is seen lagging; a normal one reads about zero."""
import json
import time

import pytest

from rigd.record.export import read_scalars
from rigd.record.run_folder import RunFolder
from rigd.service.recorded import RecordedRun
from rigd.twin.engine import Twin
from rigd.twin.lockstep import LagStats, LockstepTwin
from rigd.twin.presets import load_twin_config

TICK = 0.01


class SlowTwin(Twin):
    """The real twin whose every advance also sleeps: slower than the rig's clock."""

    def __init__(self, cfg, sleep_s: float):
        super().__init__(cfg)
        self.sleep_s = sleep_s

    def advance_to(self, t_s, arm_angle_rad, omega_rad_s):
        time.sleep(self.sleep_s)
        return super().advance_to(t_s, arm_angle_rad, omega_rad_s)


class _Sample:
    """The fields of rigd.control.loop.Sample that a recording reads."""

    def __init__(self, t, omega):
        self.t, self.estimate, self.setpoint, self.duty, self.angle = t, omega, omega, 0.5, omega * t
        self.late_ms = 0.0


def feed_in_real_time(rec: RecordedRun, seconds: float, t0: float = 100.0, omega: float = 2.0) -> None:
    """Samples at 100 Hz on the wall clock, as the real-time control loop posts them."""
    start = time.perf_counter()
    for k in range(int(seconds / TICK)):
        rec.on_sample(_Sample(t0 + k * TICK, omega))
        delay = start + (k + 1) * TICK - time.perf_counter()
        if delay > 0:
            time.sleep(delay)


@pytest.fixture(scope="module")
def cfg():
    return load_twin_config("russell-anderson-1977")


def test_a_slow_twin_is_seen_lagging_in_run_json_and_the_recording(tmp_path, cfg):
    # each advance costs 40 ms of wall time for at most ~10 ms of rig time at first: the twin
    # falls behind the rig (posts are skipped, never queued), and the lag says by how much
    twin = LockstepTwin(cfg, threaded=True, max_lag_s=0.05, twin=SlowTwin(cfg, 0.04))
    rec = RecordedRun(RunFolder(tmp_path, "slow", {}), twin)
    feed_in_real_time(rec, 1.5)
    rec.close("completed")
    meta = json.loads((rec.folder.path / "run.json").read_text())
    lag = meta["twin_lag"]
    assert lag["max_s"] >= 0.05 and lag["p99_s"] >= 0.03
    assert twin.lag.quantile(0.5) >= 0.03               # behind most of the time, not on a spike
    assert lag["over_count"] >= 1 and lag["over_s"] > 0 and meta["twin_lag_events"] == lag["over_count"]
    assert meta["twin_skipped_posts"] > 0
    t, v = read_scalars(rec.folder.rrd)["/twin/lag_s"]
    assert len(t) >= 140 and v.max() == pytest.approx(lag["max_s"], abs=1e-6)
    assert v[-20:].min() > 0.01                         # still behind at the end


def test_a_twin_that_keeps_up_reads_about_zero(tmp_path, cfg):
    twin = LockstepTwin(cfg, threaded=True, max_lag_s=0.05)
    rec = RecordedRun(RunFolder(tmp_path, "normal", {}), twin)
    feed_in_real_time(rec, 1.5)
    rec.close("completed")
    lag = json.loads((rec.folder.path / "run.json").read_text())["twin_lag"]
    # the 5-link twin steps 10 ms of physics in ~1 ms: done before the next sample comes, so
    # the median is within a tick (the slow twin's is >= 30 ms). A loaded 2-core CI machine
    # delays the worker now and then: p99 20 ms on one CI run, 30 ms on another, so the tail
    # is bounded at the 95th percentile (two ticks) and by never reaching the 50 ms limit
    summary = dict(lag, p50_s=twin.lag.quantile(0.5), p95_s=twin.lag.quantile(0.95))
    assert summary["p50_s"] <= 0.0105 and summary["p95_s"] <= 0.0205 and lag["over_count"] == 0, summary
    assert lag["samples"] == int(1.5 / TICK) - 1


def test_in_virtual_time_the_twin_never_lags(cfg):
    twin = LockstepTwin(cfg, threaded=False)
    for k in range(300):
        twin.post(5.0 + k * TICK, 0.02 * k, 2.0)
    s = twin.lag_summary()
    assert s["max_s"] <= twin.twin.dt + 1e-9 and s["over_count"] == 0 and s["samples"] == 300


def test_lag_statistics_are_bounded_and_right():
    st = LagStats(limit_s=0.05)
    lags = [0.0] * 900 + [0.02] * 80 + [0.1] * 20          # 20 ticks (0.2 s) over the limit
    for k, lag in enumerate(lags):
        st.add(k * TICK, lag)
    s = st.summary()
    assert s["max_s"] == 0.1 and s["over_count"] == 1 and s["over_samples"] == 20
    assert s["over_s"] == pytest.approx(0.19)              # from the first sample over to the last
    assert 0.02 <= s["p99_s"] <= 0.1 and st.quantile(0.5) == 0.0
    assert 0.02 <= st.quantile(0.95) <= 0.0205               # the histogram's bin edge, 2.3 % wide
    assert st.hist.nbytes < 10_000                          # fixed size, however long the run

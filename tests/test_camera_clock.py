"""McuClock on synthetic telemetry: 100 Hz, a 0.5-2 ms base delay with 10-50 ms OS stalls now
and then, a 50 ppm crystal. Achieved (5 seeds, 60 s, queried 10-60 s): |error| <= 0.17 ms
(median 2-4 us), the stated uncertainty ~40-70 us (it covers every query), drift within 1 ppm."""
import math

import numpy as np
import pytest

from rigd.camera.clock import McuClock, serial_frame_s

OFFSET = 1234.5678
PPM = 50.0


def telemetry(seed, T=60.0, rate=100.0, mcu0=3.0, stall_p=0.002):
    rng = np.random.default_rng(seed)
    mcu = mcu0 + np.arange(0, T, 1 / rate)
    sent = OFFSET + mcu * (1 + PPM * 1e-6)            # the host's clock when the MCU sent it
    arrive = sent + rng.uniform(0.5e-3, 2e-3, len(mcu))
    for t0 in sent[rng.random(len(mcu)) < stall_p]:   # the reader stalls: all due arrive at its end
        d = rng.uniform(10e-3, 50e-3)
        sel = (arrive >= t0) & (arrive < t0 + d)
        arrive[sel] = t0 + d + rng.uniform(0, 0.2e-3, sel.sum())
    return mcu, np.maximum.accumulate(arrive)         # a serial stream arrives in order


def truth(host_s):
    return (host_s - OFFSET) / (1 + PPM * 1e-6)


def run(clock, mcu, arrive, every=5, after=0.0):
    errs, us = [], []
    for i, (h, m) in enumerate(zip(arrive, mcu)):
        clock.observe(h, m)
        if i % every == 0 and m - mcu[0] >= after:
            q = h + 0.004                             # a camera frame between two telemetry frames
            est, u = clock.to_mcu(q)
            errs.append(est - truth(q))
            us.append(u)
    return np.array(errs), np.array(us)


@pytest.mark.parametrize("seed", [0, 1])
def test_within_uncertainty_and_below_a_fifth_of_a_ms(seed):
    mcu, arrive = telemetry(seed)
    c = McuClock(min_delay_s=0.5e-3)
    errs, us = run(c, mcu, arrive, after=10.0)
    assert (np.abs(errs) <= us).all()
    assert np.abs(errs).max() < 0.2e-3
    assert np.median(np.abs(errs)) < 10e-6
    assert np.median(us) < 100e-6                     # honest, not vacuous
    assert abs(c.offset()["drift_ppm"] - PPM) < 1.5
    assert c.rejected == 0 and c.resets == 0


def test_early_estimate_states_a_wider_uncertainty():
    mcu, arrive = telemetry(2, T=5.0)
    errs, us = run(McuClock(min_delay_s=0.5e-3), mcu, arrive, every=1)
    assert (np.abs(errs) <= us).all()
    assert us[:50].min() > 1e-3                       # no drift fit yet: the assumed 200 ppm


def test_without_the_least_delay_it_reads_early_by_it():
    mcu, arrive = telemetry(3, T=20.0)
    errs, _ = run(McuClock(), mcu, arrive, after=10.0)
    assert np.median(errs) == pytest.approx(-0.5e-3, abs=30e-6)


def test_nothing_observed():
    m, u = McuClock().to_mcu(10.0)
    assert math.isnan(m) and u == math.inf


def test_mcu_reset_restarts_and_keeps_the_old_epoch_for_older_times():
    mcu, arrive = telemetry(4, T=20.0)
    c = McuClock(min_delay_s=0.5e-3)
    run(c, mcu, arrive)
    before = arrive[-1] - 1.0
    # the MCU resets: its time starts again at 0, 0.3 s after the last frame
    mcu2 = np.arange(0, 15.0, 0.01)
    arrive2 = arrive[-1] + 0.3 + mcu2 + np.random.default_rng(5).uniform(0.5e-3, 2e-3, len(mcu2))
    for h, m in zip(arrive2, mcu2):
        c.observe(h, m)
    assert c.resets == 1
    est, u = c.to_mcu(before)
    assert abs(est - truth(before)) <= u < 0.2e-3
    q = arrive2[-1] + 0.004
    est, u = c.to_mcu(q)
    want = q - (arrive[-1] + 0.3)                     # the new epoch: host - mcu is that, no drift
    assert abs(est - want) <= u < 0.2e-3


def test_corrupt_times_are_rejected_and_a_startup_backlog_heals():
    mcu, arrive = telemetry(6, T=20.0)
    mcu = mcu.copy()
    mcu[[700, 1300]] += 1000.0                        # garbage: it "arrived" long before it was sent
    arrive = arrive.copy()
    arrive[:300] += 0.2          # the first 3 s came 0.2 s late (a deep buffer): an envelope to undo
    c = McuClock(min_delay_s=0.5e-3)
    errs, us = run(c, mcu, arrive, after=13.0)
    assert c.rejected >= 2 + McuClock.REJECT_RUN and c.resets == 1   # the backlog's envelope was undone
    assert (np.abs(errs) <= us).all() and np.abs(errs).max() < 0.2e-3


def test_serial_frame_time():
    assert serial_frame_s(50, 250000) == pytest.approx(2e-3)

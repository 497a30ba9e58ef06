"""Issue 21, item 9: tests that fail when the property they are named after breaks.

Each case takes the other line of defence out of the way, so that only the check under test
can catch the fault: the host's overspeed with the MCU's own overspeed off, an MCU reset that
reports the same cause as before (what a real Arduino does on every DTR reset: the clock
going back is then the only sign)."""
from __future__ import annotations

import pytest

from rigd.control.loop import ControlLoop, LoopSettings, RunAborted
from rigd.link import rigd_mavlink as mav
from rigd.service.runner import SimSession
from rigd.sim_command import make_device, sim_motor_model

MODEL = sim_motor_model()


def test_the_hosts_overspeed_trips_with_the_mcus_out_of_the_way():
    device, _ = make_device(False)
    loop = ControlLoop(SimSession(device), LoopSettings(model=MODEL, max_speed_rad_s=10.0))
    loop.start()
    device.p.overspeed_us = 0                      # the MCU's overspeed off (0 = off)
    with pytest.raises(RunAborted, match="overspeed: .* from the raw edge periods"):
        for _ in range(2000):
            loop.drive(MODEL.steady_duty(13.0))    # open loop, towards 1.3 x the limit
    assert device.duty == 0 and device.state == mav.RIG_STATE_DISARMED
    # 12.70 rad/s measured at the trip, still accelerating towards 13: one marker measures a
    # revolution's average (the two periods above 1.05 x 10 take a revolution at ~12)
    assert device.plant.omega_rad_s < 12.8, device.plant.omega_rad_s


def test_an_mcu_reset_with_an_unchanged_reset_cause_is_seen_by_its_clock_going_back():
    device, _ = make_device(False)
    device.reset()                                 # as opening an Arduino's port does: cause 2
    loop = ControlLoop(SimSession(device), LoopSettings(model=MODEL))
    loop.start()
    for _ in range(300):
        loop.tick(8.0)
    assert device.reset_cause == 2
    device.reset()                                 # again: cause 2 again, the clock back to 0
    assert device.reset_cause == 2
    with pytest.raises(RunAborted, match="the MCU reset"):
        for _ in range(20):
            loop.tick(8.0)


def test_an_open_loop_duty_that_is_not_a_number_trips_instead_of_full_duty():
    device, _ = make_device(False)
    loop = ControlLoop(SimSession(device), LoopSettings(model=MODEL))
    loop.start()
    with pytest.raises(RunAborted, match="not a number"):
        loop.drive(float("nan"))
    assert device.duty == 0 and device.state == mav.RIG_STATE_DISARMED

"""Issue 22 item 3: the loop's and the reader's scheduling (rigd.realtime), what `rigd doctor`
says of it, and the system unit that lets an unprivileged account have it."""
from __future__ import annotations

import os
import resource
import threading

import pytest

from rigd import realtime
from rigd.doctor import check_priority
from rigd.install import service_unit


def _policy_in_thread(fn) -> tuple[str, int]:
    out = {}

    def body():
        out["got"] = fn()
        out["policy"] = os.sched_getscheduler(0)
    t = threading.Thread(target=body)
    t.start()
    t.join()
    return out["got"], out["policy"]


@pytest.mark.skipif(not realtime.permitted(), reason="this machine grants no real-time priority")
def test_elevate_puts_only_the_calling_thread_in_sched_fifo_not_threads_it_starts():
    started = {}

    def loop():
        got = realtime.elevate(realtime.LOOP)
        # a worker the loop starts (a camera's fit) must not inherit real-time priority
        t = threading.Thread(target=lambda: started.__setitem__("policy", os.sched_getscheduler(0)))
        t.start()
        t.join()
        return got
    got, policy = _policy_in_thread(loop)
    assert got == f"SCHED_FIFO {realtime.LOOP}" and policy & ~os.SCHED_RESET_ON_FORK == os.SCHED_FIFO
    assert started["policy"] & ~os.SCHED_RESET_ON_FORK == os.SCHED_OTHER
    assert os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK == os.SCHED_OTHER   # this one untouched


def test_elevate_off_leaves_the_thread_alone():
    got, policy = _policy_in_thread(lambda: realtime.elevate(realtime.LOOP, enabled=False))
    assert got == "normal (real-time priority off)" and policy & ~os.SCHED_RESET_ON_FORK == os.SCHED_OTHER


def test_without_permission_doctor_warns_and_says_how(monkeypatch):
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    monkeypatch.setattr(resource, "getrlimit", lambda which: (0, 0))
    c = check_priority()
    assert c.status == "warn" and "RLIMIT_RTPRIO 0" in c.detail and "LimitRTPRIO" in c.fix


def test_the_system_unit_lets_its_account_use_real_time_priority():
    unit = service_unit(False, as_user="lab", group="dialout")
    assert f"LimitRTPRIO={realtime.DEVICE}" in unit.splitlines()
    # a user unit cannot raise a hard limit (its start would fail): it asks for none
    assert "LimitRTPRIO" not in service_unit(True)

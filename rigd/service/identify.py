"""`rigd identify`: a staircase of duties, then a step, to fit the identified motor model.

Steady speeds at each duty give A (duty per rad/s) and B (friction duty) by least squares;
tau is fitted to the step response by least squares, each measured speed being compared
with the first-order response averaged over that edge's own period (with one marker a
period is a whole revolution, far too coarse to read a 63 % point off).
"""
from __future__ import annotations


import numpy as np

from rigd.control.model import MotorModel, tach_speed
from rigd.link import rigd_mavlink as mav

STAIRS = (0.25, 0.35, 0.45, 0.55, 0.65, 0.75, 0.85)


def _hold(session, duty: float, seconds: float, dt: float = 0.01) -> list[tuple[float, float]]:
    link, out, last = session.link, [], None
    for _ in range(int(round(seconds / dt))):
        link.send_command(mav.RIG_CMD_SET_DUTY, int(round(duty * 65535)))
        session.advance(dt)
        tel = link.telemetry
        if tel.edge_count != last and tel.edge_period_ticks:
            out.append((tel.last_edge_ticks / 2e6, tach_speed(tel.edge_period_ticks, 1)))
        last = tel.edge_count
    return out


def identify(session, markers: int = 1) -> tuple[MotorModel, dict]:
    link = session.link
    for _ in range(300):
        if link.telemetry is not None:
            break
        session.advance(0.01)
    seq = link.send_command(mav.RIG_CMD_ARM)
    session.advance(0.05)
    if link.acks.get(seq) != mav.RIG_RESULT_OK:
        raise RuntimeError("the rig refused to arm")
    try:
        steady = []
        for duty in STAIRS:
            edges = _hold(session, duty, 4.0)
            late = [w for t, w in edges if t >= edges[-1][0] - 1.5] if edges else []
            if late:
                steady.append((duty, float(np.mean(late)) / markers))
        d = np.array([s[0] for s in steady])
        w = np.array([s[1] for s in steady])
        a, b = np.polyfit(w, d, 1)                       # duty = a w + b
        _hold(session, 0.35, 4.0)
        w_lo = (0.35 - b) / a
        t0 = link.telemetry.time_us / 1e6             # the step starts now
        edges = _hold(session, 0.75, 3.0)
        w_hi = (0.75 - b) / a
        tau = _fit_tau(edges, t0, w_lo, w_hi)
    finally:
        link.send_command(mav.RIG_CMD_DISARM)
        session.advance(0.05)
    model = MotorModel(a_duty_per_rad_s=float(a), b_duty=float(max(b, 0.0)), tau_s=float(tau))
    return model, {"stairs": [{"duty": float(x), "omega_rad_s": float(y)} for x, y in steady]}


def _fit_tau(edges, t0: float, w_lo: float, w_hi: float) -> float:
    """Least-squares time constant of w(t) = w_hi + (w_lo - w_hi) exp(-(t - t0)/tau),
    each edge's speed matched to the mean of w over its period [t - P, t]."""
    edges = [e for e in edges if e[0] > t0]
    if len(edges) < 3:
        return 0.2
    t = np.array([e[0] for e in edges]) - t0
    w = np.array([e[1] for e in edges])
    a, b = t - 2 * np.pi / w, t                      # each period, relative to the step
    best, best_err = 0.2, float("inf")
    for tau in np.geomspace(0.01, 5.0, 600):
        a0 = np.maximum(a, 0.0)                      # the part before the step runs at w_lo
        rise = (w_hi * (b - a0) + (w_lo - w_hi) * tau * (np.exp(-a0 / tau) - np.exp(-b / tau)))
        mean = (w_lo * (a0 - a) + rise) / (b - a)
        err = float(np.sum((mean - w) ** 2))
        if err < best_err:
            best, best_err = float(tau), err
    return best
